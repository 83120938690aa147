//! rodloop-ros's ROS 2 wire format against implementations nobody here wrote
//! (`tests/python/ros_wire.py`): rosbags and zenoh-ros-type (pycdr2) decode every message to
//! the values that went in and re-encode it to the same bytes; zenoh-ros2-sdk and rosbags
//! recompute each type's RIHS01 hash from the ROS `.msg` files (`tests/fixtures/ros_msgs/`,
//! offline); zenoh-ros2-sdk builds the same keys and tokens, Zenoh parses them, the SDK reads
//! the attachments and the xxhash binding recomputes the GIDs. The other way, setpoints encoded
//! by rosbags and by pycdr2 decode here to the values they were given.
use std::path::{Path, PathBuf};
use std::process::Command;

use rodloop_ros::graph::{self, Distro, EntityKind, Qos, RosType};
use rodloop_ros::msgs::{self, MultiArray, Time};
use serde_json::{json, Value};

#[path = "support/python.rs"]
mod python;
use python::{python, python_dir};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-roswire-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/ros_msgs")
}

/// Floats as Rust prints them (shortest round trip, `inf`, `NaN`), which Python's `float`
/// reads back bit for bit; JSON numbers have no infinities or NaN.
fn f(v: &[f64]) -> Vec<String> {
    v.iter().map(|x| format!("{x:?}")).collect()
}

/// Values with every alignment and special case worth a look: signed zero, infinities, NaN,
/// subnormals, the extremes.
fn awkward(i: usize) -> f64 {
    const SPECIAL: [f64; 8] = [
        -0.0,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NAN,
        5e-324,
        f64::MAX,
        f64::MIN_POSITIVE,
        -1.0e-300,
    ];
    if i % 11 == 5 {
        SPECIAL[(i / 11) % SPECIAL.len()]
    } else {
        (i as f64 * 0.37).sin() * 10f64.powi((i % 7) as i32 - 3)
    }
}

struct Messages {
    entries: Vec<Value>,
    dir: PathBuf,
}

impl Messages {
    fn add(&mut self, file: &str, ty: RosType, bytes: &[u8], value: Value) {
        std::fs::write(self.dir.join(file), bytes).expect("message file");
        self.entries.push(json!({
            "file": file, "type": ty.ros_name(), "len": bytes.len(), "value": value,
        }));
    }
}

