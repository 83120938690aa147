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
import os
import struct
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

try:
    import mcap.reader  # noqa: E402, F401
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


def read_record(path):
    """The recorded frames of ``path``, each with the tick it arrived in (the first 8 bytes of
    its encoding: one per tick, or fewer — the sensor's rate and latency), its Truth blocks in
    tick order, the Truth's ``every_ticks``, and why the record ends early if it does (a killed
    run's last chunk) — services/replay/src/lib.rs ``Recording::open``."""
    frames, truths = [], []
    truth_every, cut_short = 1, None
    try:
        f = open(path, "rb")
    except OSError as e:
        raise BadInput(f"services.record = `{path}`: {e.strerror}") from None
    with f:
        try:
            for _, channel, message in mcap.reader.NonSeekingReader(f).iter_messages(
                topics=list(TOPICS)
            ):
                measurement = channel.topic == "/rodloop/measurement"
                which = frames if measurement else truths
                if not measurement and "every_ticks" in channel.metadata:
                    every = channel.metadata["every_ticks"]
                    if not every.isdigit() or int(every) < 1:
                        raise BadInput(
                            f"{path}: /rodloop/truth every_ticks = `{every}` is not a count"
                        )
                    truth_every = int(every)
                if message.sequence != len(which):
                    raise BadInput(
                        f"{path}: {channel.topic} message {message.sequence} where "
                        f"{len(which)} was due"
                    )
                if measurement:
                    if len(message.data) < 8:
                        raise BadInput(
                            f"{path}: {channel.topic} message {message.sequence} is cut short"
                        )
                    frames.append((struct.unpack_from("<Q", message.data)[0], message.data))
                else:
                    truths.append(message.data)
        except BadInput:
            raise
        except Exception as e:  # noqa: BLE001 — the mcap reader's errors
            if not frames:
                raise BadInput(f"services.record = `{path}`: not a run record ({e})") from None
            cut_short = str(e) or type(e).__name__
    # a run whose driver had no Truth (services.truth = false) recorded frames only; one
    # recorded with output.record_every > 1 has the Truth of every so many ticks
    if truth_every > 1:
        truths = []
    framed = frames[-1][0] + 1 if frames else 0
    if cut_short is not None and truths:
        # the last complete tick: every block of it was written
        complete = min(framed, len(truths))
        frames = [(k, data) for k, data in frames if k < complete]
        del truths[complete:]
    framed = frames[-1][0] + 1 if frames else 0
    if not frames or (truths and framed > len(truths)):
        raise BadInput(
            f"{path}: {len(frames)} frames to tick {framed} and {len(truths)} truths: not the "
            "record of a run (the frames of the sensor, and a truth for every tick or none)"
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
