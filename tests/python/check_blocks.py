"""Compares the Python mirror of the blocks (drivers/python/rodloop_blocks.py) with the layout
the Rust build prints (`rodloop blocks --nodes N`, read from the file given): every block's
iceoryx2 type name, size, alignment, and every field's name, order, offset, size and type; the
node spacing, layout hash and contract attribute of that grid, and the arclengths, layout hash
and contract attribute of the markers at its free nodes. Prints one line per difference and exits
1 if there is any; else one line saying what agreed.

usage: check_blocks.py LAYOUT.json
"""

import ctypes
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "drivers", "python"))

import rodloop_blocks as blocks  # noqa: E402

RUST_SCALARS = {
    ctypes.c_uint64: "u64",
    ctypes.c_uint32: "u32",
    ctypes.c_double: "f64",
}


def rust_type(ctype):
    """The Rust spelling (std::any::type_name) of a ctypes field type."""
    if ctype in RUST_SCALARS:
        return RUST_SCALARS[ctype]
    if issubclass(ctype, ctypes.Array):
        return f"[{rust_type(ctype._type_)}; {ctype._length_}]"
    if issubclass(ctype, ctypes.Structure):
        return ctype.__name__  # compared with the last segment of the Rust path
    return f"<{ctype.__name__}: no Rust equivalent>"


def short(rust):
    """`rodloop_shared::blocks::Header` → `Header`; arrays and scalars unchanged."""
    return rust if rust.startswith("[") else rust.rsplit("::", 1)[-1]


def compare(layout):
    diffs = []
    fields_checked = 0
    for key, ours in (("version", blocks.VERSION), ("capacity", blocks.CAPACITY)):
        if layout[key] != ours:
            diffs.append(f"{key}: Rust {layout[key]}, Python {ours}")
    # the grid `rodloop blocks --nodes N` prints: N nodes on the default 0.5 m arm, and
    # markers at its free nodes (the default sensor), each computed here as Rust does
    nodes = layout["nodes"]
    ds = 0.5 / (nodes - 1)
    markers = [i * ds for i in range(1, nodes)]
    grid, sensor = blocks.Layout.grid(nodes, ds), blocks.Layout.markers(markers)
    if layout["ds"] != ds:
        diffs.append(f"ds of {nodes} nodes: Rust {layout['ds']!r}, Python {ds!r}")
    if layout["markers"] != markers:
        diffs.append(f"markers of {nodes} nodes: Rust {layout['markers']}, Python {markers}")
    for what, key, ours in (
        (f"layout hash of {nodes} nodes", "layout_hash", f"{grid.hash:016x}"),
        (f"layout hash of {len(markers)} markers", "markers_layout_hash", f"{sensor.hash:016x}"),
    ):
        if layout[key] != ours:
            diffs.append(f"{what}: Rust {layout[key]}, Python {ours}")
    for what, key, ours in (
        ("contract", "contract", grid.describe()),
        ("markers contract", "markers_contract", sensor.describe()),
    ):
        if layout[key] != ours:
            diffs.append(f"{what}: Rust `{layout[key]}`, Python `{ours}`")
    python = {b.__name__: b for b in blocks.BLOCKS}
    rust_names = [b["name"] for b in layout["blocks"]]
    if rust_names != list(python):
        diffs.append(f"blocks: Rust {rust_names}, Python {list(python)}")
    for rb in layout["blocks"]:
        name = rb["name"]
        pb = python.get(name)
        if pb is None:
            continue
        for what, r, p in (
            ("type name", rb["type_name"], pb.type_name()),
            ("size", rb["size"], ctypes.sizeof(pb)),
            ("alignment", rb["align"], ctypes.alignment(pb)),
        ):
            if r != p:
                diffs.append(f"{name} {what}: Rust {r}, Python {p}")
        rust_fields = [f["name"] for f in rb["fields"]]
        python_fields = [f[0] for f in pb._fields_]
        if rust_fields != python_fields:
            diffs.append(f"{name} fields: Rust {rust_fields}, Python {python_fields}")
        for rf, (fname, ftype) in zip(rb["fields"], pb._fields_):
            if rf["name"] != fname:
                continue
            fields_checked += 1
            for what, r, p in (
                ("offset", rf["offset"], getattr(pb, fname).offset),
                ("size", rf["size"], getattr(pb, fname).size),
                ("type", short(rf["type"]), rust_type(ftype)),
            ):
                if r != p:
                    diffs.append(f"{name}.{fname} {what}: Rust {r}, Python {p}")
    return diffs, fields_checked


def main():
    if len(sys.argv) != 2:
        print("check_blocks.py: error: usage: check_blocks.py LAYOUT.json", file=sys.stderr)
        sys.exit(2)
    with open(sys.argv[1]) as f:
        layout = json.load(f)
    diffs, fields = compare(layout)
    for d in diffs:
        print(d)
    if diffs:
        sys.exit(1)
    print(
        f"agreed: {len(layout['blocks'])} blocks, {fields} fields, "
        f"layout hash {layout['layout_hash']} of {layout['nodes']} nodes, "
        f"{layout['markers_layout_hash']} of {len(layout['markers'])} markers"
    )


if __name__ == "__main__":
    main()
