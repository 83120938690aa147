//! `rodloop role ros` against ROS 2 clients nobody here wrote (`tests/python/ros2_client.py`,
//! loopback only): a live run's estimate reaches zenoh-ros2-sdk's `ROS2Subscriber` as
//! PoseArrays whose poses are the recorded Estimate blocks of their ticks (read from run.mcap
//! with the PyPI mcap reader); the raw samples on the exact data key decode with zenoh-ros-type
//! (pycdr2) and carry rmw_zenoh's header and 33-byte attachment; the SDK's CLI lists the topics
//! with their types; the tokens are gone after the run; a setpoint from the SDK's
//! `ROS2Publisher` is counted in `ros_timing.json`, and a bad one refused. A ros role that
//! fails leaves the run complete, with the default run's blocks.
#[path = "support/python.rs"]
mod python;
#[path = "support/summary.rs"]
mod support;

use python::{python, python_dir};
use rodloop_report::summary::Ended;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-ros2-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

/// A port nothing listens on now (the kernel's pick, released).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn rodloop(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"));
    c.args(args);
    c
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

const DT: f64 = 2e-4;

#[test]
fn a_ros_2_client_sees_the_estimate_the_record_holds_and_the_graph_is_clean_after() {
    let Some(py) = python() else { return };
    let dir = scratch("live");
    let out = dir.join("run");
    let port = free_port();
    let live = dir.join("live.json");
    // the client first: its Zenoh peers reach for the role's endpoint until it listens
    let client = Command::new(&py)
        .arg(python_dir().join("ros2_client.py"))
        .args([
            "live",
            &port.to_string(),
            "90",
            live.to_str().expect("utf-8"),
        ])
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("python starts");
    let listen = format!("ros.listen=[\"tcp/127.0.0.1:{port}\"]");
    let run = rodloop(&[
        "run",
        "--out",
        out.to_str().expect("utf-8"),
        "--set",
        "ros.enabled=true",
        "--set",
        &listen,
        "--set",
        "output.record_every=1",
        "--set",
        "sim.duration=6",
    ])
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .output()
    .expect("rodloop runs");
    let said = String::from_utf8_lossy(&run.stdout).into_owned();
    assert!(
        run.status.success(),
        "the run failed: {}{said}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(!said.contains("role failed"), "the ros role failed: {said}");
    let status = client.wait_with_output().expect("the client ends").status;
    assert!(status.success(), "the client failed");
    let seen = json(&live);

    // the PoseArrays the SDK received are the recorded estimates of their ticks
    let matched = Command::new(&py)
        .arg(python_dir().join("ros2_client.py"))
        .args([
            "match",
            live.to_str().expect("utf-8"),
            out.join("run.mcap").to_str().expect("utf-8"),
            &DT.to_string(),
        ])
        .output()
        .expect("python runs");
    assert!(
        matched.status.success(),
        "match: {}",
        String::from_utf8_lossy(&matched.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&matched.stdout).expect("match's JSON");
    eprintln!("match: {m}");
    assert!(
        m["matched"].as_u64().unwrap_or(0) >= 5,
        "too few PoseArrays matched to the record: {m}"
    );
    assert_eq!(m["unmatched"].as_array().map(Vec::len), Some(0), "{m}");
    assert_eq!(m["frame_id"], "base");
    assert_eq!(m["stamp_err_ns"], 0, "a stamp is its tick's time: {m}");
    // positions are the block's, bit for bit through CDR; orientations as rotation matrices
    assert_eq!(m["max_dp"].as_f64(), Some(0.0), "{m}");
    assert!(m["max_dR"].as_f64().unwrap_or(1.0) < 1e-12, "{m}");
    assert!(m["max_qnorm_err"].as_f64().unwrap_or(1.0) < 1e-12, "{m}");

    // the tip is the estimate's last node; the errors carry their labels, their tick's time
    // and the tip's estimation error recomputed from the record's Truth and Estimate
    let tip = &m["tip"];
    assert!(tip["n"].as_u64().unwrap_or(0) >= 5, "{tip}");
    assert_eq!(tip["max_dp"].as_f64(), Some(0.0), "{tip}");
    // the tip's pose with covariance: the same position, and the position block of its 6 × 6
    // covariance the recorded Estimate's p_cov of the last node, bit for bit (both halves of
    // the symmetric block), every variance (rotations too) positive
    let pose = &m["tip_pose"];
    let n = pose["n"].as_u64().unwrap_or(0);
    assert!(n >= 5, "{pose}");
    assert_eq!(pose["max_dp"].as_f64(), Some(0.0), "{pose}");
    assert_eq!(pose["max_dcov"].as_f64(), Some(0.0), "{pose}");
    assert_eq!(pose["n_positive"].as_u64(), Some(n), "{pose}");
    let errors = &m["errors"];
    let n = errors["n"].as_u64().unwrap_or(0);
    assert!(n >= 5, "{errors}");
    assert_eq!(errors["finite"].as_u64(), Some(n), "{errors}");
    assert_eq!(
        errors["labels"],
        serde_json::json!(["t,e_p,e_R,eps_tip:4:4"])
    );
    assert!(
        errors["max_eps_tip_err"].as_f64().unwrap_or(1.0) < 1e-15,
        "{errors}"
    );

    // the raw samples on the exact key: rmw_zenoh's header and attachment, pycdr2 decodes
    let raw = &m["raw"];
    let n = raw["n"].as_u64().unwrap_or(0);
    assert!(n >= 5, "too few raw samples: {raw}");
    assert_eq!(raw["headers_ok"].as_u64(), Some(n), "{raw}");
    assert_eq!(raw["attachments_ok"].as_u64(), Some(n), "{raw}");
    assert_eq!(raw["pycdr2"].as_u64(), Some(n), "{raw}");
    assert_eq!(raw["max_dp"].as_f64(), Some(0.0), "{raw}");
    let seqs: Vec<i64> = raw["seqs"]
        .as_array()
        .expect("seqs")
        .iter()
        .filter_map(|s| s.as_i64())
        .collect();
    assert!(
        seqs.windows(2).all(|w| w[1] > w[0]) && seqs[0] >= 1,
        "sequence numbers increase from 1: {seqs:?}"
    );
    // the source timestamp is the system time of the send (within the test's minutes)
    let now_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("after 1970")
        .as_nanos() as i64;
    for t in raw["source_ns"].as_array().expect("source_ns") {
        let t = t.as_i64().unwrap_or(0);
        assert!((now_ns - t).abs() < 600_000_000_000, "source timestamp {t}");
    }

    // the graph: the node, a publisher per topic, the setpoint's subscription
    let tokens: Vec<&str> = seen["tokens"]
        .as_array()
        .expect("tokens")
        .iter()
        .filter_map(|t| t.as_str())
        .collect();
    let zid = seen["zid"].as_str().expect("the role's zid");
    for want in [
        format!("@ros2_lv/0/{zid}/0/0/NN/%/%rodloop/rodloop"),
        format!("@ros2_lv/0/{zid}/0/1/MP/%/%rodloop/rodloop/%rodloop%estimate/geometry_msgs::msg::dds_::PoseArray_/RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0/2::,1:,:,:,,"),
    ] {
        assert!(tokens.contains(&want.as_str()), "no token {want} in {tokens:?}");
    }
    for (topic, kind) in [
        ("%rodloop%estimate", "MP"),
        ("%rodloop%truth", "MP"),
        ("%rodloop%desired", "MP"),
        ("%rodloop%tip", "MP"),
        ("%rodloop%errors", "MP"),
        ("%rodloop%tip_pose", "MP"),
        ("%rodloop%setpoint", "MS"),
    ] {
        assert!(
            tokens.iter().any(|t| t.contains(zid)
                && t.contains(&format!("/{kind}/"))
                && t.contains(&format!("/{topic}/"))),
            "no {kind} token for {topic} in {tokens:?}"
        );
    }
    // the SDK's CLI lists them with their types
    let cli = seen["cli"]["stdout"].as_str().unwrap_or("");
    for line in [
        "/rodloop/estimate [geometry_msgs/msg/PoseArray]",
        "/rodloop/truth [geometry_msgs/msg/PoseArray]",
        "/rodloop/desired [geometry_msgs/msg/PoseArray]",
        "/rodloop/tip [geometry_msgs/msg/PointStamped]",
        "/rodloop/errors [std_msgs/msg/Float64MultiArray]",
        "/rodloop/tip_pose [geometry_msgs/msg/PoseWithCovarianceStamped]",
        "/rodloop/setpoint [std_msgs/msg/Float64MultiArray]",
    ] {
        assert!(
            cli.lines().any(|l| l.trim() == line),
            "`zenoh-ros2 topic list -t` lacks `{line}`: {}",
            seen["cli"]
        );
    }
    // after the run every token of the role was deleted
    let deleted: Vec<&str> = seen["deleted"]
        .as_array()
        .expect("deleted")
        .iter()
        .filter_map(|t| t.as_str())
        .collect();
    let mine: Vec<&str> = seen["seen_tokens"]
        .as_array()
        .expect("seen_tokens")
        .iter()
        .filter_map(|t| t.as_str())
        .filter(|t| t.split('/').nth(2) == Some(zid))
        .collect();
    assert_eq!(mine.len(), 8, "{mine:?}");
    for t in &mine {
        assert!(deleted.contains(t), "the token {t} stayed after the run");
    }
    assert_eq!(seen["cache"], serde_json::json!([]), "the SDK downloaded");

    // the setpoints: one taken, one refused (a period of 0); the one taken drives the arm
    let report = json(&out.join("ros_timing.json"));
    let sp = &report["setpoint"];
    assert_eq!(sp["received"], 2, "{report}");
    assert_eq!(sp["accepted"], 1, "{report}");
    assert_eq!(sp["rejected"], 1, "{report}");
    assert_eq!(sp["last"], serde_json::json!([0.1, 0.5, 2.0]), "{report}");
    assert!(
        sp["last_refusal"]
            .as_str()
            .is_some_and(|r| r.contains("period = 0")),
        "{report}"
    );
    assert_eq!(sp["drives_the_arm"], true);
    setpoint_drives_the_arm_and_replays(&py, &dir, &out);
    // every topic published at 100 Hz of simulated time: one block of every 50 ticks
    assert_eq!(report["every_ticks"], 50);
    for t in report["topics"].as_array().expect("topics") {
        let published = t["published"].as_u64().unwrap_or(0);
        assert!(published >= 2, "{t}");
        let (first, last) = (
            t["first_tick"].as_u64().unwrap_or(0),
            t["last_tick"].as_u64().unwrap_or(0),
        );
        assert!(
            published <= (last - first) / 50 + 1,
            "more than one block of a 50-tick window: {t}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The setpoint the client sent is in `out`'s record, stamped 512 ticks ahead (read with the
/// PyPI mcap reader); the commands of the same run without it are the same bits until the tick
/// before its own — whose command ramps to the motion at its tick — and differ from there; a
/// replay of the record asks the same setpoint at the same tick and gives the same commands.
fn setpoint_drives_the_arm_and_replays(py: &Path, dir: &Path, out: &Path) {
    let (without, replay) = (dir.join("without"), dir.join("replay"));
    let record = out.join("run.mcap");
    let record_set = format!("services.record={}", record.display());
    for (folder, extra) in [
        (&without, vec![]),
        (&replay, vec!["services.driver=replay", record_set.as_str()]),
    ] {
        let mut args = vec![
            "run",
            "--out",
            folder.to_str().expect("utf-8"),
            "--set",
            "output.record_every=1",
            "--set",
            "sim.duration=6",
        ];
        for e in &extra {
            args.extend(["--set", e]);
        }
        let run = rodloop(&args).output().expect("rodloop runs");
        assert!(
            run.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
    }
    let compared = Command::new(py)
        .arg(python_dir().join("ros2_client.py"))
        .args([
            "setpoints",
            record.to_str().expect("utf-8"),
            without.join("run.mcap").to_str().expect("utf-8"),
            replay.join("run.mcap").to_str().expect("utf-8"),
        ])
        .output()
        .expect("python runs");
    assert!(
        compared.status.success(),
        "setpoints: {}",
        String::from_utf8_lossy(&compared.stderr)
    );
    let c: serde_json::Value = serde_json::from_slice(&compared.stdout).expect("JSON");
    eprintln!("setpoints: {c}");
    let taken = c["setpoints"].as_array().expect("setpoints");
    assert_eq!(taken.len(), 1, "{c}");
    let s = &taken[0];
    let tick = s["tick"].as_u64().expect("tick");
    assert_eq!(tick, s["stamped"].as_u64().expect("stamped") + 512, "{c}");
    assert_eq!(
        [&s["offset"], &s["amplitude"], &s["period"]].map(|v| v.as_f64()),
        [Some(0.1), Some(0.5), Some(2.0)]
    );
    assert_eq!(c["first_differing_command"].as_u64(), Some(tick - 1), "{c}");
    assert_eq!(c["replay_equal"], true, "{c}");
    assert_eq!(c["replay_setpoints"], c["setpoints"], "{c}");
}

/// A ros role that cannot start (its port is taken) fails alone: the run completes, with the
/// blocks of the same run without it, and says the role failed.
#[test]
fn a_ros_role_that_fails_leaves_the_run_and_its_blocks_alone() {
    let dir = scratch("fails");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("a port");
    let port = taken.local_addr().expect("address").port();
    let run = |name: &str, extra: &[&str]| {
        let out = dir.join(name);
        let mut args = vec![
            "run",
            "--out",
            out.to_str().expect("utf-8"),
            "--set",
            "sim.duration=0.2",
        ];
        args.extend_from_slice(extra);
        let o = rodloop(&args).output().expect("rodloop runs");
        (out, o)
    };
    let listen = format!("ros.listen=[\"tcp/127.0.0.1:{port}\"]");
    let (with_ros, o) = run("with", &["--set", "ros.enabled=true", "--set", &listen]);
    let said = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "the run failed with its ros role: {}{said}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        said.contains("rodloop: the ros role failed (the run does not depend on it): ros: error: cannot open the ros role's Zenoh peer"),
        "the launcher does not say the role failed: {said}"
    );
    let (without, o) = run("without", &[]);
    assert!(o.status.success());
    let (a, b) = (support::summary(&with_ros), support::summary(&without));
    assert!(matches!(a.ended, Ended::Completed), "{:?}", a.ended);
    assert_eq!(a.digest, b.digest, "the ros role changed the run's blocks");
    drop(taken);
    std::thread::sleep(Duration::from_millis(1));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The pid of the process whose command line holds `words` in a row (NUL-separated).
fn find_process(words: &[&str]) -> Option<u32> {
    let needle: Vec<u8> = words.iter().flat_map(|w| w.bytes().chain([0])).collect();
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let cmdline = std::fs::read(e.path().join("cmdline")).ok()?;
        cmdline
            .windows(needle.len())
            .any(|w| w == needle.as_slice())
            .then_some(pid)
    })
}

/// A ros role that hangs (SIGSTOP) holds nobody up: the run completes with the blocks of the
/// same run without it, and the launcher kills the role at the end and says so.
#[test]
fn a_ros_role_that_hangs_holds_the_run_up_nowhere() {
    ros_role_signalled("hangs", libc::SIGSTOP);
}

/// A ros role killed while the run goes (SIGKILL: its iceoryx2 node is left behind, dead) stops
/// nothing: the roles pass over an observer's dead node, and the run completes with its blocks.
#[test]
fn a_ros_role_killed_mid_run_stops_nothing() {
    ros_role_signalled("killed", libc::SIGKILL);
}

fn ros_role_signalled(name: &str, signal: i32) {
    let dir = scratch(name);
    let (with_ros, without) = (dir.join("with"), dir.join("without"));
    let listen = format!("ros.listen=[\"tcp/127.0.0.1:{}\"]", free_port());
    let run = rodloop(&[
        "run",
        "--out",
        with_ros.to_str().expect("utf-8"),
        "--set",
        "sim.duration=4",
        "--set",
        "ros.enabled=true",
        "--set",
        &listen,
    ])
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .expect("rodloop starts");
    let config = with_ros.join("config.toml");
    let began = std::time::Instant::now();
    let pid = loop {
        if let Some(pid) =
            find_process(&["role", "ros", "--config", config.to_str().expect("utf-8")])
        {
            break pid;
        }
        assert!(
            began.elapsed() < Duration::from_secs(30),
            "no ros role came"
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    // the role has its node and its Zenoh peer while the run goes
    std::thread::sleep(Duration::from_millis(400));
    // SAFETY: kill() signals the ros role this test's run started.
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, signal) }, 0);
    let o = run.wait_with_output().expect("the launcher ends");
    let said = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "the run failed with its ros role stopped: {}{said}",
        String::from_utf8_lossy(&o.stderr)
    );
    let named = match signal {
        libc::SIGSTOP => "rodloop: the ros role failed (the run does not depend on it): the ros process did not end within 5 s of the run's end and was killed",
        _ => "rodloop: the ros role failed (the run does not depend on it)",
    };
    assert!(said.contains(named), "{said}");
    let o = rodloop(&[
        "run",
        "--out",
        without.to_str().expect("utf-8"),
        "--set",
        "sim.duration=4",
    ])
    .output()
    .expect("rodloop runs");
    assert!(o.status.success());
    let (a, b) = (support::summary(&with_ros), support::summary(&without));
    assert!(matches!(a.ended, Ended::Completed), "{:?}", a.ended);
    assert_eq!(
        a.digest, b.digest,
        "the stopped ros role changed the run's blocks"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `ros.distro = "humble"`: every key and token of the role carries Humble's
/// `TypeHashNotSupported` (rmw_zenoh 0.1.9, `rmw_publisher_data.cpp`) and no RIHS01 hash; the
/// namespace and node name are the configured ones.
#[test]
fn a_humble_role_writes_no_type_hashes() {
    let dir = scratch("humble");
    let out = dir.join("run");
    let listen = format!("ros.listen=[\"tcp/127.0.0.1:{}\"]", free_port());
    let o = rodloop(&[
        "run",
        "--out",
        out.to_str().expect("utf-8"),
        "--set",
        "sim.duration=0.2",
        "--set",
        "ros.enabled=true",
        "--set",
        &listen,
        "--set",
        "ros.distro=\"humble\"",
        "--set",
        "ros.namespace=\"/lab/arm1\"",
        "--set",
        "ros.node=\"bridge\"",
        "--set",
        "ros.domain_id=7",
    ])
    .output()
    .expect("rodloop runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = json(&out.join("ros_timing.json"));
    assert_eq!(report["distro"], "humble");
    let tokens: Vec<&str> = report["tokens"]
        .as_array()
        .expect("tokens")
        .iter()
        .filter_map(|t| t.as_str())
        .collect();
    assert_eq!(tokens.len(), 8, "{tokens:?}");
    assert!(
        tokens[0].starts_with("@ros2_lv/7/") && tokens[0].ends_with("/0/0/NN/%/%lab%arm1/bridge")
    );
    for t in &tokens[1..] {
        assert!(
            t.contains("/TypeHashNotSupported/") && !t.contains("RIHS01"),
            "{t}"
        );
        assert!(t.contains("/%/%lab%arm1/bridge/%lab%arm1%"), "{t}");
    }
    assert!(report["topics"]
        .as_array()
        .expect("topics")
        .iter()
        .all(|t| t["topic"]
            .as_str()
            .is_some_and(|n| n.starts_with("/lab/arm1/"))));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `[ros]`'s bad values are one line naming the key and what is accepted, exit code 2.
#[test]
fn bad_ros_settings_are_refused_naming_the_key() {
    let dir = scratch("bad");
    for (set, key) in [
        ("ros.distro=\"iron\"", "ros.distro"),
        ("ros.rate_hz=0", "ros.rate_hz"),
        ("ros.domain_id=233", "ros.domain_id"),
        ("ros.listen=[\"udp/1.2.3.4:5\"]", "ros.listen"),
        ("ros.namespace=\"rodloop\"", "ros.namespace"),
        ("ros.node=\"9lives\"", "ros.node"),
        ("ros.enabled=true", "ros.listen"),
    ] {
        let out = dir.join("never");
        let o = rodloop(&["run", "--out", out.to_str().expect("utf-8"), "--set", set])
            .output()
            .expect("rodloop runs");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{set}: {err}");
        assert_eq!(err.lines().count(), 1, "{set}: {err}");
        assert!(
            err.contains(&format!("`{key}`")) && err.contains("accepted"),
            "{set}: {err}"
        );
        assert!(!out.exists(), "{set}: a folder was made");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
