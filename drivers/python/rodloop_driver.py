"""The driver contract in Python (docs/driver.md), written once — the loop
of ``services/runtime/src/driving.rs``: the command line the launcher starts a driver with,
the run's config, the lifeline (stdin, SIGTERM, dead peers), the topics of
``rodloop_transport.py`` in start-up order, the lockstep or real-time loop, the checks of every
command, the safe command when the loop breaks, the timing report, and the end.

A driver is a class with ``measure(k, m)`` (called every tick: if a sensor frame arrives at
tick k — ``config.frame_arriving(k)`` gives its capture tick, else ``None`` — fill the zeroed
``Measurement`` view ``m`` with it, its header stamped with
``config.sensor.stamp(m.header, k, config.dt, capture)``, and return ``True``; else return
``False``), ``truth(k, t)`` (fill the ``Truth`` view of tick k on the plant's grid,
``config.plant``; called only with ``services.truth = true``) and ``apply(command)`` (a
``Command`` view on the estimator's grid, ``config.model``, valid during the call, or ``None``:
no input) — the Rust trait ``Driver`` — handed to ``run(name, make_driver)``.
``replay_driver.py`` is the example.
"""

import argparse
import ctypes
import json
import math
import os
import signal
import sys
import threading
import time
import tomllib

import iceoryx2 as iox2

import rodloop_blocks as blocks
from rodloop_transport import (  # noqa: F401 — BadInput, Failed, Stopped are the API too
    BadBlock,
    BadInput,
    Failed,
    STARTUP_TIMEOUT_S,
    Stopped,
    Topic,
    node,
    listeners,
    subscribers,
)

# process.rs: exit codes
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_STOPPED = 3
EXIT_BAD_BLOCK = 4
# realtime: sleep until this long before a tick is due, then spin (driving.rs SLEEP_MARGIN)
SLEEP_MARGIN_S = 150e-6


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message):
        usage = " ".join(self.format_usage().split()[1:])
        raise BadInput(f"{message} (usage: {usage})")


def parse_args(prog, argv):
    """The arguments the launcher starts every driver with (process.rs ``ProcessArgs``)."""
    p = _OneLineParser(
        prog=prog,
        description="A rodloop driver: started by `rodloop run` with services.driver = this file.",
    )
    p.add_argument("--config", required=True, metavar="FILE", help="the run's config.toml")
    p.add_argument("--prefix", required=True, help="the run's iceoryx2 prefix")
    p.add_argument("--root", required=True, metavar="DIR", help="the run's iceoryx2 root folder")
    p.add_argument("--out", required=True, metavar="DIR", help="the run's output folder")
    p.add_argument("--core", type=int, metavar="N", help="pin this process to CPU N")
    p.add_argument("--realtime", action="store_true", help="tick on the wall clock at 1/dt")
    return p.parse_args(argv)


