//! The covariance off the critical path against the sequential exact filter (the reference every
//! faster form is compared with): with gain delay d = 1 the covariance thread computes exactly
//! the gains the sequential filter would, so the estimates agree to the bit; with d = 2 and 5
//! the gain is d − 1 ticks stale and the estimation error grows by a measured, bounded amount.
//! Scenario: `common::moving_arm` and `common::swing`, as in `accuracy.rs`.
mod common;

use rodloop_estimator::ekf::{CovarianceSteps, Ekf};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{RodState, V3};
use rodloop_shared::dynamics::AppliedLoads;
use rodloop_shared::sensor::PositionSensor;

const TICKS: usize = 3000; // 0.6 s
const FROM: usize = 1500; // errors over the last 0.3 s

/// The estimates of every tick after FROM, and the RMS position error over them.
fn run(delay: usize) -> (Vec<RodState>, f64, f64) {
    run_with(delay, 1, CovarianceSteps::Plant)
}

fn run_with(delay: usize, every: usize, steps: CovarianceSteps) -> (Vec<RodState>, f64, f64) {
    let config = Config::default();
    let n = config.rod.nodes;
    let (mut plant, at_rest) = common::moving_arm(&config);
    let settings = common::filter(delay, every, steps);
    let mut ekf = Ekf::new(&config, at_rest, settings).expect("valid config");
    let mut sensor = PositionSensor::new(0.02, 2026).expect("valid variance");
    let mut u = AppliedLoads::zeros(n);
    let mut y = vec![V3::zeros(); n];
    let (mut sq, mut count, mut worst_v) = (0.0, 0usize, 0.0f64);
    let mut kept = Vec::new();
    for k in 0..TICKS {
        let t = k as f64 * config.sim.dt;
        sensor.measure(plant.state(), &mut y);
        ekf.update(&y).expect("filter stays positive definite");
        if k >= FROM {
            let (x, truth) = (ekf.estimate(), plant.state());
            for i in 1..n {
                sq += (x.position(i) - truth.position(i)).norm_squared();
                worst_v = worst_v.max((x.velocity(i) - truth.velocity(i)).norm());
                count += 1;
            }
            kept.push(x.clone());
        }
        common::swing(ekf.model(), t, &mut u);
        plant.set_applied(&u);
        plant.step();
        ekf.predict(&u);
    }
    (kept, (sq / count as f64).sqrt(), worst_v)
}

#[test]
fn delayed_gains_against_the_sequential_exact_filter() {
    let (exact, rms0, v0) = run(0);
    let (one, rms1, _) = run(1);
    assert!(
        exact.iter().zip(&one).all(|(a, b)| a == b),
        "d = 1 is the sequential filter, bit for bit"
    );
    assert_eq!(rms0, rms1);
    let raw = (3.0f64 * 0.02).sqrt();
    eprintln!(
        "d = 0/1: RMS position error {rms0:.4e} m (raw {raw:.3} m), worst |ε_v| {v0:.3e} m/s"
    );
    for d in [2usize, 5] {
        let (_, rms, v) = run(d);
        eprintln!(
            "d = {d}: RMS position error {rms:.4e} m ({:+.2} % against exact), worst |ε_v| {v:.3e} m/s",
            100.0 * (rms / rms0 - 1.0)
        );
        // a stale gain costs accuracy, boundedly: still 10x below the raw measurement
        assert!(rms < 2.0 * rms0, "d = {d}: {rms} vs {rms0}");
        assert!(rms < raw / 10.0, "d = {d}");
        assert!(rms != rms0, "d = {d} is a different filter");
    }
}

/// The multi-rate forms against the exact filter: a gain refreshed every k ticks (the ticks
/// between corrected with it), and a covariance transition of the fewest stable sub-steps (one
/// at 21 nodes) instead of the plant's two. Off the critical path (d = 1) each is the same
/// filter as inline, bit for bit.
#[test]
fn refreshed_gains_against_the_sequential_exact_filter() {
    let (_, rms0, _) = run(0);
    use CovarianceSteps::{FewestStable, Plant};
    for (every, steps, bound) in [
        (2usize, Plant, 0.01),
        (5, Plant, 0.10),
        (1, FewestStable, 0.01),
        (2, FewestStable, 0.01),
        (3, FewestStable, 0.5),
        (4, FewestStable, 0.5),
        (5, FewestStable, 0.5),
    ] {
        let (inline, rms, v) = run_with(0, every, steps);
        let (piped, rms_piped, _) = run_with(1, every, steps);
        assert!(
            inline.iter().zip(&piped).all(|(a, b)| a == b),
            "k = {every}, {steps:?}: the covariance thread is the inline filter"
        );
        assert_eq!(rms, rms_piped);
        let excess = rms / rms0 - 1.0;
        eprintln!(
            "gain every {every} tick(s), covariance sub-steps {steps:?}: RMS position error {rms:.4e} m ({:+.3} % against exact), worst |ε_v| {v:.3e} m/s",
            100.0 * excess
        );
        assert!(
            excess < bound,
            "k = {every}, {steps:?}: {:+.3} %",
            100.0 * excess
        );
    }
}

/// Every tick's frame of every node, those of ticks 200–209 rejected (`update_frame(None)`, as
/// the role's guard refuses one) or lost (no update at all); the estimates of every tick and
/// the final covariance.
fn run_gaps(delay: usize, rejected: bool) -> (Vec<RodState>, Vec<f64>) {
    let config = Config::default();
    let n = config.rod.nodes;
    let (mut plant, at_rest) = common::moving_arm(&config);
    let settings = common::filter(delay, 1, CovarianceSteps::Plant);
    let mut ekf = Ekf::new(&config, at_rest, settings).expect("valid config");
    let mut sensor = PositionSensor::new(0.02, 2026).expect("valid variance");
    let mut u = AppliedLoads::zeros(n);
    let mut y = vec![V3::zeros(); n];
    let mut kept = Vec::new();
    for k in 0..400 {
        sensor.measure(plant.state(), &mut y);
        match (200..210).contains(&k) {
            false => ekf.update(&y).expect("positive definite"),
            true if rejected => ekf.update_frame(None).expect("positive definite"),
            true => {}
        }
        kept.push(ekf.estimate().clone());
        common::swing(ekf.model(), k as f64 * config.sim.dt, &mut u);
        plant.set_applied(&u);
        plant.step();
        ekf.predict(&u);
    }
    let p = ekf
        .covariance()
        .p
        .col_iter()
        .flat_map(|c| c.iter().copied().collect::<Vec<_>>());
    (kept, p.collect())
}

/// A frame not used is a measurement the filter does not have: the exact filter skips its
/// update, P_k = P⁻_k (no frame at all is that filter by construction). A rejected frame gives
/// those bits — estimates and covariance — inline; on the covariance thread (d = 1), which is
/// told at the hand-over that the tick's frame was not used, the estimates are those bits too.
#[test]
fn a_frame_not_used_leaves_the_covariance_at_its_prediction() {
    let (exact, p_exact) = run_gaps(0, false);
    let (rejected, p_rejected) = run_gaps(0, true);
    assert_eq!(rejected, exact);
    assert_eq!(p_rejected, p_exact);
    for rejected in [false, true] {
        let (threaded, _) = run_gaps(1, rejected);
        for k in 0..400 {
            assert_eq!(
                threaded[k], exact[k],
                "on the thread, rejected {rejected}, tick {k}"
            );
        }
    }
}
