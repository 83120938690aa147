"""The block contract in Python: ctypes mirrors of the blocks of ``shared/src/blocks.rs``.

This is the one file that mirrors the Rust blocks. Each class has the iceoryx2 type name of its
Rust struct (``type_name()``: the Python bindings open a service only with the same name, size
and alignment), the same fields in the same order, and so the same offsets. ``rodloop blocks``
prints the Rust layout, and ``tests/e2e/python_driver.rs`` fails when this file disagrees with
it (``tests/python/check_blocks.py``): a change of a block in Rust is fixed here.

Beside the mirrors: the grid a block is on (``Layout``: a node grid, count and spacing, or a
set of markers at arclengths), whose layout hash every block's header carries and whose
``Layout.describe()`` is every topic's ``rodloop.contract`` attribute; the header's stamp and
check (``Layout.stamp``, ``Layout.check``); and the record's encoding of a block
(``decode_into``, ``encode``; ``run.mcap`` stores each block as its header and the used entries
of each column, little-endian).
"""

import ctypes
import decimal
import math
import struct
import sys

import blake3

# blocks.rs: CAPACITY (config::MAX_NODES) and VERSION
CAPACITY = 161
VERSION = 3

if sys.byteorder != "little":  # the blocks travel in the host's order, the record is LE
    raise ImportError("rodloop's blocks are little-endian; this host is big-endian")

Column = ctypes.c_double * CAPACITY


def _columns(count):
    return Column * count