class Config:
    """The keys of the run's config.toml a driver needs (the launcher writes every key), and
    what follows from them as config.rs computes it: the grid of each topic (``plant``: Truth;
    ``model``, the estimator's: Estimate and Command; ``sensor``, the markers: Measurement) and
    the ticks a sensor frame arrives in (``frame_arriving``)."""

    def __init__(self, path):
        try:
            with open(path, "rb") as f:
                table = tomllib.load(f)
        except OSError as e:
            raise BadInput(f"--config {path}: {e.strerror}") from None
        except tomllib.TOMLDecodeError as e:
            raise BadInput(f"--config {path}: not TOML ({e})") from None

        def key(name, kind, check=None, accepted=""):
            value = table
            for part in name.split("."):
                value = value.get(part) if isinstance(value, dict) else None
            if value is None:
                raise BadInput(f"{path}: {name} is missing")
            if kind is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                raise BadInput(f"{path}: {name} = {value!r} is not a {kind.__name__}")
            if check is not None and not check(value):
                raise BadInput(f"{path}: {name} = {value!r} is out of range; accepted: {accepted}")
            return value

        grid = lambda n: 3 <= n <= blocks.CAPACITY  # noqa: E731
        positive = lambda x: math.isfinite(x) and x > 0  # noqa: E731
        at_least_0 = lambda x: math.isfinite(x) and x >= 0  # noqa: E731
        self.nodes = key("rod.nodes", int, grid, "3 to 161")
        self.length = key("rod.length", float, positive, "a positive number")
        self.model_nodes = key("estimator.nodes", int, grid, "3 to 161")
        self.model_length = key("estimator.rod.length", float, positive, "a positive number")
        self.dt = key("sim.dt", float, positive, "a positive number")
        self.duration = key("sim.duration", float, positive, "a positive number")
        self.rate_hz = key("sensor.rate_hz", float, at_least_0, "0 (every tick) or a rate")
        self.latency_ms = key("sensor.latency_ms", float, at_least_0, "0 or more")
        self.markers = self._markers(path, table.get("sensor", {}).get("markers"))
        self.estimator = key("estimator.enabled", bool)
        self.controller = key("control.enabled", bool)
        self.truth = key("services.truth", bool)
        self.record = key("services.record", str)
        self.peer_deadline_s = 1e-3 * key(
            "safety.peer_deadline_ms", float, positive, "a positive number"
        )
        self.safe_command = key(
            "safety.safe_command", str, lambda s: s in ("zero", "hold"), '"zero" or "hold"'
        )
        self.hold_ms = key("safety.hold_ms", float, lambda x: x >= 0, "0 or more")
        self.max_rejections = key("safety.max_rejections", int, lambda n: n >= 1, "1 or more")
        # blocks.rs Layout::plant, ::model, ::sensor
        self.plant = blocks.Layout.grid(self.nodes, self.length / (self.nodes - 1.0))
        self.model = blocks.Layout.grid(
            self.model_nodes, self.model_length / (self.model_nodes - 1.0)
        )
        self.sensor = blocks.Layout.markers(self.markers)

    def _markers(self, path, markers):
        """config.rs ``marker_arclengths``: a list as it is; a count M, evenly spaced on the
        plant's arm with the last at the tip (s = mL/M); 0, one at each free node of the
        estimator's grid."""
        accepted = "0 (the estimator's free nodes) to 161 markers, or a list of arclengths"
        if markers is None:
            raise BadInput(f"{path}: sensor.markers is missing")
        if isinstance(markers, list):
            ok = 1 <= len(markers) <= blocks.CAPACITY and all(
                isinstance(x, (int, float)) and not isinstance(x, bool)
                and math.isfinite(x) and 0 < x <= self.length
                for x in markers
            )
            if not ok:
                raise BadInput(
                    f"{path}: sensor.markers = {markers!r} is out of range; accepted: "
                    f"1 to 161 arclengths in (0, rod.length = {self.length}] m"
                )
            return [float(x) for x in markers]
        if not isinstance(markers, int) or isinstance(markers, bool):
            raise BadInput(f"{path}: sensor.markers = {markers!r} is not a count or a list")
        if not 0 <= markers <= blocks.CAPACITY:
            raise BadInput(
                f"{path}: sensor.markers = {markers} is out of range; accepted: {accepted}"
            )
        if markers == 0:
            n = self.model_nodes
            ds = self.model_length / (n - 1.0)
            return [i * ds for i in range(1, n)]
        return [i * self.length / markers for i in range(1, markers + 1)]

    def ticks(self):
        """config.rs ``ticks``: round(duration / dt), half away from zero."""
        return math.floor(self.duration / self.dt + 0.5)

    def frame_every(self):
        """config.rs ``frame_every``: ticks from one sensor frame to the next (1: every tick)."""
        if self.rate_hz > 0:
            return max(1, math.floor(1.0 / (self.rate_hz * self.dt) + 0.5))
        return 1

    def latency_ticks(self):
        """config.rs ``latency_ticks``: ticks from a frame's capture to its arrival."""
        return math.floor(self.latency_ms * 1e-3 / self.dt + 0.5)

    def frame_arriving(self, k):
        """config.rs ``frame_arriving``: the capture tick of the frame that arrives at tick k,
        or ``None`` when none does (frames are taken at the multiples of ``frame_every`` and
        arrive ``latency_ticks`` later)."""
        capture = k - self.latency_ticks()
        if capture < 0 or capture % self.frame_every() != 0:
            return None
        return capture


