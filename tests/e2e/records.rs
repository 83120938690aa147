//! No input destroys a record, and a record that is not whole is read as far as it is: a full
//! disk fails the run naming ENOSPC and the file, leaves a summary and a record the PyPI
//! reader (the independent reference) and both replays read; a record with a corrupted chunk
//! is refused by both replays, naming the chunk; a cut record plays to its last complete
//! tick in both; a replay never writes where it reads; a replay's bad input exits 2 with the
//! reason.
//!
//! `RODLOOP_E2E_BIN` (a `rodloop`) and `RODLOOP_E2E_REPLAY_PY` (a `replay_driver.py`) run
//! these against another build (they fail on one without these guarantees).
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

#[path = "support/python.rs"]
mod python;
use python::python;
#[path = "support/summary.rs"]
mod support;
use rodloop_report::summary::Ended;

fn rodloop_bin() -> PathBuf {
    std::env::var_os("RODLOOP_E2E_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_rodloop-e2e")))
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-records-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

/// The Python replay: `RODLOOP_E2E_REPLAY_PY` (another checkout's), or this one's.
fn replay_py() -> PathBuf {
    std::env::var_os("RODLOOP_E2E_REPLAY_PY")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../drivers/python/replay_driver.py")
        })
}

/// `PATH` with the pinned Python's folder first (the Python driver's `#!/usr/bin/env python3`).
fn path_with(py: Option<&Path>) -> std::ffi::OsString {
    let mut path = std::ffi::OsString::new();
    if let Some(bin) = py.and_then(Path::parent) {
        path.push(bin);
        path.push(":");
    }
    path.push(std::env::var_os("PATH").unwrap_or_default());
    path
}

/// `rodloop run ARGS --out OUT` in `cwd`.
fn run_in(cwd: &Path, py: Option<&Path>, args: &[&str], out: &Path) -> Output {
    Command::new(rodloop_bin())
        .current_dir(cwd)
        .env("PATH", path_with(py))
        .arg("run")
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .expect("rodloop starts")
}

