"""A ROS 2 client of a live rodloop run's ros role, built only from the PyPI packages
(zenoh-ros2-sdk 0.1.8, eclipse-zenoh 1.10.2, zenoh-ros-type 0.3.0, mcap), for
tests/e2e/ros2.rs. Three commands:

``live PORT SECONDS OUT.json``: connects to the role's Zenoh endpoint tcp/127.0.0.1:PORT (peer
mode, retrying until the role listens) and, for up to SECONDS,
* receives /rodloop/estimate with zenoh_ros2_sdk.ROS2Subscriber (the SDK's registry is
  tests/fixtures/ros_msgs, its download cache an empty folder), keeping the PoseArrays;
* subscribes with a raw eclipse-zenoh subscriber to the exact data key (computed here from the
  SDK's type-hash and key functions) and keeps each sample's payload and attachment;
* publishes setpoints on /rodloop/setpoint with zenoh_ros2_sdk.ROS2Publisher: one valid
  [offset, amplitude, period] and one with a period of 0;
* asks the graph for its tokens (`liveliness().get("@ros2_lv/0/**")`) and runs the SDK's CLI
  `zenoh-ros2 --router 127.0.0.1:PORT --no-daemon --timeout 3 topic list -t`;
* watches the role's tokens with a liveliness subscriber until each one is deleted (the run
  ended) or SECONDS run out.
It writes what it saw to OUT.json.

``match LIVE.json RUN.MCAP``: matches each PoseArray the SDK received to the Estimate block of
its tick (its stamp / dt) in run.mcap, read with the PyPI mcap reader and decoded from the
record's documented layout (docs/driver.md: the 48-byte header, then each column's entries),
and the raw samples' bytes with zenoh-ros-type (pycdr2). Prints one JSON document.

``setpoints WITH.mcap WITHOUT.mcap REPLAY.mcap``: the setpoints the first record took, the
first tick whose Command differs from the second's (the same run without them), and whether
the third (a replay of the first) holds the same Commands and setpoints. Prints one JSON
document.
"""

import json
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time

FIXTURES = os.path.join(os.path.dirname(__file__), "..", "fixtures", "ros_msgs")
CACHE = tempfile.mkdtemp(prefix="rodloop-ros2-sdk-cache-")
os.environ["ZENOH_ROS2_SDK_CACHE"] = CACHE

from zenoh_ros2_sdk.message_registry import get_registry  # noqa: E402

# the registry's first call fixes its folder
REGISTRY = get_registry(os.path.abspath(FIXTURES))

import zenoh  # noqa: E402

ESTIMATE = "/rodloop/estimate"
SETPOINT = "/rodloop/setpoint"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"


def data_key(topic, ros_type):
    """The rmw_zenoh data key, from the SDK's own functions and the fixtures' .msg files."""
    from zenoh_ros2_sdk.keyexpr import topic_keyexpr
    from zenoh_ros2_sdk.utils import get_type_hash, load_dependencies_recursive, ros2_to_dds_type

    text = REGISTRY.get_msg_file_path(ros_type).read_text()
    deps = load_dependencies_recursive(ros_type, text, REGISTRY)
    h = get_type_hash(ros_type, msg_definition=text, dependencies=deps)
    return topic_keyexpr(0, topic, ros2_to_dds_type(ros_type), h)


