//! The live view (`output.live`): a WebSocket client on localhost — tungstenite, speaking the
//! Foxglove WebSocket protocol (foxglove.sdk.v1: the server advertises its channels in JSON, the
//! client subscribes, messages come as binary frames) — subscribes to the scene channel of a run
//! and receives its frames while the run goes; the run's blocks are those of a run without it.
#[path = "support/summary.rs"]
mod support;

use foxglove::schemas::SceneUpdate;
use foxglove::Decode;
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-live-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A port nobody listens on now.
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("a port");
    l.local_addr().expect("an address").port()
}

/// Connects to the live view at `port` (retrying while the run starts up).
fn connect(port: u16, until: Instant) -> WebSocket<TcpStream> {
    loop {
        let mut request = format!("ws://127.0.0.1:{port}")
            .into_client_request()
            .expect("a request");
        request.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            "foxglove.sdk.v1".parse().expect("a header"),
        );
        if let Ok(stream) = TcpStream::connect(("127.0.0.1", port)) {
            stream
                .set_read_timeout(Some(Duration::from_secs(10)))
                .expect("a timeout");
            if let Ok((socket, _)) = tungstenite::client(request, stream) {
                return socket;
            }
        }
        assert!(Instant::now() < until, "the live view never answered");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_websocket_client_on_localhost_receives_the_scene_while_the_run_goes() {
    let dir = scratch("ws");
    let port = free_port();
    let live = format!("output.live=127.0.0.1:{port}");
    // 2 s of simulated time, 100 scene frames: the run lasts many seconds of wall time
    let mut child = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .args(["run", "--set", "sim.duration=2", "--set", &live, "--out"])
        .arg(dir.join("live"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("rodloop starts");
    let until = Instant::now() + Duration::from_secs(60);
    let mut socket = connect(port, until);

    // the advertisement names the scene channel with the SDK's SceneUpdate schema
    let scene = loop {
        let Message::Text(text) = socket.read().expect("a message") else {
            continue;
        };
        let m: serde_json::Value = serde_json::from_str(&text).expect("JSON");
        if m["op"] != "advertise" {
            continue;
        }
        let channels = m["channels"].as_array().expect("channels");
        if let Some(c) = channels.iter().find(|c| c["topic"] == "/rodloop/scene") {
            assert_eq!(c["schemaName"], "foxglove.SceneUpdate");
            assert_eq!(c["encoding"], "protobuf");
            break c["id"].as_u64().expect("an id");
        }
    };
    let subscribe = serde_json::json!({
        "op": "subscribe",
        "subscriptions": [{ "id": 7, "channelId": scene }],
    });
    socket
        .send(Message::Text(subscribe.to_string().into()))
        .expect("subscribed");

    // scene frames while the launcher is still running, their times advancing
    let mut times = Vec::new();
    while times.len() < 20 {
        assert!(Instant::now() < until, "{} scene frames", times.len());
        let Message::Binary(data) = socket.read().expect("a frame") else {
            continue;
        };
        // opcode 1 (message data), subscription id, log time, then the SceneUpdate
        if data[0] != 1 {
            continue;
        }
        assert_eq!(u32::from_le_bytes(data[1..5].try_into().expect("id")), 7);
        let t = u64::from_le_bytes(data[5..13].try_into().expect("time"));
        let update = SceneUpdate::decode(&data[13..]).expect("a SceneUpdate");
        // the three arms as line strips, the sensor's 20 markers (at the estimator's free
        // nodes, a frame every tick) as spheres, and the estimate's 2σ ellipsoid at each of its
        // 21 nodes
        let shapes: Vec<(&str, usize, usize)> = update
            .entities
            .iter()
            .map(|e| {
                let points = e.lines.first().map_or(0, |l| l.points.len());
                (e.id.as_str(), points, e.spheres.len())
            })
            .collect();
        assert_eq!(
            shapes,
            [
                ("actual", 21, 0),
                ("desired", 21, 0),
                ("estimate", 21, 0),
                ("markers", 0, 20),
                ("uncertainty", 0, 21)
            ],
            "a scene of three arms, the markers and the estimate's uncertainty"
        );
        assert!(
            child.try_wait().expect("a status").is_none(),
            "received after the run ended"
        );
        times.push(t);
    }
    assert!(times.windows(2).all(|w| w[0] < w[1]), "{times:?}");
    let status = child.wait().expect("the run ends");
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_string(&mut err);
    }
    assert!(status.success(), "{err}");

    // the live view changes no block
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .args(["run", "--set", "sim.duration=2", "--out"])
        .arg(dir.join("plain"))
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        support::summary(&dir.join("live")).digest,
        support::summary(&dir.join("plain")).digest
    );
    let _ = std::fs::remove_dir_all(&dir);
}
