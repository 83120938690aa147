//! The driver contract from Python (`drivers/python/`, on the PyPI iceoryx2 0.10.0 bindings):
//! its ctypes mirror of the blocks has the layout this build prints (`rodloop blocks`), and its
//! replay driver, run as `services.driver`, closes the loop with the Rust estimator and
//! controller in lockstep — every block of the run the same, bit for bit, as in the recorded
//! run it plays (the simulator's, the independent reference: the same measurements in give the
//! same estimates and commands out only if every block crossed intact, in order, each tick's
//! command taken before the next measurement went out).
use std::path::{Path, PathBuf};
use std::process::Command;

#[path = "support/python.rs"]
mod python;
use python::{python, python_dir};
#[path = "support/summary.rs"]
mod support;
use rodloop_report::summary::{Ended, Summary};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-pydrv-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

fn replay_driver() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../drivers/python/replay_driver.py")
}

/// `PATH` with the pinned Python's folder first: the driver's `#!/usr/bin/env python3` finds
/// it, as the README's `. .venv/bin/activate` does for a user.
fn path_with(py: &Path) -> std::ffi::OsString {
    let bin = py.parent().expect("python in a folder");
    let mut path = std::ffi::OsString::from(bin);
    if let Some(rest) = std::env::var_os("PATH") {
        path.push(":");
        path.push(rest);
    }
    path
}

fn rodloop(py: &Path, args: &[&str], out: &Path) -> Summary {
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .env("PATH", path_with(py))
        .arg("run")
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .expect("rodloop starts");
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    support::summary(out)
}

/// check_blocks.py on a layout: its exit code and output.
fn check(py: &Path, layout: &serde_json::Value, dir: &Path, name: &str) -> (i32, String) {
    let file = dir.join(name);
    std::fs::write(&file, layout.to_string()).expect("layout file");
    let o = Command::new(py)
        .arg(python_dir().join("check_blocks.py"))
        .arg(&file)
        .output()
        .expect("python starts");
    let text =
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    (o.status.code().unwrap_or(-1), text)
}

fn blocks_json(nodes: &str) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .args(["blocks", "--nodes", nodes])
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("JSON")
}