def live(port, seconds, out_path):
    began = time.monotonic()
    out = {"sdk": [], "raw": [], "tokens": [], "deleted": [], "cli": None, "errors": []}
    lock = threading.Lock()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    s = zenoh.open(conf)

    key = data_key(ESTIMATE, POSE_ARRAY)
    out["key"] = key

    def on_raw(sample):
        a = sample.attachment
        with lock:
            if len(out["raw"]) < 40:
                out["raw"].append(
                    {
                        "payload": sample.payload.to_bytes().hex(),
                        "attachment": a.to_bytes().hex() if a is not None else None,
                    }
                )

    raw_sub = s.declare_subscriber(key, on_raw)
    out["tip"], out["errors"], out["tip_pose"] = [], [], []

    def keep(name):
        def on(sample):
            with lock:
                if len(out[name]) < 40:
                    out[name].append(sample.payload.to_bytes().hex())

        return on

    more = [
        s.declare_subscriber(data_key("/rodloop/tip", "geometry_msgs/msg/PointStamped"), keep("tip")),
        s.declare_subscriber(
            data_key("/rodloop/errors", "std_msgs/msg/Float64MultiArray"), keep("errors")
        ),
        s.declare_subscriber(
            data_key("/rodloop/tip_pose", "geometry_msgs/msg/PoseWithCovarianceStamped"),
            keep("tip_pose"),
        ),
    ]

    seen_tokens = set()

    def on_token(sample):
        k = str(sample.key_expr)
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                seen_tokens.add(k)
            else:
                out["deleted"].append(k)

    token_sub = s.liveliness().declare_subscriber("@ros2_lv/0/**", on_token, history=True)

    from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber

    def on_pose_array(m):
        st = m.header.stamp
        poses = [
            [
                p.position.x,
                p.position.y,
                p.position.z,
                p.orientation.x,
                p.orientation.y,
                p.orientation.z,
                p.orientation.w,
            ]
            for p in m.poses
        ]
        with lock:
            if len(out["sdk"]) < 40:
                out["sdk"].append(
                    {
                        "sec": int(st.sec),
                        "nanosec": int(st.nanosec),
                        "frame_id": m.header.frame_id,
                        "poses": poses,
                    }
                )

    sub = ROS2Subscriber(
        topic=ESTIMATE,
        msg_type=POSE_ARRAY,
        callback=on_pose_array,
        router_ip="127.0.0.1",
        router_port=port,
        domain_id=0,
    )
    pub = ROS2Publisher(
        topic=SETPOINT,
        msg_type="std_msgs/msg/Float64MultiArray",
        router_ip="127.0.0.1",
        router_port=port,
        domain_id=0,
    )

    # until the SDK has PoseArrays and the raw subscriber samples
    while time.monotonic() - began < seconds:
        with lock:
            if all(len(out[k]) >= 5 for k in ("sdk", "raw", "tip", "errors", "tip_pose")):
                break
        time.sleep(0.05)

    import numpy as np
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    Layout = ts.types["std_msgs/msg/MultiArrayLayout"]
    Dim = ts.types["std_msgs/msg/MultiArrayDimension"]
    for values in ([0.1, 0.5, 2.0], [0.1, 0.5, 0.0]):
        pub.publish(
            layout=Layout(dim=[Dim(label="setpoint", size=3, stride=3)], data_offset=0),
            data=np.array(values, dtype=np.float64),
        )
        time.sleep(0.2)

    replies = s.liveliness().get("@ros2_lv/0/**", timeout=2.0)
    for r in replies:
        if r.ok is not None:
            out["tokens"].append(str(r.ok.key_expr))

    try:
        cli = subprocess.run(
            [
                os.path.join(os.path.dirname(sys.executable), "zenoh-ros2"),
                "--router",
                f"127.0.0.1:{port}",
                "--no-daemon",
                "--timeout",
                "3",
                "topic",
                "list",
                "-t",
            ],
            capture_output=True,
            text=True,
            timeout=60,
            env={**os.environ, "ZENOH_ROS2_SDK_CACHE": CACHE},
        )
        out["cli"] = {"code": cli.returncode, "stdout": cli.stdout, "stderr": cli.stderr[-2000:]}
    except Exception as e:  # a CLI that hangs or is missing: said, not fatal here
        out["cli"] = {"code": None, "stdout": "", "stderr": repr(e)}

    # the role's tokens (its zid is the estimate publisher's token's): gone once the run ends
    with lock:
        role = sorted(t for t in seen_tokens if "/MP/" in t and "%rodloop%estimate" in t)
    zid = role[0].split("/")[2] if role else None
    out["zid"] = zid
    while time.monotonic() - began < seconds:
        with lock:
            mine = {t for t in seen_tokens if zid and t.split("/")[2] == zid}
            gone = mine.issubset(set(out["deleted"]))
        if mine and gone:
            break
        time.sleep(0.1)
    with lock:
        out["seen_tokens"] = sorted(seen_tokens)

    sub.close()
    pub.close()
    from zenoh_ros2_sdk.session import ZenohSession

    ZenohSession.get_instance().close()
    raw_sub.undeclare()
    for m in more:
        m.undeclare()
    token_sub.undeclare()
    s.close()
    out["cache"] = os.listdir(CACHE)
    if not out["cache"]:
        os.rmdir(CACHE)
    with open(out_path, "w") as f:
        json.dump(out, f)


HEADER = 48
ESTIMATE_COLUMNS = 3 + 9 + 3 + 3 + 3 + 3 + 2 + 6 + 6
# Estimate.p_cov's first column (p, r, v, w, q, u, material before it)
P_COV = 3 + 9 + 3 + 3 + 3 + 3 + 2
TRUTH_COLUMNS = 3 + 9 + 3 + 3


