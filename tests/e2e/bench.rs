//! The two latency benchmarks from the command line: they run, write what they say, and refuse
//! bad input with one line and exit code 2. (Timings are never asserted: shared machines.)
use std::path::PathBuf;
use std::process::Command;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-bench-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// Runs `rodloop bench <args> --json DIR/out.json --out DIR` and reads the JSON it wrote.
fn bench_json(args: &[&str], dir: &std::path::Path) -> serde_json::Value {
    let out = ["--out", dir.to_str().expect("utf-8")];
    bench_json_only(&[args, &out].concat(), &dir.join("out.json"))
}

/// Runs `rodloop bench <args> --json JSON` and reads the JSON it wrote.
fn bench_json_only(args: &[&str], json: &std::path::Path) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .arg("bench")
        .args(args)
        .arg("--json")
        .arg(json)
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(&std::fs::read_to_string(json).expect("json written")).expect("json")
}

#[test]
fn bench_riccati_reports_every_variant_against_the_measured_peak() {
    let dir = scratch("riccati");
    let r = bench_json(
        &["riccati", "--nodes", "6", "--steps", "40", "--every", "2"],
        &dir,
    );
    assert!(r["peak_gflops"].as_f64().expect("peak") > 0.1);
    let variants = r["variants"].as_array().expect("variants");
    let named = |part: &str| {
        variants
            .iter()
            .find(|v| v["name"].as_str().is_some_and(|n| n.contains(part)))
            .unwrap_or_else(|| panic!("a variant named *{part}*"))
    };
    let (exact, naive, multi) = (named("exact"), named("naive"), named("multirate-k2"));
    for v in [exact, naive, multi] {
        assert_eq!(v["nodes"], 6);
        assert_eq!(v["states"], 60);
        assert_eq!(v["measurements"], 15);
        for key in ["p50_us", "p99_us", "p999_us", "mflop", "floor_us"] {
            assert!(v[key].as_f64().expect(key) > 0.0, "{key} of {}", v["name"]);
        }
        assert!(v["p50_us"].as_f64() <= v["p99_us"].as_f64());
        let name = v["name"].as_str().expect("name");
        assert!(
            dir.join(format!("riccati-{name}-6.hgrm")).exists(),
            "{name}.hgrm"
        );
    }
    // the structure saves work: FLOPs, not time, are asserted
    assert!(exact["mflop"].as_f64() < naive["mflop"].as_f64());
    assert!(multi["mflop"].as_f64() < exact["mflop"].as_f64());
    // the structured step allocates nothing per tick (the counting allocator is installed)
    assert_eq!(exact["allocations_per_tick"].as_f64(), Some(0.0));
    assert_eq!(multi["allocations_per_tick"].as_f64(), Some(0.0));
    // the same form on two cores, as the estimator runs it: the covariance thread's cycles and
    // the state thread's ticks, each the work of the one-core multi-rate form per tick
    let one_core = named("multirate-k2-fewest-substeps");
    for part in [
        "multirate-k2-covariance-thread",
        "multirate-k2-pipelined-tick",
    ] {
        let v = named(part);
        assert_eq!(v["cores"], 2, "{part}");
        assert!(v["p50_us"].as_f64().expect("p50") > 0.0, "{part}");
        assert_eq!(v["mflop"], one_core["mflop"], "{part}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_loop_measures_both_transports_and_the_loop() {
    let dir = scratch("loop");
    let r = bench_json(
        &[
            "loop",
            "--round-trips",
            "300",
            "--seconds",
            "0.02",
            "--nodes",
            "11",
        ],
        &dir,
    );
    for part in ["hop_between_cores", "ring_three_processes_one_core"] {
        for t in ["iceoryx2", "uds"] {
            assert_eq!(r[part][t]["count"], 300, "{part} {t}");
            assert!(r[part][t]["p50_us"].as_f64().expect("p50") > 0.0);
        }
        assert!(r[part]["uds_over_iceoryx2_p50"].as_f64().expect("ratio") > 0.0);
    }
    assert_eq!(r["loop"]["ticks"], 100);
    assert_eq!(r["loop"]["latency_us"]["critical_path"]["count"], 100);
    for f in [
        "hop-iceoryx2.hgrm",
        "hop-uds.hgrm",
        "ring-iceoryx2.hgrm",
        "ring-uds.hgrm",
        "loop.svg",
    ] {
        assert!(dir.join(f).exists(), "{f}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// With `--realtime` the ring is also measured as a `--realtime` run passes its blocks: under
/// SCHED_FIFO (or, refused, the ordinary scheduler, said so), one round trip per period.
#[test]
fn bench_loop_realtime_paces_the_ring_at_the_period() {
    let dir = scratch("loop-rt");
    let r = bench_json(
        &[
            "loop",
            "--realtime",
            "--round-trips",
            "300",
            "--seconds",
            "0.02",
        ],
        &dir,
    );
    let rt = &r["ring_three_processes_one_core"]["iceoryx2_realtime"];
    assert_eq!(rt["latency"]["count"], 300, "{rt}");
    assert_eq!(rt["round_trips"], 330, "{rt}");
    let scheduling = rt["driver_scheduling"].as_str().expect("a string");
    assert!(
        scheduling == "SCHED_FIFO 42" || scheduling.starts_with("SCHED_OTHER (SCHED_FIFO refused"),
        "{scheduling}"
    );
    // round trip k starts at k·dt: 330 of them span at least 329 periods of 200 µs
    let wall = rt["wall_s"].as_f64().expect("wall_s");
    assert!(wall >= 329.0 * 200e-6, "{wall} s: not paced");
    assert!(rt["latency"]["p50_us"].as_f64() <= rt["latency"]["p99_us"].as_f64());
    assert!(dir.join("ring-iceoryx2-realtime.hgrm").exists());
    let svg = std::fs::read_to_string(dir.join("loop.svg")).expect("loop.svg");
    assert!(
        svg.contains("SCHED_FIFO at 1/dt"),
        "the figure shows the paced ring"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_bad_input_is_one_line_and_exit_2() {
    for args in [
        vec!["bench", "riccati", "--nodes", "2"],
        vec!["bench", "riccati", "--every", "0"],
        vec!["bench", "loop", "--round-trips", "5"],
        vec!["bench", "loop", "--seconds=-1"],
        vec!["bench", "bookkeeping", "--rounds", "0"],
        vec!["bench", "bookkeeping", "--nodes", "2"],
        vec!["bench", "bookkeeping", "--seconds", "nan"],
        vec!["bench", "controller", "--nodes", "2"],
        vec!["bench", "controller", "--rounds", "0"],
        vec!["bench", "controller", "--law", "pid"],
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
            .args(&args)
            .output()
            .expect("rodloop starts");
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
}

/// The controller's step in its four variants: every one timed `rounds × steps` times, none
/// allocating (the loop's hot path), and the JSON it says it wrote.
#[test]
fn bench_controller_times_every_variant_without_allocating() {
    let dir = scratch("controller");
    let json = dir.join("controller.json");
    let r = bench_json_only(&["controller", "--steps", "300", "--rounds", "2"], &json);
    let variants = r["variants"].as_array().expect("variants");
    assert_eq!(variants.len(), 4, "{r}");
    for v in variants {
        assert_eq!(v["steps"].as_u64(), Some(600), "{v}");
        assert!(v["us_p50"].as_f64().is_some_and(|t| t > 0.0), "{v}");
        // the test binary counts allocations (as the launcher does)
        assert_eq!(v["allocations_per_step"].as_f64(), Some(0.0), "{v}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_envelope_writes_its_table_json_and_figure_and_refuses_a_row_it_has_not() {
    let dir = scratch("envelope");
    // two rows, one seed, a fifth of a second: the outputs, not the envelope (that is
    // tests/e2e/envelope.rs)
    let r = bench_json(
        &[
            "envelope",
            "--seeds",
            "2",
            "--rows",
            "1,6",
            "--duration",
            "0.2",
        ],
        &dir,
    );
    let rows = r.as_array().expect("a list of outcomes");
    assert_eq!(rows.len(), 4, "2 rows × 2 seeds");
    let key = |o: &serde_json::Value| (o["row"].as_u64(), o["seed"].as_u64());
    assert_eq!(
        rows.iter().map(key).collect::<Vec<_>>(),
        [
            (Some(1), Some(1)),
            (Some(1), Some(2)),
            (Some(6), Some(1)),
            (Some(6), Some(2))
        ]
    );
    for o in rows {
        assert!(o["status"].is_string() && o["ratio_p"].is_number(), "{o}");
        assert!(o["nees"]["lo"].as_f64() < o["nees"]["hi"].as_f64(), "{o}");
    }
    // the seeds differ (their sensor noise), the scenario's start does not
    assert_ne!(rows[0]["final_tracking"], rows[1]["final_tracking"]);
    assert_eq!(rows[0]["initial_tracking"], rows[1]["initial_tracking"]);
    let md = std::fs::read_to_string(dir.join("envelope.md")).expect("envelope.md");
    assert!(
        md.contains("| 1 | paper |") && md.contains("| 6 | setpoint"),
        "{md}"
    );
    let svg = std::fs::read_to_string(dir.join("envelope.svg")).expect("envelope.svg");
    assert!(
        svg.starts_with("<svg") && svg.contains("setpoint"),
        "{}",
        &svg[..200]
    );
    // one row past the envelope's last
    let past = (rodloop_experiments::envelope::SCENARIOS.len() + 1).to_string();
    for (bad, key) in [
        (&["--rows", past.as_str()][..], "--rows"),
        (&["--seeds", "0"][..], "--seeds"),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
            .args(["bench", "envelope", "--out"])
            .arg(dir.join("bad"))
            .args(bad)
            .output()
            .expect("rodloop starts");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(err.contains(key), "{err}");
        assert!(!dir.join("bad").exists(), "nothing written for bad input");
    }
}

/// The bookkeeping benchmark: its rounds and medians, each ratio the median of the rounds' own
/// ratios, and no scratch folder left behind. (Which is faster is never asserted.)
#[test]
fn bench_bookkeeping_reports_rounds_medians_and_their_ratios() {
    let dir = scratch("bookkeeping");
    let json = dir.join("out.json");
    let child = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .args(["bench", "bookkeeping", "--rounds", "3", "--seconds", "0.05"])
        .arg("--json")
        .arg(&json)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("rodloop starts");
    let pid = child.id();
    let o = child.wait_with_output().expect("rodloop ends");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json written")).expect("json");
    let rounds = r["rounds"].as_array().expect("rounds");
    assert_eq!(rounds.len(), 3);
    let field = |x: &serde_json::Value, k: &str| x[k].as_f64().expect(k);
    let mut off = Vec::new();
    for x in rounds {
        for k in ["simulator_ms", "record_off_ms", "record_on_ms"] {
            let v = field(x, k);
            assert!(v.is_finite() && v > 0.0, "{k} {v}");
        }
        off.push(field(x, "record_off_ms") / field(x, "simulator_ms"));
    }
    off.sort_by(f64::total_cmp);
    assert_eq!(field(&r, "record_off_ratio"), off[1], "the median of three");
    assert_eq!(field(&r, "record_off_target"), 2.0);
    assert_eq!(field(&r, "record_on_target"), 3.0);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("record off") && stdout.contains("(target 2)"),
        "{stdout}"
    );
    let runs = std::env::temp_dir().join(format!("rodloop-bookkeeping-{pid}"));
    assert!(!runs.exists(), "{} is left behind", runs.display());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `bench identifiability` from the command line: a short run of a row writes its JSON (the
/// bound itself is tests/e2e/realistic.rs), and bad input is one line, exit code 2.
#[test]
fn bench_identifiability_writes_its_bounds_and_refuses_bad_input() {
    let dir = scratch("identifiability");
    let json = dir.join("out.json");
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .args([
            "bench",
            "identifiability",
            "--rows",
            "12",
            "--duration",
            "0.2",
        ])
        .arg("--json")
        .arg(&json)
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("| 12 | markers every 0.1 m"), "{out}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json written")).expect("json");
    let b = &r[0];
    // 0.2 s at 100 Hz: the frames captured at ticks 0, 50, …, 1000, five markers each
    assert_eq!(
        (b["frames"].as_u64(), b["coordinates"].as_u64()),
        (Some(21), Some(315))
    );
    assert!(b["final_position_std_m"].as_f64() > Some(0.0), "{b}");
    assert!(
        b["std_ln_e"].as_f64() < Some(0.1),
        "the frames add to the prior: {b}"
    );
    let past = (rodloop_experiments::envelope::SCENARIOS.len() + 1).to_string();
    for (bad, key) in [
        (&["--rows", past.as_str()][..], "--rows"),
        (&["--target", "0"][..], "--target"),
        (&["--duration=-1"][..], "--duration"),
        (&["--set", "sensor.rate_hz=7"][..], "sensor.rate_hz"),
    ] {
        let bad_json = dir.join("bad.json");
        let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
            .args(["bench", "identifiability"])
            .args(bad)
            .arg("--json")
            .arg(&bad_json)
            .output()
            .expect("rodloop starts");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{bad:?}: {err}");
        assert!(err.contains(key), "{bad:?}: {err}");
        assert!(!bad_json.exists(), "nothing written for bad input");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `bench budget` times every part of the roles' tick at each grid asked for: six parts, each
/// of them timed (none reads 0 at its median), whose means add up to the tick's mean.
#[test]
fn bench_budget_times_every_part_of_the_tick_at_each_grid() {
    let dir = scratch("budget");
    let json = dir.join("out.json");
    let r = bench_json_only(
        &[
            "budget",
            "--nodes",
            "11,21",
            "--plant-nodes",
            "21",
            "--ticks",
            "60",
            "--rounds",
            "1",
        ],
        &json,
    );
    let grids = r.as_array().expect("a list of grids");
    assert_eq!(grids.len(), 2);
    for (g, nodes) in grids.iter().zip([11, 21]) {
        assert_eq!(g["estimator_nodes"], nodes, "{g}");
        let parts = g["parts"].as_array().expect("parts");
        assert_eq!(parts.len(), 6, "{g}");
        let sum: f64 = parts
            .iter()
            .map(|p| p["us_mean"].as_f64().unwrap_or(-1.0))
            .sum();
        let tick = g["tick_us_mean"].as_f64().expect("tick mean");
        assert!(
            (sum - tick).abs() <= 0.01 * tick,
            "parts {sum} µs, tick {tick} µs: {g}"
        );
        for p in parts {
            assert!(p["us_p50"].as_f64().unwrap_or(0.0) > 0.0, "{p}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