fn text(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The error lines of a run's stderr (beside what it says of itself at the start), the last
/// line among them.
fn error_lines(err: &str) -> usize {
    let n = err.lines().filter(|l| l.contains("error")).count();
    let last = err.trim().lines().last().unwrap_or_default();
    match last.starts_with("rodloop: error: ") {
        true => n,
        false => n + 1000,
    }
}

/// A 0.2 s run recorded with every block (a replay with Truth needs it).
fn record(dir: &Path) -> PathBuf {
    let out = dir.join("recorded");
    // by this build: the record is the test's input, whichever build it tests
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .current_dir(dir)
        .args([
            "run",
            "--set",
            "sim.duration=0.2",
            "--set",
            "output.record_every=1",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", text(&o));
    out.join("run.mcap")
}

/// The replays: the Rust one (`services.driver = "replay"`) and the Python one.
fn replays(py: Option<&Path>) -> Vec<(&'static str, String)> {
    let mut r = vec![("rust", "services.driver=replay".to_string())];
    if py.is_some() {
        r.push((
            "python",
            format!("services.driver={}", replay_py().display()),
        ));
    }
    r
}

/// A replay run of `record` for `duration` s.
fn replay(
    dir: &Path,
    py: Option<&Path>,
    driver: &str,
    record: &Path,
    duration: f64,
    out: &Path,
) -> Output {
    let duration = format!("sim.duration={duration}");
    let record = format!("services.record={}", record.display());
    run_in(
        dir,
        py,
        &["--set", driver, "--set", &record, "--set", &duration],
        out,
    )
}

/// The records of an MCAP file by the specification's layout (opcode, u64 length, body):
/// (opcode, offset) of each record before the data end.
fn records_of(bytes: &[u8]) -> Vec<(u8, usize, usize)> {
    let mut at = 8;
    let mut found = Vec::new();
    while at + 9 <= bytes.len() {
        let op = bytes[at];
        let n = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().expect("8 bytes")) as usize;
        if op == 0x0f || at + 9 + n > bytes.len() {
            break;
        }
        found.push((op, at, n));
        at += 9 + n;
    }
    found
}

/// The PyPI reader (mcap, the independent reference) on `path`: `make_reader`'s messages per
/// topic and its error, if it has one, in a JSON line.
fn pypi_read(py: &Path, path: &Path, validate: bool, ordered: bool) -> serde_json::Value {
    let script = r#"
import json, sys
from mcap.reader import make_reader, NonSeekingReader
path, validate, ordered = sys.argv[1], sys.argv[2] == "1", sys.argv[3] == "1"
counts, error = {}, None
try:
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=validate) if ordered else NonSeekingReader(f, validate_crcs=validate)
        it = reader.iter_messages() if ordered else reader.iter_messages(log_time_order=False)
        for _, channel, message in it:
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
except Exception as e:
    error = type(e).__name__ + ": " + str(e)
print(json.dumps({"counts": counts, "error": error}))
"#;
    let o = Command::new(py)
        .args(["-c", script])
        .arg(path)
        .arg(if validate { "1" } else { "0" })
        .arg(if ordered { "1" } else { "0" })
        .output()
        .expect("python starts");
    assert!(o.status.success(), "{}", text(&o));
    serde_json::from_slice(&o.stdout).expect("a JSON line")
}

/// The ticks a replay with Truth can play from the PyPI reader's counts: every tick with its
/// truth and (at the default sensor, a frame every tick) its frame.
fn complete_ticks(counts: &serde_json::Value) -> u64 {
    let n = |t: &str| counts[t].as_u64().unwrap_or(0);
    n("/rodloop/measurement").min(n("/rodloop/truth"))
}

/// A tmpfs of `bytes` at `dir`, unmounted when dropped; `None` (the test says it skipped)
/// where mounting is not allowed.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, bytes: u64) -> Option<Tmpfs> {
        std::fs::create_dir_all(dir).expect("mount point");
        let o = Command::new("mount")
            .args(["-t", "tmpfs", "-o"])
            .arg(format!("size={bytes}"))
            .arg("tmpfs")
            .arg(dir)
            .output();
        match o {
            Ok(o) if o.status.success() => Some(Tmpfs(dir.to_path_buf())),
            other => {
                eprintln!(
                    "SKIPPED: cannot mount a tmpfs at {} ({}): a full disk needs root or CAP_SYS_ADMIN",
                    dir.display(),
                    other.map_or_else(|e| e.to_string(), |o| text(&o))
                );
                None
            }
        }
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// A disk that fills as the run records: the run goes to its end, exits 1 (not the input code
/// 2) with one line naming ENOSPC and the full path of the file; summary.json says the recorder
/// failed; run.mcap is cut at its last complete chunk and closed, so the PyPI reader reads it
/// whole with every CRC checked, and both replays play its ticks (and refuse more, exit 2).
#[test]
fn a_full_disk_fails_the_run_naming_enospc_and_the_file_and_leaves_a_readable_record() {
    let dir = scratch("full");
    // 4 MiB: the record of every block fills it in ≈ 0.08 s of the run's 0.4 s
    let Some(disk) = Tmpfs::mount(&dir.join("disk"), 4 << 20) else {
        return;
    };
    let out = disk.0.join("run");
    let o = run_in(
        &dir,
        None,
        &[
            "--set",
            "sim.duration=0.4",
            "--set",
            "output.record_every=1",
        ],
        &out,
    );
    let err = text(&o);
    assert_eq!(
        o.status.code(),
        Some(1),
        "a run failure, not bad input: {err}"
    );
    let line = err.lines().last().unwrap_or_default();
    assert_eq!(error_lines(&err), 1, "one error line: {err}");
    assert!(
        line.contains("No space left on device") && line.contains("ENOSPC"),
        "{line}"
    );
    // the full path of the file that could not be written
    let named = [
        "run.mcap",
        "errors.csv",
        "tip.csv",
        "summary.json",
        "errors.svg",
        "tracking.svg",
    ]
    .iter()
    .any(|f| line.contains(&format!("{}/{f}", out.display())));
    assert!(
        named,
        "the file's full path under {}: {line}",
        out.display()
    );
    let summary = support::summary(&out);
    match &summary.ended {
        Ended::Failed(f) => {
            assert_eq!(f.role, "recorder");
            assert!(f.reason.contains("ENOSPC"), "{}", f.reason);
        }
        Ended::Completed => panic!("summary.json says completed"),
    }
    assert!(
        !out.join(".reserve").exists(),
        "the reserve is freed at the end"
    );
    // the cut record, off the full disk, for the readers
    let cut = dir.join("cut.mcap");
    std::fs::copy(out.join("run.mcap"), &cut).expect("copied");
    drop(disk);
    let Some(py) = python() else { return };
    let read = pypi_read(&py, &cut, true, true);
    assert!(
        read["error"].is_null(),
        "the PyPI reader reads it whole: {read}"
    );
    let ticks = complete_ticks(&read["counts"]);
    assert!(
        ticks > 10 && ticks < 2001,
        "{ticks} ticks recorded of 2001: {read}"
    );
    for (name, driver) in replays(Some(&py)) {
        // the ticks it has, to the last: a clean short run
        let last = (ticks - 1) as f64 * 2e-4;
        let o = replay(
            &dir,
            Some(&py),
            &driver,
            &cut,
            last,
            &dir.join(format!("{name}-all")),
        );
        assert!(
            o.status.success(),
            "{name} plays ticks 0 to {}: {}",
            ticks - 1,
            text(&o)
        );
        let played = support::summary(&dir.join(format!("{name}-all")));
        assert_eq!(played.ticks, ticks - 1, "{name}");
        // one tick more than it has: refused before the run, naming what it holds
        let o = replay(
            &dir,
            Some(&py),
            &driver,
            &cut,
            last + 2e-4,
            &dir.join(format!("{name}-more")),
        );
        assert_eq!(o.status.code(), Some(2), "{name}: {}", text(&o));
        assert!(
            text(&o).contains(&format!("holds ticks 0 to {}", ticks - 1)),
            "{name}: {}",
            text(&o)
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A disk without room for the run's reserve at the start is an output folder the run cannot
/// write: exit 2, one line naming the folder and ENOSPC, nothing written in it.
#[test]
fn a_disk_full_at_the_start_is_bad_input_and_nothing_is_written() {
    let dir = scratch("full-at-start");
    let Some(disk) = Tmpfs::mount(&dir.join("disk"), 512 << 10) else {
        return;
    };
    let out = disk.0.join("run");
    let o = run_in(&dir, None, &["--set", "sim.duration=0.1"], &out);
    let err = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(error_lines(&err), 1, "one error line: {err}");
    assert!(
        err.contains(&out.display().to_string()) && err.contains("ENOSPC"),
        "{err}"
    );
    let left: Vec<_> = std::fs::read_dir(&out)
        .map(|d| d.flatten().map(|e| e.file_name()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "nothing written: {left:?}");
    drop(disk);
    let _ = std::fs::remove_dir_all(&dir);
}

/// One byte changed inside a chunk of a real record (found by the MCAP layout; the PyPI
/// reader's CRC check confirms the corruption), and one in a record outside the chunks (the
/// data section's CRC): both replays refuse, exit 2, one line naming the chunk and its offset,
/// and write nothing.
#[test]
fn both_replays_refuse_a_corrupted_record_naming_the_chunk() {
    let dir = scratch("corrupt");
    let py = python();
    let source = record(&dir);
    let bytes = std::fs::read(&source).expect("the record");
    let records = records_of(&bytes);
    let chunks: Vec<_> = records.iter().filter(|r| r.0 == 0x06).collect();
    assert!(chunks.len() > 4, "{} chunks", chunks.len());
    let (_, at, n) = *chunks[3];
    let mut bad = bytes.clone();
    // a block's f64 in the middle of chunk 3's records: a frame's position, edited
    bad[at + 9 + n / 2] ^= 0x40;
    let corrupt = dir.join("corrupt.mcap");
    std::fs::write(&corrupt, &bad).expect("written");
    // outside the chunks: a message index after one
    let (_, index_at, _) = *records
        .iter()
        .find(|r| r.0 == 0x07)
        .expect("a message index");
    let mut bad = bytes.clone();
    // its first entry's log time (after the channel id u16 and the entries' length u32)
    bad[index_at + 9 + 6 + 3] ^= 0x01;
    let outside = dir.join("outside.mcap");
    std::fs::write(&outside, &bad).expect("written");
    if let Some(py) = &py {
        let read = pypi_read(py, &corrupt, true, false);
        let error = read["error"].as_str().unwrap_or_default();
        assert!(error.starts_with("CRCValidationError"), "{read}");
    }
    for (name, driver) in replays(py.as_deref()) {
        let out = dir.join(format!("{name}-replayed"));
        let o = replay(&dir, py.as_deref(), &driver, &corrupt, 0.1, &out);
        let err = text(&o);
        assert_eq!(o.status.code(), Some(2), "{name}: {err}");
        assert_eq!(error_lines(&err), 1, "{name}: one error line: {err}");
        assert!(
            err.contains(&format!("chunk 3 (at byte {at})")) && err.contains("CRC"),
            "{name}: {err}"
        );
        assert!(!out.exists(), "{name}: nothing written");
        let o = replay(&dir, py.as_deref(), &driver, &outside, 0.1, &out);
        let err = text(&o);
        assert_eq!(o.status.code(), Some(2), "{name}: {err}");
        assert!(err.contains("data section's CRC"), "{name}: {err}");
        assert!(!out.exists(), "{name}: nothing written");
    }
    // the role processes themselves: bad input is their exit 2 too, with the reason
    let config = std::fs::read_to_string(source.with_file_name("config.toml")).expect("config");
    let config = config.replace(
        "record = \"\"",
        &format!("record = \"{}\"", corrupt.display()),
    );
    let config_file = dir.join("corrupt.toml");
    std::fs::write(&config_file, config).expect("written");
    let role_args = |c: &mut Command| {
        c.arg("--config")
            .arg(&config_file)
            .args([
                "--prefix",
                "rltest_",
                "--root",
                "/nonexistent",
                "--core",
                "0",
                "--out",
            ])
            .arg(&dir);
    };
    let mut rust = Command::new(rodloop_bin());
    rust.args(["role", "replay"]);
    role_args(&mut rust);
    let o = rust.output().expect("starts");
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("chunk 3"), "{}", text(&o));
    if let Some(py) = &py {
        let mut c = Command::new(py);
        c.arg(replay_py());
        role_args(&mut c);
        let o = c.output().expect("starts");
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        assert!(text(&o).contains("chunk 3"), "{}", text(&o));
        // an empty file: the reason is said, not `()`
        let empty = dir.join("empty.mcap");
        std::fs::write(&empty, b"").expect("written");
        let config = std::fs::read_to_string(&config_file)
            .expect("config")
            .replace(&corrupt.display().to_string(), &empty.display().to_string());
        std::fs::write(&config_file, config).expect("written");
        let mut c = Command::new(py);
        c.arg(replay_py());
        role_args(&mut c);
        let o = c.output().expect("starts");
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        assert!(text(&o).contains("not an MCAP file"), "{}", text(&o));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A record cut where a killed run leaves it (in a chunk, no footer): the PyPI stream reader
/// reads it to its last complete chunk, then fails; both replays play exactly those ticks and
/// refuse one more (exit 2), saying it is cut short.
#[test]
fn both_replays_play_a_cut_record_to_its_last_complete_tick() {
    let dir = scratch("cut");
    let py = python();
    let source = record(&dir);
    let bytes = std::fs::read(&source).expect("the record");
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).expect("written");
    let ticks = match &py {
        Some(py) => {
            let read = pypi_read(py, &cut, true, false);
            assert!(
                !read["error"].is_null(),
                "a cut record ends in an error: {read}"
            );
            complete_ticks(&read["counts"])
        }
        None => 600,
    };
    assert!(ticks > 100 && ticks < 1001, "{ticks}");
    for (name, driver) in replays(py.as_deref()) {
        let last = (ticks - 1) as f64 * 2e-4;
        let out = dir.join(format!("{name}-all"));
        let o = replay(&dir, py.as_deref(), &driver, &cut, last, &out);
        assert!(o.status.success(), "{name}: {}", text(&o));
        assert_eq!(support::summary(&out).ticks, ticks - 1, "{name}");
        let o = replay(
            &dir,
            py.as_deref(),
            &driver,
            &cut,
            0.2,
            &dir.join(format!("{name}-more")),
        );
        assert_eq!(o.status.code(), Some(2), "{name}: {}", text(&o));
        assert!(
            text(&o).contains(&format!("holds ticks 0 to {}", ticks - 1))
                && text(&o).contains("cut short"),
            "{name}: {}",
            text(&o)
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A replay whose output is the folder of its record — by the same path, through `..`, through
/// a symlinked folder, or a `run.mcap` that is a symlink to it — is refused before anything is
/// written: exit 2, one line naming both; the record's bytes are unchanged.
#[test]
fn a_replay_never_writes_where_it_reads() {
    let dir = scratch("self");
    let py = python();
    let source = record(&dir);
    let before = std::fs::read(&source).expect("the record");
    let folder = source.parent().expect("its folder").to_path_buf();
    let linked = dir.join("linked");
    std::os::unix::fs::symlink(&folder, &linked).expect("a symlink");
    let other = dir.join("other");
    std::fs::create_dir_all(&other).expect("a folder");
    std::os::unix::fs::symlink(&source, other.join("run.mcap")).expect("a symlink");
    let outs = [
        folder.clone(),
        folder.join("..").join("recorded"),
        linked.clone(),
        other.clone(),
    ];
    for (name, driver) in replays(py.as_deref()) {
        for out in &outs {
            let o = replay(&dir, py.as_deref(), &driver, &source, 0.1, out);
            let err = text(&o);
            assert_eq!(
                o.status.code(),
                Some(2),
                "{name} into {}: {err}",
                out.display()
            );
            assert_eq!(error_lines(&err), 1, "one error line: {err}");
            assert!(
                err.contains(&source.display().to_string())
                    && err.contains(&out.join("run.mcap").display().to_string()),
                "{name}: both named: {err}"
            );
            assert_eq!(
                std::fs::read(&source).expect("the record"),
                before,
                "{name} into {}: the record is unchanged",
                out.display()
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
