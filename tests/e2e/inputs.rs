//! No input destroys data or the machine: every configuration value out of its range is refused
//! before anything is written, a run that goes non-finite ends at once with its reason, a
//! summary and figures, and a run never writes into a folder another run holds or has written
//! its record to (docs/failures.md, "Inputs and the output folder").
#[path = "support/python.rs"]
mod python;
#[path = "support/summary.rs"]
mod support;

use rodloop_shared::config::{Config, RANGES};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant, SystemTime};

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_rodloop-e2e")
}

fn rodloop(args: &[&str]) -> Output {
    Command::new(exe())
        .args(args)
        .output()
        .expect("rodloop starts")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-inputs-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// What a folder holds: each file's name, bytes and modification time.
fn contents(dir: &Path) -> BTreeMap<String, (Vec<u8>, SystemTime)> {
    let mut files = BTreeMap::new();
    for entry in std::fs::read_dir(dir).expect("a folder") {
        let entry = entry.expect("an entry");
        let path = entry.path();
        let bytes = std::fs::read(&path).expect("readable");
        let modified = entry.metadata().and_then(|m| m.modified()).expect("a time");
        files.insert(
            entry.file_name().to_string_lossy().into_owned(),
            (bytes, modified),
        );
    }
    files
}

/// A folder that looks like an earlier run's: a record, a configuration, a summary.
fn earlier_record(dir: &Path) {
    std::fs::create_dir_all(dir).expect("folder");
    std::fs::write(dir.join("run.mcap"), vec![0x89u8; 4096]).expect("write");
    std::fs::write(dir.join("config.toml"), "[rod]\nnodes = 21\n").expect("write");
    std::fs::write(dir.join("summary.json"), "{\"digest\": \"earlier\"}\n").expect("write");
}

/// Every numeric key of the configuration (each `config::RANGES` key: the unit tests hold that
/// every number has one) set to 1e300, −1e300 and NaN (an array's component alike; an integer
/// key to the largest integer TOML has) is refused with exit code 2 and one line naming the key
/// and the value — and nothing written: a folder that does not exist is not made, and a folder
/// holding an earlier run is left as it was, byte for byte. A short run, so that the value a
/// build did not refuse shows as a run rather than a wait.
#[test]
fn every_numeric_key_out_of_range_is_refused_before_anything_is_written() {
    let dir = scratch("ranges");
    let earlier = dir.join("earlier");
    earlier_record(&earlier);
    let before = contents(&earlier);
    let never = dir.join("never");
    let defaults = toml::Value::try_from(Config::default()).expect("serializes");
    let mut cases = 0;
    for r in RANGES {
        let default = r
            .key
            .split('.')
            .try_fold(&defaults, |v, part| v.get(part))
            .expect("a key");
        let values: Vec<(String, String)> = match default {
            toml::Value::Array(_) => ["1e300", "-1e300", "nan"]
                .iter()
                .map(|x| (format!("[0,{x},0]"), x.replace("nan", "NaN")))
                .collect(),
            toml::Value::Integer(_) => vec![(
                "9223372036854775807".to_string(),
                "9.223372036854776e18".to_string(),
            )],
            _ => ["1e300", "-1e300", "nan"]
                .iter()
                .map(|x| (x.to_string(), x.replace("nan", "NaN")))
                .collect(),
        };
        for (value, shown) in values {
            for out in [&earlier, &never] {
                let set = format!("{}={value}", r.key);
                let o = rodloop(&[
                    "run",
                    "--mode",
                    "single",
                    "--set",
                    "sim.duration=0.002",
                    "--set",
                    &set,
                    "--out",
                    out.to_str().expect("utf-8"),
                ]);
                let stderr = text(&o.stderr);
                assert_eq!(o.status.code(), Some(2), "{set}: {stderr}");
                assert_eq!(stderr.trim_end().lines().count(), 1, "{set}: {stderr}");
                assert!(
                    stderr.contains(&format!("`{}`", r.key)) && stderr.contains(&shown),
                    "{set}: names the key and {shown}: {stderr}"
                );
                assert!(stderr.contains("accepted"), "{set}: {stderr}");
                assert!(!never.exists(), "{set}: made {}", never.display());
                assert!(
                    contents(&earlier) == before,
                    "{set}: touched the earlier run"
                );
                cases += 1;
            }
        }
    }
    assert!(cases > 250, "{cases} cases");
    // the issue's: a length that a name cannot hold, the estimator's alike, and an amplitude
    // whose run went non-finite and whose figure took all memory
    for set in [
        "rod.length=1e300",
        "estimator.rod.length=1e250",
        "control.amplitude=1e300",
    ] {
        let o = rodloop(&[
            "run",
            "--set",
            set,
            "--out",
            earlier.to_str().expect("utf-8"),
        ]);
        let stderr = text(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{set}: {stderr}");
        let key = set.split('=').next().expect("a key");
        assert!(
            stderr.contains(&format!("config `{key}`")),
            "{set}: {stderr}"
        );
        assert!(
            contents(&earlier) == before,
            "{set}: touched the earlier run"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A typo is told the closest key and its section's keys — not every key of the configuration
/// on one line.
#[test]
fn a_typo_is_told_the_closest_key() {
    let dir = scratch("typo");
    let o = rodloop(&[
        "run",
        "--set",
        "rod.lenght=1",
        "--out",
        dir.join("x").to_str().expect("utf-8"),
    ]);
    let stderr = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("did you mean `rod.length`?"),
        "names the key meant: {stderr}"
    );
    assert!(stderr.contains("[rod] has: "), "{stderr}");
    assert!(
        !stderr.contains("sim.dt"),
        "lists its section's keys only: {stderr}"
    );
    assert!(!dir.join("x").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs `args` with the address space capped at 4 GB (`RLIMIT_AS`) and killed after `limit`:
/// a run that allocates without bound fails or is killed instead of taking the machine.
fn bounded(args: &[&str], limit: Duration) -> (Output, Duration) {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(exe());
    cmd.args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
    // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec
    unsafe {
        cmd.pre_exec(|| {
            let cap = libc::rlimit {
                rlim_cur: 4_000_000_000,
                rlim_max: 4_000_000_000,
            };
            match libc::setrlimit(libc::RLIMIT_AS, &cap) {
                0 => Ok(()),
                _ => Err(std::io::Error::last_os_error()),
            }
        });
    }
    let start = Instant::now();
    let mut child: Child = cmd.spawn().expect("rodloop starts");
    while child.try_wait().expect("waits").is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let output = child.wait_with_output().expect("output");
    (output, start.elapsed())
}

/// A run whose arm goes non-finite — released from an arc of curvature 100 1/m (in range:
/// but its radius, 1 cm, is below the rod's 2 cm, the inner side compressed beyond its length;
/// the integrator leaves the finite numbers at tick 2294) — ends at the tick the plant's state
/// does, with exit code 1 and the reason naming the plant, the non-finite state and the tick;
/// it writes a `summary.json` that reads (`ended` failed), figures that are whole SVG
/// documents, and stays within 4 GB of address space and a minute. Both modes.
#[test]
fn a_run_that_goes_non_finite_ends_with_its_reason_a_summary_and_figures() {
    for mode in ["multi", "single"] {
        let dir = scratch(&format!("diverge-{mode}"));
        let out = dir.join("out");
        let (o, took) = bounded(
            &[
                "run",
                "--mode",
                mode,
                "--set",
                "estimator.enabled=false",
                "--set",
                "control.enabled=false",
                "--set",
                "sim.initial_curvature=[100,0,0]",
                "--set",
                "sim.duration=1",
                "--out",
                out.to_str().expect("utf-8"),
            ],
            Duration::from_secs(60),
        );
        let stderr = text(&o.stderr);
        assert!(
            took < Duration::from_secs(60),
            "{mode}: killed after {took:?}: {stderr}"
        );
        assert_eq!(o.status.code(), Some(1), "{mode}: {stderr}");
        let line = stderr
            .lines()
            .find(|l| l.starts_with("rodloop: error:"))
            .unwrap_or_else(|| panic!("{mode}: an error line: {stderr}"));
        assert!(
            line.contains("the plant's state is non-finite at tick "),
            "{mode}: names the plant's non-finite state: {line}"
        );
        let tick: u64 = line
            .split("non-finite at tick ")
            .nth(1)
            .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
            .and_then(|d| d.parse().ok())
            .unwrap_or_else(|| panic!("{mode}: a tick: {line}"));
        assert!(tick > 0 && tick < 5000, "{mode}: tick {tick}");
        let summary = support::summary(&out);
        let failure = summary
            .ended
            .failure()
            .unwrap_or_else(|| panic!("{mode}: ended failed: {:?}", summary.ended));
        assert!(
            failure.reason.contains("non-finite at tick"),
            "{mode}: {failure:?}"
        );
        // the run stopped at the divergence, not a deadline or a rejection count later
        assert!(
            summary.ticks + 2 >= tick && summary.ticks <= tick,
            "{mode}: {} ticks recorded, diverged at {tick}",
            summary.ticks
        );
        for fig in ["errors.svg", "tracking.svg"] {
            let svg = std::fs::read_to_string(out.join(fig)).expect("figure");
            assert!(
                svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"),
                "{mode}: {fig} is an SVG document"
            );
            assert!(
                svg.len() < 5_000_000,
                "{mode}: {fig} is {} bytes",
                svg.len()
            );
            assert!(
                !svg.contains("NaN") && !svg.contains("inf"),
                "{mode}: {fig} draws no non-finite coordinate"
            );
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// A run started on a folder another run is writing is refused at once — exit code 2, one line
/// naming the folder and the other run's process — and writes nothing there: the first run
/// completes, and its record reads whole with the PyPI mcap reader, its digests those of its
/// own summary (whose configuration is its own).
#[test]
fn a_second_run_on_a_folder_in_use_is_refused_naming_its_holder() {
    let dir = scratch("concurrent");
    let out = dir.join("out");
    let out_s = out.to_str().expect("utf-8");
    let first = Command::new(exe())
        .args([
            "run",
            "--set",
            "sim.seed=1",
            "--set",
            "sim.duration=1",
            "--set",
            "output.record_every=1",
            "--out",
            out_s,
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("rodloop starts");
    let pid = first.id();
    // the first run is under way: its record is open
    let start = Instant::now();
    while !out.join("run.mcap").exists() {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the first run starts"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    for mode in ["multi", "single"] {
        let o = rodloop(&[
            "run",
            "--mode",
            mode,
            "--set",
            "sim.seed=2",
            "--set",
            "sim.duration=0.1",
            "--out",
            out_s,
        ]);
        let stderr = text(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{mode}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{mode}: {stderr}");
        assert!(
            stderr.contains(out_s) && stderr.contains(&format!("process {pid}")),
            "{mode}: names the folder and the run holding it: {stderr}"
        );
    }
    let first = first.wait_with_output().expect("the first run ends");
    assert!(first.status.success(), "{}", text(&first.stderr));
    let summary = support::summary(&out);
    assert_eq!(summary.config.sim.seed, 1);
    assert!(summary.ended.failure().is_none(), "{:?}", summary.ended);
    assert!(
        !out.join(".rodloop.lock").exists(),
        "the lock is gone with its run"
    );
    if let Some(py) = python::python() {
        let read = Command::new(&py)
            .arg(python::python_dir().join("check_digests.py"))
            .arg(out.join("run.mcap"))
            .output()
            .expect("python starts");
        assert!(read.status.success(), "{}", text(&read.stderr));
        let python: serde_json::Value = serde_json::from_slice(&read.stdout).expect("JSON");
        assert_eq!(
            summary.digest, python["digest"],
            "the record is the first run's"
        );
        let digests = serde_json::to_value(&summary.digests).expect("digests");
        assert_eq!(digests, python["digests"]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run into a folder holding a finished run's record is refused, naming the folder and the
/// record and leaving it as it was; `--overwrite` replaces it: the earlier run's files are
/// removed and the new run's written. A replay never overwrites the record it plays.
#[test]
fn a_finished_runs_folder_is_refused_unless_overwrite() {
    let dir = scratch("finished");
    let out = dir.join("out");
    let out_s = out.to_str().expect("utf-8");
    let short = ["--set", "sim.duration=0.02"];
    let run = |extra: &[&str]| {
        let mut args = vec!["run", "--out", out_s];
        args.extend_from_slice(&short);
        args.extend_from_slice(extra);
        rodloop(&args)
    };
    let o = run(&["--set", "sim.seed=1"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let before = contents(&out);
    assert!(before.contains_key("summary.json") && before.contains_key("run.mcap"));
    assert!(!before.contains_key(".rodloop.lock"));
    for mode in ["multi", "single"] {
        let o = run(&["--mode", mode, "--set", "sim.seed=2"]);
        let stderr = text(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{mode}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
        assert!(
            stderr.contains(out_s)
                && stderr.contains("another run's record")
                && stderr.contains("--overwrite"),
            "{mode}: {stderr}"
        );
        assert!(
            contents(&out) == before,
            "{mode}: the earlier run is as it was"
        );
    }
    // a killed run leaves its record and no summary: refused alike
    let killed = dir.join("killed");
    std::fs::create_dir_all(&killed).expect("folder");
    std::fs::write(killed.join("run.mcap"), b"\x89MCAP0\r\n").expect("write");
    let o = rodloop(&[
        "run",
        "--set",
        "sim.duration=0.02",
        "--out",
        killed.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o.stderr));
    assert!(
        text(&o.stderr).contains("(run.mcap)"),
        "{}",
        text(&o.stderr)
    );
    // a replay of the folder's own record: --overwrite would remove what it plays
    let record = format!("services.record={}", out.join("run.mcap").display());
    let o = run(&[
        "--overwrite",
        "--set",
        "services.driver=replay",
        "--set",
        &record,
        "--set",
        "services.truth=false",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o.stderr));
    assert!(
        text(&o.stderr).contains("a replay never writes where it reads"),
        "{}",
        text(&o.stderr)
    );
    assert!(contents(&out) == before, "the played record is as it was");
    // --overwrite: the new run's record in place of the earlier one's
    let o = run(&[
        "--overwrite",
        "--set",
        "sim.seed=2",
        "--set",
        "estimator.enabled=false",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let summary = support::summary(&out);
    assert_eq!(summary.config.sim.seed, 2);
    assert!(
        !out.join("riccati.hgrm").exists(),
        "the earlier run's files are gone (this run has no estimator)"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run shorter than the estimation errors' settling time (0.5 s) has no maximum estimation
/// error to report: `max_estimation_error` is null, not 0; a longer one reports it.
#[test]
fn a_short_run_reports_no_max_estimation_error() {
    let dir = scratch("settled");
    for (duration, reported) in [("0.1", false), ("0.6", true)] {
        let out = dir.join(duration);
        let o = rodloop(&[
            "run",
            "--mode",
            "single",
            "--set",
            &format!("sim.duration={duration}"),
            "--out",
            out.to_str().expect("utf-8"),
        ]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        let raw: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("summary.json")).expect("summary"),
        )
        .expect("JSON");
        let eps = &raw["max_estimation_error"];
        match reported {
            false => assert!(eps.is_null(), "{duration} s: {eps}"),
            true => assert!(
                eps["p"].as_f64().is_some_and(|p| p > 0.0),
                "{duration} s: {eps}"
            ),
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Without Truth the tip the run reports is the estimate's, and the terminal says so.
#[test]
fn without_truth_the_final_tip_is_said_to_be_the_estimate() {
    let dir = scratch("no-truth");
    for (truth, estimate) in [("false", true), ("true", false)] {
        let out = dir.join(truth);
        let o = rodloop(&[
            "run",
            "--set",
            "sim.duration=0.02",
            "--set",
            &format!("services.truth={truth}"),
            "--out",
            out.to_str().expect("utf-8"),
        ]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        let stdout = text(&o.stdout);
        assert_eq!(
            stdout.contains("final tip (estimate"),
            estimate,
            "truth = {truth}: {stdout}"
        );
        assert!(stdout.contains("final tip"), "{stdout}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