fn encode_messages(dir: &Path) -> Vec<Value> {
    let mut m = Messages {
        entries: Vec::new(),
        dir: dir.to_path_buf(),
    };
    let mut buf = Vec::new();

    let pose = ([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0]);
    msgs::pose_array(&mut buf, Time { sec: 1, nanosec: 2 }, "rod", [pose]).expect("encodes");
    m.add(
        "pose_array_golden.cdr",
        RosType::POSE_ARRAY,
        &buf,
        json!({"sec": 1, "nanosec": 2, "frame_id": "rod",
               "poses": [f(&[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0])]}),
    );

    let poses: Vec<[f64; 7]> = (0..81)
        .map(|i| std::array::from_fn(|k| awkward(7 * i + k)))
        .collect();
    let stamp = Time::from_nanos(1_766_650_000_123_456_789);
    let split = |p: &[f64; 7]| ([p[0], p[1], p[2]], [p[3], p[4], p[5], p[6]]);
    msgs::pose_array(&mut buf, stamp, "rod_base", poses.iter().map(split)).expect("encodes");
    m.add(
        "pose_array_81.cdr",
        RosType::POSE_ARRAY,
        &buf,
        json!({"sec": stamp.sec, "nanosec": stamp.nanosec, "frame_id": "rod_base",
               "poses": poses.iter().map(|p| f(p)).collect::<Vec<_>>()}),
    );

    msgs::pose_array(&mut buf, Time::default(), "", []).expect("encodes");
    m.add(
        "pose_array_empty.cdr",
        RosType::POSE_ARRAY,
        &buf,
        json!({"sec": 0, "nanosec": 0, "frame_id": "", "poses": []}),
    );

    // every string length mod 8 before the point's 8-aligned floats
    for len in 0..8 {
        let frame = &"world/tip"[..len];
        let stamp = Time {
            sec: -7 - len as i32,
            nanosec: 999_999_999,
        };
        let p = [awkward(len), -0.0, f64::MAX];
        msgs::point_stamped(&mut buf, stamp, frame, p).expect("encodes");
        m.add(
            &format!("point_stamped_{len}.cdr"),
            RosType::POINT_STAMPED,
            &buf,
            json!({"sec": stamp.sec, "nanosec": stamp.nanosec, "frame_id": frame, "point": f(&p)}),
        );
    }

    // every string length mod 8 before the pose's 8-aligned floats, then the fixed 36
    for len in [0usize, 3, 4, 7] {
        let frame = &"base/tip"[..len];
        let stamp = Time {
            sec: 3 + len as i32,
            nanosec: 17,
        };
        let pose: [f64; 7] = std::array::from_fn(|k| awkward(3 * len + k));
        let covariance: [f64; 36] = std::array::from_fn(|k| awkward(100 + 36 * len + k));
        let split = (
            [pose[0], pose[1], pose[2]],
            [pose[3], pose[4], pose[5], pose[6]],
        );
        msgs::pose_with_covariance_stamped(&mut buf, stamp, frame, split, &covariance)
            .expect("encodes");
        m.add(
            &format!("pose_with_covariance_stamped_{len}.cdr"),
            RosType::POSE_WITH_COVARIANCE_STAMPED,
            &buf,
            json!({"sec": stamp.sec, "nanosec": stamp.nanosec, "frame_id": frame,
                   "pose": f(&pose), "covariance": f(&covariance)}),
        );
    }

    msgs::float64_multi_array(&mut buf, &[("x", 3, 3)], 0, &[1.0, 2.0, 3.0]).expect("encodes");
    m.add(
        "float64_multi_array_golden.cdr",
        RosType::FLOAT64_MULTI_ARRAY,
        &buf,
        json!({"dims": [["x", 3, 3]], "data_offset": 0, "data": f(&[1.0, 2.0, 3.0])}),
    );
    let state: Vec<f64> = (0..81 * 13).map(awkward).collect();
    let dims = [("node", 81, 81 * 13), ("field", 13, 13)];
    msgs::float64_multi_array(&mut buf, &dims, 3, &state).expect("encodes");
    m.add(
        "float64_multi_array_state.cdr",
        RosType::FLOAT64_MULTI_ARRAY,
        &buf,
        json!({"dims": [["node", 81, 1053], ["field", 13, 13]], "data_offset": 3,
               "data": f(&state)}),
    );
    msgs::float64_multi_array(&mut buf, &[], 0, &[]).expect("encodes");
    m.add(
        "float64_multi_array_empty.cdr",
        RosType::FLOAT64_MULTI_ARRAY,
        &buf,
        json!({"dims": [], "data_offset": 0, "data": []}),
    );

    let names = ["a0", "actuator_1", "tendon_two"];
    let (pos, vel, eff) = ([0.5, -0.0, 3.25], [awkward(5), 1.0, 2.0], [1e9, -1e-9, 0.0]);
    msgs::joint_state(&mut buf, stamp, "rod_base", &names, &pos, &vel, &eff).expect("encodes");
    m.add(
        "joint_state.cdr",
        RosType::JOINT_STATE,
        &buf,
        json!({"sec": stamp.sec, "nanosec": stamp.nanosec, "frame_id": "rod_base",
               "name": names, "position": f(&pos), "velocity": f(&vel), "effort": f(&eff)}),
    );
    msgs::joint_state(
        &mut buf,
        Time::default(),
        "b",
        &names[..1],
        &[],
        &[],
        &[7.5],
    )
    .expect("encodes");
    m.add(
        "joint_state_sparse.cdr",
        RosType::JOINT_STATE,
        &buf,
        json!({"sec": 0, "nanosec": 0, "frame_id": "b", "name": ["a0"],
               "position": [], "velocity": [], "effort": f(&[7.5])}),
    );
    m.entries
}

