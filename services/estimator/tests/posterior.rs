//! The posterior covariance the filter hands over with its estimate (`Ekf::position_covariance`,
//! `Ekf::node_covariance`, `Ekf::covariance_tick`), in both forms, against independent
//! references: the inline filter's own dense P (`Covariance::position_block` and P's entries),
//! the covariance thread's tick (gain delay d, gain every k) against the inline filter's P of
//! that tick (the two are the same filter to the bit: `gain_delay.rs`), the reduced subspace
//! with every node a control node (φ = I) against the dense P, and the subspace's prolongation
//! against an explicit Φ P_z Φᵀ built here with nalgebra from the hat weights' definition
//! (docs/decisions/0001-reduced-error-subspace.md). Scenario: `common::moving_arm`, `swing`.
mod common;

use nalgebra::DMatrix;
use rodloop_estimator::ekf::{CovarianceSteps, Ekf, FilterSettings};
use rodloop_estimator::form::CovarianceKind;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::V3;
use rodloop_shared::dynamics::AppliedLoads;
use rodloop_shared::sensor::PositionSensor;

/// What a run keeps of each tick t (after its update): the covariance's tick, the d × d
/// position covariance, the nodes' 3 × 3 blocks (position, rotation), and — inline only — the
/// dense P's position block and rotation blocks read from `Ekf::covariance` directly.
struct Tick {
    of: Option<u64>,
    position: Vec<f64>,
    nodes: Vec<(nalgebra::Matrix3<f64>, nalgebra::Matrix3<f64>)>,
    reference: Option<(Vec<f64>, Vec<nalgebra::Matrix3<f64>>)>,
    /// The raw handed-over blocks (P_z's for the subspace).
    raw: (DMatrix<f64>, DMatrix<f64>),
}

fn run(settings: FilterSettings, ticks: usize) -> Vec<Tick> {
    let config = Config::default();
    let n = config.rod.nodes;
    let d = 3 * (n - 1);
    let (mut plant, at_rest) = common::moving_arm(&config);
    let inline = settings.gain_delay == 0;
    let mut ekf = Ekf::new(&config, at_rest, settings).expect("valid config");
    let mut sensor = PositionSensor::new(0.02, 2026).expect("valid variance");
    let mut u = AppliedLoads::zeros(n);
    let mut y = vec![V3::zeros(); n];
    let mut kept = Vec::new();
    let keep = |ekf: &Ekf| {
        let mut position = vec![0.0; d];
        position.resize(d * d, 0.0);
        ekf.position_covariance(&mut position);
        let reference = inline.then(|| {
            let mut block = vec![0.0; d * d];
            ekf.covariance().position_block(&mut block);
            let p = &ekf.covariance().p;
            let rot = (0..n - 1)
                .map(|a| nalgebra::Matrix3::from_fn(|k, l| p[(6 * a + 3 + k, 6 * a + 3 + l)]))
                .collect();
            (block, rot)
        });
        let post = ekf.posterior();
        let to = |m: &faer::Mat<f64>| DMatrix::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)]);
        Tick {
            of: ekf.covariance_tick(),
            position,
            nodes: (0..n).map(|i| ekf.node_covariance(i)).collect(),
            reference,
            raw: (to(&post.position), to(&post.rotation)),
        }
    };
    for k in 0..ticks {
        sensor.measure(plant.state(), &mut y);
        ekf.update(&y).expect("filter stays positive definite");
        kept.push(keep(&ekf));
        common::swing(ekf.model(), k as f64 * config.sim.dt, &mut u);
        plant.set_applied(&u);
        plant.step();
        ekf.predict(&u);
    }
    kept
}

fn settings(delay: usize, every: usize, kind: CovarianceKind) -> FilterSettings {
    FilterSettings {
        covariance: kind,
        ..common::filter(delay, every, CovarianceSteps::Plant)
    }
}

#[test]
fn the_inline_filter_hands_over_its_dense_p_of_the_same_tick() {
    let n = Config::default().rod.nodes;
    for every in [1usize, 3] {
        for (t, tick) in run(settings(0, every, CovarianceKind::Dense), 40)
            .iter()
            .enumerate()
        {
            let t = t as u64;
            // every tick its own; with a gain every k, the last refresh's (its P after its
            // downdate, which the ticks up to the next refresh leave alone)
            assert_eq!(tick.of, Some(t - t % every as u64), "k = {every}, tick {t}");
            if every == 1 {
                let (block, rot) = tick.reference.as_ref().expect("inline");
                assert_eq!(
                    &tick.position, block,
                    "tick {t}: Covariance::position_block"
                );
                for a in 0..n - 1 {
                    assert_eq!(tick.nodes[a + 1].1, rot[a], "tick {t}, node {}", a + 1);
                    let d = 3 * (n - 1);
                    let own = nalgebra::Matrix3::from_fn(|k, l| block[3 * a + k + d * (3 * a + l)]);
                    assert_eq!(tick.nodes[a + 1].0, own, "tick {t}, node {}", a + 1);
                }
            }
            assert_eq!(tick.nodes[0].0, nalgebra::Matrix3::zeros(), "the base");
            assert!(tick.nodes[n - 1].0.trace() > 0.0);
        }
    }
}

