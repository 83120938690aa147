//! A camera's frames: fewer than one a tick, late, of a few markers. The filter applies a late
//! frame at its capture tick and steps the mean forward again; once caught up its estimate is
//! the one the same frames give undelayed — to the bit, since both run the same operations.
//! The marker model's Jacobian is checked against finite differences of h.
mod common;

use common::{filter, moving_arm, swing};
use rodloop_estimator::ekf::{CovarianceSteps, Ekf, FilterSettings, Sensor};
use rodloop_estimator::form::{auto_control_nodes, CovarianceKind};
use rodloop_estimator::observation::Observation;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{Grid, RodState, V3};
use rodloop_shared::dynamics::AppliedLoads;
use rodloop_shared::sensor::PositionSensor;

/// Frames every 25 ticks (200 Hz) of six markers, the last at the tip, taken up to tick 500;
/// the filter `latency` ticks late, its covariance inline. Returns the estimates of every tick.
fn run(latency: u64, markers: &[f64]) -> (Vec<RodState>, Vec<RodState>) {
    run_with(latency, markers, 0, &[])
}

/// [`run_with`] on the covariance thread in the sparse form (the default's: the reduced
/// subspace of 15 control nodes).
fn run_sparse(latency: u64, markers: &[f64]) -> Vec<RodState> {
    let mut settings = filter(1, 1, CovarianceSteps::FewestStable);
    settings.covariance = CovarianceKind::Subspace {
        control_nodes: auto_control_nodes(21),
    };
    run_settings(latency, markers, settings, &[]).0
}

/// [`run`] with the covariance on its thread (`gain_delay` 1) or inline (0), and the frames
/// captured at the ticks of `dropped` never arriving.
fn run_with(
    latency: u64,
    markers: &[f64],
    gain_delay: usize,
    dropped: &[u64],
) -> (Vec<RodState>, Vec<RodState>) {
    let settings = filter(gain_delay, 1, CovarianceSteps::FewestStable);
    run_settings(latency, markers, settings, dropped)
}

fn run_settings(
    latency: u64,
    markers: &[f64],
    settings: FilterSettings,
    dropped: &[u64],
) -> (Vec<RodState>, Vec<RodState>) {
    run_frames(latency, markers, settings, dropped, &[])
}

/// [`run_settings`] with the frames captured at the ticks of `rejected` arriving but not used
/// (as the role's guard refuses a frame: `None`).
fn run_frames(
    latency: u64,
    markers: &[f64],
    settings: FilterSettings,
    dropped: &[u64],
    rejected: &[u64],
) -> (Vec<RodState>, Vec<RodState>) {
    let config = Config::default();
    let (mut plant, at_rest) = moving_arm(&config);
    let grid = plant.model().grid.clone();
    let sensor = Sensor {
        markers: Some(markers.to_vec()),
        frame_every: 25,
        latency,
        gyros: None,
    };
    let mut ekf = Ekf::with_sensor(&config, at_rest, settings, sensor).expect("valid");
    let mut camera = PositionSensor::new(0.02, 3).expect("valid");
    let at = Observation::markers(&grid, markers);
    let mut u = AppliedLoads::zeros(grid.nodes);
    let mut frames: Vec<(u64, Vec<V3>)> = Vec::new();
    let (mut estimates, mut truths) = (Vec::new(), Vec::new());
    for k in 0..800u64 {
        if k % 25 == 0 && k <= 500 {
            // taken (its noise drawn), and lost on the way when dropped
            let mut y = vec![V3::zeros(); markers.len()];
            at.predict(plant.state(), &mut y);
            camera.perturb(&mut y);
            if !dropped.contains(&k) {
                frames.push((k, y));
            }
        }
        if let Some((c, y)) = frames.iter().find(|(c, _)| c + latency == k) {
            let y = (!rejected.contains(c)).then_some(&y[..]);
            match latency {
                0 => ekf.update_frame(y),
                _ => ekf.update_late(*c, y),
            }
            .expect("positive definite");
        }
        estimates.push(ekf.estimate().clone());
        truths.push(plant.state().clone());
        swing(plant.model(), k as f64 * config.sim.dt, &mut u);
        ekf.predict(&u);
        plant.set_applied(&u);
        plant.step();
    }
    (estimates, truths)
}

fn velocity_error(x: &RodState, truth: &RodState) -> f64 {
    (1..x.nodes())
        .map(|i| (x.velocity(i) - truth.velocity(i)).norm())
        .fold(0.0, f64::max)
}

/// The frames did something: by tick `at` the velocities the filter started without are found
/// (their largest error below half the start's).
fn assert_velocities_found(estimates: &[RodState], truths: &[RodState], at: usize) {
    let first = velocity_error(&estimates[0], &truths[0]);
    let last = velocity_error(&estimates[at], &truths[at]);
    assert!(
        last < 0.5 * first,
        "velocity error {first} at start, {last} at tick {at}"
    );
}

