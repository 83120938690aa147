//! The envelope measures the filter that ships (issue 37): every row runs the configuration's
//! defaults for the filter's form, gain interval, gain delay and catch-up, and its NEES is that
//! filter's — the reduced subspace's positions from their prolonged covariance Φ_p P_z Φ_pᵀ,
//! compared with the estimate and the truth at the tick the posterior is of.
use rodloop_experiments::envelope::{config, run_one, NeesTarget, SCENARIOS};
use rodloop_shared::config::{Config, CovarianceStructure};

/// Every row runs the default filter but the one row whose label names another (row 10: a gain
/// every tick); no row forces the dense form or puts the covariance on the calling thread.
#[test]
fn every_row_runs_the_shipped_filter() {
    let shipped = Config::default().estimator;
    assert_eq!(shipped.covariance, CovarianceStructure::Sparse);
    for (i, sc) in SCENARIOS.iter().enumerate() {
        let c = config(sc, 1, 1.0, &[]).expect("the row's configuration is valid");
        let e = &c.estimator;
        assert_eq!(e.covariance, shipped.covariance, "row {}", i + 1);
        assert_eq!(e.gain_delay, shipped.gain_delay, "row {}", i + 1);
        assert_eq!(e.catch_up_ticks, shipped.catch_up_ticks, "row {}", i + 1);
        match sc.name.contains("a gain every tick") {
            true => assert_eq!(e.gain_every, 1, "row {}", i + 1),
            false => assert_eq!(e.gain_every, shipped.gain_every, "row {}", i + 1),
        }
    }
}

/// A disturbed row's filter takes the process noise the disturbance implies, on its own model
/// (docs/estimator.md, "Process noise from a disturbance": 1.01e-3 and 0.101 on the paper's rod).
#[test]
fn a_disturbed_row_takes_the_process_noise_of_its_disturbance() {
    let (row, sc) = SCENARIOS
        .iter()
        .enumerate()
        .find(|(_, sc)| sc.disturbed && sc.name.starts_with("paper"))
        .expect("the paper's row, disturbed");
    assert_eq!(sc.nees, NeesTarget::Band, "row {}", row + 1);
    let c = config(sc, 1, 1.0, &[]).expect("valid");
    assert!((c.sim.disturbance_force - 0.08).abs() < 1e-12);
    assert!(
        (c.estimator.process_noise_v / 1.01e-3 - 1.0).abs() < 0.01,
        "{:?}",
        c.estimator
    );
    assert!(
        (c.estimator.process_noise_w / 0.101 - 1.0).abs() < 0.01,
        "{:?}",
        c.estimator
    );
}

/// The paper's row under the disturbance with the shipped sparse filter: its NEES is computed
/// (not "—") over the rank of the prolonged covariance — 3 × 14 free control nodes of the
/// default 15, not the 60 of the 20 free nodes — and the filter is not overconfident: its
/// NEES/d not above the band, nor collapsed to the 0.000 of a truth without the noise it
/// assumes.
#[test]
fn the_sparse_forms_nees_is_of_its_prolonged_posterior() {
    let row = 1 + SCENARIOS
        .iter()
        .position(|sc| sc.disturbed && sc.name.starts_with("paper"))
        .expect("the paper's row, disturbed");
    let o = run_one(row, 1, 10.0, &[]).expect("the row runs");
    eprintln!("{}", serde_json::to_string(&o).unwrap_or_default());
    assert_eq!(o.status, "converged", "{o:?}");
    assert!(o.nees.samples > 500, "{o:?}");
    assert_eq!(o.nees.dim, 42, "{o:?}");
    assert!(o.nees.per_dim <= o.nees.hi, "{o:?}");
    assert!(o.nees.per_dim > 0.5, "{o:?}");
}

/// Late frames (markers at the nodes, 200 Hz, 10 ms late, disturbed): the NEES is computed at
/// each frame's capture tick — the estimate that frame corrected there against the truth then
/// and the posterior of that tick — not left out, and it is not overconfident.
#[test]
fn late_frames_have_a_nees_at_their_capture_tick() {
    let row = 1 + SCENARIOS
        .iter()
        .position(|sc| sc.disturbed && sc.name.starts_with("markers at the estimator's nodes"))
        .expect("the late camera's row, disturbed");
    let c = config(&SCENARIOS[row - 1], 1, 1.0, &[]).expect("valid");
    assert!(c.latency_ticks() > 0);
    let o = run_one(row, 1, 4.0, &[]).expect("the row runs");
    eprintln!("{}", serde_json::to_string(&o).unwrap_or_default());
    assert_eq!(o.status, "converged", "{o:?}");
    // 3 s after the settling second, a sample every 10 ms
    assert!(o.nees.samples > 250, "{o:?}");
    assert_eq!(o.nees.dim, 42, "{o:?}");
    assert!(o.nees.per_dim <= o.nees.hi && o.nees.per_dim > 0.5, "{o:?}");
}