def estimates(path, topic="/rodloop/estimate", columns=ESTIMATE_COLUMNS):
    """The record's blocks of `topic` by tick: (time, nodes, positions, row-major rotations)."""
    from mcap.reader import make_reader

    blocks = {}
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=[topic]):
            d = message.data
            tick, _capture, t = struct.unpack_from("<QQd", d, 0)
            (nodes,) = struct.unpack_from("<I", d, 24)
            if len(d) != HEADER + 8 * nodes * columns:
                raise SystemExit(f"an Estimate of {len(d)} bytes does not hold {nodes} nodes")
            col = lambda j: struct.unpack_from(f"<{nodes}d", d, HEADER + 8 * nodes * j)  # noqa
            p = [col(j) for j in range(3)]
            r = [col(3 + j) for j in range(9)]
            blocks[tick] = (t, nodes, p, r)
    return blocks


def setpoints(with_path, without_path, replay_path):
    """The setpoints the first record took (its /rodloop/setpoint channel, JSON), the first tick
    whose Command differs between it and the record of the same run without them, and whether
    the replay's record holds the first's Commands and setpoints byte for byte."""
    from mcap.reader import make_reader

    def read(path):
        commands, taken = {}, []
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(
                topics=["/rodloop/command", "/rodloop/setpoint"]
            ):
                if channel.topic == "/rodloop/setpoint":
                    taken.append(json.loads(message.data))
                else:
                    (tick,) = struct.unpack_from("<Q", message.data, 0)
                    commands[tick] = bytes(message.data)
        return commands, taken

    (a, sa), (b, _), (c, sc) = read(with_path), read(without_path), read(replay_path)
    differs = sorted(k for k in a if a[k] != b.get(k))
    print(
        json.dumps(
            {
                "setpoints": sa,
                "first_differing_command": differs[0] if differs else None,
                "commands": len(a),
                "replay_equal": a == c,
                "replay_setpoints": sc,
            }
        )
    )


def tip_covariances(path):
    """The record's Estimates by tick: the last node's p_cov entries (xx, yy, zz, xy, xz, yz)."""
    from mcap.reader import make_reader

    out = {}
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/rodloop/estimate"]):
            d = message.data
            (tick,) = struct.unpack_from("<Q", d, 0)
            (nodes,) = struct.unpack_from("<I", d, 24)
            at = lambda j: HEADER + 8 * (nodes * (P_COV + j) + nodes - 1)  # noqa
            out[tick] = [struct.unpack_from("<d", d, at(j))[0] for j in range(6)]
    return out


def rotation(qx, qy, qz, qw):
    """The rotation matrix of a unit quaternion (Hamilton convention, as ROS's tf2), row-major."""
    return [
        1 - 2 * (qy * qy + qz * qz),
        2 * (qx * qy - qz * qw),
        2 * (qx * qz + qy * qw),
        2 * (qx * qy + qz * qw),
        1 - 2 * (qx * qx + qz * qz),
        2 * (qy * qz - qx * qw),
        2 * (qx * qz - qy * qw),
        2 * (qy * qz + qx * qw),
        1 - 2 * (qx * qx + qy * qy),
    ]