class Lifeline:
    """What the driver watches (process.rs ``Lifeline``): its stdin (the launcher closes it
    when the run is over, or is gone), SIGTERM/SIGINT from the launcher, and dead peers."""

    def __init__(self):
        self.terminated = False
        self.stdin_closed = threading.Event()
        self.go = threading.Event()
        self.publishers = {}
        self.iox_config = None
        self._looked = 0.0
        signal.signal(signal.SIGTERM, self._on_terminate)
        signal.signal(signal.SIGINT, self._on_terminate)
        threading.Thread(target=self._watch_stdin, daemon=True).start()

    def _on_terminate(self, *_):
        self.terminated = True

    def _watch_stdin(self):
        # the launcher's first line is `go` (every port of the run is there and checked); the
        # end of stdin is the end of the run
        try:
            seen = b""
            while True:
                chunk = os.read(0, 4096)
                if not chunk:
                    break
                if not self.go.is_set():
                    seen += chunk
                    if b"\n" in seen:
                        line = seen.split(b"\n", 1)[0].decode(errors="replace").split()
                        if line and line[0] == "go":
                            for word in line[1:]:
                                topic, _, pid = word.partition("=")
                                self.publishers[topic] = int(pid, 16)
                            self.go.set()
        except OSError:
            pass
        self.stdin_closed.set()

    def await_go(self, commands):
        """Waits for the launcher's ``go`` line (every port of the run is there and checked),
        which names each topic's publisher: ``commands`` then takes blocks of that publisher
        only (transport.rs ``go_line``)."""
        while not self.go.wait(1e-3):
            why = self.check()
            if why is not None:
                raise Stopped(why)
        if commands is not None:
            commands.publisher = self.publishers.get("command")

    def quick(self):
        if self.terminated:
            return "the launcher stopped the run"
        if self.stdin_closed.is_set():
            return "the launcher is gone"
        return None

    def check(self):
        why = self.quick()
        if why is not None or self.iox_config is None:
            return why
        now = time.monotonic()
        if now - self._looked < 2e-3:
            return None
        self._looked = now
        for state in iox2.Node.list(iox2.ServiceType.Ipc, self.iox_config):
            if isinstance(state, iox2.NodeState.Dead):
                details = state._0.details()
                name = f"the {details.name.as_str()}" if details is not None else "a peer"
                return f"{name} process died"
        return None


def _percentiles_us(ns):
    if not ns:
        return {"count": 0, "p50_us": 0.0, "p99_us": 0.0, "p999_us": 0.0, "p9999_us": 0.0,
                "max_us": 0.0}
    s = sorted(ns)
    at = lambda q: s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))] / 1e3  # noqa: E731
    return {"count": len(s), "p50_us": at(0.5), "p99_us": at(0.99), "p999_us": at(0.999),
            "p9999_us": at(0.9999), "max_us": s[-1] / 1e3}


def _write_hgrm(out, name, ns):
    """DIR/<name>.hgrm: the percentile distribution text of telemetry's hgrm.rs (HdrHistogram's
    `outputPercentileDistribution`, µs), at its quantile steps (5 a half distance), from the
    exact samples rather than HDR buckets."""
    s = sorted(ns)
    lines = [f"{'Value':>12} {'Percentile':>14} {'TotalCount':>10} {'1/(1-Percentile)':>14}", ""]
    if s:
        n = len(s)
        q, level = 0.0, 0
        while True:
            rank = min(n, max(1, math.ceil(q * n - 1e-9)))
            value = s[rank - 1] / 1e3
            if q >= 1.0 or rank == n:
                lines.append(f"{s[-1] / 1e3:>12.3f} {1.0:>2.12f} {n:>10}")
                break
            lines.append(f"{value:>12.3f} {q:>2.12f} {rank:>10} {1 / (1 - q):>14.2f}")
            step = 0.5 ** (level + 1) / 5
            q += step
            if q >= 1 - 0.5 ** (level + 1) - 1e-12:
                q, level = 1 - 0.5 ** (level + 1), level + 1
        mean = sum(s) / n / 1e3
        sd = math.sqrt(sum((x / 1e3 - mean) ** 2 for x in s) / n)
        lines.append(f"#[Mean    = {mean:>12.3f}, StdDeviation   = {sd:>12.3f}]")
        lines.append(f"#[Max     = {s[-1] / 1e3:>12.3f}, Total count    = {n:>12}]")
    with open(os.path.join(out, f"{name}.hgrm"), "w") as f:
        f.write("\n".join(lines) + "\n")


