//! Determinism across processes (docs/architecture.md): the same config and seed give
//! bit-identical blocks whether plant, estimator and controller run as three processes over
//! iceoryx2 or in one process, and on every repeat — proved by the digest over every block of
//! every topic that `summary.json` records. And a role process that fails is reported by the
//! launcher in one line, with nothing half-written.
#[path = "support/summary.rs"]
mod support;

use rodloop_report::summary::{Mode, Summary};
use std::path::{Path, PathBuf};
use std::process::Command;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-modes-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn run(out: &Path, args: &[&str]) -> Summary {
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .arg("run")
        .args(args)
        .args(["--out", out.to_str().expect("utf-8")])
        .output()
        .expect("rodloop starts");
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    support::summary(out)
}

/// `rodloop run ARGS --out OUT` for a run that is to fail: its exit code and stderr.
fn run_failing(out: &Path, args: &[&str]) -> (Option<i32>, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .arg("run")
        .args(args)
        .args(["--out", out.to_str().expect("utf-8")])
        .output()
        .expect("rodloop starts");
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// `rodloop run --mode MODE --set S...` for the keys `sets` into DIR/NAME.
fn run_mode(dir: &Path, name: &str, mode: &str, sets: &[&str]) -> Summary {
    let mut args = vec!["--mode", mode];
    for s in sets {
        args.extend(["--set", s]);
    }
    run(&dir.join(name), &args)
}

/// The loop's own blocks (all but Truth) of two runs are the same, bit for bit.
fn same_loop(a: &Summary, b: &Summary) {
    for topic in ["measurement", "estimate", "command"] {
        assert_eq!(a.digests.topic(topic), b.digests.topic(topic), "{topic}");
    }
}

/// The material the filter learns (`estimator.material = "estimated"`, its model's E +10 % and
/// ρ −5 % off the arm's, a tracker's σ = 1 mm) travels in the Estimate block to the controller,
/// whose feedforward takes it: in three processes as in one, to the bit. Within 0.2 s it has
/// moved from the configured 1, 1 towards the arm's 0.909, 1.053.
#[test]
fn the_material_the_filter_learns_reaches_the_controller_alike_in_both_modes() {
    let dir = scratch("material");
    let sets = [
        "sim.duration=0.2",
        "estimator.rod.youngs_modulus=3.3e7",
        "estimator.rod.density=1900",
        "sensor.noise_cov=1e-6",
        "estimator.material=estimated",
        "estimator.process_noise_v=1e-2",
        "estimator.process_noise_w=1e-1",
    ];
    let go = |mode: &str| run_mode(&dir, mode, mode, &sets);
    let (m, s) = (go("multi"), go("single"));
    for topic in ["estimate", "command"] {
        assert_eq!(m.digests.topic(topic), s.digests.topic(topic), "{topic}");
    }
    assert_eq!(m.final_estimate_material, s.final_estimate_material);
    let found = m.final_estimate_material.expect("a material");
    let (bending, density) = (found.bending_stiffness, found.density);
    // on its way from 1 to the truth, not yet there, and not past it
    assert!(bending < 0.99 && bending > 0.909, "{found:?}");
    assert!(density > 1.01 && density < 1.053, "{found:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A camera's frames, late (row 5's: five markers at 100 Hz, 10 ms late, the material
/// estimated from a tracker's σ): the covariance on its thread, handed each capture at its
/// frame's arrival, and the stepping forward spread over the next 10 ticks — in three processes
/// as in one, to the bit. Stepped forward at once instead, the loop is another run (its
/// estimates take each frame 10 ticks sooner, and the arm follows them).
#[test]
fn late_frames_caught_up_over_ticks_are_the_same_bits_in_both_modes() {
    let dir = scratch("late");
    let sets = [
        "sim.duration=0.3",
        "sensor.markers=5",
        "sensor.rate_hz=100",
        "sensor.latency_ms=10",
        "sensor.noise_cov=1e-6",
        "estimator.material=estimated",
        "estimator.process_noise_v=1e-2",
        "estimator.process_noise_w=1e-1",
    ];
    let (m, s) = (
        run_mode(&dir, "m", "multi", &sets),
        run_mode(&dir, "s", "single", &sets),
    );
    same_loop(&m, &s);
    assert_eq!(m.final_estimate_material, s.final_estimate_material);
    let at_once = [&sets[..], &["estimator.catch_up_ticks=0"]].concat();
    let at_once = run_mode(&dir, "once", "single", &at_once);
    assert_ne!(
        m.digests.topic("estimate"),
        at_once.digests.topic("estimate")
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn multi_equals_single_equals_multi_again() {
    let dir = scratch("det");
    // 0.2 s of the paper scenario: 1001 ticks, every topic, the estimator in the loop
    let short = ["--set", "sim.duration=0.2"];
    let multi = |name: &str| {
        let mut args = vec!["--mode", "multi"];
        args.extend(short);
        run(&dir.join(name), &args)
    };
    let a = multi("a");
    let mut single_args = vec!["--mode", "single"];
    single_args.extend(short);
    let s = run(&dir.join("s"), &single_args);
    let b = multi("b");
    assert_eq!(a.mode, Mode::Multi);
    assert_eq!(s.mode, Mode::Single);
    for topic in ["measurement", "truth", "estimate", "command"] {
        let blocks = a.digests.topic(topic).expect("count").blocks;
        assert_eq!(
            blocks,
            if topic == "command" { 1000 } else { 1001 },
            "{topic}"
        );
        assert_eq!(
            a.digests.topic(topic),
            s.digests.topic(topic),
            "{topic}: multi vs single"
        );
        assert_eq!(
            a.digests.topic(topic),
            b.digests.topic(topic),
            "{topic}: multi vs multi"
        );
    }
    assert_eq!(a.digest, s.digest);
    assert_eq!(a.digest, b.digest);
    // the files drawn from the blocks agree too
    for f in ["errors.csv", "tip.csv"] {
        let read = |d: &str| std::fs::read(dir.join(d).join(f)).expect("file");
        assert_eq!(read("a"), read("s"), "{f}");
    }
    // a different seed is a different run: the digest can tell
    let mut other = vec!["--mode", "multi", "--set", "sim.seed=1"];
    other.extend(short);
    let c = run(&dir.join("c"), &other);
    assert_ne!(
        c.digests.topic("measurement"),
        a.digests.topic("measurement")
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn roles_switch_off_in_both_modes_alike() {
    let dir = scratch("roles");
    for (name, set) in [
        ("truth-fed", "estimator.enabled=false"),
        ("no-control", "control.enabled=false"),
    ] {
        let args =
            |mode: &'static str| vec!["--mode", mode, "--set", "sim.duration=0.05", "--set", set];
        let m = run(&dir.join(format!("{name}-m")), &args("multi"));
        let s = run(&dir.join(format!("{name}-s")), &args("single"));
        assert_eq!(m.digest, s.digest, "{name}");
        let expect_blocks = |topic: &str, n: u64| {
            assert_eq!(
                m.digests.topic(topic).map(|d| d.blocks),
                Some(n),
                "{name}: {topic}"
            );
        };
        if name == "truth-fed" {
            expect_blocks("estimate", 0);
            expect_blocks("command", 250);
        } else {
            expect_blocks("estimate", 251);
            expect_blocks("command", 0);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_plant_starts_from_the_configured_arc_and_the_estimator_from_straight_in_both_modes() {
    // κ = (2, 0, 0) 1/m: over L = 0.5 m the arc turns kL = 1 rad about x, so its tip is at
    // (0, −(1 − cos 1)/2, sin 1/2) m (the circle of radius 1/k toward −y); the spin (0.5, 0, 0)
    // rad/s turns it about x. The filter starts straight and at rest, so its first errors are
    // the distance of the tip from (0, 0, L), the tip's angle 1 rad, |spin| and the largest
    // |spin × p| = 0.5·(chord 2 sin(½)/2).
    let dir = scratch("start");
    let (k, l, w) = (2.0f64, 0.5f64, 0.5f64);
    let tip = [0.0, -(1.0 - (k * l).cos()) / k, (k * l).sin() / k];
    let expected_eps = [
        (tip[1] * tip[1] + (tip[2] - l).powi(2)).sqrt(),
        k * l,
        w * 2.0 * (0.5 * k * l).sin() / k,
        w,
    ];
    for mode in ["single", "multi"] {
        let out = dir.join(mode);
        let summary = run(
            &out,
            &[
                "--mode",
                mode,
                "--set",
                "sim.duration=0.002",
                "--set",
                "control.enabled=false",
                "--set",
                "sim.initial_curvature=[2,0,0]",
                "--set",
                "sim.initial_spin=[0.5,0,0]",
            ],
        );
        assert_eq!(summary.config.sim.initial_curvature[0], 2.0);
        let first_row = |file: &str| -> Vec<f64> {
            let csv = std::fs::read_to_string(out.join(file)).expect(file);
            let row = csv.lines().nth(1).expect("a row at t = 0");
            row.split(',').map(|x| x.parse().expect("number")).collect()
        };
        let t = first_row("tip.csv");
        for c in 0..3 {
            assert!(
                (t[1 + c] - tip[c]).abs() < 1e-12,
                "{mode}: tip {t:?} vs {tip:?}"
            );
        }
        let e = first_row("errors.csv");
        for (j, name) in ["ε_p", "ε_R", "ε_v", "ε_w"].iter().enumerate() {
            let got = e[5 + j];
            assert!(
                (got - expected_eps[j]).abs() < 1e-6,
                "{mode}: {name} {got} vs {}",
                expected_eps[j]
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_failing_role_is_one_line_and_the_record_says_how_the_run_ended() {
    let dir = scratch("fail");
    // under the paper's law the dense filter cannot survive this swing (README, "where the
    // estimator's limits are"): the estimator process fails mid-run and the launcher reports
    // its line (the actuators' limits opened wide: the commands of the diverging estimate
    // would be rejected first)
    let (code, err) = run_failing(
        &dir,
        &[
            "--set",
            "safety.max_force=1e12",
            "--set",
            "safety.max_moment=1e12",
            "--set",
            "estimator.covariance=dense",
            "--set",
            "estimator.gain_every=2",
            "--set",
            "control.law=paper",
            "--set",
            "control.amplitude=2",
            "--set",
            "control.offset=1",
            "--set",
            "control.phase=0",
            "--set",
            "sim.duration=0.5",
        ],
    );
    assert_eq!(code, Some(1), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("estimator: error: tick"), "{err}");
    assert!(
        err.contains("the driver applied the safe command (zero input)"),
        "{err}"
    );
    // what the run did up to its failure is kept, complete, and says how it ended
    for f in ["errors.csv.tmp", "tip.csv.tmp"] {
        assert!(!dir.join(f).exists(), "{f} left behind");
    }
    let summary = support::summary(&dir);
    let ended = summary.ended.failure().expect("status failed");
    assert_eq!(ended.role, "estimator", "{ended:?}");
    let last = ended.last_complete_tick.expect("a tick");
    assert_eq!(
        ended.safe_command.as_ref().map(|s| s.from_tick),
        Some(last + 1),
        "{ended:?}"
    );
    let svg = std::fs::read_to_string(dir.join("errors.svg")).expect("errors.svg");
    assert!(
        svg.contains("stopped at t ="),
        "the figure says the run stopped"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The topics of a record and how many messages each holds.
fn counts(record: &Path) -> std::collections::BTreeMap<String, u64> {
    let bytes = std::fs::read(record).expect("run.mcap");
    let mut counts = std::collections::BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).expect("an MCAP file") {
        let m = m.expect("message");
        *counts.entry(m.channel.topic.clone()).or_insert(0u64) += 1;
    }
    counts
}

#[test]
fn a_replayed_run_gives_the_same_estimates_and_commands_and_the_record_holds_every_block() {
    let dir = scratch("replay");
    let short = ["--set", "sim.duration=0.1"];
    let every_block = ["--set", "output.record_every=1"];
    let a = run(&dir.join("a"), &[&short[..], &every_block].concat());
    let record = dir.join("a").join("run.mcap");

    // the record of every block: one channel per topic with every block, the config as metadata
    let held = counts(&record);
    for (topic, n) in [
        ("/rodloop/measurement", 501),
        ("/rodloop/truth", 501),
        ("/rodloop/estimate", 501),
        ("/rodloop/command", 500),
    ] {
        assert_eq!(held.get(topic), Some(&n), "{topic}");
    }
    let bytes = std::fs::read(&record).expect("run.mcap");
    let summary = mcap::read::Summary::read(&bytes)
        .expect("summary")
        .expect("present");
    assert!(!summary.metadata_indexes.is_empty(), "config metadata");
    // chunks as `output.compression` says: "none" (the default) writes them uncompressed,
    // "zstd" (the replay below) compressed
    let compressions = |path: &Path| {
        let bytes = std::fs::read(path).expect("run.mcap");
        let summary = mcap::read::Summary::read(&bytes)
            .expect("summary")
            .expect("present");
        let mut c: Vec<String> = summary
            .chunk_indexes
            .iter()
            .map(|c| c.compression.clone())
            .collect();
        c.dedup();
        c
    };
    assert_eq!(compressions(&record), [""], "uncompressed chunks");

    // the replay driver plays the measurements back; estimator and controller are unchanged
    let record_s = record.to_str().expect("utf-8").to_string();
    let replay_set = format!("services.record={record_s}");
    let mut args = vec![
        "--set",
        "services.driver=replay",
        "--set",
        replay_set.as_str(),
        "--set",
        "output.compression=\"zstd\"",
    ];
    args.extend(short);
    let b = run(&dir.join("b"), &args);
    same_loop(&a, &b);
    let replayed = dir.join("b").join("run.mcap");
    assert_eq!(compressions(&replayed), ["zstd"], "zstd chunks");
    assert_eq!(
        counts(&replayed).get("/rodloop/measurement"),
        Some(&501),
        "the compressed record reads back"
    );
    // a record too short for the run is refused in one line
    let replay_only = &args[..4];
    let (code, err) = run_failing(
        &dir.join("c"),
        &[replay_only, &["--set", "sim.duration=0.2"]].concat(),
    );
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("holds ticks 0 to 500; this run needs 1001"),
        "{err}"
    );

    // the default record: every Measurement, the other blocks every 10th tick, the view
    // channels at 50 Hz (every 100th tick); the same run, so the same digest
    let d = run(&dir.join("d"), &short);
    assert_eq!(d.digest, a.digest);
    let default_record = dir.join("d").join("run.mcap");
    let held = counts(&default_record);
    for (topic, n) in [
        ("/rodloop/measurement", 501),
        ("/rodloop/truth", 51),
        ("/rodloop/estimate", 51),
        ("/rodloop/command", 50),
        ("/rodloop/scene", 6),
        ("/rodloop/errors", 6),
        ("/rodloop/tip", 6),
    ] {
        assert_eq!(held.get(topic), Some(&n), "{topic}");
    }
    // it replays without Truth, to the same loop; with Truth it is refused, naming the key
    let default_set = format!(
        "services.record={}",
        default_record.to_str().expect("utf-8")
    );
    let replay_default = [
        "--set",
        "services.driver=replay",
        "--set",
        default_set.as_str(),
        short[0],
        short[1],
    ];
    let e = run(
        &dir.join("e"),
        &[&replay_default[..], &["--set", "services.truth=false"]].concat(),
    );
    same_loop(&a, &e);
    let (code, err) = run_failing(&dir.join("f"), &replay_default);
    assert_eq!(code, Some(2), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("every 10th tick only") && err.contains("output.record_every = 1"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--realtime` ticks on the wall clock but changes no number: the simulator waits for each
/// command (a late one is counted; the clock then skips the periods it ran into, or with
/// `services.overrun = "catch_up"` starts the ticks behind at once), so the blocks equal the
/// lockstep run's; the summary says how it was scheduled and what it missed.
#[test]
fn a_realtime_run_gives_the_lockstep_blocks_and_reports_its_deadlines() {
    let dir = scratch("realtime");
    let args = ["--set", "sim.duration=0.05"];
    let lockstep = run(&dir.join("lockstep"), &args);
    let mut rt_args = args.to_vec();
    rt_args.push("--realtime");
    let rt = run(&dir.join("rt"), &rt_args);
    // and with no core left to halt
    let catching_up = run(
        &dir.join("catch_up"),
        &[
            &rt_args[..],
            &[
                "--set",
                "services.overrun=catch_up",
                "--set",
                "services.idle_poll=true",
            ],
        ]
        .concat(),
    );
    // every core was kept from halting by a SCHED_IDLE spinner, and the blocks are the same
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let polled = &catching_up.multi().idle_poll;
    assert_eq!(
        polled.as_ref().map(|p| p.cores_polled),
        Some(cores),
        "{polled:?}"
    );
    assert!(rt.multi().idle_poll.is_none() && lockstep.multi().idle_poll.is_none());
    for (summary, overrun) in [(&rt, "skip"), (&catching_up, "catch_up")] {
        assert_eq!(summary.digest, lockstep.digest);
        assert_eq!(summary.ticks, 250);
        let r = summary.multi();
        assert!(r.realtime);
        assert_eq!(r.overrun.as_deref(), Some(overrun));
        let misses = r.deadline_misses.expect("deadline_misses");
        let late = r.late_commands.expect("late_commands");
        assert!(late <= 250);
        // every late command misses one period or more ("skip": all it ran into)
        match overrun {
            "skip" => assert!(misses >= late, "{misses} {late}"),
            _ => assert_eq!(misses, late),
        }
        // every late command has one of the two causes
        let causes = r
            .deadline_miss_causes
            .as_ref()
            .expect("deadline_miss_causes");
        assert_eq!(causes.overrun + causes.behind, late, "{causes:?}");
        assert!(
            causes.longest_run <= late && causes.runs <= late,
            "{causes:?}"
        );
    }
    let rt = rt.multi();
    let cpus = rt.host_cpus.as_ref().expect("host_cpus per core");
    assert!(!cpus.is_empty());
    for c in cpus {
        assert!((0.0..=1.0).contains(&c.idle) && c.steal_s >= 0.0, "{c:?}");
    }
    if std::path::Path::new("/proc/sys/kernel/sched_rt_period_us").exists() {
        let t = &rt.rt_throttle;
        assert!(
            t.as_ref().is_some_and(|t| t.sched_rt_period_us > 0),
            "{t:?}"
        );
    }
    let scheduling = rt.scheduling.as_deref().expect("scheduling");
    assert!(scheduling.starts_with("SCHED_"), "{scheduling}");
    let latency = &rt.latency_us;
    for (h, p) in [
        ("tick_period", &latency.tick_period),
        ("critical_path", &latency.critical_path),
        ("riccati", &latency.riccati),
    ] {
        assert!(p.as_ref().expect(h).p99_us > 0.0, "{h}");
        assert!(
            dir.join("rt").join(format!("{h}.hgrm")).exists(),
            "{h}.hgrm"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A driver without ground truth (a real arm: `services.truth = false`) publishes measurements
/// only. The loop is the same — the estimator and controller never read Truth — so its
/// measurements, estimates and commands equal the run with Truth bit for bit, in both modes;
/// the recorder tracks against the estimate (its tracking error is the estimate's, which the
/// run with Truth also has as e − ε to within the estimation error), records no estimation
/// error, and the truthless record replays only as such.
#[test]
fn a_driver_without_truth_gives_the_same_loop_and_a_record_without_truth() {
    let dir = scratch("no-truth");
    let short = ["--set", "sim.duration=0.1"];
    let with = run(&dir.join("with"), &short);
    let mut args = vec!["--set", "services.truth=false"];
    args.extend(short);
    let multi = run(&dir.join("multi"), &args);
    let mut single_args = args.clone();
    single_args.extend(["--mode", "single"]);
    let single = run(&dir.join("single"), &single_args);
    assert_eq!(multi.digest, single.digest, "multi == single without Truth");
    same_loop(&with, &multi);
    assert_eq!(multi.digests.topic("truth").map(|d| d.blocks), Some(0));
    assert!(multi.max_estimation_error.is_none());
    assert!(multi.reference.starts_with("estimate"));
    assert_eq!(with.reference, "truth");
    // the recorder's tracking error is the estimate's: against the truth it differs from the
    // run with Truth by no more than that run's estimation error (triangle inequality)
    let (e_truth, e_est) = (with.final_tracking_error.p, multi.final_tracking_error.p);
    let errors = std::fs::read_to_string(dir.join("with").join("errors.csv")).expect("csv");
    let last = errors.lines().last().expect("rows");
    let eps_p: f64 = last
        .split(',')
        .nth(5)
        .expect("eps_p")
        .parse()
        .expect("number");
    assert!(
        (e_truth - e_est).abs() <= eps_p + 1e-12,
        "{e_truth} {e_est} {eps_p}"
    );
    let rows = std::fs::read_to_string(dir.join("multi").join("errors.csv")).expect("csv");
    assert!(rows
        .lines()
        .nth(1)
        .expect("a row")
        .ends_with("NaN,NaN,NaN,NaN"));
    // its record has no truth channel, and replays with services.truth = false only
    let record = dir.join("multi").join("run.mcap");
    let bytes = std::fs::read(&record).expect("run.mcap");
    let truths = mcap::MessageStream::new(&bytes)
        .expect("an MCAP file")
        .filter(|m| {
            m.as_ref()
                .is_ok_and(|m| m.channel.topic == "/rodloop/truth")
        })
        .count();
    assert_eq!(truths, 0);
    let replay_set = format!("services.record={}", record.to_str().expect("utf-8"));
    let mut replay = vec![
        "--set",
        "services.driver=replay",
        "--set",
        replay_set.as_str(),
    ];
    replay.extend(args.iter().copied());
    let replayed = run(&dir.join("replayed"), &replay);
    same_loop(&multi, &replayed);
    // the same record with services.truth left true is refused in one line
    let (code, err) = run_failing(&dir.join("refused"), &[&replay[..4], &short[..]].concat());
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("holds no Truth"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
