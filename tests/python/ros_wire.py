"""rodloop-ros's wire format read by implementations nobody here wrote (tests/e2e/ros_wire.rs).

Usage: ros_wire.py MANIFEST FIXTURES OUT

MANIFEST (JSON, written by the Rust test) lists CDR files rodloop-ros encoded with the values
that went in, the type names and hashes it prints, and its data keys, liveliness tokens, GIDs
and attachments. This script

* decodes every message with rosbags (`Typestore.deserialize_cdr`, the CDR of zenoh-ros2-sdk)
  and with zenoh-ros-type (pycdr2), compares the values with the manifest's, and re-encodes
  them with both, comparing the bytes with rodloop-ros's;
* computes each type's RIHS01 hash from the `.msg` files in FIXTURES with zenoh-ros2-sdk's
  REP-2016 implementation (`utils.get_type_hash`) and with rosbags' (`hash_rihs01`);
* builds the keys and tokens with zenoh-ros2-sdk (`keyexpr.py`), parses them as Zenoh key
  expressions, decodes the QoS chunks and attachments with the SDK and recomputes the GIDs
  with the xxhash binding of the XXH3 reference;
* encodes the manifest's setpoints with rosbags and with pycdr2 into OUT, for the Rust test
  to decode.

The SDK never reaches the network: its registry is FIXTURES, its cache an empty folder, and
its git download path raises. Exit 0 with an `agreed:` line, or 1 naming each disagreement.
"""

import json
import os
import pathlib
import shutil
import struct
import sys
import tempfile

# before any SDK import: the SDK's clone cache, which must stay unused
CACHE = tempfile.mkdtemp(prefix="rodloop-ros-sdk-cache-")
os.environ["ZENOH_ROS2_SDK_CACHE"] = CACHE

MANIFEST, FIXTURES, OUT = (pathlib.Path(a) for a in sys.argv[1:4])
WRONG = []

from zenoh_ros2_sdk.message_registry import get_registry  # noqa: E402

# the registry's first call fixes its folder (zenoh-ros2-sdk 0.1.8, message_registry.py)
REGISTRY = get_registry(str(FIXTURES))

import zenoh_ros2_sdk.message_registry as _registry_module  # noqa: E402


def _no_download(*args, **kwargs):
    # the registry logs and swallows the exception: the list keeps it
    WRONG.append(f"zenoh-ros2-sdk tried to download a message definition: {args}")
    raise RuntimeError(f"zenoh-ros2-sdk tried to download a message definition: {args}")


# a .msg missing from the fixtures fails here instead of cloning from GitHub
_registry_module.get_repository_for_package = _no_download
_registry_module.get_message_file_path = _no_download

import xxhash  # noqa: E402
import zenoh  # noqa: E402
import zenoh_ros_type  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402
from zenoh_ros2_sdk.attachment import Attachment  # noqa: E402
from zenoh_ros2_sdk.entity import EndpointEntity, EntityKind, NodeEntity  # noqa: E402
from zenoh_ros2_sdk.keyexpr import (  # noqa: E402
    endpoint_liveliness_keyexpr,
    node_liveliness_keyexpr,
    topic_keyexpr,
)
from zenoh_ros2_sdk.qos import QosProfile, QosReliability  # noqa: E402
from zenoh_ros2_sdk.utils import (  # noqa: E402
    get_type_hash,
    load_dependencies_recursive,
    ros2_to_dds_type,
)

def agree(what, got, want):
    if got != want:
        WRONG.append(f"{what}: got {got!r}, want {want!r}")
    return got == want


def bits(x):
    return struct.pack("<d", float(x))


def floats(what, got, want):
    got = list(got)
    if len(got) != len(want):
        WRONG.append(f"{what}: {len(got)} values, want {len(want)}")
        return
    for i, (g, w) in enumerate(zip(got, want)):
        if bits(g) != bits(float(w)):
            WRONG.append(f"{what}[{i}]: got {g!r}, want {w}")


# rosbags' type store from the fixtures, as zenoh-ros2-sdk builds its own
STORE = get_typestore(Stores.EMPTY)
_defs = {}
for msg in sorted(FIXTURES.glob("*/msg/*.msg")):
    _defs.update(get_types_from_msg(msg.read_text(), f"{msg.parts[-3]}/msg/{msg.stem}"))
STORE.register(_defs)

