#!/usr/bin/env python3
"""A rodloop driver in Python: plays the Measurement (and Truth) blocks of a recorded run
(``services.record``, a ``run.mcap``) back tick by tick and consumes the commands — the Rust
``rodloop role replay`` on the PyPI iceoryx2 bindings. Run it as the driver of a run:

    rodloop run --set services.driver=drivers/python/replay_driver.py \\
                --set services.record=runs/<earlier run>/run.mcap

(README, "Writing a hardware driver"). A driver for an arm replaces ``ReplayDriver``'s three
methods with the arm's sensors and actuators.
"""

import ctypes
import os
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

TOPICS = {"/rodloop/measurement": "measurements", "/rodloop/truth": "truths"}


def read_record(path):
    """The recorded Measurement and Truth blocks of ``path`` in tick order, the Truth's
    ``every_ticks``, and why the record ends early if it does (a killed run's last chunk)."""
    found = {"measurements": [], "truths": []}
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
                which = found[TOPICS[channel.topic]]
                if channel.topic == "/rodloop/truth" and "every_ticks" in channel.metadata:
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
                which.append(message.data)
        except BadInput:
            raise
        except Exception as e:  # noqa: BLE001 — the mcap reader's errors
            if not found["measurements"]:
                raise BadInput(f"services.record = `{path}`: not a run record ({e})") from None
            cut_short = str(e) or type(e).__name__
    measurements, truths = found["measurements"], found["truths"]
    if truth_every > 1:
        truths = []
    if cut_short is not None and truths:
        complete = min(len(measurements), len(truths))
        del measurements[complete:], truths[complete:]
    if not measurements or (truths and len(truths) != len(measurements)):
        raise BadInput(
            f"{path}: {len(measurements)} measurements and {len(truths)} truths: not the record "
            "of a run (one measurement per tick, and a truth for each or none)"
        )
    return measurements, truths, truth_every, cut_short


class ReplayDriver:
    """The driver: measure and truth give the recorded blocks; apply consumes the command (a
    recording cannot be steered; the launcher records it)."""

    def __init__(self, config):
        path = config.record
        if not path:
            raise BadInput(
                "services.record is empty: set it to the run.mcap to play back "
                "(--set services.record=DIR/run.mcap)"
            )
        self.measurements, self.truths, every, cut_short = read_record(path)
        if config.truth and not self.truths:
            raise BadInput(
                f"{path} holds no Truth (its run's driver had none): replay it with "
                "services.truth = false"
                if every == 1
                else f"{path} holds the Truth of every {every}th tick only (its run had "
                f"output.record_every = {every}): replay it with services.truth = false, or "
                "record the run with output.record_every = 1"
            )
        if len(self.measurements) < config.ticks() + 1:
            held = len(self.measurements) - 1
            short = f" (cut short: {cut_short})" if cut_short else ""
            raise BadInput(
                f"{path} holds ticks 0 to {held}{short}; this run needs {config.ticks() + 1} "
                f"(sim.duration = {config.duration} s): set sim.duration at most "
                f"{held * config.dt} s"
            )
        self.layout = blocks.Layout(config.nodes)
        # a record of another grid or build is refused before the run starts
        first = blocks.Measurement()
        try:
            blocks.decode_into(ctypes.addressof(first), blocks.Measurement, self.measurements[0])
        except ValueError as e:
            raise BadInput(f"{path}: {e}") from None
        wrong = self.layout.check(first.header, "recorded Measurement", 0)
        if wrong is not None:
            raise BadInput(f"{path}: {wrong}")

    def _play(self, recorded, what, k, block_view):
        try:
            blocks.decode_into(ctypes.addressof(block_view), type(block_view), recorded[k])
        except ValueError as e:
            raise rodloop_driver.Failed(f"recorded {what} of tick {k}: {e}") from None
        wrong = self.layout.check(block_view.header, f"recorded {what}", k)
        if wrong is not None:
            raise rodloop_driver.Failed(wrong)

    def measure(self, k, m):
        self._play(self.measurements, "Measurement", k, m)

    def truth(self, k, t):
        self._play(self.truths, "Truth", k, t)

    def apply(self, command):
        pass


if __name__ == "__main__":
    rodloop_driver.run("replay", ReplayDriver)
