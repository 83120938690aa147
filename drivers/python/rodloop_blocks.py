"""The block contract in Python: ctypes mirrors of the blocks of ``shared/src/blocks.rs``.

This is the one file that mirrors the Rust blocks. Each class has the iceoryx2 type name of its
Rust struct (``type_name()``: the Python bindings open a service only with the same name, size
and alignment), the same fields in the same order, and so the same offsets. ``rodloop blocks``
prints the Rust layout, and ``tests/e2e/python_driver.rs`` fails when this file disagrees with
it (``tests/python/check_blocks.py``): a change of a block in Rust is fixed here.

Beside the mirrors: the layout hash every block's header carries and every topic's
``rodloop.contract`` attribute names (``layout_hash``, ``contract``), the header's stamp and check
(``Layout``), and the record's encoding of a block (``decode_into``; ``run.mcap`` stores each
block as its header and the used entries of each column, little-endian).
"""

import ctypes
import math
import struct
import sys

import blake3

# blocks.rs: CAPACITY (config::MAX_NODES) and VERSION
CAPACITY = 161
VERSION = 1

if sys.byteorder != "little":  # the blocks travel in the host's order, the record is LE
    raise ImportError("rodloop's blocks are little-endian; this host is big-endian")

Column = ctypes.c_double * CAPACITY


def _columns(count):
    return Column * count


class Header(ctypes.Structure):
    """What every block starts with: tick k, its time k·dt, the grid's nodes, the layout."""

    _fields_ = [
        ("tick", ctypes.c_uint64),
        ("time", ctypes.c_double),
        ("nodes", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("layout", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name():
        return "rodloop::Header::v1"


class Measurement(ctypes.Structure):
    """Noisy positions of every node, m: y[axis][node]."""

    _fields_ = [("header", Header), ("y", _columns(3))]

    @staticmethod
    def type_name():
        return "rodloop::Measurement::v1"


class Truth(ctypes.Structure):
    """The arm's actual state: p, R (entry k is row k//3, column k%3), v (global), ω (body)."""

    _fields_ = [
        ("header", Header),
        ("p", _columns(3)),
        ("r", _columns(9)),
        ("v", _columns(3)),
        ("w", _columns(3)),
    ]

    @staticmethod
    def type_name():
        return "rodloop::Truth::v1"


class Estimate(ctypes.Structure):
    """The estimate after tick k's update, with its edge strains q̂ and û."""

    _fields_ = [
        ("header", Header),
        ("p", _columns(3)),
        ("r", _columns(9)),
        ("v", _columns(3)),
        ("w", _columns(3)),
        ("q", _columns(3)),
        ("u", _columns(3)),
    ]

    @staticmethod
    def type_name():
        return "rodloop::Estimate::v1"


class Command(ctypes.Structure):
    """Force f (N/m, world frame) and moment l (N·m/m, body frame) per node over tick k, and
    their rates: f(τ) = f + ḟτ for τ in [0, dt)."""

    _fields_ = [
        ("header", Header),
        ("f", _columns(3)),
        ("l", _columns(3)),
        ("f_rate", _columns(3)),
        ("l_rate", _columns(3)),
    ]

    @staticmethod
    def type_name():
        return "rodloop::Command::v1"


BLOCKS = (Header, Measurement, Truth, Estimate, Command)


def column_fields(block):
    """The block's column groups after the header: (name, offset, columns), in wire order."""
    out = []
    for name, ctype in block._fields_[1:]:
        out.append((name, getattr(block, name).offset, ctype._length_))
    return out


def column_count(block):
    return sum(count for _, _, count in column_fields(block))


def layout_hash(nodes):
    """blocks.rs ``layout_hash``: BLAKE3 of b"rodloop blocks" and the version, node count,
    capacity and every block's size as little-endian u64, its first 8 bytes read as a LE u64."""
    h = blake3.blake3(b"rodloop blocks")
    for x in (VERSION, nodes, CAPACITY) + tuple(ctypes.sizeof(b) for b in BLOCKS):
        h.update(struct.pack("<Q", x))
    return struct.unpack("<Q", h.digest()[:8])[0]


def contract(nodes):
    """The value of every topic's ``rodloop.contract`` attribute (transport.rs ``contract``)."""
    return f"block version {VERSION}, {nodes} nodes, layout {layout_hash(nodes):016x}"


class Layout:
    """A run's grid as the blocks see it (blocks.rs ``Layout``): stamps and checks headers."""

    def __init__(self, nodes):
        self.nodes = nodes
        self.hash = layout_hash(nodes)

    def stamp(self, header, tick, dt):
        header.tick = tick
        header.time = float(tick) * dt
        header.nodes = self.nodes
        header.version = VERSION
        header.layout = self.hash

    def check(self, header, what, tick):
        """``None`` if ``header`` fits this grid and is the block of ``tick``, else what differs."""
        if header.version != VERSION:
            return (
                f"{what} block of version {header.version}, this build reads version {VERSION}"
            )
        if header.nodes != self.nodes or header.layout != self.hash:
            return (
                f"{what} block for {header.nodes} nodes (layout {header.layout:016x}), "
                f"this run has {self.nodes} (layout {self.hash:016x})"
            )
        if header.tick != tick:
            return f"{what} block of tick {header.tick} where tick {tick} was due: protocol error"
        return None


def first_not_finite(block_view, nodes):
    """``None`` if the time and every used entry are finite numbers, else which is not
    ("f[1] of node 3 is nan"), as the Rust guard says it."""
    if not math.isfinite(block_view.header.time):
        return f"the time is {block_view.header.time}"
    base = ctypes.addressof(block_view)
    for name, offset, count in column_fields(type(block_view)):
        for j in range(count):
            at = base + offset + 8 * CAPACITY * j
            values = (ctypes.c_double * nodes).from_address(at)
            if not all(map(math.isfinite, values)):
                i = next(i for i, x in enumerate(values) if not math.isfinite(x))
                return f"{name}[{j}] of node {i} is {values[i]}"
    return None


HEADER_BYTES = ctypes.sizeof(Header)


def encoded_nodes(block, data):
    """The node count of a recorded block, checked against its length."""
    if len(data) < HEADER_BYTES:
        raise ValueError(f"a block of {len(data)} bytes is cut short")
    nodes = struct.unpack_from("<I", data, 16)[0]
    expected = HEADER_BYTES + 8 * nodes * column_count(block)
    if nodes > CAPACITY or len(data) != expected:
        raise ValueError(
            f"a block of {len(data)} bytes does not hold {nodes} nodes of "
            f"{column_count(block)} columns"
        )
    return nodes


def decode_into(address, block, data):
    """Writes the recorded encoding ``data`` of a ``block`` into the block at ``address`` (a
    loaned sample's payload): the header, each column's used entries, zeros past the grid."""
    nodes = encoded_nodes(block, data)
    ctypes.memset(address, 0, ctypes.sizeof(block))
    ctypes.memmove(address, data, HEADER_BYTES)
    at = HEADER_BYTES
    for _, offset, count in column_fields(block):
        for j in range(count):
            ctypes.memmove(address + offset + 8 * CAPACITY * j, data[at:], 8 * nodes)
            at += 8 * nodes


def encode(block_view):
    """The record's encoding of a block: its header and the used entries of each column."""
    nodes = min(block_view.header.nodes, CAPACITY)
    base = ctypes.addressof(block_view)
    out = [ctypes.string_at(base, HEADER_BYTES)]
    for _, offset, count in column_fields(type(block_view)):
        for j in range(count):
            out.append(ctypes.string_at(base + offset + 8 * CAPACITY * j, 8 * nodes))
    return b"".join(out)