PYCDR2 = {
    "geometry_msgs/msg/PoseArray": zenoh_ros_type.PoseArray,
    "geometry_msgs/msg/PointStamped": zenoh_ros_type.PointStamped,
    "std_msgs/msg/Float64MultiArray": zenoh_ros_type.Float64MultiArray,
    "sensor_msgs/msg/JointState": zenoh_ros_type.JointState,
    "geometry_msgs/msg/PoseWithCovarianceStamped": zenoh_ros_type.PoseWithCovarianceStamped,
}


def check_header(what, m, want):
    agree(f"{what} stamp.sec", m.header.stamp.sec, want["sec"])
    agree(f"{what} stamp.nanosec", m.header.stamp.nanosec, want["nanosec"])
    agree(f"{what} frame_id", m.header.frame_id, want["frame_id"])


def check_value(what, ty, m, want):
    """The fields of a decoded message (rosbags' or pycdr2's: the same attribute names)."""
    if ty == "geometry_msgs/msg/PoseArray":
        check_header(what, m, want)
        if agree(f"{what} poses", len(m.poses), len(want["poses"])):
            for i, (p, w) in enumerate(zip(m.poses, want["poses"])):
                o, q = p.position, p.orientation
                floats(f"{what} poses[{i}]", [o.x, o.y, o.z, q.x, q.y, q.z, q.w], w)
    elif ty == "geometry_msgs/msg/PointStamped":
        check_header(what, m, want)
        floats(f"{what} point", [m.point.x, m.point.y, m.point.z], want["point"])
    elif ty == "std_msgs/msg/Float64MultiArray":
        dims = [[d.label, d.size, d.stride] for d in m.layout.dim]
        agree(f"{what} layout.dim", dims, want["dims"])
        agree(f"{what} layout.data_offset", m.layout.data_offset, want["data_offset"])
        floats(f"{what} data", m.data, want["data"])
    elif ty == "geometry_msgs/msg/PoseWithCovarianceStamped":
        check_header(what, m, want)
        o, q = m.pose.pose.position, m.pose.pose.orientation
        floats(f"{what} pose", [o.x, o.y, o.z, q.x, q.y, q.z, q.w], want["pose"])
        floats(f"{what} covariance", m.pose.covariance, want["covariance"])
    elif ty == "sensor_msgs/msg/JointState":
        check_header(what, m, want)
        agree(f"{what} name", list(m.name), want["name"])
        for field in ("position", "velocity", "effort"):
            floats(f"{what} {field}", getattr(m, field), want[field])
    else:
        WRONG.append(f"{what}: unknown type {ty}")


def check_messages(manifest):
    for entry in manifest["messages"]:
        ty, path, want = entry["type"], OUT / entry["file"], entry["value"]
        raw = path.read_bytes()
        what = entry["file"]
        agree(f"{what} length", len(raw), entry["len"])
        try:
            via_rosbags = STORE.deserialize_cdr(raw, ty)
            check_value(f"{what} (rosbags)", ty, via_rosbags, want)
            again = bytes(STORE.serialize_cdr(via_rosbags, ty))
            agree(f"{what} re-encoded by rosbags", again.hex(), raw.hex())
        except Exception as e:
            WRONG.append(f"{what} (rosbags) does not decode as {ty}: {e!r}")
        try:
            via_pycdr2 = PYCDR2[ty].deserialize(raw)
            check_value(f"{what} (pycdr2)", ty, via_pycdr2, want)
            agree(f"{what} re-encoded by pycdr2", bytes(via_pycdr2.serialize()).hex(), raw.hex())
        except Exception as e:
            WRONG.append(f"{what} (pycdr2) does not decode as {ty}: {e!r}")
    return len(manifest["messages"])


def check_hashes(manifest):
    for t in manifest["types"]:
        name = t["ros_name"]
        msg = REGISTRY.get_msg_file_path(name)
        agree(f"{name} definition read from the fixtures", msg.parent.parent.parent, FIXTURES)
        text = msg.read_text()
        deps = load_dependencies_recursive(name, text, REGISTRY)
        sdk = get_type_hash(name, msg_definition=text, dependencies=deps)
        agree(f"{name} RIHS01 (zenoh-ros2-sdk)", t["hash"], sdk)
        agree(f"{name} RIHS01 (rosbags)", t["hash"], STORE.hash_rihs01(name))
        agree(f"{name} DDS name", t["dds_name"], ros2_to_dds_type(name))
    return len(manifest["types"])


