//! `rodloop run` and `rodloop diag` end to end: the outputs the rest of the tools read, and bad
//! input refused with one clear line, exit code 2 and nothing written.
#[path = "support/summary.rs"]
mod support;

use std::path::PathBuf;
use std::process::{Command, Output};

fn rodloop(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .args(args)
        .output()
        .expect("rodloop starts")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

#[test]
fn run_writes_the_summary_and_the_tip_trajectory() {
    let dir = scratch("run");
    let out = dir.join("out");
    let o = rodloop(&[
        "run",
        "--set",
        "control.enabled=false",
        "--set",
        "estimator.enabled=false",
        "--set",
        "sim.duration=0.1",
        "--set",
        "rod.nodes=41",
        "--set",
        "sim.gravity=[0,-9.81,0]",
        "--out",
        out.to_str().expect("utf-8 path"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains(out.to_str().expect("utf-8")),
        "says where the output went: {stdout}"
    );
    let summary = support::summary(&out);
    assert_eq!(summary.ticks, 500);
    assert_eq!(summary.config.rod.nodes, 41);
    assert_eq!(summary.config.sim.dt, 2e-4);
    assert!(summary.wall_time_s > 0.0);
    let csv = std::fs::read_to_string(out.join("tip.csv")).expect("tip.csv exists");
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t,x,y,z"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|x| x.parse().expect("number")).collect())
        .collect();
    assert_eq!(rows.len(), 501, "one row per tick from t = 0");
    assert_eq!(
        rows[0],
        vec![0.0, 0.0, 0.0, 0.5],
        "starts straight along +z"
    );
    let last = &rows[500];
    assert!((last[0] - 0.1).abs() < 1e-12);
    let tip = summary.final_tip_position;
    for k in 0..3 {
        assert_eq!(tip[k], last[k + 1], "summary and csv agree");
    }
    // Released straight under gravity the tip swings about the static sag (−0.0509 m) at the first
    // bending frequency (2.73 Hz), which carries ≈ 97 % of the static tip deflection:
    // y(t) ≈ −0.0509 (1 − cos 2π·2.73·t).
    let first_mode = -0.0509 * (1.0 - (2.0 * std::f64::consts::PI * 2.73 * 0.1f64).cos());
    assert!(
        (last[2] / first_mode - 1.0).abs() < 0.1,
        "tip y {} vs {first_mode}",
        last[2]
    );
    assert!(!out.join("tip.csv.tmp").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_config_file_and_decimation_are_honoured() {
    let dir = scratch("file");
    let cfg = dir.join("rod.toml");
    std::fs::write(
        &cfg,
        "[sim]\nduration = 0.02\n[output]\ntip_every = 10\n[control]\nenabled = false\n",
    )
    .expect("write");
    let out = dir.join("out");
    let o = rodloop(&[
        "run",
        "--config",
        cfg.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary = support::summary(&out);
    assert_eq!(summary.ticks, 100);
    assert_eq!(summary.tip_csv.every_ticks, 10);
    let csv = std::fs::read_to_string(out.join("tip.csv")).expect("tip.csv");
    assert_eq!(
        csv.lines().count(),
        1 + 11,
        "header + t = 0, 0.002, ..., 0.02"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_is_one_line_exit_2_and_nothing_written() {
    let dir = scratch("bad");
    let file = dir.join("a-file");
    std::fs::write(&file, "x").expect("write");
    let missing = dir.join("missing.toml");
    let not_a_dir = file.join("out");
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--set".into(), "rod.lenght=1".into()], "rod.lenght"),
        (vec!["--set".into(), "rod.length=-0.5".into()], "rod.length"),
        (vec!["--set".into(), "rod.length=abc".into()], "rod.length"),
        (
            vec!["--set".into(), "rod.youngs_modulus=0".into()],
            "rod.youngs_modulus",
        ),
        (
            vec!["--set".into(), "rod.density=-2000".into()],
            "rod.density",
        ),
        (
            vec!["--set".into(), "rod.shear_modulus=nan".into()],
            "rod.shear_modulus",
        ),
        (vec!["--set".into(), "rod.nodes=2".into()], "rod.nodes"),
        (
            vec![
                "--set".into(),
                "estimator.nodes=41".into(),
                "--set".into(),
                "estimator.covariance_substeps=1".into(),
            ],
            "estimator.covariance_substeps",
        ),
        (
            vec!["--set".into(), "estimator.gain_every=0".into()],
            "estimator.gain_every",
        ),
        (
            vec!["--set".into(), "estimator.covariance=banded".into()],
            "estimator.covariance",
        ),
        (
            vec![
                "--set".into(),
                "estimator.covariance=sparse".into(),
                "--set".into(),
                "estimator.gain_delay=0".into(),
            ],
            "estimator.covariance",
        ),
        (
            vec!["--set".into(), "estimator.covariance_nodes=1".into()],
            "estimator.covariance_nodes",
        ),
        (vec!["--set".into(), "rod.nodes=4.5".into()], "rod.nodes"),
        // more nodes than a block holds (blocks::CAPACITY = 161)
        (vec!["--set".into(), "rod.nodes=162".into()], "rod.nodes"),
        (
            vec!["--set".into(), "estimator.gain_delay=-1".into()],
            "estimator.gain_delay",
        ),
        (
            vec!["--set".into(), "services.critical_core=x".into()],
            "services.critical_core",
        ),
        (
            vec!["--set".into(), "services.truth=1".into()],
            "services.truth",
        ),
        (
            vec!["--set".into(), "services.overrun=drop".into()],
            "services.overrun",
        ),
        (
            vec!["--set".into(), "services.idle_poll=yes".into()],
            "services.idle_poll",
        ),
        (
            vec![
                "--set".into(),
                "services.truth=false".into(),
                "--set".into(),
                "estimator.enabled=false".into(),
            ],
            "services.truth",
        ),
        (
            vec!["--set".into(), "output.tip_every=0".into()],
            "output.tip_every",
        ),
        (vec!["--set".into(), "rod.damping=-1".into()], "rod.damping"),
        (vec!["--set".into(), "sim.dt=nan".into()], "sim.dt"),
        (vec!["--set".into(), "sim.dt=0.01".into()], "sim.dt"),
        (
            vec!["--set".into(), "sim.gravity=[0,-9.81]".into()],
            "sim.gravity",
        ),
        (vec!["--set".into(), "control.k_v=-2".into()], "control.k_v"),
        (
            vec!["--set".into(), "sensor.noise_cov=nan".into()],
            "sensor.noise_cov",
        ),
        (
            vec!["--set".into(), "estimator.enabled=yes".into()],
            "estimator.enabled",
        ),
        (vec!["--set".into(), "rod.nodes".into()], "KEY=VALUE"),
        // what the loop does when things fail
        (
            vec!["--set".into(), "safety.peer_deadline_ms=nan".into()],
            "safety.peer_deadline_ms",
        ),
        (
            vec!["--set".into(), "safety.peer_deadline_ms=0".into()],
            "safety.peer_deadline_ms",
        ),
        (
            vec!["--set".into(), "safety.safe_command=brake".into()],
            "safety.safe_command",
        ),
        (
            vec!["--set".into(), "safety.hold_ms=-1".into()],
            "safety.hold_ms",
        ),
        (
            vec!["--set".into(), "safety.max_rejections=0".into()],
            "safety.max_rejections",
        ),
        (
            vec!["--set".into(), "safety.max_position_jump=inf".into()],
            "safety.max_position_jump",
        ),
        (
            vec!["--set".into(), "safety.max_rejections=\"ten\"".into()],
            "safety.max_rejections",
        ),
        // the record must reach the disk at least every 100 ms of simulated time
        (
            vec!["--set".into(), "output.flush_ms=500".into()],
            "output.flush_ms",
        ),
        // the view channels at most a frame a tick; the record's blocks at most every tick
        (
            vec!["--set".into(), "output.view_hz=-50".into()],
            "output.view_hz",
        ),
        (
            vec!["--set".into(), "output.record_every=0".into()],
            "output.record_every",
        ),
        (
            vec!["--set".into(), "output.live=\"localhost\"".into()],
            "output.live",
        ),
        (
            vec!["--set".into(), "safety.deadline=5".into()],
            "safety.deadline",
        ),
        (
            vec!["--set".into(), "control.law=pid".into()],
            "control.law",
        ),
        (
            vec!["--set".into(), "sim.initial_curvature=[0.2,nan,0]".into()],
            "sim.initial_curvature",
        ),
        (
            vec!["--set".into(), "sim.initial_spin=[0,0,inf]".into()],
            "sim.initial_spin",
        ),
        // a split run (docs/two-hosts.md): roles by name, TCP endpoints, a way to the other host
        (
            vec!["--set".into(), r#"services.here=["arm"]"#.into()],
            "services.here",
        ),
        (
            vec![
                "--set".into(),
                r#"services.here=["driver","driver"]"#.into(),
            ],
            "services.here",
        ),
        (
            vec!["--set".into(), r#"services.here=["driver"]"#.into()],
            "link.listen",
        ),
        (
            vec!["--set".into(), r#"link.listen=["udp/0.0.0.0:7450"]"#.into()],
            "link.listen",
        ),
        (
            vec!["--set".into(), r#"link.connect=["tcp/arm-pc"]"#.into()],
            "link.connect",
        ),
        (vec!["--set".into(), "link.run=a/b".into()], "link.run"),
        (
            vec!["--set".into(), "link.delay_ticks=65".into()],
            "link.delay_ticks",
        ),
        (
            vec![
                "--mode".into(),
                "single".into(),
                "--set".into(),
                r#"services.here=["driver"]"#.into(),
                "--set".into(),
                r#"link.listen=["tcp/0.0.0.0:7450"]"#.into(),
            ],
            "services.here",
        ),
        (
            vec!["--config".into(), missing.display().to_string()],
            "missing.toml",
        ),
        (
            vec!["--out".into(), not_a_dir.display().to_string()],
            "cannot create",
        ),
    ];
    for (args, needle) in cases {
        let out = dir.join("never");
        let mut all = vec!["run".to_string()];
        all.extend(args.iter().cloned());
        if !args.contains(&"--out".to_string()) {
            all.push("--out".into());
            all.push(out.display().to_string());
        }
        let refs: Vec<&str> = all.iter().map(String::as_str).collect();
        let o = rodloop(&refs);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {stderr}");
        assert_eq!(
            stderr.trim_end().lines().count(),
            1,
            "{args:?}: one line, got {stderr}"
        );
        assert!(
            stderr.contains(needle),
            "{args:?}: names {needle}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(!out.exists(), "{args:?}: wrote {}", out.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_closed_loop_writes_errors_and_figures() {
    let dir = scratch("loop");
    for (name, roles) in [
        ("control", ["--set", "estimator.enabled=false"]),
        ("estimate", ["--set", "control.enabled=false"]),
    ] {
        let out = dir.join(name);
        let mut args = vec![
            "run",
            "--set",
            "sim.duration=0.2",
            "--set",
            "estimator.enabled=true",
        ];
        args.extend(roles);
        let out_s = out.to_str().expect("utf-8").to_string();
        args.extend(["--out", out_s.as_str()]);
        let o = rodloop(&args);
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let csv = std::fs::read_to_string(out.join("errors.csv")).expect("errors.csv");
        let mut lines = csv.lines();
        assert_eq!(
            lines.next(),
            Some("t,e_p,e_R,e_v,e_w,eps_p,eps_R,eps_v,eps_w")
        );
        assert_eq!(lines.count(), 1001, "{name}: one row per tick from t = 0");
        for fig in ["errors.svg", "tracking.svg"] {
            let svg = std::fs::read_to_string(out.join(fig)).expect("figure");
            assert!(
                svg.starts_with("<svg") && svg.contains("</svg>"),
                "{name}: {fig}"
            );
        }
        let summary = support::summary(&out);
        let (e0, e1) = (summary.initial_tracking_error, summary.final_tracking_error);
        if name == "control" {
            // the swing starts bent, κ(s) = 0.5(1 − s/L)² 1/m, while the arm is straight: the
            // tip tangent is turned κ₀L/3 ≈ 0.083 rad and the tip is ≈ κ₀L²/4 ≈ 3.1 cm off
            assert!(e0.p > 0.02 && e0.r > 0.05);
            assert!(e1.p.is_finite() && e1.r < 1.0);
        } else {
            assert!(!summary.roles.controller);
            // 0.2 s is inside the filter's transient (0.5 s): no maximum to report, but every
            // row of errors.csv has the estimation errors
            assert!(summary.max_estimation_error.is_none());
            let rows = csv.lines().skip(1);
            let eps_p: Vec<f64> = rows
                .map(|l| {
                    l.split(',')
                        .nth(5)
                        .and_then(|x| x.parse().ok())
                        .expect("eps_p")
                })
                .collect();
            assert!(
                eps_p.iter().all(|e| e.is_finite()) && eps_p.iter().any(|e| *e > 0.0),
                "estimation errors reported"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A `rodloop diag …` refused: exit code 2 and one line on stderr naming each of `needles`.
fn refused(args: &[&str], needles: &[&str]) {
    let o = rodloop(args);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {stderr}");
    assert_eq!(
        stderr.trim_end().lines().count(),
        1,
        "{args:?}: one line, got {stderr}"
    );
    assert!(stderr.starts_with("rodloop: error: "), "{args:?}: {stderr}");
    for needle in needles {
        assert!(
            stderr.contains(needle),
            "{args:?}: names {needle}: {stderr}"
        );
    }
    assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
}

#[test]
fn diag_stiff_prints_every_free_estimator_node_finite() {
    // 100 ticks, a line every 20: t = 0, 0.004, …, 0.02
    let o = rodloop(&[
        "diag",
        "stiff",
        "--set",
        "sim.duration=0.02",
        "--every",
        "20",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 6, "a line every 20 of 100 ticks: {stdout}");
    for (k, line) in lines.iter().enumerate() {
        let (nodes, worst) = line.split_once(" | worst node ").expect("the worst node");
        let numbers: Vec<f64> = nodes
            .split_whitespace()
            .map(|x| x.parse().expect("a number"))
            .collect();
        // the time, then |ω̂ − ω| of each of the estimator's 20 free nodes (21 by default)
        assert_eq!(numbers.len(), 1 + 20, "{line}");
        assert!((numbers[0] - 0.004 * k as f64).abs() < 1e-9, "{line}");
        assert!(numbers.iter().all(|x| x.is_finite() && *x >= 0.0), "{line}");
        let (node, body) = worst.split_once(" body ").expect("its body-frame error");
        let node: usize = node.parse().expect("a node");
        assert!(node <= 20, "{line}");
        let body: Vec<f64> = body
            .trim_matches(|c| c == '(' || c == ')')
            .split(", ")
            .map(|x| x.parse().expect("a number"))
            .collect();
        assert_eq!(body.len(), 3, "{line}");
        assert!(body.iter().all(|x| x.is_finite()), "{line}");
    }
}

#[test]
fn diag_held_gain_names_a_row_out_of_range() {
    let rows = format!("1 to {}", rodloop_experiments::envelope::SCENARIOS.len());
    refused(&["diag", "held-gain", "--row", "99"], &["row 99", &rows]);
    refused(&["diag", "held-gain", "--row", "0"], &["row 0", &rows]);
}

#[test]
fn diag_set_typo_is_one_line_exit_2() {
    refused(
        &["diag", "stiff", "--set", "sim.duraton=0.02"],
        &["sim.duraton", "unknown key"],
    );
    refused(
        &["diag", "held-gain", "--set", "estimator.proces_noise_v=1"],
        &["row 10", "estimator.proces_noise_v", "unknown key"],
    );
}

#[test]
fn diag_inputs_it_cannot_analyse_are_one_line_exit_2() {
    // the plant's 29 edges do not divide into the estimator's 20
    refused(
        &["diag", "stiff", "--set", "rod.nodes=30"],
        &["rod.nodes = 30", "1 + j·20"],
    );
    refused(&["diag", "stiff", "--every", "0"], &["--every 0"]);
    // row 11's markers arrive at 200 Hz, 10 ms late
    refused(&["diag", "held-gain", "--row", "11"], &["row 11", "sensor"]);
    // the 10 s run has 50 000 ticks
    refused(
        &["diag", "held-gain", "--at", "100,50000"],
        &["--at 50000", "0 to 49999"],
    );
    refused(
        &["diag", "closed", "--at", "3000"],
        &["--at 3000", "0 to 2999"],
    );
    refused(
        &["diag", "closed", "--initial-std-rates", "0"],
        &["--initial-std-rates 0", "> 0"],
    );
}
