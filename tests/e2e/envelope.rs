//! The robustness envelope, one test a row of `rodloop bench envelope`'s matrix (seed 1,
//! 10 s, as the bench runs it, with the shipped filter: its form, gain interval, delay and
//! catch-up): the loop converges — the final tracking error in p and R below
//! 1 % of the initial, or, where the estimate limits it, below twice the estimation error of the
//! last second — and the filter is not overconfident about the positions (their time-averaged
//! NEES not above its 95 % χ² band; below it, the filter is conservative). The thresholds are
//! the envelope's targets, not a record of this code's output.
use rodloop_experiments::envelope::{run_one, Outcome, SCENARIOS};

fn row(r: usize) -> Outcome {
    row_with(r, &[])
}

fn row_with(r: usize, sets: &[&str]) -> Outcome {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let o = run_one(r, 1, 10.0, &sets).expect("the scenario's configuration is valid");
    eprintln!("{}", serde_json::to_string(&o).unwrap_or_default());
    o
}

/// Converged by the envelope's criterion (`run_one` decides it; here it is checked again from the
/// numbers it reports).
fn assert_converged(o: &Outcome) {
    assert_eq!(
        o.status, "converged",
        "row {} ({}): {o:?}",
        o.row, o.scenario
    );
    let ok = |ratio: f64, fin: f64, est: f64| ratio < 0.01 || fin < 2.0 * est;
    assert!(
        ok(o.ratio_p, o.final_tracking.p, o.final_estimation.p),
        "{o:?}"
    );
    assert!(
        ok(o.ratio_r, o.final_tracking.r, o.final_estimation.r),
        "{o:?}"
    );
    assert!(o.nees.samples > 500, "the NEES has its samples: {o:?}");
}

fn assert_not_overconfident(o: &Outcome) {
    assert!(SCENARIOS[o.row - 1].consistent);
    assert!(
        o.nees.per_dim <= o.nees.hi,
        "row {} ({}): NEES/d {} above its band {}–{}",
        o.row,
        o.scenario,
        o.nees.per_dim,
        o.nees.lo,
        o.nees.hi
    );
}

#[test]
fn row_1_the_paper_scenario() {
    let o = row(1);
    assert_converged(&o);
    assert!(o.ratio_p < 1e-3 && o.ratio_r < 1e-3, "{o:?}");
    assert_not_overconfident(&o);
}

/// The uncertain starts converge with the default Q = 0 too but are overconfident there; with
/// this process noise they are not, and track the same
/// (docs/decisions/0012-process-noise-defaults.md). Tested with it only, to keep the suite short.
const PROCESS_NOISE: [&str; 2] = [
    "estimator.process_noise_v=1e-2",
    "estimator.process_noise_w=1e-1",
];

#[test]
fn row_2_an_uncertain_start() {
    let o = row_with(2, &PROCESS_NOISE);
    assert_converged(&o);
    assert_not_overconfident(&o);
}

#[test]
fn row_3_a_wrong_start() {
    let o = row_with(3, &PROCESS_NOISE);
    assert_converged(&o);
    assert_not_overconfident(&o);
}

#[test]
fn row_4_a_swing_of_amplitude_1() {
    let o = row(4);
    assert_converged(&o);
    assert_not_overconfident(&o);
}

#[test]
fn row_5_the_harsh_swing() {
    // converges; its filter is allowed to be inconsistent (linearization error by design)
    assert_converged(&row(5));
}

#[test]
fn row_6_a_setpoint_to_a_bent_arc() {
    let o = row(6);
    assert_converged(&o);
    assert_not_overconfident(&o);
}

#[test]
fn row_7_a_precise_sensor() {
    let o = row(7);
    assert_converged(&o);
    assert_not_overconfident(&o);
}

#[test]
fn row_8_a_noisier_sensor() {
    let o = row(8);
    assert_converged(&o);
    assert_not_overconfident(&o);
}
