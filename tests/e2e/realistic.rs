//! The estimator of a real arm — its own grid (21 nodes) and parameters, a camera's markers at
//! a camera's rate and latency — in five rows, each a 10 s run of `rodloop bench envelope`'s
//! matrix (seed 1) with the shipped filter (its form, gain interval, delay and catch-up),
//! measured on the estimator's grid against the truth interpolated there. Each
//! must keep its estimation error bounded and below the raw sensor's (the RMS error of one
//! marker, √(3σ²)) and end with its tracking error in p and R a bounded fraction of the
//! initial. The targets for that fraction, 1 % (rows 1, 3, 4) and 5 % (rows 2, 5), are met in
//! rows 1 to 4 — row 1 with its model's lumped inertia the continuum's (what
//! `estimator.rod.continuum_inertia = "auto"`, the default, gives a model on a grid other than
//! the plant's: the 21-node grid's error is its lumped masses',
//! docs/decisions/0007-continuum-inertia.md), row 2 with the process noise its filter sets for
//! the parameters' error (1e-2, 1e-1) and a gain every tick
//! (docs/decisions/0012-process-noise-defaults.md). The bounds below are the targets where they
//! hold and about 1.5× the row's result where they do not, so that a regression fails. Row 5's
//! target is not met: its five markers at 100 Hz see too little to follow a model 10 % off, and
//! no estimator can learn the material well enough from those frames — the Cramér–Rao bound of
//! its run leaves the final position above the target (`row_5s_sensor_cannot_know_…`,
//! docs/decisions/0011-row-5-sensor-bound.md). With a tracker's σ = 1 mm instead and the
//! material estimated, the same row meets both criteria (the envelope's row 15, the last test).
use rodloop_experiments::envelope::{run_one, Outcome, SCENARIOS};

/// Row r here is the envelope's row 8 + r.
fn row(r: usize) -> Outcome {
    let o = run_one(8 + r, 1, 10.0, &[]).expect("the scenario's configuration is valid");
    eprintln!("{}", serde_json::to_string(&o).unwrap_or_default());
    o
}

fn assert_row(o: &Outcome, within: f64) {
    let name = SCENARIOS[o.row - 1].name;
    assert!(o.status != "diverged", "{name}: {o:?}");
    // the paper's sensor: σ² = 0.02 m² per axis
    let raw = (3.0f64 * 0.02).sqrt();
    let est = &o.max_estimation_after_1s;
    assert!(
        est.p.is_finite() && est.p < raw,
        "{name}: ε_p {} against the raw sensor's {raw}",
        est.p
    );
    assert!(
        o.ratio_p < within && o.ratio_r < within,
        "{name}: final tracking over initial p {}, R {} (target < {within})",
        o.ratio_p,
        o.ratio_r
    );
}

#[test]
fn row_1_plant_81_nodes_estimator_21() {
    assert_row(&row(1), 0.01);
}

#[test]
fn row_2_a_mismodeled_arm() {
    // with the process noise the row sets for its model (1e-2, 1e-1) and a gain every tick
    assert_row(&row(2), 0.05);
}

/// Row 2 is not an edge: its filter holds beside its configured numbers too — here the model's
/// density 0.13 % lower (1897.5 kg/m³). That model is where a gain held over two ticks with the
/// covariance linearized once per refresh fails: under the row's q_ω the covariance grows in
/// the stiff node-to-node modes' angular velocities, the sensor's noise goes into them and the
/// innovation covariance fails (docs/decisions/0008-every-k-linearized-per-tick.md). The row
/// takes a gain every tick.
#[test]
fn row_2_holds_beside_its_configured_numbers() {
    let o = run_one(10, 1, 10.0, &["estimator.rod.density=1897.5".to_string()])
        .expect("the scenario's configuration is valid");
    eprintln!("{}", serde_json::to_string(&o).unwrap_or_default());
    assert_row(&o, 0.05);
    // the stiff modes stay where the every-tick filter keeps them, far below the angular
    // velocity errors of a filter on its way to diverging
    assert!(o.max_estimation_after_1s.w < 15.0, "{o:?}");
}

#[test]
fn row_3_a_camera_at_200_hz_10_ms_late() {
    assert_row(&row(3), 0.01);
}

#[test]
fn row_4_five_markers_at_100_hz() {
    assert_row(&row(4), 0.01);
}

#[test]
fn row_5_all_together() {
    assert_row(&row(5), 0.45);
}

