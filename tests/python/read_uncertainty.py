"""Decodes the Estimate blocks of a rodloop run.mcap with the PyPI mcap reader, the columns
placed by the Python mirror of the blocks (drivers/python/rodloop_blocks.py, which
tests/e2e/python_driver.rs holds to the Rust layout), and prints, per tick, each node's
position and its uncertainty (``p_cov``, ``r_cov``: xx, yy, zz, xy, xz, yz) as the IEEE-754 bits
of each value, for the Rust test to compare bit for bit (tests/e2e/uncertainty.rs).
Usage: read_uncertainty.py RUN.MCAP"""

import json
import pathlib
import struct
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "drivers" / "python"))

from mcap.reader import make_reader  # noqa: E402
from rodloop_blocks import Estimate, column_fields  # noqa: E402

HEADER = 48


def main(path):
    # each field's first column on the wire: the fields' columns in order, n entries each
    first, at = {}, 0
    for name, _offset, count in column_fields(Estimate):
        first[name] = (at, count)
        at += count
    columns = at
    out = {"columns": columns, "ticks": {}}
    with open(path, "rb") as f:
        for schema, _channel, message in make_reader(f).iter_messages(topics=["/rodloop/estimate"]):
            out["schema"] = schema.name
            d = message.data
            (tick,) = struct.unpack_from("<Q", d, 0)
            (nodes,) = struct.unpack_from("<I", d, 24)
            if len(d) != HEADER + 8 * nodes * columns:
                raise SystemExit(f"an Estimate of {len(d)} bytes does not hold {nodes} nodes")

            def field(name):
                start, count = first[name]
                return [
                    list(struct.unpack_from(f"<{nodes}Q", d, HEADER + 8 * nodes * (start + j)))
                    for j in range(count)
                ]

            out["ticks"][str(tick)] = {
                "nodes": nodes,
                "p": field("p"),
                "p_cov": field("p_cov"),
                "r_cov": field("r_cov"),
            }
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