#[test]
fn a_late_frame_gives_the_undelayed_estimate_once_caught_up() {
    let markers = [0.1, 0.2, 0.3, 0.4, 0.45, 0.5];
    let (on_time, truths) = run(0, &markers);
    let (late, _) = run(50, &markers);
    // from the last frame's arrival on (captured at 500, in at 550) the two are one estimate
    for k in 550..800 {
        assert_eq!(late[k], on_time[k], "tick {k}");
    }
    // before it they differ: the late filter has not seen the frames of the last 10 ms
    assert!(late[540] != on_time[540]);
    assert_velocities_found(&on_time, &truths, 549);
}

/// On the covariance thread (the default `gain_delay` 1) a late frame's covariance work is
/// done off the critical path: the thread is handed the corrected capture when its frame
/// arrives and has the frames' interval to make the next capture's gain. It is the same filter
/// as the inline one, to the bit, at every tick (with the material estimated too: the thread
/// linearizes at the material the capture's model had) — and, once caught up, the same as the
/// thread's undelayed filter.
#[test]
fn on_the_covariance_thread_a_late_frame_gives_the_inline_filter_s_estimate_to_the_bit() {
    let markers = [0.1, 0.2, 0.3, 0.4, 0.45, 0.5];
    let (inline, _) = run_with(50, &markers, 0, &[]);
    let (threaded, _) = run_with(50, &markers, 1, &[]);
    for k in 0..800 {
        assert_eq!(threaded[k], inline[k], "tick {k}");
    }
    let (on_time, _) = run_with(0, &markers, 1, &[]);
    for k in 550..800 {
        assert_eq!(threaded[k], on_time[k], "tick {k}");
    }
    assert!(threaded[540] != on_time[540]);
    // with the material estimated too: the thread linearizes at the material the state
    // thread's model had at the capture, handed over with it
    let material = |gain_delay| {
        let mut settings = filter(gain_delay, 1, CovarianceSteps::FewestStable);
        settings.estimate_material = true;
        run_settings(50, &markers, settings, &[]).0
    };
    let (inline, threaded) = (material(0), material(1));
    for k in 0..800 {
        assert_eq!(threaded[k], inline[k], "the material estimated, tick {k}");
    }
    // the sparse form (the default's) alike: late on the thread, caught up, is on time
    let (late, on_time) = (run_sparse(50, &markers), run_sparse(0, &markers));
    for k in 550..800 {
        assert_eq!(late[k], on_time[k], "sparse, tick {k}");
    }
    assert!(late[540] != on_time[540] && late[600] != threaded[600]);
}

/// With the stepping forward spread over D = 10 predictions (`catch_up_ticks`, off the critical
/// path) the estimate is the live one until the corrected one has caught up, and from then on
/// the one the same frames give undelayed — to the bit. 200 Hz frames 50 ticks late: each frame's
/// branch takes 6 steps a prediction.
#[test]
fn a_late_frame_caught_up_over_ten_ticks_gives_the_undelayed_estimate_from_then_on() {
    let markers = [0.1, 0.2, 0.3, 0.4, 0.45, 0.5];
    let (on_time, truths) = run_with(0, &markers, 1, &[]);
    let mut settings = filter(1, 1, CovarianceSteps::FewestStable);
    settings.catch_up_ticks = 10;
    let (spread, _) = run_settings(50, &markers, settings, &[]);
    let (at_once, _) = run_with(50, &markers, 1, &[]);
    // the last frame arrives at 550; its branch reaches the live estimate at 560
    for k in 560..800 {
        assert_eq!(spread[k], on_time[k], "tick {k}");
    }
    // until then the live estimate, without the frame (the frames before it are in)
    assert!(spread[555] != at_once[555]);
    assert_velocities_found(&spread, &truths, 559);
    // between arrivals, once each branch is back, it is the filter that stepped at once
    for k in (0..800).filter(|k| (k % 25) >= 10) {
        assert_eq!(spread[k], at_once[k], "tick {k}");
    }
}

/// The same with the material estimated: the branch carries the material's sensitivities
/// (restored at the capture, corrected there, stepped with it), the live estimate its own, and
/// once back the branch's are the filter's — the estimates and the material found are those of
/// the filter that stepped forward at once.
#[test]
fn with_the_material_estimated_the_spread_catch_up_is_the_one_at_once() {
    let markers = [0.1, 0.2, 0.3, 0.4, 0.45, 0.5];
    let mut settings = filter(1, 1, CovarianceSteps::FewestStable);
    settings.estimate_material = true;
    let (at_once, _) = run_settings(50, &markers, settings, &[]);
    settings.catch_up_ticks = 10;
    let (spread, _) = run_settings(50, &markers, settings, &[]);
    for k in (0..800).filter(|k| (k % 25) >= 10) {
        assert_eq!(spread[k], at_once[k], "tick {k}");
    }
    assert!(spread[555] != at_once[555]);
}