/// Row 5 from an uncertain start (the envelope's row 14): the filter starts at the truth,
/// unsure of it by the envelope's std (p 1 cm, η 0.05 rad, v 0.3 m/s, ω 1 rad/s). It completes
/// under the default smooth prior (the curvatures the walk), which gives little uncertainty to
/// the rates' node-to-node modes that five markers at 100 Hz cannot see; under the "shape"
/// prior (the node rotations and rates a random walk) the estimate's ω drifts off and the
/// filter can diverge (docs/decisions/0004-smooth-initial-prior.md).
#[test]
fn row_5_from_an_uncertain_start_completes() {
    let o = run_one(14, 1, 10.0, &[]).expect("the scenario's configuration is valid");
    eprintln!("{}", serde_json::to_string(&o).unwrap_or_default());
    assert_row(&o, 0.35);
}

/// Row 5's target against what its sensor can tell at all: the Cramér–Rao bound of its run on
/// the arm's E and ρ (known to ±10 % beforehand), carried to the final position at the worst
/// node (`rodloop bench identifiability`, `experiments/src/identifiability.rs`). Row 2,
/// whose sensor sees every node every tick, is bounded far below its target and meets it; row
/// 5's five markers at 100 Hz leave even an estimator given everything but the material
/// several times its target, so no filter can meet it
/// (docs/decisions/0011-row-5-sensor-bound.md). The bounds are computed twice, the central
/// differences' step 2× apart: the Fisher information must not depend on it (their error is
/// O(δ²); the differences must also stand above the integrator's round-off).
#[test]
fn row_5s_sensor_cannot_know_the_material_to_what_its_target_needs_row_2s_can() {
    use rodloop_experiments::identifiability::{bound, STEP};
    let b = |row: usize, step: f64| {
        let b = bound(8 + row, 1, 10.0, 0.05, &[], step).expect("the scenario runs");
        eprintln!("{}", serde_json::to_string(&b).unwrap_or_default());
        b
    };
    let (b5, b5_wide) = (b(5, STEP), b(5, 2.0 * STEP));
    let b2 = b(2, STEP);
    for i in 0..2 {
        for j in 0..2 {
            let (f, g) = (b5.fisher[i][j], b5_wide.fisher[i][j]);
            assert!(
                (f - g).abs() < 0.01 * f.abs(),
                "𝓘[{i}][{j}] {f} with step {STEP}, {g} with 2× that"
            );
        }
    }
    // the frames are those the row's sensor delivers within the run: 10 s at 100 Hz, the last
    // 10 ms late frame captured by 9.99 s; five markers (every node, every tick, in row 2)
    assert_eq!((b5.frames, b5.coordinates), (1000, 15_000));
    assert_eq!((b2.frames, b2.coordinates), (50_001, 50_001 * 60));
    assert!(b2.bound_over_target < 0.5, "row 2: {b2:?}");
    assert!(b5.bound_over_target > 2.0, "row 5: {b5:?}");
    // a bound: the run's own filter, which does not estimate the material, ends above it
    assert!(b5.final_estimation_p_m > b5.final_position_std_m, "{b5:?}");
    assert!(b2.final_estimation_p_m > b2.final_position_std_m, "{b2:?}");
}

/// Row 5 with a motion-capture tracker's noise (σ = 1 mm) instead of the paper's 0.14 m — the
/// envelope's row 15, which also estimates the material (`estimator.material = "estimated"`) with
/// row 2's process noise. There the frames carry enough, and the filter finds the arm's
/// bending stiffness and density to within 1 % and keeps its estimate below that sensor's raw
/// error. The Estimate block carries the material to the controller, whose feedforward then
/// cancels the arm's loads, not the configured model's, so the final p is held below 1 %,
/// which a controller on the configured material misses
/// (docs/decisions/0006-material-estimation.md).
#[test]
fn row_5_with_a_tracker_learns_the_material_and_meets_the_target() {
    let o = run_one(15, 1, 10.0, &[]).expect("the scenario's configuration is valid");
    eprintln!("{}", serde_json::to_string(&o).unwrap_or_default());
    assert!(o.status != "diverged", "{o:?}");
    let raw = (3.0f64 * 1e-6).sqrt();
    let est = &o.max_estimation_after_1s;
    assert!(est.p < raw, "ε_p {} against the raw sensor's {raw}", est.p);
    assert!(o.ratio_p < 0.05 && o.ratio_r < 0.05, "{o:?}");
    assert!(
        o.ratio_p < 0.01,
        "the controller's feedforward uses the material found: {o:?}"
    );
    // the truth: E 3.0e7 and ρ 2000 against the estimator's 3.3e7 and 1900
    let truth = [3.0 / 3.3, 2000.0 / 1900.0];
    let found = o.material.expect("the material is estimated");
    for (f, t) in found.iter().zip(truth) {
        assert!(
            (f / t - 1.0).abs() < 0.01,
            "found {found:?}, the truth {truth:?}"
        );
    }
}