#[test]
fn the_python_mirror_of_the_blocks_has_the_layout_rust_prints_and_a_difference_is_named() {
    let Some(py) = python() else { return };
    let dir = scratch("layout");
    for nodes in ["21", "41"] {
        let layout = blocks_json(nodes);
        let (code, text) = check(&py, &layout, &dir, &format!("layout{nodes}.json"));
        assert_eq!(code, 0, "{text}");
        // every field of every block (31: 7 + 3 + 4 + 5 + 7 + 5), and the hashes of this grid
        // and of the markers at its free nodes (BLAKE3 on both sides, over what each side
        // computes of its own blocks and grids)
        let blocks = layout["blocks"].as_array().expect("blocks");
        let fields: usize = blocks
            .iter()
            .map(|b| b["fields"].as_array().expect("fields").len())
            .sum();
        let agreed = format!("agreed: {} blocks, {fields} fields", blocks.len());
        let hash = |key: &str| layout[key].as_str().expect("hash").to_string();
        assert!(
            text.contains(&agreed)
                && text.contains(&hash("layout_hash"))
                && text.contains(&hash("markers_layout_hash")),
            "`{agreed}` and the hashes not in {text}"
        );
    }

    // the check can fail: a block of another layout, as a changed blocks.rs would print it
    let mut changed = blocks_json("21");
    let blocks = changed["blocks"].as_array_mut().expect("blocks");
    let number = |v: &serde_json::Value| v.as_u64().expect("a number");
    let measurement = blocks
        .iter_mut()
        .find(|b| b["name"] == "Measurement")
        .expect("Measurement");
    let size = number(&measurement["size"]);
    measurement["size"] = (size + 8).into();
    let y = measurement["fields"]
        .as_array_mut()
        .expect("fields")
        .iter_mut()
        .find(|f| f["name"] == "y")
        .expect("y");
    let offset = number(&y["offset"]);
    y["offset"] = (offset + 8).into();
    let command = blocks
        .iter_mut()
        .find(|b| b["name"] == "Command")
        .expect("Command");
    let type_name = command["type_name"]
        .as_str()
        .expect("type name")
        .to_string();
    command["type_name"] = "rodloop::Command::v0".into();
    let l = command["fields"]
        .as_array_mut()
        .expect("fields")
        .iter_mut()
        .find(|f| f["name"] == "l")
        .expect("l");
    let l_type = l["type"].as_str().expect("type").to_string();
    l["type"] = l_type.replace("f64", "f32").into();
    changed["layout_hash"] = "0123456789abcdef".into();
    // a grid of another spacing, and markers elsewhere, are other contracts
    changed["contract"] = "block version 3, 21 nodes 0.03 m apart, layout 0123456789abcdef".into();
    changed["markers"][0] = 0.03.into();
    let (code, text) = check(&py, &changed, &dir, "changed.json");
    assert_eq!(code, 1, "{text}");
    for named in [
        format!("Measurement size: Rust {}, Python {size}", size + 8),
        format!("Measurement.y offset: Rust {}, Python {offset}", offset + 8),
        format!("Command type name: Rust rodloop::Command::v0, Python {type_name}"),
        format!(
            "Command.l type: Rust {}, Python {l_type}",
            l_type.replace("f64", "f32")
        ),
        "layout hash of 21 nodes: Rust 0123456789abcdef".to_string(),
        "contract: Rust `block version 3, 21 nodes 0.03 m apart".to_string(),
        "markers of 21 nodes: Rust [0.03, 0.05".to_string(),
    ] {
        assert!(text.contains(&named), "`{named}` not in:\n{text}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_python_replay_driver_closes_the_loop_in_lockstep_with_every_block_as_recorded() {
    let Some(py) = python() else { return };
    let dir = scratch("loop");
    // 0.2 s of the paper's scenario, every block in the record (the replay publishes Truth)
    let short = ["--set", "sim.duration=0.2"];
    let mut args = short.to_vec();
    args.extend(["--set", "output.record_every=1"]);
    let original = rodloop(&py, &args, &dir.join("sim"));
    let record = dir.join("sim").join("run.mcap");
    let driver = format!("services.driver={}", replay_driver().display());
    let record_key = format!("services.record={}", record.display());
    let mut args = short.to_vec();
    args.extend(["--set", &driver, "--set", &record_key]);
    let replayed = rodloop(&py, &args, &dir.join("python"));

    assert_eq!(replayed.ended, Ended::Completed, "{replayed:?}");
    for (topic, blocks) in [
        ("measurement", 1001),
        ("truth", 1001),
        ("estimate", 1001),
        // every tick's command reached the Python driver (the launcher records what it sends;
        // a command the driver did not take would have stopped the lockstep)
        ("command", 1000),
    ] {
        assert_eq!(
            replayed.digests.topic(topic).map(|d| d.blocks),
            Some(blocks),
            "{topic}: {replayed:?}"
        );
        assert_eq!(
            replayed.digests.topic(topic),
            original.digests.topic(topic),
            "{topic}"
        );
    }
    assert_eq!(replayed.digest, original.digest);
    assert_eq!(replayed.max_estimation_error, original.max_estimation_error);
    // the Python driver's own report: a critical path for each tick's command
    let critical = &replayed.multi().latency_us.critical_path;
    assert_eq!(
        critical.as_ref().map(|c| c.count),
        Some(1000),
        "{replayed:?}"
    );
    assert_eq!(replayed.multi().rejected.command, Some(0));

    // an arm without ground truth: Measurements only, the same loop
    let mut args = short.to_vec();
    args.extend([
        "--set",
        &driver,
        "--set",
        &record_key,
        "--set",
        "services.truth=false",
    ]);
    let blind = rodloop(&py, &args, &dir.join("python-no-truth"));
    assert_eq!(blind.ended, Ended::Completed, "{blind:?}");
    assert_eq!(blind.digests.topic("truth").map(|d| d.blocks), Some(0));
    for topic in ["measurement", "estimate", "command"] {
        assert_eq!(
            blind.digests.topic(topic),
            original.digests.topic(topic),
            "{topic}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A camera's frames: 1 kHz (every 5th tick at 5 kHz), each arriving 1 ms (5 ticks) after it
/// was captured, on an estimator's grid of its own (11 nodes, the plant's 21): the Python replay
/// publishes a frame only in the ticks one arrived in, with its capture tick, Truth on the
/// plant's grid, and takes Command on the estimator's — and the run is the recorded one bit for
/// bit (the simulator stamped the frames: their ticks, capture ticks and markers).
#[test]
fn the_python_replay_driver_plays_sparse_late_frames_on_the_estimators_grid_bit_for_bit() {
    let Some(py) = python() else { return };
    let dir = scratch("sparse");
    let sensor = [
        "--set",
        "sim.duration=0.2",
        "--set",
        "sensor.rate_hz=1000",
        "--set",
        "sensor.latency_ms=1",
        "--set",
        "estimator.nodes=11",
    ];
    let mut args = sensor.to_vec();
    args.extend(["--set", "output.record_every=1"]);
    let original = rodloop(&py, &args, &dir.join("sim"));
    let record = dir.join("sim").join("run.mcap");
    let driver = format!("services.driver={}", replay_driver().display());
    let record_key = format!("services.record={}", record.display());
    let mut args = sensor.to_vec();
    args.extend(["--set", &driver, "--set", &record_key]);
    let replayed = rodloop(&py, &args, &dir.join("python"));

    assert_eq!(replayed.ended, Ended::Completed, "{replayed:?}");
    // frames at ticks 5, 10, …, 1000 (captured at 0, 5, …, 995)
    for (topic, blocks) in [
        ("measurement", 200),
        ("truth", 1001),
        ("estimate", 1001),
        ("command", 1000),
    ] {
        assert_eq!(
            replayed.digests.topic(topic).map(|d| d.blocks),
            Some(blocks),
            "{topic}: {replayed:?}"
        );
        assert_eq!(
            replayed.digests.topic(topic),
            original.digests.topic(topic),
            "{topic}"
        );
    }
    assert_eq!(replayed.digest, original.digest);
    let critical = &replayed.multi().latency_us.critical_path;
    assert_eq!(
        critical.as_ref().map(|c| c.count),
        Some(1000),
        "{replayed:?}"
    );

    // a run whose sensor differs from the recorded one's is refused before it starts
    // (no latency: a frame due at tick 0, which the record has not)
    let mut args = sensor.to_vec();
    args.extend([
        "--set",
        "sensor.latency_ms=0",
        "--set",
        &driver,
        "--set",
        &record_key,
    ]);
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .env("PATH", path_with(&py))
        .arg("run")
        .args(&args)
        .arg("--out")
        .arg(dir.join("other-sensor"))
        .output()
        .expect("rodloop starts");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("replay: error: ")
            && err.contains("has no frame at tick 0, where this run's sensor has one"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The driver started by hand: its exit code and stderr.
fn driver_alone(py: &Path, args: &[&str]) -> (Option<i32>, String) {
    let o = Command::new(replay_driver())
        .env("PATH", path_with(py))
        .args(args)
        .output()
        .expect("the driver starts");
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn the_python_driver_refuses_bad_input_with_one_line_and_exit_code_2() {
    let Some(py) = python() else { return };
    let dir = scratch("bad");
    let out = dir.to_str().expect("utf-8");
    let config = dir.join("config.toml");
    let cfg = config.to_str().expect("utf-8");
    let write = |services: &str| {
        std::fs::write(
            &config,
            format!(
                "[rod]\nnodes = 21\nlength = 0.5\n[sim]\ndt = 0.0002\nduration = 0.2\n\
                 [sensor]\nmarkers = 0\nrate_hz = 0.0\nlatency_ms = 0.0\n[estimator]\n\
                 enabled = true\nnodes = 21\n[estimator.rod]\nlength = 0.5\n[control]\n\
                 enabled = true\n[services]\n{services}\n[safety]\n\
                 peer_deadline_ms = 1000.0\nsafe_command = \"zero\"\nhold_ms = 100.0\n\
                 max_rejections = 10\n"
            ),
        )
        .expect("config")
    };
    let missing = dir.join("no-such-run.mcap");
    let not_a_record = dir.join("not-a-record.mcap");
    std::fs::write(&not_a_record, b"hello").expect("file");
    let cases: Vec<(String, Vec<&str>, &str)> = vec![
        (
            String::new(),
            vec!["--config", cfg],
            "the following arguments are required: --prefix, --root, --out",
        ),
        (
            String::new(),
            vec![
                "--config", cfg, "--prefix", "p", "--root", "r", "--out", out, "--core", "one",
            ],
            "argument --core: invalid int value: 'one'",
        ),
        (
            String::new(),
            vec![
                "--config",
                "/nonexistent/config.toml",
                "--prefix",
                "p",
                "--root",
                "r",
                "--out",
                out,
            ],
            "--config /nonexistent/config.toml: No such file or directory",
        ),
        (
            "truth = true\nrecord = \"\"".into(),
            vec![
                "--config", cfg, "--prefix", "p", "--root", "r", "--out", out,
            ],
            "services.record is empty",
        ),
        (
            format!("truth = true\nrecord = \"{}\"", missing.display()),
            vec![
                "--config", cfg, "--prefix", "p", "--root", "r", "--out", out,
            ],
            "no-such-run.mcap`: No such file or directory",
        ),
        (
            format!("truth = true\nrecord = \"{}\"", not_a_record.display()),
            vec![
                "--config", cfg, "--prefix", "p", "--root", "r", "--out", out,
            ],
            "not a run record",
        ),
        (
            "truth = \"yes\"\nrecord = \"\"".into(),
            vec![
                "--config", cfg, "--prefix", "p", "--root", "r", "--out", out,
            ],
            "services.truth = 'yes' is not a bool",
        ),
        (
            "record = \"\"".into(),
            vec![
                "--config", cfg, "--prefix", "p", "--root", "r", "--out", out,
            ],
            "services.truth is missing",
        ),
    ];
    for (services, args, expected) in &cases {
        write(services);
        let (code, err) = driver_alone(&py, args);
        assert_eq!(code, Some(2), "{args:?}: {err}");
        assert_eq!(err.lines().count(), 1, "one line: {err}");
        assert!(
            err.starts_with("replay: error: ") && err.contains(expected),
            "{args:?}: `{expected}` not in {err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
