//! A run split across two hosts (docs/two-hosts.md), on this machine: two launchers, each with
//! its own iceoryx2 domain (no shared memory between them), meeting only over Zenoh TCP on
//! 127.0.0.1 — the arm's side running the driver, the workstation's the estimator and the
//! controller. What a user relies on:
//! - a lockstep split run computes the one-process run's blocks, bit for bit (its digests), on
//!   both sides, for a plant and an estimator on different grids, a sensor with late frames and
//!   a command delay; the workstation's record replays to the same estimates and commands;
//! - a host that goes away ends the other side at once with one line naming it, the driver
//!   applying the safe command;
//! - a client nobody here wrote (the PyPI `eclipse-zenoh`) reads the link's blocks off the
//!   network: each equal, byte for byte, to the block `run.mcap` recorded of that tick.
#[path = "support/python.rs"]
mod python;
#[path = "support/summary.rs"]
mod support;

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The runs here use both cores: one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-split-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

/// A TCP port nobody listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// The keys of the arm's side (the driver, listening on `port`) or the workstation's (the
/// estimator and the controller, connecting), after the run's own.
fn side(arm: bool, port: u16, run: &[&str]) -> Vec<String> {
    let mut sets: Vec<String> = run.iter().map(|s| s.to_string()).collect();
    sets.push(format!("link.run=t{port}"));
    match arm {
        true => sets.extend([
            r#"services.here=["driver"]"#.to_string(),
            format!(r#"link.listen=["tcp/127.0.0.1:{port}"]"#),
            "link.host=arm".to_string(),
        ]),
        false => sets.extend([
            r#"services.here=["estimator", "controller"]"#.to_string(),
            format!(r#"link.connect=["tcp/127.0.0.1:{port}"]"#),
            "link.host=ws".to_string(),
        ]),
    }
    sets
}

fn launch(out: &Path, sets: &[String], extra: &[&str]) -> Child {
    let mut c = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"));
    c.arg("run").args(extra);
    for s in sets {
        c.args(["--set", s]);
    }
    c.args(["--out", out.to_str().expect("utf-8")])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("rodloop starts")
}

/// Waits for a launcher to end, at most `limit`; its exit code, stdout and stderr.
fn finish(mut child: Child, limit: Duration) -> (Option<i32>, String, String) {
    let began = Instant::now();
    while child.try_wait().expect("wait").is_none() {
        if began.elapsed() > limit {
            let _ = child.kill();
            panic!("a launcher did not end within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let output = child.wait_with_output().expect("output");
    (
        output.status.code(),
        String::from_utf8_lossy(&output.stdout).into_owned(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

/// Every recorded block of `topic`, by tick.
fn recorded(path: &Path, topic: &str) -> BTreeMap<u64, Vec<u8>> {
    let bytes = std::fs::read(path).expect("run.mcap");
    let mut blocks = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).expect("an MCAP record") {
        let m = m.expect("a message");
        if m.channel.topic == format!("/rodloop/{topic}") {
            let tick = u64::from_le_bytes(m.data[..8].try_into().expect("a header"));
            blocks.insert(tick, m.data.into_owned());
        }
    }
    blocks
}

/// A split lockstep run of `run`'s keys and the one-process run of the same: every digest of
/// both sides equals the one-process run's.
fn split_equals_single(name: &str, run: &[&str]) {
    let _one = serial();
    let dir = scratch(name);
    let port = free_port();
    let arm = launch(&dir.join("arm"), &side(true, port, run), &[]);
    let ws = launch(&dir.join("ws"), &side(false, port, run), &[]);
    let (arm_code, arm_out, arm_err) = finish(arm, Duration::from_secs(240));
    let (ws_code, ws_out, ws_err) = finish(ws, Duration::from_secs(240));
    assert_eq!(arm_code, Some(0), "the arm's side: {arm_out}{arm_err}");
    assert_eq!(ws_code, Some(0), "the workstation's side: {ws_out}{ws_err}");
    assert!(
        arm_out.contains("linked to the host `ws` (estimator, controller)"),
        "{arm_out}"
    );
    assert!(
        ws_out.contains("linked to the host `arm` (driver)"),
        "{ws_out}"
    );
    let sets: Vec<String> = run.iter().map(|s| s.to_string()).collect();
    let single = launch(&dir.join("single"), &sets, &["--mode", "single"]);
    let (code, out, err) = finish(single, Duration::from_secs(240));
    assert_eq!(code, Some(0), "{out}{err}");
    let one = support::summary(&dir.join("single"));
    for host in ["arm", "ws"] {
        let s = support::summary(&dir.join(host));
        assert_eq!(s.ticks, one.ticks, "{host}");
        assert_eq!(s.digest, one.digest, "the {host} side's run digest");
        assert_eq!(
            serde_json::to_value(&s.digests).expect("digests"),
            serde_json::to_value(&one.digests).expect("digests"),
            "the {host} side's digests of each topic"
        );
        // the link lost nothing either way
        let link: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(host).join("link_timing.json"))
                .expect("link_timing.json"),
        )
        .expect("JSON");
        for t in link["topics"].as_array().expect("topics") {
            assert_eq!(t["lost"], 0, "{host}: {t}");
            assert!(t["blocks"].as_u64().expect("blocks") > 0, "{host}: {t}");
        }
    }
    // the workstation's record replays as any other: its measurements played back give the
    // split run's estimates and commands
    let mut replay: Vec<String> = run.iter().map(|s| s.to_string()).collect();
    replay.extend([
        "services.driver=replay".to_string(),
        format!(
            "services.record={}",
            dir.join("ws").join("run.mcap").display()
        ),
        "services.truth=false".to_string(),
    ]);
    let played = launch(&dir.join("replay"), &replay, &[]);
    let (code, out, err) = finish(played, Duration::from_secs(240));
    assert_eq!(code, Some(0), "{out}{err}");
    let (r, ws) = (
        support::summary(&dir.join("replay")),
        support::summary(&dir.join("ws")),
    );
    let digests =
        |s: &rodloop_report::summary::Summary| serde_json::to_value(&s.digests).expect("digests");
    for topic in ["measurement", "estimate", "command"] {
        assert_eq!(
            digests(&r)[topic],
            digests(&ws)[topic],
            "the replay's {topic}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_lockstep_run_split_across_two_hosts_gives_the_one_process_runs_digests() {
    split_equals_single("paper", &["sim.duration=0.3"]);
}

#[test]
fn a_split_run_on_two_grids_late_frames_and_a_delay_gives_the_one_process_digests() {
    split_equals_single(
        "grids",
        &[
            "sim.duration=0.3",
            "rod.nodes=41",
            "estimator.nodes=21",
            "sensor.rate_hz=500",
            "sensor.latency_ms=2",
            "link.delay_ticks=2",
        ],
    );
}

/// Reads a launcher's stdout until it says it is linked (the other host is there).
fn await_linked(child: &mut Child) -> std::process::ChildStdout {
    let stdout = child.stdout.take().expect("stdout");
    let mut lines = std::io::BufReader::new(stdout);
    let began = Instant::now();
    let mut line = String::new();
    while began.elapsed() < Duration::from_secs(60) {
        line.clear();
        if lines.read_line(&mut line).expect("stdout") == 0 {
            panic!("the launcher ended before it was linked");
        }
        if line.contains("linked to the host") {
            return lines.into_inner();
        }
    }
    panic!("no link within 60 s");
}

/// The workstation's side is killed while the run goes; the arm's side ends with a line that
/// names the workstation, and its driver applies the safe command. `whole_host`: every process
/// of that side dies at once (a host that loses power: no word from it), else its launcher only
/// (its roles and link see it go and say so).
fn the_arm_outlives_the_workstation(name: &str, whole_host: bool) {
    let _one = serial();
    let dir = scratch(name);
    let port = free_port();
    let run = ["sim.duration=60", "safety.peer_deadline_ms=500"];
    let mut arm = launch(&dir.join("arm"), &side(true, port, &run), &[]);
    let mut ws = launch(&dir.join("ws"), &side(false, port, &run), &[]);
    let _arm_out = await_linked(&mut arm);
    let _ws_out = await_linked(&mut ws);
    std::thread::sleep(Duration::from_millis(800));
    let ws_pid = ws.id();
    let roles: Vec<u32> = children_of(ws_pid);
    // SAFETY: kill() only sends signals to processes this test started.
    unsafe { libc::kill(ws_pid as libc::pid_t, libc::SIGKILL) };
    if whole_host {
        for pid in &roles {
            // SAFETY: as above.
            unsafe { libc::kill(*pid as libc::pid_t, libc::SIGKILL) };
        }
    }
    let killed = Instant::now();
    let _ = ws.wait();
    let (code, _, err) = finish(arm, Duration::from_secs(60));
    let took = killed.elapsed();
    assert_eq!(code, Some(1), "{err}");
    let line = err.lines().last().unwrap_or_default();
    assert!(
        line.contains("the host `ws` (estimator, controller)"),
        "{line}"
    );
    match whole_host {
        true => assert!(line.contains("went away"), "{line}"),
        false => assert!(
            line.contains("ended its side of the run: its launcher is gone"),
            "{line}"
        ),
    }
    assert!(
        line.contains("the driver applied the safe command"),
        "{line}"
    );
    let s = support::summary(&dir.join("arm"));
    let ended = s.ended.failure().expect("a failed run");
    assert_eq!(ended.role, "link", "{ended:?}");
    let safe = ended.safe_command.as_ref().expect("the safe command");
    assert_eq!(safe.command, "zero");
    // not a test of speed: the end comes with the lease and the deadline, not at the run's end
    assert!(
        took < Duration::from_secs(30),
        "the arm's side took {took:?}"
    );
    for pid in roles {
        // SAFETY: signal 0 only asks whether the process exists.
        let alive = unsafe { libc::kill(pid as libc::pid_t, 0) } == 0;
        if alive {
            // SAFETY: as above.
            unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The processes whose parent is `pid`.
fn children_of(pid: u32) -> Vec<u32> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(child) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else {
            continue;
        };
        let parent = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse::<u32>().ok());
        if parent == Some(pid) {
            found.push(child);
        }
    }
    found
}

#[test]
fn a_killed_workstation_launcher_ends_the_arms_side_naming_it() {
    the_arm_outlives_the_workstation("launcher", false);
}

#[test]
fn a_workstation_that_dies_whole_ends_the_arms_side_naming_it() {
    the_arm_outlives_the_workstation("host", true);
}

#[test]
fn the_pypi_zenoh_client_reads_the_blocks_the_record_holds() {
    let Some(py) = python::python() else { return };
    let _one = serial();
    let dir = scratch("client");
    let port = free_port();
    let run = ["sim.duration=1.0"];
    let got = dir.join("client.jsonl");
    let key = format!("rodloop/t{port}/measurement");
    let mut client = Command::new(py)
        .arg(python::python_dir().join("link_client.py"))
        .args([&format!("tcp/127.0.0.1:{port}"), &key])
        .arg(&got)
        .arg("120")
        .stdout(Stdio::piped())
        .spawn()
        .expect("python starts");
    let mut ready = String::new();
    std::io::BufReader::new(client.stdout.take().expect("stdout"))
        .read_line(&mut ready)
        .expect("the client's first line");
    assert_eq!(ready.trim(), "ready");
    let arm = launch(&dir.join("arm"), &side(true, port, &run), &[]);
    let ws = launch(&dir.join("ws"), &side(false, port, &run), &[]);
    let (code, out, err) = finish(arm, Duration::from_secs(240));
    assert_eq!(code, Some(0), "{out}{err}");
    let (code, out, err) = finish(ws, Duration::from_secs(240));
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(client.wait().expect("the client ends").success());
    let record = recorded(&dir.join("ws").join("run.mcap"), "measurement");
    let contract: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("arm").join("link_timing.json"))
            .expect("link_timing.json"),
    )
    .expect("JSON");
    let contract =
        u64::from_str_radix(contract["contract"].as_str().expect("contract"), 16).expect("hex");
    let lines = std::fs::read_to_string(&got).expect("the client's samples");
    let mut matched = 0;
    let mut last_seq = 0;
    for line in lines.lines() {
        let s: serde_json::Value = serde_json::from_str(line).expect("JSON");
        assert_eq!(s["key"], key.as_str());
        let payload = hex(s["payload"].as_str().expect("payload"));
        let attachment = hex(s["attachment"].as_str().expect("an attachment"));
        assert_eq!(attachment.len(), 16);
        let seq = u64::from_le_bytes(attachment[..8].try_into().expect("8 bytes"));
        assert_eq!(
            u64::from_le_bytes(attachment[8..].try_into().expect("8 bytes")),
            contract
        );
        assert!(
            seq > last_seq,
            "sequence numbers rise: {seq} after {last_seq}"
        );
        last_seq = seq;
        let tick = u64::from_le_bytes(payload[..8].try_into().expect("a header"));
        assert_eq!(
            record.get(&tick),
            Some(&payload),
            "the Measurement of tick {tick} the client read is the one recorded"
        );
        matched += 1;
    }
    assert!(
        matched >= 100,
        "the client read {matched} Measurements of {}",
        record.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
        .collect()
}

/// Two hosts that do not describe one run never start it: each side ends with one line that
/// says what differs, and no block is sent.
#[test]
fn hosts_that_disagree_on_the_run_do_not_start_it() {
    let _one = serial();
    let dir = scratch("disagree");
    // another grid on the workstation: another contract
    let port = free_port();
    let arm = launch(&dir.join("arm"), &side(true, port, &["rod.nodes=21"]), &[]);
    let ws = launch(&dir.join("ws"), &side(false, port, &["rod.nodes=41"]), &[]);
    for (host, child) in [("arm", arm), ("ws", ws)] {
        let (code, out, err) = finish(child, Duration::from_secs(120));
        assert_eq!(code, Some(1), "{host}: {out}{err}");
        assert!(err.contains("runs another configuration"), "{host}: {err}");
        assert!(!out.contains("linked"), "{host}: {out}");
    }
    // both hosts run the driver
    let port = free_port();
    let mut first = side(true, port, &[]);
    let mut second = side(false, port, &[]);
    first.retain(|s| !s.starts_with("services.here"));
    second.retain(|s| !s.starts_with("services.here"));
    first.push(r#"services.here=["driver", "controller"]"#.into());
    second.push(r#"services.here=["driver", "estimator"]"#.into());
    let a = launch(&dir.join("a"), &first, &[]);
    let b = launch(&dir.join("b"), &second, &[]);
    for (host, child) in [("a", a), ("b", b)] {
        let (code, out, err) = finish(child, Duration::from_secs(120));
        assert_eq!(code, Some(1), "{host}: {out}{err}");
        assert!(err.contains("must split the run's roles"), "{host}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A command delay of two ticks costs the tracking next to nothing: the controller computes
/// each command for the arm it will meet (a Smith predictor on the estimator's model), and the
/// delayed loop ends where the undelayed one does. (Carried over the delay by its rates alone,
/// p + d·dt·v, the estimate's angular velocity error grew without bound: 7 rad/s after 2 s,
/// where the undelayed run's is 0.01.)
#[test]
fn a_command_delay_costs_the_tracking_next_to_nothing() {
    let _one = serial();
    let dir = scratch("delay");
    let mut finals = Vec::new();
    for d in [0, 2] {
        let out = dir.join(format!("d{d}"));
        let sets = vec![
            "sim.duration=2".to_string(),
            format!("link.delay_ticks={d}"),
        ];
        let run = launch(&out, &sets, &["--mode", "single"]);
        let (code, o, e) = finish(run, Duration::from_secs(240));
        assert_eq!(code, Some(0), "delay {d}: {o}{e}");
        finals.push(support::summary(&out).final_tracking_error);
    }
    let (plain, delayed) = (&finals[0], &finals[1]);
    assert!(
        delayed.p <= 1.05 * plain.p,
        "p: {} against {}",
        delayed.p,
        plain.p
    );
    assert!(
        delayed.r <= 1.05 * plain.r,
        "R: {} against {}",
        delayed.r,
        plain.r
    );
    assert!(
        delayed.w <= 2.0 * plain.w,
        "ω: {} against {}",
        delayed.w,
        plain.w
    );
    let _ = std::fs::remove_dir_all(&dir);
}