def keyexpr_ok(what, k):
    try:
        zenoh.KeyExpr(k)
    except Exception as e:  # the binding raises zenoh.ZError
        WRONG.append(f"{what} {k!r} is not a Zenoh key expression: {e}")


def check_graph(manifest):
    g = manifest["graph"]
    node = NodeEntity(
        domain_id=g["domain"],
        session_id=g["zid"],
        node_id=g["node_id"],
        node_name=g["node"],
        namespace=g["namespace"],
    )
    agree("node token", g["node_token"], node_liveliness_keyexpr(node))
    keyexpr_ok("node token", g["node_token"])
    for e in g["endpoints"]:
        what = f"{e['kind']} {e['topic']} ({e['distro']})"
        key = topic_keyexpr(g["domain"], e["topic"], e["dds_name"], e["hash"])
        agree(f"{what} data key", e["key"], key)
        keyexpr_ok(f"{what} data key", e["key"])
        ep = EndpointEntity(
            node=node,
            entity_id=e["entity_id"],
            kind=EntityKind(e["kind"]),
            name=e["topic"],
            dds_type_name=e["dds_name"],
            type_hash=e["hash"],
            qos=e["qos"],
        )
        agree(f"{what} token", e["token"], endpoint_liveliness_keyexpr(ep))
        keyexpr_ok(f"{what} token", e["token"])
        qos = QosProfile.decode(e["qos"])
        want_rel = QosReliability.BEST_EFFORT if e["best_effort"] else QosReliability.RELIABLE
        agree(f"{what} QoS reliability", qos.reliability, want_rel)
        agree(f"{what} QoS depth", qos.history_depth, e["depth"])
        gid = xxhash.xxh3_128(e["token"].encode()).intdigest().to_bytes(16, "little")
        agree(f"{what} GID", e["gid"], gid.hex())
        att = bytes.fromhex(e["attachment"])
        agree(f"{what} attachment length", len(att), 33)
        a = Attachment.from_bytes(att)
        agree(f"{what} attachment seq", a.sequence_id, e["seq"])
        agree(f"{what} attachment time", a.timestamp_ns, e["t_ns"])
        agree(f"{what} attachment GID", a.gid, gid)
    return 1 + len(g["endpoints"])


def write_setpoints(manifest):
    """Each setpoint encoded by rosbags and by pycdr2, for rodloop-ros's decoder."""
    import numpy as np

    ty = "std_msgs/msg/Float64MultiArray"
    cls = STORE.types
    for i, sp in enumerate(manifest["setpoints"]):
        data = [float(x) for x in sp["data"]]
        dim, layout = cls["std_msgs/msg/MultiArrayDimension"], cls["std_msgs/msg/MultiArrayLayout"]
        dims = [dim(label=l, size=s, stride=t) for l, s, t in sp["dims"]]
        layout = layout(dim=dims, data_offset=sp["data_offset"])
        msg = cls[ty](layout=layout, data=np.array(data, dtype=np.float64))
        (OUT / f"setpoint{i}.rosbags.cdr").write_bytes(bytes(STORE.serialize_cdr(msg, ty)))
        z = zenoh_ros_type
        msg = z.Float64MultiArray(
            layout=z.MultiArrayLayout(
                dim=[z.MultiArrayDimension(label=l, size=s, stride=t) for l, s, t in sp["dims"]],
                data_offset=sp["data_offset"],
            ),
            data=data,
        )
        (OUT / f"setpoint{i}.pycdr2.cdr").write_bytes(msg.serialize())
    return len(manifest["setpoints"])


def main():
    manifest = json.loads(MANIFEST.read_text())
    counts = []
    for stage in (check_messages, check_hashes, check_graph, write_setpoints):
        try:
            counts.append(stage(manifest))
        except Exception as e:
            WRONG.append(f"{stage.__name__} failed: {e!r}")
            counts.append(0)
    n_msgs, n_types, n_graph, n_sp = counts
    agree("zenoh-ros2-sdk's download cache (unused)", os.listdir(CACHE), [])
    shutil.rmtree(CACHE, ignore_errors=True)
    if WRONG:
        for w in WRONG:
            print(f"DISAGREE: {w}")
        sys.exit(1)
    print(
        f"agreed: {n_msgs} messages (rosbags, pycdr2, byte for byte), {n_types} type hashes "
        f"(zenoh-ros2-sdk, rosbags), {n_graph} tokens with their keys, GIDs and attachments; "
        f"{n_sp} setpoints written"
    )


if __name__ == "__main__":
    main()
