"""Decodes the view channels of a rodloop run.mcap with the PyPI mcap reader (and
mcap-protobuf-support for the protobuf scene), knowing nothing of rodloop's blocks, and prints
every decoded message as one JSON document on stdout for the Rust test to check
(tests/e2e/view.rs). Usage: read_view.py RUN.MCAP"""

import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

SCENE, ERRORS, TIP = "/rodloop/scene", "/rodloop/errors", "/rodloop/tip"


def points(line):
    return [[p.x, p.y, p.z] for p in line.points]


def main(path):
    out = {"scene": [], "errors": [], "tip": [], "schemas": {}}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=[SCENE]):
            out["schemas"][channel.topic] = [schema.name, schema.encoding, channel.message_encoding]
            out["scene"].append(
                {
                    "log_time": message.log_time,
                    "entities": [
                        {
                            "id": e.id,
                            "frame_id": e.frame_id,
                            "stamp_ns": e.timestamp.seconds * 1_000_000_000 + e.timestamp.nanos,
                            "type": [line.type for line in e.lines],
                            "points": [points(line) for line in e.lines],
                            "spheres": [
                                {
                                    "at": [s.pose.position.x, s.pose.position.y, s.pose.position.z],
                                    "size": [s.size.x, s.size.y, s.size.z],
                                    "orientation": [
                                        s.pose.orientation.x,
                                        s.pose.orientation.y,
                                        s.pose.orientation.z,
                                        s.pose.orientation.w,
                                    ],
                                }
                                for s in e.spheres
                            ],
                        }
                        for e in decoded.entities
                    ],
                }
            )
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(topics=[ERRORS, TIP]):
            out["schemas"][channel.topic] = [schema.name, schema.encoding, channel.message_encoding]
            key = "errors" if channel.topic == ERRORS else "tip"
            body = json.loads(message.data)
            out[key].append({"log_time": message.log_time, "message": body})
    # a NaN (none is expected: the errors channel writes a missing error as null) would make the
    # document invalid JSON and the Rust side's parse fail, which is what it should do
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