def _write_report(out, name, value):
    """DIR/<name>, whole or not at all (the launcher may read it the moment we end)."""
    path = os.path.join(out, name)
    staged = path + ".tmp"
    with open(staged, "w") as f:
        json.dump(value, f)
    os.replace(staged, path)


class _Loop:
    """The loop of driving.rs ``drive``: tick k publishes the frame that arrives at k, if one
    does (and Truth_k), then takes Command_k, checks it and applies it."""

    def __init__(self, args, config, driver, lifeline):
        self.args, self.config, self.driver, self.lifeline = args, config, driver, lifeline
        # what the driver writes in a tick without a frame (nothing, or a protocol error)
        self.no_frame = blocks.Measurement()
        self.critical_ns, self.period_ns = [], []
        self.misses = 0
        self.rejected = 0
        self.in_a_row = 0
        self.last_good = None
        self.start_ns = time.monotonic_ns()
        self.dt_ns = config.dt * 1e9
        self.last_publish = None

    def clock(self, k):
        """Tick k is due at start + k·dt: sleep to just before it, then spin; a late tick
        starts at once and the clock does not slip."""
        due = self.start_ns + k * self.dt_ns
        ahead = (due - time.monotonic_ns()) * 1e-9
        if ahead > SLEEP_MARGIN_S:
            time.sleep(ahead - SLEEP_MARGIN_S)
        while time.monotonic_ns() < due:
            pass

    def safe(self):
        """The safe command (``safety.safe_command``): the last good one held without its
        rates, or ``None`` (zero input)."""
        if self.config.safe_command == "hold" and self.last_good is not None:
            held = blocks.Command.from_buffer_copy(self.last_good)
            for c in (held.f_rate, held.l_rate):
                ctypes.memset(ctypes.addressof(c), 0, ctypes.sizeof(c))
            return held
        return None

    def tick(self, k, measurements, truths, commands):
        why = self.lifeline.quick()
        if why is not None:
            raise Stopped(why)
        if self.args.realtime:
            self.clock(k)
        published = time.monotonic_ns()
        if self.last_publish is not None:
            self.period_ns.append(published - self.last_publish)
        self.last_publish = published
        if self.config.frame_arriving(k) is not None:

            def frame(m):
                if not self.driver.measure(k, m):
                    raise Failed(
                        f"the driver has no frame at tick {k}, where the sensor's is due "
                        "(sensor.rate_hz, sensor.latency_ms)"
                    )

            measurements.send(frame)
        else:
            ctypes.memset(ctypes.addressof(self.no_frame), 0, ctypes.sizeof(self.no_frame))
            if self.driver.measure(k, self.no_frame):
                raise Failed(
                    f"the driver has a frame at tick {k}, where none is due "
                    "(sensor.rate_hz, sensor.latency_ms)"
                )
        if truths is not None:
            truths.send(lambda t: self.driver.truth(k, t))
        if k == self.config.ticks():
            return
        if commands is None:
            self.driver.apply(None)
            return
        timeout = STARTUP_TIMEOUT_S if k == 0 else self.config.peer_deadline_s
        sample, command = commands.next(k, timeout, self.lifeline)
        try:
            arrived = time.monotonic_ns()
            self.critical_ns.append(arrived - published)
            # the command for tick k must be in before tick k + 1 is due
            if self.args.realtime and arrived > self.start_ns + (k + 1) * self.dt_ns:
                self.misses += 1
            bad = blocks.first_not_finite(command, self.config.model.nodes)
            if bad is None:
                self.in_a_row = 0
                if self.config.safe_command == "hold":
                    self.last_good = blocks.Command.from_buffer_copy(command)
                self.driver.apply(command)
            else:
                # a command that is not finite is not applied: the safe command is, this tick
                self.rejected += 1
                self.in_a_row += 1
                if self.in_a_row >= self.config.max_rejections:
                    raise Failed(
                        f"{self.in_a_row} Command blocks in a row rejected "
                        f"(safety.max_rejections = {self.config.max_rejections}); the last: {bad}"
                    )
                self.driver.apply(self.safe())
        finally:
            sample.delete()

    def hold_safe(self, from_tick, reason):
        """The loop is broken: the safe command from ``from_tick`` on, for safety.hold_ms."""
        held = self.safe()
        hold = max(1, math.floor(self.config.hold_ms * 1e-3 / self.config.dt + 0.5))
        applied, refused = 0, None
        for j in range(hold):
            if self.args.realtime:
                self.clock(from_tick + j)
            try:
                self.driver.apply(held)
            except Exception as e:  # a driver that cannot apply it says so
                refused = str(e)
                break
            applied += 1
        return {"from_tick": from_tick, "ticks": applied, "refused": refused,
                "command": "hold" if held is not None else "zero", "reason": reason,
                "state": None}

    def report(self, out, safe):
        timing = {
            "ticks": self.config.ticks(),
            "realtime": self.args.realtime,
            "deadline_misses": self.misses,
            "scheduling": "SCHED_OTHER",
            "tick_period": _percentiles_us(self.period_ns),
            "critical_path": _percentiles_us(self.critical_ns),
            "rejected": {"command": self.rejected},
        }
        if safe is not None:
            timing["safe"] = safe
        _write_hgrm(out, "tick_period", self.period_ns)
        _write_hgrm(out, "critical_path", self.critical_ns)
        _write_report(out, "plant_timing.json", timing)


