//! The paper's scenario (section V), as `rodloop run` runs it by default: 21 nodes, dt 2e-4,
//! 10 s, noisy positions, the controller driven by the estimate. Checked against the theory, not
//! against a recorded run: the desired swing starts at rest at the end of its swing (phase π/2),
//! so every node's initial tracking error is in position only, and the error ODE
//! ë + k_v ė + k_p e = 0 with k_p = 1, k_v = 2 (paper eq. (17)) gives e(s,t) = (1 + t)e^{−t} e(s,0)
//! for every node — the sup-norm over s decays by exactly that factor. That is the paper's law
//! (`control.law = "paper"`); the default reference feedforward adds the rod's elasticity to the
//! PD terms and is checked for convergence only.
#[path = "support/summary.rs"]
mod support;

use rodloop_report::summary::Summary;
use std::path::Path;
use std::process::Command;

/// `rodloop run ARGS --out DIR` (multi-process, the default), its summary.
fn run(dir: &Path, args: &[&str]) -> Summary {
    let _ = std::fs::remove_dir_all(dir);
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .arg("run")
        .args(args)
        .args(["--out", dir.to_str().expect("utf-8")])
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    support::summary(dir)
}

#[test]
fn the_default_law_converges_in_the_paper_scenario() {
    let dir = std::env::temp_dir().join(format!("rodloop-paper-ref-{}", std::process::id()));
    let summary = run(&dir, &["--mode", "single"]);
    assert_eq!(
        summary.config.control.law,
        rodloop_shared::config::ControlLaw::Reference
    );
    let (e0, e1) = (summary.initial_tracking_error, summary.final_tracking_error);
    for (key, ratio) in [("p", e1.p / e0.p), ("R", e1.r / e0.r)] {
        eprintln!("reference law: final/initial tracking error {key}: {ratio:.3e}");
        assert!(ratio < 0.01, "{key}: {ratio}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_paper_scenario_converges_with_the_estimator_in_the_loop() {
    let dir = std::env::temp_dir().join(format!("rodloop-paper-{}", std::process::id()));
    // the paper's filter: Q = 0
    let summary = run(
        &dir,
        &[
            "--set",
            "control.law=paper",
            "--set",
            "estimator.process_noise_v=0",
            "--set",
            "estimator.process_noise_w=0",
        ],
    );
    assert!(summary.roles.estimator, "the estimator is on by default");
    assert!(summary.roles.controller);
    let (e0, e1) = (summary.initial_tracking_error, summary.final_tracking_error);
    for (key, ratio) in [("p", e1.p / e0.p), ("R", e1.r / e0.r)] {
        eprintln!("final/initial tracking error {key}: {ratio:.3e}");
        assert!(ratio < 0.01, "{key}: {ratio}");
    }
    // the estimate earns its keep: 10x below the raw measurement error, √(3·0.02) m per node
    let raw = (3.0f64 * 0.02).sqrt();
    let eps = summary.max_estimation_error.expect("estimation errors");
    eprintln!("max estimation errors after 0.5 s: {eps:?}");
    assert!(eps.p < raw / 10.0);
    for (key, e) in [("R", eps.r), ("v", eps.v), ("w", eps.w)] {
        assert!(e < 0.1, "ε_{key} bounded");
    }

    // the position error's sup-norm against (1 + t)e^{−t}, each whole second
    let csv = std::fs::read_to_string(dir.join("errors.csv")).expect("errors.csv");
    let rows: Vec<Vec<f64>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|x| x.parse().expect("number")).collect())
        .collect();
    assert_eq!(rows.len(), 50_001);
    let e0 = rows[0][1];
    let mut worst: f64 = 0.0;
    for second in 1..=10 {
        let row = &rows[second * 5000];
        let t = row[0];
        assert!((t - second as f64).abs() < 1e-9);
        let theory = (1.0 + t) * (-t).exp();
        worst = worst.max((row[1] / e0 - theory).abs());
    }
    eprintln!("sup-norm of e_p vs (1 + t)e^(-t) e_p(0): worst deviation {worst:.2e} of e_p(0)");
    assert!(worst < 0.01, "{worst}");
    let _ = std::fs::remove_dir_all(&dir);
}