/// Frames that never arrive (captures 200, 225 and 250) are measurements the filter does not
/// have: the exact filter skips their updates (P_j = P⁻_j), and the undelayed inline filter
/// with those frames missing is that filter. On the covariance thread the same filter is the
/// same bits at every tick; late (inline, and on the thread, which is handed a missing frame's
/// cycle when its latency is up) it is those bits once caught up. Twice the same run is the
/// same bits (no wait without end, nothing read depends on timing), and the frames after the
/// gap still find the velocities the filter started without.
#[test]
fn frames_that_never_arrive_are_skipped_as_the_exact_filter_skips_them() {
    let markers = [0.1, 0.2, 0.3, 0.4, 0.45, 0.5];
    let dropped = [200, 225, 250];
    let (exact, truths) = run_with(0, &markers, 0, &dropped);
    let (threaded, _) = run_with(0, &markers, 1, &dropped);
    for k in 0..800 {
        assert_eq!(threaded[k], exact[k], "on the thread, tick {k}");
    }
    let (late_inline, _) = run_with(50, &markers, 0, &dropped);
    let (late, _) = run_with(50, &markers, 1, &dropped);
    let (again, _) = run_with(50, &markers, 1, &dropped);
    assert_eq!(late, again);
    for k in 0..800 {
        assert_eq!(late[k], late_inline[k], "late, tick {k}");
    }
    for k in 550..800 {
        assert_eq!(late[k], exact[k], "late, caught up, tick {k}");
    }
    // the gap changed the estimate from the first missing frame on (tick 200)
    let (full, _) = run_with(0, &markers, 0, &[]);
    assert_eq!(exact[199], full[199]);
    assert!(exact[300] != full[300]);
    assert_velocities_found(&late, &truths, 549);
}

/// A frame that arrives and is not used (the role's guard rejected it) is a frame the filter
/// does not have: the same bits as the frame never arriving — the covariance is not downdated
/// for it — late on the thread and undelayed inline.
#[test]
fn a_rejected_frame_is_a_frame_that_never_came() {
    let markers = [0.1, 0.2, 0.3, 0.4, 0.45, 0.5];
    let gaps = [200, 225, 250];
    for (latency, gain_delay) in [(50, 1), (0, 0)] {
        let settings = filter(gain_delay, 1, CovarianceSteps::FewestStable);
        let (rejected, _) = run_frames(latency, &markers, settings, &[], &gaps);
        let (dropped, _) = run_frames(latency, &markers, settings, &gaps, &[]);
        for k in 0..800 {
            assert_eq!(rejected[k], dropped[k], "latency {latency}, tick {k}");
        }
    }
}

#[test]
fn the_marker_model_is_its_own_jacobian() {
    // h is linear in the node positions: h(x + δ) − h(x) = H δ exactly, H with (1 − t) and t
    let grid = Grid::new(0.5, 21);
    let x = RodState::arc(&grid, &V3::new(0.0, 1.5, 0.3), &V3::zeros());
    let s = [0.01, 0.0125, 0.3, 0.333, 0.5];
    let obs = Observation::markers(&grid, &s);
    let (mut h0, mut h1) = (vec![V3::zeros(); s.len()], vec![V3::zeros(); s.len()]);
    obs.predict(&x, &mut h0);
    for node in 1..grid.nodes {
        for k in 0..3 {
            let eps = 1e-6;
            let mut y = x.clone();
            let mut p = y.position(node);
            p[k] += eps;
            y.set_position(node, &p);
            obs.predict(&y, &mut h1);
            for (m, (a, b)) in h0.iter().zip(&h1).enumerate() {
                let fd = (b - a) / eps;
                let weight: f64 = obs
                    .entries(m)
                    .iter()
                    .filter(|(free, w)| *free + 1 == node && *w != 0.0)
                    .map(|(_, w)| *w)
                    .sum();
                let mut want = V3::zeros();
                want[k] = weight;
                assert!(
                    (fd - want).norm() < 1e-8,
                    "marker {m}, node {node}, axis {k}: {fd} vs {want}"
                );
            }
        }
    }
    // the marker at 0.01 m is 40 % of the way to node 1 from the clamped base: one entry, 0.4
    let e = obs.entries(0);
    assert_eq!(e[0].1, 0.0);
    assert!((e[1].1 - 0.4).abs() < 1e-12 && e[1].0 == 0);
}