class Header(ctypes.Structure):
    """What every block starts with: the tick k it is published in, the tick its content was
    captured at (a sensor frame's: k minus the sensor's latency; k for every other block), its
    time k·dt, the entries of its grid (nodes, or a Measurement's markers), the version, the
    grid's layout hash and its node spacing ds (0 for a Measurement)."""

    _fields_ = [
        ("tick", ctypes.c_uint64),
        ("capture", ctypes.c_uint64),
        ("time", ctypes.c_double),
        ("nodes", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("layout", ctypes.c_uint64),
        ("ds", ctypes.c_double),
    ]

    @staticmethod
    def type_name():
        return "rodloop::Header::v3"


class Measurement(ctypes.Structure):
    """One sensor frame: the markers' arclengths on the arm, s[0][marker] (m), and their
    noisy positions, y[axis][marker] (m). Published only in the tick a frame arrives."""

    _fields_ = [("header", Header), ("s", _columns(1)), ("y", _columns(3))]

    @staticmethod
    def type_name():
        return "rodloop::Measurement::v3"


class Imu(ctypes.Structure):
    """One IMU frame: the IMUs' arclengths on the arm, s[0][imu] (m), their gyros' angular
    velocity w[axis][imu] (rad/s) and their accelerometers' specific force f[axis][imu]
    (m/s², Rᵀ(a − g)), both in the section's body frame. Published in the tick a sample
    arrives (docs/driver.md, "IMU frames")."""

    _fields_ = [("header", Header), ("s", _columns(1)), ("w", _columns(3)), ("f", _columns(3))]

    @staticmethod
    def type_name():
        return "rodloop::Imu::v3"


class Truth(ctypes.Structure):
    """The arm's actual state on the plant's grid: p, R (entry k is row k//3, column k%3),
    v (global), ω (body)."""

    _fields_ = [
        ("header", Header),
        ("p", _columns(3)),
        ("r", _columns(9)),
        ("v", _columns(3)),
        ("w", _columns(3)),
    ]

    @staticmethod
    def type_name():
        return "rodloop::Truth::v3"


class Estimate(ctypes.Structure):
    """The estimate after tick k's update on the estimator's grid, with its edge strains q̂
    and û (entry j belongs to the edge from node j to j + 1) and the material of the model
    behind it at each node: factors of ``estimator.rod``'s bending stiffness and density (1
    where the filter does not estimate them), and the filter's uncertainty at each node: the
    3 × 3 covariance of the position error (m², ``p_cov``) and of the body-frame rotation error
    (rad², ``r_cov``), each as its 6 unique entries xx, yy, zz, xy, xz, yz (``COVARIANCE_ENTRIES``;
    zero at the base)."""

    _fields_ = [
        ("header", Header),
        ("p", _columns(3)),
        ("r", _columns(9)),
        ("v", _columns(3)),
        ("w", _columns(3)),
        ("q", _columns(3)),
        ("u", _columns(3)),
        ("material", _columns(2)),
        ("p_cov", _columns(6)),
        ("r_cov", _columns(6)),
    ]

    @staticmethod
    def type_name():
        return "rodloop::Estimate::v3"


class Command(ctypes.Structure):
    """Force f (N/m, world frame) and moment l (N·m/m, body frame) densities at the nodes of
    the estimator's grid over tick k, and their rates: f(τ) = f + ḟτ for τ in [0, dt).
    Piecewise linear in s between the nodes: an arm on another grid maps them onto its own
    (``shared/src/grids.rs`` ``LoadMap``)."""

    _fields_ = [
        ("header", Header),
        ("f", _columns(3)),
        ("l", _columns(3)),
        ("f_rate", _columns(3)),
        ("l_rate", _columns(3)),
    ]

    @staticmethod
    def type_name():
        return "rodloop::Command::v3"


BLOCKS = (Header, Measurement, Imu, Truth, Estimate, Command)
# the blocks whose sizes the layout hash covers (blocks.rs ``layout_hash``; Imu's layouts add
# its size of their own, ``Layout.imus``)
HASHED_BLOCKS = (Header, Measurement, Truth, Estimate, Command)

# (row, column) of each of Estimate.p_cov's (and r_cov's) six columns in the 3 × 3 covariance
COVARIANCE_ENTRIES = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def covariance(block, field, i):
    """Node i's 3 × 3 covariance (a list of rows) from an Estimate's ``p_cov`` or ``r_cov``."""
    columns = getattr(block, field)
    out = [[0.0] * 3 for _ in range(3)]
    for k, (a, b) in enumerate(COVARIANCE_ENTRIES):
        out[a][b] = out[b][a] = columns[k][i]
    return out


def column_fields(block):
    """The block's column groups after the header: (name, offset, columns), in wire order."""
    out = []
    for name, ctype in block._fields_[1:]:
        out.append((name, getattr(block, name).offset, ctype._length_))
    return out


def column_count(block):
    return sum(count for _, _, count in column_fields(block))


def layout_hash(nodes, places):
    """blocks.rs ``layout_hash``: BLAKE3 of b"rodloop blocks", the version, entry count,
    capacity and every block's size as little-endian u64, then the bits of what places the
    entries (a grid: its node spacing; markers: each arclength) as LE u64; its first 8 bytes
    read as a LE u64."""
    h = blake3.blake3(b"rodloop blocks")
    for x in (VERSION, nodes, CAPACITY) + tuple(ctypes.sizeof(b) for b in HASHED_BLOCKS):
        h.update(struct.pack("<Q", x))
    for x in places:
        h.update(struct.pack("<d", x))
    return struct.unpack("<Q", h.digest()[:8])[0]


def rust_display(x):
    """An f64 as Rust's ``{}`` prints it: the shortest digits that read back to it, never an
    exponent, no ``.0`` on a whole number (0.025, 0.00001, 3)."""
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    text = format(decimal.Decimal(repr(x)), "f")
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    return text


class Layout:
    """The grid a block is on, as the blocks see it (blocks.rs ``Layout``): a node grid (count
    and spacing) or a set of markers, with its layout hash, computed once; stamps and checks
    headers. ``Layout.grid(nodes, ds)``, ``Layout.markers(s)``."""

    def __init__(self, nodes, ds, hash_):
        self.nodes, self.ds, self.hash = nodes, ds, hash_

    @classmethod
    def grid(cls, nodes, ds):
        """The grid of ``nodes`` nodes spaced ``ds`` apart (Truth, Estimate, Command)."""
        return cls(nodes, float(ds), layout_hash(nodes, [float(ds)]))

    @classmethod
    def markers(cls, s):
        """The markers at arclengths ``s`` (Measurement)."""
        s = [float(x) for x in s]
        return cls(len(s), 0.0, layout_hash(len(s), s))

    @classmethod
    def imus(cls, s):
        """The IMUs at arclengths ``s`` (Imu): the hash of the places -1 (the IMUs' tag) and
        ``s``, XOR the Imu block's size (blocks.rs ``Layout::imus``)."""
        s = [float(x) for x in s]
        return cls(len(s), 0.0, layout_hash(len(s), [-1.0] + s) ^ ctypes.sizeof(Imu))

    def describe(self):
        """What a peer expects of a topic on this grid: its ``rodloop.contract`` attribute."""
        if self.ds == 0.0:
            return f"block version {VERSION}, {self.nodes} markers, layout {self.hash:016x}"
        return (
            f"block version {VERSION}, {self.nodes} nodes {rust_display(self.ds)} m apart, "
            f"layout {self.hash:016x}"
        )

    def stamp(self, header, tick, dt, capture=None):
        """The header of tick ``tick`` (time tick·dt) whose content was captured at tick
        ``capture`` (``tick`` if not given: every block but a late sensor frame)."""
        header.tick = tick
        header.capture = tick if capture is None else capture
        header.time = float(tick) * dt
        header.nodes = self.nodes
        header.version = VERSION
        header.layout = self.hash
        header.ds = self.ds

    def check(self, header, what, tick):
        """``None`` if ``header`` fits this grid and is the block of ``tick``, else what differs
        (as blocks.rs ``Layout::check`` says it)."""
        if header.version != VERSION:
            return (
                f"{what} block of version {header.version}, this build reads version {VERSION}"
            )
        if header.nodes != self.nodes or header.layout != self.hash:
            theirs = Layout(header.nodes, header.ds, header.layout)
            return f"{what} block of {theirs.describe()}; this run's is {self.describe()}"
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


# blocks.rs HEADER_BYTES: the encoded header is the header's memory (no padding in it)
HEADER_BYTES = ctypes.sizeof(Header)
assert HEADER_BYTES == 48


def encoded_nodes(block, data):
    """The node count of a recorded block, checked against its length."""
    if len(data) < HEADER_BYTES:
        raise ValueError(f"a block of {len(data)} bytes is cut short")
    nodes = struct.unpack_from("<I", data, 24)[0]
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