def drive(args, config, name, driver):
    """The driver's whole run over iceoryx2; raises ``Failed`` or ``Stopped`` when it breaks."""
    lifeline = Lifeline()
    if args.core is not None:
        try:
            os.sched_setaffinity(0, {args.core})
        except OSError:
            pass  # as the Rust roles: pinning is best effort
    node_, lifeline.iox_config = node(args.prefix, name, args.root)
    ports = []
    try:
        # every peer subscribes first and creates its publishers once their subscribers exist;
        # each topic on its grid (transport.rs Topics::open)
        commands = None
        if config.controller:
            commands = Topic(node_, blocks.Command, config.model).subscriber()
            ports.append(commands)
        def barrier(topic):
            roles = (config.estimator, config.controller)
            return subscribers(topic, *roles), listeners(topic, *roles)

        measurements = Topic(node_, blocks.Measurement, config.sensor).publisher_for(
            *barrier("Measurement"), lifeline
        )
        ports.append(measurements)
        truths = None
        if config.truth:
            truths = Topic(node_, blocks.Truth, config.plant).publisher_for(
                *barrier("Truth"), lifeline
            )
            ports.append(truths)
        lifeline.await_go(commands)
        run = _Loop(args, config, driver, lifeline)
        broken = None
        for k in range(config.ticks() + 1):
            try:
                run.tick(k, measurements, truths, commands)
            except Exception as e:  # noqa: BLE001 — every failure breaks the loop alike
                if not isinstance(e, (Failed, Stopped, BadBlock)):
                    e = Failed(f"{type(e).__name__}: {e}")
                # our failure, unless a peer or the launcher is gone
                why = lifeline.check()
                if isinstance(e, Failed) and why is not None:
                    e = Stopped(f"{why} ({e})")
                broken = (k, e)
                break
        safe = run.hold_safe(broken[0], str(broken[1])) if broken else None
        run.report(args.out, safe)
        if broken is not None:
            raise broken[1]
        # keep the publishers open until the launcher has every block: it closes our stdin
        while lifeline.quick() is None:
            time.sleep(1e-3)
    finally:
        # the ports before the node (the node is released when the process ends)
        for p in reversed(ports):
            p.delete()


def run(name, make_driver, argv=None):
    """A driver process's main: parses the launcher's arguments, reads the config, makes the
    driver (``make_driver(config)``, which raises ``BadInput`` for what it cannot run with)
    and drives it; ends with one line on stderr and the contract's exit code."""
    try:
        args = parse_args(name, sys.argv[1:] if argv is None else argv)
        config = Config(args.config)
        if not os.path.isdir(args.out):
            raise BadInput(f"--out {args.out}: not a folder")
        driver = make_driver(config)
        drive(args, config, name, driver)
    except BadInput as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    except Failed as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        sys.exit(EXIT_FAILED)
    except Stopped as e:
        print(f"{name}: stopped: {e}", file=sys.stderr)
        sys.exit(EXIT_STOPPED)
    except BadBlock as e:
        print(f"{name}: bad block from {e.peer}: {e}", file=sys.stderr)
        sys.exit(EXIT_BAD_BLOCK)
    except Exception as e:  # noqa: BLE001 — iceoryx2's own errors: one line, not a traceback
        print(f"{name}: error: {type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(EXIT_FAILED)
    sys.exit(0)
