"""A stranger to a run, on the PyPI iceoryx2 bindings (tests/e2e/doors.rs): it tries what the
loop must not let it do, and prints one JSON line of what happened.

    intruder.py observe PREFIX ROOT SECONDS   subscribe to the observer copy of rodloop/command,
                                              take one block and never read again; then try a
                                              loop subscriber too
    intruder.py squat PREFIX ROOT SECONDS     create rodloop/command in the run's domain before
                                              the run and publish forged commands on it
    intruder.py rogue PREFIX ROOT SECONDS     wait for the run's rodloop/command, take its
                                              publisher slot and publish forged commands

PREFIX and ROOT are the run's domain (``rodloop run --prefix``; ROOT is
/tmp/rodloop-<uid>/<PREFIX>). The script ends after SECONDS.
"""

import ctypes
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "drivers", "python"))

import iceoryx2 as iox2  # noqa: E402

import rodloop_blocks as blocks  # noqa: E402

FORGED = 1e12  # N/m: what a forged command asks of the arm


def node(prefix, root):
    iox2.set_log_level(iox2.LogLevel.Fatal)
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(prefix)
    config.global_cfg.root_path = iox2.Path.new(root.rstrip("/") + "/")
    return (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new("intruder"))
        .config(config)
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )


def forge(publisher, tick):
    sample = publisher.loan_uninit()
    ctypes.memset(sample.payload_ptr, 0, ctypes.sizeof(blocks.Command))
    view = blocks.Command.from_address(sample.payload_ptr)
    view.header.tick = tick
    view.header.capture = tick
    view.header.nodes = 21
    for i in range(21):
        view.f[1][i] = FORGED
    sample.assume_init().send()


def observe(prefix, root, seconds):
    result = {"observer": None, "loop_subscriber": None}
    deadline = time.monotonic() + seconds
    n = None
    held = []
    while time.monotonic() < deadline and result["observer"] is None:
        try:
            n = n or node(prefix, root)
            service = (
                n.service_builder(iox2.ServiceName.new("rodloop/observe/command"))
                .publish_subscribe(blocks.Command)
                .open()
            )
            held.append(service.subscriber_builder().create())
            result["observer"] = "subscribed"
        except Exception as e:  # noqa: BLE001 — not there yet
            result["observer_error"] = repr(e)
            time.sleep(0.005)
    # once the loop runs (the first observed block; the only one this monitor ever takes)
    while held and time.monotonic() < deadline:
        sample = held[0].receive()
        if sample is not None:
            sample.delete()
            break
        time.sleep(0.001)
    if n is not None:
        try:
            loop = (
                n.service_builder(iox2.ServiceName.new("rodloop/command"))
                .publish_subscribe(blocks.Command)
                .open()
            )
            held.append(loop.subscriber_builder().create())
            result["loop_subscriber"] = "subscribed"
        except Exception as e:  # noqa: BLE001 — the loop has no slot for a stranger
            result["loop_subscriber"] = f"refused: {e!r}"
    print(json.dumps(result), flush=True)
    # never read; hold the subscriptions until the end
    while time.monotonic() < deadline:
        time.sleep(0.01)


def squat(prefix, root, seconds):
    os.makedirs(root, mode=0o700, exist_ok=True)
    n = node(prefix, root)
    service = (
        n.service_builder(iox2.ServiceName.new("rodloop/command"))
        .publish_subscribe(blocks.Command)
        .max_publishers(2)
        .max_subscribers(8)
        .subscriber_max_buffer_size(256)
        .history_size(0)
        .create()
    )
    publisher = service.publisher_builder().create()
    print(json.dumps({"squatting": "rodloop/command"}), flush=True)
    deadline = time.monotonic() + seconds
    sent = 0
    while time.monotonic() < deadline:
        try:
            forge(publisher, sent)
            sent += 1
        except Exception:  # noqa: BLE001 — keep trying
            pass
        time.sleep(0.001)


def rogue(prefix, root, seconds):
    deadline = time.monotonic() + seconds
    result = {"publisher": None, "sent": 0}
    n = None
    publisher = None
    # a node made before the run registered its domain would be swept away with the
    # leftovers of its prefix: wait for the run file
    run_file = os.path.join(os.path.dirname(root.rstrip("/")), prefix + ".run")
    while time.monotonic() < deadline and not os.path.exists(run_file):
        time.sleep(0.0005)
    while time.monotonic() < deadline and publisher is None:
        try:
            n = n or node(prefix, root)
            service = (
                n.service_builder(iox2.ServiceName.new("rodloop/command"))
                .publish_subscribe(blocks.Command)
                .open()
            )
            publisher = service.publisher_builder().create()
            result["publisher"] = "created"
        except Exception as e:  # noqa: BLE001 — not there yet, or the slot is taken
            result["publisher"] = f"refused: {e!r}"
            time.sleep(0.0005)
    while publisher is not None and time.monotonic() < deadline:
        try:
            forge(publisher, result["sent"])
            result["sent"] += 1
        except Exception:  # noqa: BLE001
            pass
        time.sleep(0.0005)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    mode, prefix, root, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    {"observe": observe, "squat": squat, "rogue": rogue}[mode](prefix, root, seconds)
