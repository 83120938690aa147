#!/usr/bin/env python3
"""A rodloop driver in Python: plays the sensor frames (Measurement blocks, in the ticks they
arrived in) and the Truth blocks of a recorded run (``services.record``, a ``run.mcap``) back
tick by tick and consumes the commands — the Rust
``rodloop role replay`` on the PyPI iceoryx2 bindings. Run it as the driver of a run:

    rodloop run --set services.driver=drivers/python/replay_driver.py \\
                --set services.record=runs/<earlier run>/run.mcap

(docs/driver.md). A driver for an arm replaces ``ReplayDriver``'s three
methods with the arm's sensors and actuators.
"""

import ctypes
import io
import os
import struct
import sys
import zlib

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

try:
    import zstandard  # noqa: E402
    from mcap.data_stream import ReadDataStream  # noqa: E402
    from mcap.records import Channel  # noqa: E402
    import rodloop_blocks as blocks  # noqa: E402
    import rodloop_driver  # noqa: E402
    from rodloop_driver import BadInput  # noqa: E402
except ImportError as e:
    print(
        f"replay: error: {e.msg}: this driver needs the packages of drivers/python/"
        "requirements.txt (python3 -m venv .venv && .venv/bin/pip install -r "
        "drivers/python/requirements.txt, then run with .venv/bin first on PATH)",
        file=sys.stderr,
    )
    sys.exit(2)

TOPICS = ("/rodloop/measurement", "/rodloop/truth")

# the MCAP specification's (mcap.dev/spec): the magic, and the opcodes a scan tells apart
MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x02, 0x04, 0x05, 0x06, 0x0F
# a chunk whose writer never came back to fill its length in (the Rust writer's placeholder)
UNFINISHED = 2**64 - 1
# the footer record and the closing magic: opcode, length 20, its fields, magic
FOOTER_BYTES = 1 + 8 + 20 + 8
# the largest uncompressed chunk a scan unpacks (the writer's are under a MiB)
MAX_CHUNK = 1 << 30


class Scan:
    """A record read as the MCAP specification lays it out, from its start, every CRC it has
    checked: iterating yields each record's (opcode, body) in file order, a chunk's records in
    place of the chunk once its CRC is checked; the data section's CRC is checked at its end.
    A record cut short (a killed run, a full disk: no data end, no footer) is read to its last
    complete record and ``cut`` then says why it ends; in a record that ends with its footer,
    a record that runs past the end is a corruption. A corruption raises ``BadInput`` naming
    the chunk — services/replay/src/scan.rs ``scan``, the Rust twin."""

    def __init__(self, path):
        self.path, self.cut = path, None

    def __iter__(self):
        path = self.path
        try:
            f = open(path, "rb")
        except OSError as e:
            raise BadInput(f"services.record = `{path}`: {e.strerror}") from None
        with f:
            size = os.fstat(f.fileno()).st_size
            complete = False
            if size >= 8 + FOOTER_BYTES:
                f.seek(size - FOOTER_BYTES)
                tail = f.read(FOOTER_BYTES)
                complete = (
                    tail[0] == OP_FOOTER
                    and struct.unpack_from("<Q", tail, 1)[0] == 20
                    and tail[29:] == MAGIC
                )
                f.seek(0)
            if f.read(8) != MAGIC:
                raise BadInput(
                    f"{path}: not a run record: not an MCAP file (it does not begin with the MCAP magic)"
                )
            crc, at, chunk = zlib.crc32(MAGIC), 8, 0
            while True:
                left = size - at
                why = None
                if left == 0:
                    why = "it ends without its data end and footer (cut short)"
                elif left < 9:
                    why = "a record's opcode and length are cut short"
                else:
                    head = f.read(9)
                    op, n = struct.unpack("<BQ", head)
                    if op == OP_CHUNK and n == UNFINISHED:
                        why = f"chunk {chunk} was never finished"
                    elif n > left - 9:
                        why = f"a record (opcode {op:#04x}) of {n} bytes runs past the end of the file"
                if why is not None:
                    if complete:
                        raise BadInput(
                            f"{path}: corrupted: {why} at byte {at}, in a record that ends "
                            "with its footer"
                        )
                    self.cut = f"{why}; read to byte {at}"
                    return
                if op == OP_DATA_END:
                    self._data_end(f, at, n, crc, size)
                    return
                body = f.read(n)
                crc = zlib.crc32(body, zlib.crc32(head, crc))
                if op == OP_CHUNK:
                    try:
                        records = unpack_chunk(body)
                    except ValueError as e:
                        raise BadInput(
                            f"{path}: corrupted: chunk {chunk} (at byte {at}): {e}"
                        ) from None
                    i = 0
                    while i < len(records):
                        if len(records) - i < 9:
                            raise BadInput(f"{path}: corrupted: a record in chunk {chunk} is cut short")
                        rop, rn = struct.unpack_from("<BQ", records, i)
                        if rn > len(records) - i - 9:
                            raise BadInput(
                                f"{path}: corrupted: a record in chunk {chunk} runs past the chunk"
                            )
                        yield rop, records[i + 9 : i + 9 + rn]
                        i += 9 + rn
                    chunk += 1
                else:
                    yield op, body
                at += 9 + n

    def _data_end(self, f, at, n, computed, size):
        """The data end record at ``at``: its CRC against ``computed`` (of every byte before
        it), then the summary section's, from the footer."""
        path = self.path
        if n < 4:
            raise BadInput(f"{path}: corrupted: the data end record at byte {at} is {n} bytes")
        (saved,) = struct.unpack("<I", f.read(4))
        if saved not in (0, computed):
            raise BadInput(
                f"{path}: corrupted: the data section's CRC is {computed:08x}, its data end "
                f"record (at byte {at}) says {saved:08x}"
            )
        if size < FOOTER_BYTES:
            return
        footer = size - FOOTER_BYTES
        f.seek(footer + 9)
        start, _, saved = struct.unpack("<QQI", f.read(20))
        if start == 0 or saved == 0:
            return
        if start > footer:
            raise BadInput(
                f"{path}: corrupted: the footer's summary start {start} is past the footer"
            )
        f.seek(start)
        computed = zlib.crc32(f.read(size - 12 - start))
        if computed != saved:
            raise BadInput(
                f"{path}: corrupted: the summary section's CRC is {computed:08x}, its footer "
                f"says {saved:08x}"
            )