#[test]
fn the_covariance_thread_hands_over_the_posterior_of_a_named_earlier_tick() {
    for (delay, every) in [(1usize, 1usize), (1, 2), (2, 1), (3, 2)] {
        let ticks = 40;
        let inline = run(settings(0, every, CovarianceKind::Dense), ticks);
        let piped = run(settings(delay, every, CovarianceKind::Dense), ticks);
        let (d, k) = (delay as u64, every as u64);
        for (t, tick) in piped.iter().enumerate() {
            let t = t as u64;
            // the gain of refresh r = ⌊(t + 1 − d)/k⌋·k carries P_{r−k} (riccati.rs)
            let want = (t + 1).saturating_sub(d);
            let r = want - want % k;
            let of = r.checked_sub(k);
            assert_eq!(tick.of, of, "d = {delay}, k = {every}, tick {t}");
            match of {
                None => {
                    // the prior P₀, as the inline filter has it before its first update
                    assert!(tick.position.iter().all(|v| v.is_finite()));
                    assert!(tick.nodes[1].0.trace() > 0.0, "the prior is not zero");
                }
                Some(j) if delay == 1 => {
                    // d = 1 is the inline filter to the bit: its P of tick j
                    let reference = &inline[j as usize];
                    assert_eq!(reference.of, Some(j));
                    assert_eq!(
                        tick.position, reference.position,
                        "d 1, k {every}, tick {t}"
                    );
                    assert_eq!(tick.nodes, reference.nodes, "d 1, k {every}, tick {t}");
                }
                Some(_) => {}
            }
        }
    }
}

#[test]
fn the_subspace_with_every_node_a_control_node_is_the_full_covariance() {
    let n = Config::default().rod.nodes;
    let ticks = 300;
    let dense = run(settings(1, 1, CovarianceKind::Dense), ticks);
    let every = CovarianceKind::Subspace { control_nodes: n };
    let sparse = run(settings(1, 1, every), ticks);
    // φ = I: the handed-over P_z block is the position covariance itself
    for tick in &sparse {
        let raw: Vec<f64> = tick.raw.0.iter().copied().collect();
        assert_eq!(tick.position, raw);
    }
    // the prior: P_z = P₀ exactly (the trace-matched projection with φ = I is the identity)
    assert_eq!(sparse[0].of, None);
    assert_eq!(sparse[0].position, dense[0].position, "P₀");
    assert_eq!(sparse[0].nodes, dense[0].nodes, "P₀");
    // after frames: the same covariance but for the step (one Crank–Nicolson step per tick
    // against the dense form's explicit sub-steps; decision 0001: 0.1 % in the errors), which
    // differ while the prior's velocity uncertainty moves into the positions (≈ 10 % over the
    // first ticks) and agree once the frames hold the covariance (after 50 ticks, 10 ms)
    let (mut worst, mut worst_trace) = (0.0f64, 0.0f64);
    let d = 3 * (n - 1);
    for (t, (s, dn)) in sparse.iter().zip(&dense).enumerate().skip(50) {
        let trace = |x: &[f64]| (0..d).map(|i| x[i + d * i]).sum::<f64>();
        worst_trace = worst_trace.max((trace(&s.position) / trace(&dn.position) - 1.0).abs());
        let d = dn;
        assert_eq!(s.of, d.of, "tick {t}");
        let diff: f64 = s
            .position
            .iter()
            .zip(&d.position)
            .map(|(a, b)| (a - b).powi(2))
            .sum();
        let norm: f64 = d.position.iter().map(|b| b * b).sum();
        worst = worst.max((diff / norm).sqrt());
    }
    eprintln!(
        "φ = I against the dense P: worst relative Frobenius difference {worst:.3e}, \
         of the trace {worst_trace:.3e}"
    );
    assert!(worst < 0.01, "{worst}");
}

/// The control nodes' fine indices i_c = round(c·M/M_c) and the hat weights between them, as
/// decision 0001 defines them: a dense M × M_c matrix φ (the base's column dropped).
fn hat(m: usize, mc: usize) -> DMatrix<f64> {
    let at: Vec<f64> = (0..=mc)
        .map(|c| ((c * m) as f64 / mc as f64).round())
        .collect();
    DMatrix::from_fn(m, mc, |a, b| {
        let (s, lo, mid) = ((a + 1) as f64, at[b], at[b + 1]);
        let hi = at.get(b + 2).copied().unwrap_or(f64::INFINITY);
        if s > lo && s <= mid {
            (s - lo) / (mid - lo)
        } else if s > mid && s < hi {
            (hi - s) / (hi - mid)
        } else {
            0.0
        }
    })
}

#[test]
fn the_subspace_prolongs_its_control_nodes_blocks() {
    let n = Config::default().rod.nodes;
    let (m, control) = (n - 1, 8);
    let kind = CovarianceKind::Subspace {
        control_nodes: control,
    };
    let phi = hat(m, control - 1);
    let big = phi.kronecker(&DMatrix::<f64>::identity(3, 3));
    for (t, tick) in run(settings(1, 2, kind), 30).iter().enumerate() {
        let (pz, rz) = &tick.raw;
        assert_eq!(pz.nrows(), 3 * (control - 1));
        let sigma = &big * pz * big.transpose();
        let rot = &big * rz * big.transpose();
        let scale = sigma.amax();
        for (i, (a, b)) in tick.position.iter().zip(sigma.iter()).enumerate() {
            assert!(
                (a - b).abs() <= 1e-12 * scale,
                "tick {t}, entry {i}: {a} vs {b}"
            );
        }
        for a in 0..m {
            let block =
                |x: &DMatrix<f64>| nalgebra::Matrix3::from_fn(|k, l| x[(3 * a + k, 3 * a + l)]);
            let (p, r) = tick.nodes[a + 1];
            assert!(
                (p - block(&sigma)).amax() <= 1e-12 * scale,
                "tick {t}, node {a}"
            );
            assert!(
                (r - block(&rot)).amax() <= 1e-12 * rot.amax(),
                "tick {t}, node {a}"
            );
        }
    }
}