def match(live_path, mcap_path, dt):
    import zenoh_ros_type

    with open(live_path) as f:
        seen = json.load(f)
    blocks = estimates(mcap_path)
    res = {"matched": 0, "unmatched": [], "max_dp": 0.0, "max_dR": 0.0, "max_qnorm_err": 0.0}
    for m in seen["sdk"]:
        ns = m["sec"] * 1_000_000_000 + m["nanosec"]
        tick = round(ns / (dt * 1e9))
        if tick not in blocks:
            res["unmatched"].append(tick)
            continue
        t, nodes, p, r = blocks[tick]
        if len(m["poses"]) != nodes:
            res["unmatched"].append(tick)
            continue
        res["matched"] += 1
        res["stamp_err_ns"] = max(res.get("stamp_err_ns", 0), abs(ns - round(t * 1e9)))
        for i, (x, y, z, qx, qy, qz, qw) in enumerate(m["poses"]):
            for a, b in zip((x, y, z), (p[0][i], p[1][i], p[2][i])):
                res["max_dp"] = max(res["max_dp"], abs(a - b))
            # the quaternion's sign is free: its rotation matrix is compared
            got = rotation(qx, qy, qz, qw)
            for k in range(9):
                res["max_dR"] = max(res["max_dR"], abs(got[k] - r[k][i]))
            res["max_qnorm_err"] = max(
                res["max_qnorm_err"], abs((qx * qx + qy * qy + qz * qz + qw * qw) ** 0.5 - 1)
            )
        res["frame_id"] = m["frame_id"]
    # the raw samples: header, attachment, and pycdr2's decoding of the payload
    raw = {"n": len(seen["raw"]), "headers_ok": 0, "attachments_ok": 0, "seqs": [], "pycdr2": 0}
    raw_dp = 0.0
    for sample in seen["raw"]:
        b = bytes.fromhex(sample["payload"])
        if b[:4] == b"\x00\x01\x00\x00":
            raw["headers_ok"] += 1
        a = bytes.fromhex(sample["attachment"]) if sample["attachment"] else b""
        if len(a) == 33 and a[16] == 0x10:
            raw["attachments_ok"] += 1
            raw["seqs"].append(struct.unpack_from("<q", a, 0)[0])
            raw.setdefault("source_ns", []).append(struct.unpack_from("<q", a, 8)[0])
        msg = zenoh_ros_type.PoseArray.deserialize(b)
        ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        tick = round(ns / (dt * 1e9))
        if tick in blocks:
            _, nodes, p, _ = blocks[tick]
            if len(msg.poses) == nodes:
                raw["pycdr2"] += 1
                for i, pose in enumerate(msg.poses):
                    q = pose.position
                    for x, y in zip((q.x, q.y, q.z), (p[0][i], p[1][i], p[2][i])):
                        raw_dp = max(raw_dp, abs(x - y))
    raw["max_dp"] = raw_dp
    res["raw"] = raw
    # the tip: the estimate's last node; the errors: their labels, and the tip's estimation
    # error recomputed from the record's Truth and Estimate of the tick
    truths = estimates(mcap_path, "/rodloop/truth", TRUTH_COLUMNS)

    def tick_of(stamp):
        return round((stamp.sec * 1_000_000_000 + stamp.nanosec) / (dt * 1e9))

    tips = {"n": 0, "max_dp": 0.0}
    for h in seen["tip"]:
        msg = zenoh_ros_type.PointStamped.deserialize(bytes.fromhex(h))
        k = tick_of(msg.header.stamp)
        _, nodes, p, _ = blocks[k]
        tips["n"] += 1
        for x, y in zip((msg.point.x, msg.point.y, msg.point.z), (c[nodes - 1] for c in p)):
            tips["max_dp"] = max(tips["max_dp"], abs(x - y))
    res["tip"] = tips
    # the tip's pose with covariance: the last node's position, and the position block of the
    # 6 × 6 covariance the record's p_cov (xx, yy, zz, xy, xz, yz) of that node and tick
    poses = {"n": 0, "max_dp": 0.0, "max_dcov": 0.0, "n_positive": 0}
    covs = tip_covariances(mcap_path)
    for h in seen["tip_pose"]:
        msg = zenoh_ros_type.PoseWithCovarianceStamped.deserialize(bytes.fromhex(h))
        k = tick_of(msg.header.stamp)
        _, nodes, p, _ = blocks[k]
        poses["n"] += 1
        q = msg.pose.pose.position
        for x, y in zip((q.x, q.y, q.z), (c[nodes - 1] for c in p)):
            poses["max_dp"] = max(poses["max_dp"], abs(x - y))
        c = list(msg.pose.covariance)
        for j, (a, b) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
            for got in (c[6 * a + b], c[6 * b + a]):
                poses["max_dcov"] = max(poses["max_dcov"], abs(got - covs[k][j]))
        if all(c[7 * i] > 0 for i in range(6)):
            poses["n_positive"] += 1
    res["tip_pose"] = poses
    errors = {"n": 0, "labels": set(), "finite": 0, "max_eps_tip_err": 0.0}
    for h in seen["errors"]:
        msg = zenoh_ros_type.Float64MultiArray.deserialize(bytes.fromhex(h))
        errors["n"] += 1
        errors["labels"].update(f"{d.label}:{d.size}:{d.stride}" for d in msg.layout.dim)
        data = list(msg.data)
        if len(data) == 4 and all(x == x and abs(x) != float("inf") for x in data):
            errors["finite"] += 1
        k = round(data[0] / dt)
        tip_err = sum(
            (blocks[k][2][j][blocks[k][1] - 1] - truths[k][2][j][truths[k][1] - 1]) ** 2
            for j in range(3)
        ) ** 0.5
        best = abs(data[3] - tip_err)
        errors["max_eps_tip_err"] = max(errors["max_eps_tip_err"], best)
    errors["labels"] = sorted(errors["labels"])
    res["errors"] = errors
    res["blocks"] = len(blocks)
    json.dump(res, sys.stdout)


if __name__ == "__main__":
    if sys.argv[1] == "live":
        live(int(sys.argv[2]), float(sys.argv[3]), sys.argv[4])
    elif sys.argv[1] == "match":
        match(sys.argv[2], sys.argv[3], float(sys.argv[4]))
    elif sys.argv[1] == "setpoints":
        setpoints(sys.argv[2], sys.argv[3], sys.argv[4])
        if not os.listdir(CACHE):
            os.rmdir(CACHE)
    else:
        raise SystemExit(f"unknown command {sys.argv[1]!r}; accepted: live, match, setpoints")