const ZID: &str = "1f2e3d4c5b6a79880f1e2d3c4b5a6978";

fn graph_manifest() -> Value {
    let (ns, node) = ("/rodloop", "rodloop_bridge");
    let endpoints = [
        (
            EntityKind::Publisher,
            "/rodloop/rod/poses",
            RosType::POSE_ARRAY,
            Distro::Jazzy,
            Qos::best_effort(1),
        ),
        (
            EntityKind::Publisher,
            "/rodloop/rod/state",
            RosType::FLOAT64_MULTI_ARRAY,
            Distro::Humble,
            Qos::best_effort(5),
        ),
        (
            EntityKind::Publisher,
            "/rodloop/rod/tip",
            RosType::POINT_STAMPED,
            Distro::Jazzy,
            Qos::reliable(10),
        ),
        (
            EntityKind::Subscription,
            "/rodloop/rod/actuator_setpoint",
            RosType::FLOAT64_MULTI_ARRAY,
            Distro::Jazzy,
            Qos::reliable(1),
        ),
        (
            EntityKind::Subscription,
            "/rodloop/rod/joints",
            RosType::JOINT_STATE,
            Distro::Humble,
            Qos::best_effort(3),
        ),
    ];
    let endpoints: Vec<Value> = endpoints
        .iter()
        .enumerate()
        .map(|(i, &(kind, topic, ty, distro, qos))| {
            let id = i as u32 + 1;
            let token = graph::entity_token(kind, 0, ZID, 0, id, ns, node, topic, ty, distro, &qos)
                .expect("token");
            let gid = graph::gid(&token);
            let (seq, t_ns) = (id as i64 * 1000 + 1, 1_766_650_000_123_456_789 + id as i64);
            json!({
                "kind": kind.segment(), "entity_id": id, "topic": topic,
                "dds_name": ty.dds_name(), "distro": distro.name(), "hash": ty.hash(distro),
                "qos": qos.to_keyexpr(), "best_effort": qos.best_effort, "depth": qos.depth,
                "key": graph::data_key(0, topic, ty, distro).expect("key"),
                "token": token, "gid": hex(&gid),
                "attachment": hex(&graph::attachment(seq, t_ns, gid)), "seq": seq, "t_ns": t_ns,
            })
        })
        .collect();
    json!({
        "domain": 0, "zid": ZID, "node_id": 0, "namespace": ns, "node": node,
        "node_token": graph::node_token(0, ZID, 0, ns, node).expect("token"),
        "endpoints": endpoints,
    })
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn setpoints() -> Vec<MultiArray> {
    let sp = |dims: &[(&str, u32, u32)], data_offset, data: Vec<f64>| MultiArray {
        dims: dims
            .iter()
            .map(|&(l, s, t)| (l.to_string(), s, t))
            .collect(),
        data_offset,
        data,
    };
    vec![
        sp(&[("actuator", 4, 4)], 0, vec![0.1, -0.2, 0.3, -0.0]),
        sp(&[], 0, vec![]),
        sp(
            &[("a", 2, 6), ("b", 3, 3)],
            1,
            (0..7).map(|i| awkward(i * 11 + 5)).collect(),
        ),
    ]
}

fn manifest(dir: &Path) -> Value {
    let types: Vec<Value> = RosType::ALL
        .iter()
        .map(|t| {
            let hash = t.hash(Distro::Jazzy);
            json!({"ros_name": t.ros_name(), "dds_name": t.dds_name(), "hash": hash})
        })
        .collect();
    let setpoints: Vec<Value> = setpoints()
        .into_iter()
        .map(|s| json!({"dims": s.dims, "data_offset": s.data_offset, "data": f(&s.data)}))
        .collect();
    json!({
        "messages": encode_messages(dir),
        "types": types,
        "graph": graph_manifest(),
        "setpoints": setpoints,
    })
}

/// ros_wire.py on a manifest: its exit code and output.
fn run(py: &Path, manifest: &Value, dir: &Path) -> (i32, String) {
    let file = dir.join("manifest.json");
    std::fs::write(&file, manifest.to_string()).expect("manifest");
    let o = Command::new(py)
        .arg(python_dir().join("ros_wire.py"))
        .arg(&file)
        .arg(fixtures())
        .arg(dir)
        .output()
        .expect("python starts");
    let text =
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    (o.status.code().unwrap_or(-1), text)
}

#[test]
fn independent_ros_implementations_read_and_write_what_rodloop_ros_does() {
    let Some(py) = python() else { return };
    let dir = scratch("agree");
    let m = manifest(&dir);
    let (code, text) = run(&py, &m, &dir);
    assert_eq!(code, 0, "{text}");
    let n = m["messages"].as_array().expect("messages").len();
    assert!(
        text.contains(&format!(
            "agreed: {n} messages (rosbags, pycdr2, byte for byte), 5 type hashes"
        )),
        "{text}"
    );
    // the notes' sizes, as the independent readers saw them
    let len = |file: &str| std::fs::metadata(dir.join(file)).expect("file").len();
    assert_eq!(len("float64_multi_array_golden.cdr"), 60);
    assert_eq!(len("pose_array_golden.cdr"), 84);
    assert_eq!(len("pose_array_81.cdr"), 4572);

    // the other way: setpoints rosbags and pycdr2 encoded decode to what they were given
    for (i, want) in setpoints().into_iter().enumerate() {
        for by in ["rosbags", "pycdr2"] {
            let bytes = std::fs::read(dir.join(format!("setpoint{i}.{by}.cdr"))).expect("setpoint");
            let got = msgs::decode_float64_multi_array(&bytes)
                .unwrap_or_else(|e| panic!("setpoint {i} by {by}: {e}"));
            assert_eq!(got.dims, want.dims, "setpoint {i} by {by}");
            assert_eq!(got.data_offset, want.data_offset, "setpoint {i} by {by}");
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got.data), bits(&want.data), "setpoint {i} by {by}");
        }
    }
}

