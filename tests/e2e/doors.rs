//! Who may reach a run (docs/driver.md, "The run's domain"; docs/failures.md): strangers on
//! the PyPI iceoryx2 bindings (`tests/python/intruder.py`) — a monitor that never reads, a
//! process that made the run's service before it, one that races the roles for a publisher
//! slot — another user, files that look like rodloop's, and the actuator limits that judge
//! every command alike in the driver and the estimator.
#[path = "support/python.rs"]
mod python;
#[path = "support/summary.rs"]
mod support;

use python::{python, python_dir};
use rodloop_report::summary::Ended;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-doors-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A prefix of this test's own (a run's prefix is checked: letters, digits, `_`).
fn prefix(tag: &str) -> String {
    format!("dr{}{tag}_", std::process::id())
}

fn rodloop(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"));
    c.args(args);
    c
}

fn start(out: &Path, extra: &[&str]) -> Child {
    let mut c = rodloop(&["run", "--out", out.to_str().expect("utf-8")]);
    c.args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("rodloop starts")
}

fn finish(child: Child) -> (Option<i32>, String) {
    let o = child.wait_with_output().expect("the launcher ends");
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// The intruder, in `mode`, against the run of `prefix`, for `seconds`.
fn intruder(py: &Path, mode: &str, prefix: &str, seconds: f64) -> Child {
    let root = rodloop_shared::domain::runs_dir()
        .expect("the runs folder")
        .join(prefix);
    Command::new(py)
        .arg(python_dir().join("intruder.py"))
        .args([
            mode,
            prefix,
            root.to_str().expect("utf-8"),
            &seconds.to_string(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("python starts")
}

fn said(child: Child) -> serde_json::Value {
    let o = child.wait_with_output().expect("the intruder ends");
    let text = String::from_utf8_lossy(&o.stdout);
    serde_json::from_str(text.lines().last().unwrap_or("null")).unwrap_or_else(|e| {
        panic!("the intruder said `{text}`: {e}");
    })
}

/// The largest |f| (N/m) of any command in a record.
fn largest_force(record: &Path) -> f64 {
    let bytes = std::fs::read(record).expect("run.mcap");
    let mut largest = 0.0f64;
    let Ok(stream) = mcap::MessageStream::new(&bytes) else {
        return largest;
    };
    for m in stream {
        let Ok(m) = m else { break };
        if m.channel.topic != "/rodloop/command" {
            continue;
        }
        let mut c = rodloop_shared::blocks::boxed::<rodloop_shared::blocks::Command>();
        rodloop_shared::blocks::Block::decode(&mut *c, &m.data).expect("a Command");
        for i in 0..c.header.nodes as usize {
            let f = (0..3).map(|k| c.f[k][i] * c.f[k][i]).sum::<f64>().sqrt();
            largest = largest.max(f);
        }
    }
    largest
}

const SHORT: &[&str] = &["--set", "sim.duration=0.4"];

#[test]
fn a_monitor_that_never_reads_stalls_nothing_and_the_loop_has_no_slot_for_it() {
    let Some(py) = python() else { return };
    let dir = scratch("monitor");
    let p = prefix("m");
    // long enough that a blocking subscriber's 256 slots fill many times over
    let run = start(&dir, &["--prefix", &p, "--set", "sim.duration=1.0"]);
    let monitor = intruder(&py, "observe", &p, 20.0);
    let (code, err) = finish(run);
    let seen = said(monitor);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(seen["observer"], "subscribed", "{seen}");
    let refused = seen["loop_subscriber"].as_str().unwrap_or_default();
    assert!(
        refused.contains("ExceedsMaxSupportedSubscribers"),
        "a stranger got a loop subscriber: {seen}"
    );
    assert!(matches!(support::summary(&dir).ended, Ended::Completed));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_service_made_before_the_run_is_not_the_runs_and_its_commands_never_reach_the_arm() {
    let Some(py) = python() else { return };
    let dir = scratch("squat");
    let p = prefix("s");
    let squatter = intruder(&py, "squat", &p, 20.0);
    // the squatter's service exists once it says so
    let mut squatter = squatter;
    {
        use std::io::BufRead;
        let out = squatter.stdout.take().expect("stdout");
        let mut line = String::new();
        std::io::BufReader::new(out)
            .read_line(&mut line)
            .expect("the squatter says it squats");
        assert!(line.contains("squatting"), "{line}");
    }
    let (code, err) = finish(start(
        &dir,
        &[&["--prefix", p.as_str()][..], SHORT].concat(),
    ));
    let _ = squatter.kill();
    let _ = squatter.wait();
    // the run's domain is made fresh: the squatter's service is swept away with it, or
    // refuses the run; either way none of its 1e12 N/m commands is applied or recorded
    match code {
        Some(0) => {
            let largest = largest_force(&dir.join("run.mcap"));
            assert!(
                largest < 1e6,
                "a forged command was recorded: {largest} N/m"
            );
            let tip = support::summary(&dir).final_tip_position;
            assert!(tip.iter().all(|x| x.abs() < 1.0), "{tip:?}");
        }
        _ => assert!(
            err.contains("exists before the run") || err.contains("not this run's"),
            "{err}"
        ),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_stranger_that_races_the_roles_for_a_publisher_is_refused_before_anything_is_applied() {
    let Some(py) = python() else { return };
    let dir = scratch("rogue");
    let p = prefix("r");
    let rogue = intruder(&py, "rogue", &p, 15.0);
    let (code, err) = finish(start(
        &dir,
        &[&["--prefix", p.as_str()][..], SHORT].concat(),
    ));
    let told = said(rogue);
    match code {
        // the rogue got the slot first: the start gate finds its port and the run never starts
        Some(1) => {
            assert!(
                err.contains("not a process of this run")
                    || err.contains("another process publishes"),
                "{err}"
            );
            let record = dir.join("run.mcap");
            if record.exists() {
                let largest = largest_force(&record);
                assert!(
                    largest < 1e6,
                    "a forged command was recorded: {largest} N/m"
                );
            }
        }
        // the controller got it first: the rogue is refused, and nothing forged is applied
        Some(0) => {
            let largest = largest_force(&dir.join("run.mcap"));
            assert!(
                largest < 1e6,
                "a forged command was recorded: {largest} N/m ({told})"
            );
        }
        other => panic!("{other:?}: {err}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn another_user_can_neither_enter_nor_block_a_run_and_runs_beside_it() {
    // SAFETY: getuid cannot fail.
    if unsafe { libc::getuid() } != 0 {
        eprintln!("skipped: another user needs root to switch to (setpriv)");
        return;
    }
    let setpriv = |args: &[&str]| {
        Command::new("setpriv")
            .args(["--reuid=65534", "--regid=65534", "--clear-groups", "--"])
            .args(args)
            .output()
    };
    if !setpriv(&["true"]).is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: setpriv cannot switch to uid 65534 here");
        return;
    }
    let exe = env!("CARGO_BIN_EXE_rodloop-e2e");
    if !setpriv(&[exe, "--help"]).is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: uid 65534 cannot run {exe} (its folders are closed to others)");
        return;
    }
    let dir = scratch("root");
    let p = prefix("u");
    let run = start(&dir, &["--prefix", &p, "--set", "sim.duration=1.0"]);
    let runs = rodloop_shared::domain::runs_dir().expect("the runs folder");
    let root = runs.join(&p);
    let started = std::time::Instant::now();
    while !root.exists() {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the run does not start"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    use std::os::unix::fs::PermissionsExt;
    let mode = |p: &Path| std::fs::metadata(p).map(|m| m.permissions().mode() & 0o777);
    assert_eq!(mode(&runs).ok(), Some(0o700));
    assert_eq!(mode(&root).ok(), Some(0o700));
    // the other user cannot list, enter or write the run's folders
    for args in [
        vec!["ls", root.to_str().expect("utf-8")],
        vec!["ls", runs.to_str().expect("utf-8")],
        vec!["touch", &format!("{}/x", root.display())],
    ] {
        let o = setpriv(&args).expect("setpriv");
        assert!(!o.status.success(), "{args:?} worked for another user");
    }
    // its shared memory is the owner's only, the node counter too: sealed once the launcher's
    // node has made it (the root folder exists a moment before that node)
    let open_to_others = || {
        std::fs::read_dir("/dev/shm")
            .expect("/dev/shm")
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&p))
            .filter(|e| mode(&e.path()).unwrap_or(0) & 0o077 != 0)
            .map(|e| e.path().display().to_string())
            .collect::<Vec<_>>()
    };
    let sealing = std::time::Instant::now();
    while !open_to_others().is_empty() && sealing.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(open_to_others().is_empty(), "{:?}", open_to_others());
    // and it runs rodloop itself, beside root's run, in a domain of its own
    let theirs = scratch("theirs");
    std::fs::create_dir_all(&theirs).expect("folder");
    std::fs::set_permissions(&theirs, std::fs::Permissions::from_mode(0o777)).expect("chmod");
    let o = setpriv(&[
        exe,
        "run",
        "--out",
        &format!("{}/out", theirs.display()),
        "--set",
        "sim.duration=0.1",
    ])
    .expect("setpriv");
    assert!(
        o.status.success(),
        "another user's run: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let (code, err) = finish(run);
    assert_eq!(code, Some(0), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&theirs);
}

#[test]
fn files_that_look_like_a_dead_runs_are_not_removed_unless_a_run_registered_them() {
    let dir = scratch("decoys");
    std::fs::create_dir_all(&dir).expect("folder");
    // named as rodloop's files once were: `rl`, letters, the PID of a process that is gone
    let dead = 4_000_000 + std::process::id() % 100_000;
    let decoys = [
        PathBuf::from(format!("/dev/shm/rlx{dead}_decoy.data")),
        PathBuf::from(format!("/tmp/iceoryx2/rlx{dead}_decoy.service")),
        rodloop_shared::domain::runs_dir()
            .expect("the runs folder")
            .join(format!("rlx{dead}_decoy")),
    ];
    for d in &decoys {
        std::fs::create_dir_all(d.parent().expect("a folder")).expect("folder");
        std::fs::write(d, b"not rodloop's").expect("decoy");
    }
    let (code, err) = finish(start(&dir.join("run"), SHORT));
    assert_eq!(code, Some(0), "{err}");
    for d in &decoys {
        assert!(d.exists(), "{} was removed", d.display());
        let _ = std::fs::remove_file(d);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn prefixes_are_checked_and_a_live_runs_prefix_is_refused() {
    let dir = scratch("prefix");
    for bad in ["a/b", "x y", "", "waytoolongforaniceoryx2prefix_"] {
        let o = rodloop(&["run", "--prefix", bad, "--out"])
            .arg(dir.join("bad"))
            .output()
            .expect("runs");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{bad}: {err}");
        assert!(
            err.contains("--prefix") && err.contains("accepted"),
            "{err}"
        );
        assert!(
            !dir.join("bad").exists(),
            "nothing is written for bad input"
        );
    }
    let p = prefix("l");
    let first = start(
        &dir.join("a"),
        &["--prefix", &p, "--set", "sim.duration=2.0"],
    );
    // listed while it lives
    let started = std::time::Instant::now();
    loop {
        let o = rodloop(&["runs"]).output().expect("runs");
        let text = String::from_utf8_lossy(&o.stdout).into_owned();
        if let Some(line) = text.lines().find(|l| l.contains(&p)) {
            let run: serde_json::Value = serde_json::from_str(line).expect("a JSON line");
            assert_eq!(run["mode"], "multi");
            assert!(
                run["out"].as_str().unwrap_or_default().ends_with("/a"),
                "{run}"
            );
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "never listed: {text}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let second = rodloop(&["run", "--prefix", &p, "--out"])
        .arg(dir.join("b"))
        .args(SHORT)
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(2), "{err}");
    assert!(err.contains("a live run") && err.contains("pid"), "{err}");
    assert!(
        !dir.join("b").exists(),
        "nothing is written for a prefix in use"
    );
    let (code, err) = finish(first);
    assert_eq!(code, Some(0), "{err}");
    let o = rodloop(&["runs"]).output().expect("runs");
    assert!(
        !String::from_utf8_lossy(&o.stdout).contains(&p),
        "listed after its end"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every command beyond `safety.max_force` is rejected and the arm gets zero input: the plant
/// then moves exactly as in a run without a controller, and the estimator — predicting with
/// what the arm got, not with what it was sent — gives exactly that run's estimates.
#[test]
fn a_command_beyond_the_actuators_limits_is_rejected_alike_by_driver_and_estimator() {
    let dir = scratch("limits");
    let common = [
        "--set",
        "sim.duration=0.2",
        "--set",
        "safety.safe_command=\"zero\"",
        "--set",
        "safety.max_rejections=1000000",
    ];
    let limited = [&common[..], &["--set", "safety.max_force=1e-9"]].concat();
    let (code, err) = finish(start(&dir.join("limited"), &limited));
    assert_eq!(code, Some(0), "{err}");
    let open = [&common[..], &["--set", "control.enabled=false"]].concat();
    let (code, err) = finish(start(&dir.join("open"), &open));
    assert_eq!(code, Some(0), "{err}");
    let (a, b) = (
        support::summary(&dir.join("limited")),
        support::summary(&dir.join("open")),
    );
    assert_eq!(
        a.multi().rejected.command,
        Some(1000),
        "every command rejected"
    );
    for topic in ["truth", "estimate"] {
        assert_eq!(
            a.digests.topic(topic).map(|d| &d.digest),
            b.digests.topic(topic).map(|d| &d.digest),
            "{topic}"
        );
    }
    // with the default limit of rejections, a run of them ends the run naming the limit
    let (code, err) = finish(start(
        &dir.join("stopped"),
        &[
            "--set",
            "sim.duration=0.2",
            "--set",
            "safety.max_moment=1e-9",
        ],
    ));
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("safety.max_moment") && err.contains("10 Command blocks in a row rejected"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A block that breaks the contract is its publisher's fault: a driver that stamps the wrong
/// tick on a Measurement (`rodloop role poison`, `tick@`) is the role the run names, whoever
/// received the block first — not the estimator that refused it, not the launcher.
#[test]
fn a_bad_block_is_blamed_on_the_role_that_sent_it() {
    let dir = scratch("blame");
    std::fs::create_dir_all(&dir).expect("folder");
    let driver = dir.join("poison.sh");
    std::fs::write(
        &driver,
        format!(
            "#!/bin/sh\nexec '{}' role poison \"$@\"\n",
            env!("CARGO_BIN_EXE_rodloop-e2e")
        ),
    )
    .expect("script");
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&driver, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    let out = dir.join("run");
    let mut c = rodloop(&["run", "--out", out.to_str().expect("utf-8")]);
    let set_driver = format!("services.driver={}", driver.display());
    let child = c
        .args(["--set", &set_driver])
        .args(SHORT)
        .env("RODLOOP_POISON", "tick@200")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("rodloop starts");
    let (code, err) = finish(child);
    assert_eq!(code, Some(1), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("bad block from the driver") || err.contains("the driver sent a bad"),
        "{err}"
    );
    let ended = support::summary(&out).ended;
    let ended = ended.failure().expect("failed");
    assert_eq!(ended.role, "driver", "{ended:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `rodloop blocks --set ...` prints any configuration's topics; the Python mirror computes
/// each grid's layout hash and each topic's ports on its own (`rodloop_blocks.Layout`,
/// `rodloop_transport.subscribers`), and they agree.
#[test]
fn the_contract_of_any_configuration_is_printed_and_python_computes_the_same() {
    let Some(py) = python() else { return };
    let sets = [
        "rod.length=0.8",
        "rod.nodes=31",
        "sensor.markers=7",
        "estimator.nodes=11",
        "estimator.rod.length=0.8",
        "estimator.enabled=true",
        "control.enabled=false",
    ];
    let mut c = rodloop(&["blocks"]);
    for s in sets {
        c.args(["--set", s]);
    }
    let o = c.output().expect("runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let script = r#"
import json, sys
sys.path.insert(0, sys.argv[1])
import rodloop_blocks as b, rodloop_transport as t
d = json.load(sys.stdin)
L = 0.8
want = {
    "rodloop/measurement": (b.Layout.markers([m * L / 7 for m in range(1, 8)]), "Measurement"),
    "rodloop/truth": (b.Layout.grid(31, L / 30), "Truth"),
    "rodloop/estimate": (b.Layout.grid(11, L / 10), "Estimate"),
    "rodloop/command": (b.Layout.grid(11, L / 10), "Command"),
}
bad = []
for topic in d["topics"]:
    layout, name = want[topic["service"]]
    if topic["layout_hash"] != f"{layout.hash:016x}":
        bad.append(f"{name}: hash {topic['layout_hash']} against {layout.hash:016x}")
    if topic["contract"] != layout.describe():
        bad.append(f"{name}: contract {topic['contract']!r} against {layout.describe()!r}")
    published = {"Measurement": True, "Truth": True, "Estimate": True, "Command": False}[name]
    subs = t.subscribers(name, True, False) if published else 0
    if topic["subscribers"] != subs or topic["listeners"] != (t.listeners(name, True, False) if published else 0):
        bad.append(f"{name}: ports {topic['subscribers']}/{topic['listeners']} against {subs}")
print("; ".join(bad) or "agree")
"#;
    let mut child = Command::new(&py)
        .args(["-c", script])
        .arg(python_dir().join("../../drivers/python"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("python starts");
    use std::io::Write;
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(&o.stdout)
        .expect("written");
    let said = child.wait_with_output().expect("python ends");
    let text = String::from_utf8_lossy(&said.stdout);
    assert_eq!(text.trim(), "agree", "{text}");
    // a bad key is bad input, as for `rodloop run`
    let o = rodloop(&["blocks", "--set", "rod.lenght=1"])
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(2));
}

/// A run in another PID namespace (a container) has a PID that means nothing here, and may be
/// a live process's or nobody's: a run started here beside it must not take it for a dead one.
/// Its run file's lock is held by the kernel across namespaces: the run is listed as live and
/// its files are left alone, and it completes.
#[test]
fn a_live_run_in_another_pid_namespace_is_not_taken_for_a_dead_one() {
    let ok = Command::new("unshare")
        .args(["--pid", "--fork", "--mount-proc", "true"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!("skipped: unshare cannot make a PID namespace here (needs root)");
        return;
    }
    let dir = scratch("pidns");
    let p = prefix("n");
    let out = dir.join("inside");
    let inside = Command::new("unshare")
        .args([
            "--pid",
            "--fork",
            "--mount-proc",
            env!("CARGO_BIN_EXE_rodloop-e2e"),
        ])
        .args(["run", "--prefix", &p, "--set", "sim.duration=1.0", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("unshare starts");
    let started = std::time::Instant::now();
    let listed = loop {
        if let Some(r) = rodloop_shared::domain::live_runs()
            .expect("the runs folder")
            .into_iter()
            .find(|r| r.prefix == p)
        {
            break r;
        }
        assert!(started.elapsed() < Duration::from_secs(30), "never listed");
        std::thread::sleep(Duration::from_millis(5));
    };
    // its PID is the namespace's own (1 is its unshare's child)
    assert!(listed.pid < 100, "{listed:?}");
    let beside = dir.join("beside");
    let (code, err) = finish(start(&beside, SHORT));
    assert_eq!(code, Some(0), "{err}");
    let removed = support::summary(&beside).multi().stale_runs_removed.clone();
    assert!(
        !removed.contains(&p),
        "the live run was cleaned: {removed:?}"
    );
    let (code, err) = finish(inside);
    assert_eq!(code, Some(0), "the run inside: {err}");
    let _ = std::fs::remove_dir_all(&dir);
}