def unpack_chunk(body):
    """A chunk's records, uncompressed, their CRC checked (ValueError says what is wrong)."""
    if len(body) < 32:
        raise ValueError("its header is cut short")
    size, crc, name_len = struct.unpack_from("<QII", body, 16)
    if len(body) < 40 + name_len:
        raise ValueError("its header is cut short")
    name = body[32 : 32 + name_len]
    (records_len,) = struct.unpack_from("<Q", body, 32 + name_len)
    records = body[40 + name_len : 40 + name_len + records_len]
    if len(records) != records_len:
        raise ValueError(f"its records' length {records_len} runs past the chunk")
    if size > MAX_CHUNK:
        raise ValueError(f"its uncompressed size {size} is not a chunk's")
    if name == b"zstd":
        try:
            records = zstandard.ZstdDecompressor().decompress(records, max_output_size=size)
        except zstandard.ZstdError as e:
            raise ValueError(f"its zstd data does not decompress: {e}") from None
    elif name != b"":
        raise ValueError(
            f"its compression `{name.decode(errors='replace')}` is not one rodloop writes "
            '("" or "zstd")'
        )
    if len(records) != size:
        raise ValueError(
            f"its records are {len(records)} bytes uncompressed where its header says {size}"
        )
    computed = zlib.crc32(records)
    if crc != 0 and crc != computed:
        raise ValueError(f"its CRC is {computed:08x} where its header says {crc:08x}")
    return records