/// The check has teeth: one flipped payload bit, a wrong hash constant, a token with a
/// segment missing and a GID with its halves swapped are each named.
#[test]
fn a_wrong_byte_hash_token_or_gid_is_named() {
    let Some(py) = python() else { return };
    let dir = scratch("teeth");
    let mut m = manifest(&dir);
    let file = dir.join("pose_array_81.cdr");
    let mut bytes = std::fs::read(&file).expect("file");
    bytes[4 + 32 + 8] ^= 0x01; // the first pose's y, lowest mantissa bit
    std::fs::write(&file, bytes).expect("file");
    m["types"][1]["hash"] = json!(RosType::POSE_ARRAY.hash(Distro::Jazzy));
    let token = m["graph"]["endpoints"][0]["token"]
        .as_str()
        .expect("token")
        .replace("/%/%rodloop/", "/%rodloop/");
    m["graph"]["endpoints"][0]["token"] = json!(token);
    let gid = m["graph"]["endpoints"][1]["gid"]
        .as_str()
        .expect("gid")
        .to_string();
    m["graph"]["endpoints"][1]["gid"] = json!(format!("{}{}", &gid[16..], &gid[..16]));
    let (code, text) = run(&py, &m, &dir);
    assert_eq!(code, 1, "{text}");
    for want in [
        "DISAGREE: pose_array_81.cdr (rosbags) poses[0][1]",
        "DISAGREE: pose_array_81.cdr (pycdr2) poses[0][1]",
        "DISAGREE: geometry_msgs/msg/PointStamped RIHS01 (zenoh-ros2-sdk)",
        "DISAGREE: geometry_msgs/msg/PointStamped RIHS01 (rosbags)",
        "DISAGREE: MP /rodloop/rod/poses (jazzy) token",
        "DISAGREE: MP /rodloop/rod/state (humble) GID",
    ] {
        assert!(text.contains(want), "`{want}` not in {text}");
    }
}
