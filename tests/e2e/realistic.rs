//! Issue 14's rows: the estimator of a real arm — its own grid (21 nodes) and parameters, a
//! camera's markers at a camera's rate and latency — each a 10 s run of `rodloop bench
//! envelope`'s matrix (seed 1), measured on the estimator's grid against the truth interpolated
//! there. Each must keep its estimation error bounded and below the raw sensor's (the RMS error
//! of one marker, √(3σ²)) — the criterion — and end with its tracking error in p and R
//! a bounded fraction of the initial. The targets for that fraction, 1 % (rows 1, 3, 4)
//! and 5 % (rows 2, 5), are met in rows 1 and 2, 3 and 4 — row 1 with its model's lumped
//! inertia the continuum's (`estimator.rod.continuum_inertia`: the 21-node grid's error is its
//! lumped masses'; without it 0.73 %, 1.0 %), row 2 with the process noise its filter sets for
//! the parameters' error (1e-2, 1e-1; 28 % at the paper's Q = 0) and a gain every tick.
//! Measured final/initial p, R with seed 1 (README, "The estimator of a real arm"): row 1
//! 0.22 %, 0.38 % (seeds 1–5: 0.14–0.23 %, 0.30–0.45 %); row 2 1.9 %, 2.5 %; row 5 26 %, 29 %. The bounds below are the targets where they hold and about 1.5× the
//! measured numbers where they do not, so that a regression fails. Row 5's target stays open:
//! its five markers at 100 Hz see too little to follow a model 10 % off (with the process noise
//! of row 2 it ends at 32 %; with the truth fed back, at 2.3 %; 5 % would need the model's E to
//! ±0.8 % and ρ to ±0.6 %, `services/estimator/DESIGN.md`, session 8) — and no estimator can
//! get them that well from those frames: the Cramér–Rao bound of its run leaves the final
//! position 4.9× the target (`row_5s_sensor_cannot_know_…`). With a tracker's σ = 1 mm instead
//! and the material estimated, the same row meets both criteria (the envelope's row 15, the last
//! test).
use rodloop_experiments::envelope::{run_one, Outcome, SCENARIOS};

/// The row r is the envelope's row 8 + r.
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
    // 0.22 %, 0.38 % measured
    assert_row(&row(1), 0.01);
}

#[test]
fn row_2_a_mismodeled_arm() {
    // with the process noise the row sets for its model (1e-2, 1e-1) and a gain every tick:
    // 1.9 %, 2.5 % measured
    assert_row(&row(2), 0.05);
}

/// Row 2 is not an edge: its filter holds beside its configured numbers too. The model's
/// density 0.13 % lower (1897.5 kg/m³) diverged at tick 20 474 while the row's filter held its
/// gain over every second tick: with the row's q_ω that filter's covariance grew in the stiff
/// node-to-node modes' angular velocities (the gain's ω rows 4e-4 → 3.9 by 2.6 s), the
/// sensor's noise went into them, and the estimate's ω error grew from 3 to hundreds of rad/s
/// before the innovation covariance failed (services/estimator/DESIGN.md, session 15). With a gain
/// every tick it ends at 1.7 %, 2.4 % (seed 1; at 1890: 1.1 %, 2.0 %).
#[test]
fn row_2_holds_beside_its_configured_numbers() {
    let o = run_one(10, 1, 10.0, &["estimator.rod.density=1897.5".to_string()])
        .expect("the scenario's configuration is valid");
    eprintln!("{}", serde_json::to_string(&o).unwrap_or_default());
    assert_row(&o, 0.05);
    // the stiff modes stay where the every-tick filter keeps them (5.5 rad/s at most over
    // seeds 1–5 at the row's numbers; 30–57 under the held gain, on their way to diverging)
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

/// Row 5 from an uncertain start (the envelope's row 14, which the issue asks for): the filter
/// starts at the truth, unsure of it by the envelope's std (p 1 cm, η 0.05 rad, v 0.3 m/s, ω
/// 1 rad/s). Under the former prior ("shape": the node rotations and rates a random walk) seeds 1
/// and 2 diverged (2.1 s, 2.7 s) whatever the process noise: the rates' node-to-node modes, which
/// five markers at 100 Hz cannot see, kept their 1 rad/s and the estimate's ω went 15–30 rad/s
/// off. Under the default smooth prior (the curvatures the walk) all five seeds complete: seed 1
/// at 21.6 %, 24.7 % with ε_p 25 mm (seeds 1–5: 21.6–59 % in p; README, the five seeds' table).
#[test]
fn row_5_from_an_uncertain_start_completes() {
    let o = run_one(14, 1, 10.0, &[]).expect("the scenario's configuration is valid");
    eprintln!("{}", serde_json::to_string(&o).unwrap_or_default());
    assert_row(&o, 0.35);
}

/// Row 5's target against what its sensor can tell at all: the Cramér–Rao bound of its run on
/// the arm's E and ρ (known to ±10 % beforehand), carried to the final position at the worst
/// node (`rodloop bench identifiability`, `services/launcher/src/identifiability.rs`). Row 2,
/// whose sensor sees every node every tick, is bounded far below its target (measured 0.25×)
/// and meets it; row 5's five markers at 100 Hz leave even an estimator given everything but the
/// material 4.9× its target — which is why no filter here has met it. The bounds are computed
/// twice, the central differences' step 2× apart: the Fisher information must not depend on it
/// (their error is O(δ²): 2.5 % at 4× the step, measured; the differences must also stand above
/// the integrator's round-off).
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
/// row 2's process noise. There the frames carry enough (the bound above: 0.04 mm), and the
/// filter finds the arm's bending stiffness and density to 0.6 % (seeds 1–5: 0.909–0.914 and
/// 1.051–1.053 of the estimator's, the truth 0.909 and 1.053) and keeps its estimate below that
/// sensor's raw error (1.30–1.55 mm against 1.73 mm). The Estimate block carries the material to
/// the controller, whose feedforward then cancels the arm's loads, not the configured model's:
/// the arm ends at 0.24–0.68 % (p) and 1.1–4.3 % (R), where it ended at 1.9–2.3 % and
/// 2.5–5.25 % while the controller kept the configured material (before session 12). So the final p is
/// held below 1 %, which that controller missed on every seed.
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