def read_record(path):
    """The recorded frames of ``path``, each with the tick it arrived in (the first 8 bytes of
    its encoding: one per tick, or fewer — the sensor's rate and latency), its Truth blocks in
    tick order, the Truth's ``every_ticks``, and why the record ends early if it does (a killed
    run's last chunk, a full disk) — services/replay/src/lib.rs ``Recording::open``."""
    frames, truths = [], []
    truth_every = 1
    topics = {}  # channel id: its topic, for the two a replay reads
    scan = Scan(path)
    for op, body in scan:
        if op == OP_CHANNEL:
            try:
                channel = Channel.read(ReadDataStream(io.BytesIO(body)))
            except Exception as e:  # noqa: BLE001 — the mcap parser's errors
                raise BadInput(f"{path}: corrupted: a channel record: {e!r}") from None
            if channel.topic in TOPICS:
                topics[channel.id] = channel.topic
            if channel.topic == "/rodloop/truth" and "every_ticks" in channel.metadata:
                every = channel.metadata["every_ticks"]
                if not every.isdigit() or int(every) < 1:
                    raise BadInput(
                        f"{path}: /rodloop/truth every_ticks = `{every}` is not a count"
                    )
                truth_every = int(every)
            continue
        if op != OP_MESSAGE:
            continue
        if len(body) < 22:
            raise BadInput(f"{path}: corrupted: a message record of {len(body)} bytes")
        channel_id, sequence = struct.unpack_from("<HI", body)
        topic = topics.get(channel_id)
        if topic is None:
            continue
        data = body[22:]
        measurement = topic == "/rodloop/measurement"
        which = frames if measurement else truths
        if sequence != len(which):
            raise BadInput(f"{path}: {topic} message {sequence} where {len(which)} was due")
        if measurement:
            if len(data) < 8:
                raise BadInput(f"{path}: {topic} message {sequence} is cut short")
            frames.append((struct.unpack_from("<Q", data)[0], data))
        else:
            truths.append(data)
    cut_short = scan.cut
    # a run whose driver had no Truth (services.truth = false) recorded frames only; one
    # recorded with output.record_every > 1 has the Truth of every so many ticks
    if truth_every > 1:
        truths = []
    framed = frames[-1][0] + 1 if frames else 0
    if truths:
        # the last complete tick: every block of it was written (a record cut short, or ended
        # early and closed by its recorder, may end between a frame and its truth)
        complete = min(framed, len(truths)) if cut_short is not None else len(truths)
        frames = [(k, data) for k, data in frames if k < complete]
        del truths[complete:]
    framed = frames[-1][0] + 1 if frames else 0
    if not frames or (truths and framed > len(truths)):
        short = f" (cut short: {cut_short})" if cut_short else ""
        raise BadInput(
            f"{path}: {len(frames)} frames to tick {framed} and {len(truths)} truths{short}: "
            "not the record of a run (the frames of the sensor, and a truth for every tick or "
            "none)"
        )
    return frames, truths, truth_every, cut_short


class ReplayDriver:
    """The driver: measure and truth give the recorded blocks (a frame in the ticks the
    recorded run had one in); apply consumes the command (a recording cannot be steered; the
    launcher records it)."""

    def __init__(self, config):
        path = config.record
        if not path:
            raise BadInput(
                "services.record is empty: set it to the run.mcap to play back "
                "(--set services.record=DIR/run.mcap)"
            )
        frames, self.truths, every, cut_short = read_record(path)
        self.frames = dict(frames)
        if config.truth and not self.truths:
            raise BadInput(
                f"{path} holds no Truth (its run's driver had none): replay it with "
                "services.truth = false"
                if every == 1
                else f"{path} holds the Truth of every {every}th tick only (its run had "
                f"output.record_every = {every}): replay it with services.truth = false, or "
                "record the run with output.record_every = 1"
            )
        ticks = len(self.truths) if self.truths else frames[-1][0] + 1
        if ticks < config.ticks() + 1:
            short = f" (cut short: {cut_short})" if cut_short else ""
            raise BadInput(
                f"{path} holds ticks 0 to {ticks - 1}{short}; this run needs "
                f"{config.ticks() + 1} (sim.duration = {config.duration} s): set sim.duration "
                f"at most {(ticks - 1) * config.dt} s"
            )
        self.plant, self.sensor = config.plant, config.sensor
        # a record of another sensor (markers, rate, latency) is refused before the run starts
        first_tick, first_data = frames[0]
        first = blocks.Measurement()
        try:
            blocks.decode_into(ctypes.addressof(first), blocks.Measurement, first_data)
        except ValueError as e:
            raise BadInput(f"{path}: {e}") from None
        wrong = self.sensor.check(first.header, "recorded Measurement", first_tick)
        if wrong is not None:
            raise BadInput(f"{path}: {wrong}")
        for k in range(config.ticks() + 1):
            due, held = config.frame_arriving(k) is not None, k in self.frames
            if due != held:
                raise BadInput(
                    f"{path} has {'no' if due else 'a'} frame at tick {k}, where this run's "
                    f"sensor has {'one' if due else 'none'} (sensor.rate_hz = {config.rate_hz}, "
                    f"sensor.latency_ms = {config.latency_ms}): replay it with the sensor "
                    "settings of its run"
                )

    def _play(self, data, what, k, grid, block_view):
        try:
            blocks.decode_into(ctypes.addressof(block_view), type(block_view), data)
        except ValueError as e:
            raise rodloop_driver.Failed(f"recorded {what} of tick {k}: {e}") from None
        wrong = grid.check(block_view.header, f"recorded {what}", k)
        if wrong is not None:
            raise rodloop_driver.Failed(wrong)

    def measure(self, k, m):
        data = self.frames.get(k)
        if data is None:
            return False
        self._play(data, "Measurement", k, self.sensor, m)
        return True

    def truth(self, k, t):
        self._play(self.truths[k], "Truth", k, self.plant, t)

    def apply(self, command):
        pass


if __name__ == "__main__":
    rodloop_driver.run("replay", ReplayDriver)
