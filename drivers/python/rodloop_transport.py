"""The transport every peer of a run shares, in Python (``shared/src/transport.rs``): the four
block topics as iceoryx2 publish-subscribe services, each with an event service whose
notifications are only wake-ups, in the run's domain (its prefix and root folder, given on the
command line, and its secret, in ``RODLOOP_RUN_SECRET``), each on its own grid
(``rodloop_blocks.Layout``: Measurement on the sensor's markers, Truth on the plant's grid,
Estimate and Command on the estimator's), which its ``rodloop.contract`` attribute names; the
start-up barrier; the receive that never waits on the event alone. The launcher creates every
service; a peer only opens them, and only if they carry the run's secret.
"""

import ctypes
import os
import time

import iceoryx2 as iox2

import rodloop_blocks as blocks

# transport.rs: the subscriber buffer every loop service has (the launcher creates them)
BUFFER = 256
SERVICES = {
    "Measurement": "rodloop/measurement",
    "Truth": "rodloop/truth",
    "Estimate": "rodloop/estimate",
    "Command": "rodloop/command",
}
# transport.rs TopicName::publisher
PUBLISHERS = {
    "Measurement": "the driver",
    "Truth": "the driver",
    "Estimate": "the estimator",
    "Command": "the controller",
}
CONTRACT_KEY = "rodloop.contract"
RUN_KEY = "rodloop.run"
SECRET_ENV = "RODLOOP_RUN_SECRET"
# process.rs: tick 0's block may take this long (start-up)
STARTUP_TIMEOUT_S = 30.0
# how long one blocking wait lasts before the peers are looked at again
WAIT_SLICE = iox2.Duration.from_millis(2)


class BadInput(Exception):
    """Input the driver cannot run with: its one line, exit code 2."""


class Failed(Exception):
    """The driver's own failure: ``<role>: error: ...``, exit code 1."""


class Stopped(Exception):
    """A peer or the launcher was lost: ``<role>: stopped: ...``, exit code 3."""


class BadBlock(Exception):
    """A peer's block broke the contract (its tick, grid, version or publisher):
    ``<role>: bad block from the <peer>: ...``, exit code 4 — the launcher names the peer."""

    def __init__(self, peer, reason):
        super().__init__(reason)
        self.peer = peer


def listeners(topic, estimator, controller):
    """transport.rs ``loop_ports``: the listeners of ``topic``, one per role that reads it."""
    return {
        "Measurement": int(estimator),
        "Truth": int(controller and not estimator),
        "Estimate": int(controller),
        "Command": 1 + int(estimator),
    }[topic]


def subscribers(topic, estimator, controller):
    """transport.rs ``loop_ports``: how many subscribe to ``topic``: its listeners and the
    launcher's recorder (which naps and is never woken)."""
    return 1 + listeners(topic, estimator, controller)


def node(prefix, name, root):
    """A node of the run's domain: iceoryx2 from its built-in defaults (no config file leaks
    in), the run's prefix and root folder, no signal handlers (the driver owns its signals)."""
    iox2.set_log_level(iox2.LogLevel.Error)
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(prefix)
    config.global_cfg.root_path = iox2.Path.new(root.rstrip("/") + "/")
    node = (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(name))
        .config(config)
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )
    return node, config


class Topic:
    """One topic: its publish-subscribe service and its wake-up event (transport.rs ``Topic``),
    on the grid ``layout`` (a ``rodloop_blocks.Layout``): a service created by a peer with
    another grid, layout or block version is refused, naming both."""

    def __init__(self, node, block, layout):
        self.block = block
        self.layout = layout
        self.what = block.__name__
        self.service_name = SERVICES[self.what]
        ours = layout.describe()
        secret = os.environ.get(SECRET_ENV)
        if secret is None:
            raise BadInput(f"no {SECRET_ENV} in the environment: a driver is started by `rodloop run`")
        verifier = (
            iox2.AttributeVerifier.new()
            .require(iox2.AttributeKey.new(CONTRACT_KEY), iox2.AttributeValue.new(ours))
            .require(iox2.AttributeKey.new(RUN_KEY), iox2.AttributeValue.new(secret))
        )
        name = iox2.ServiceName.new(self.service_name)

        def builder():
            return node.service_builder(name).publish_subscribe(block)

        try:
            self.service = builder().open_with_attributes(verifier)
        except Exception as e:  # say what differs: the existing service's contract
            theirs = None
            try:
                for kv in builder().open().attributes.key_values(
                    iox2.AttributeKey.new(CONTRACT_KEY)
                ):
                    theirs = kv.to_string()
            except Exception:
                pass
            if theirs is not None and theirs != ours:
                raise Failed(
                    f"service `{self.service_name}` is for another run: it carries {theirs}, "
                    f"this peer {ours}"
                ) from None
            raise Failed(
                f"iceoryx2: service `{self.service_name}` ({self.what} blocks) cannot be opened: "
                f"not this run's (no secret), another block type or build: {e!r}"
            ) from None
        self.event = (
            node.service_builder(iox2.ServiceName.new(f"{self.service_name}/ready"))
            .event()
            .open_with_attributes(verifier)
        )

    def publisher_for(self, count, listening_count, lifeline):
        """The start-up barrier, then the publisher: waits until ``count`` subscribers and
        ``listening_count`` listeners exist (samples sent earlier are lost)."""
        start = time.monotonic()
        while True:
            have = self.service.dynamic_config.number_of_subscribers
            listening = self.event.dynamic_config.number_of_listeners
            if have >= count and listening >= listening_count:
                break
            why = lifeline.check()
            if why is not None:
                raise Stopped(why)
            if time.monotonic() - start > STARTUP_TIMEOUT_S:
                raise Failed(
                    f"{have} of {count} subscribers ({listening} of {listening_count} listening) "
                    f"of `{self.service_name}` "
                    f"came within {STARTUP_TIMEOUT_S:.0f} s"
                )
            time.sleep(1e-3)
        publisher = (
            self.service.publisher_builder()
            .backpressure_strategy(iox2.BackpressureStrategy.RetryUntilDelivered)
            .create()
        )
        return Sender(publisher, self.event.notifier_builder().create(), self.block)

    def subscriber(self):
        """A subscriber whose blocks are checked against the topic's grid."""
        return Receiver(
            self.service.subscriber_builder().buffer_size(BUFFER).create(),
            self.event.listener_builder().create(),
            self.block,
            self.layout,
        )


class Sender:
    def __init__(self, publisher, notifier, block):
        self.publisher, self.notifier, self.block = publisher, notifier, block

    def send(self, fill):
        """Loans a sample, zeroes it, lets ``fill(view)`` write the block, sends, wakes. A
        ``fill`` that raises sends nothing: the loaned sample is returned unsent."""
        sample = self.publisher.loan_uninit()
        address = sample.payload_ptr
        ctypes.memset(address, 0, ctypes.sizeof(self.block))
        try:
            fill(self.block.from_address(address))
        except BaseException:
            sample.delete()
            raise
        sample.assume_init().send()
        self.notifier.notify()

    def delete(self):
        self.notifier.delete()
        self.publisher.delete()


class Receiver:
    def __init__(self, subscriber, listener, block, layout):
        self.subscriber, self.listener = subscriber, listener
        self.block, self.layout = block, layout
        # the publisher the launcher's ``go`` named (its blocks only are taken), once it has
        self.publisher = None

    def next(self, tick, timeout_s, lifeline):
        """The sample of tick ``tick``: look, wait on the event in slices, look again — never
        the wait alone, which deadlocks when the sample came in and its notification was
        already consumed. The caller deletes the sample when done with it."""
        start = time.monotonic()
        waited = False
        while True:
            sample = self.subscriber.receive()
            if sample is not None:
                view = self.block.from_address(sample.payload_ptr)
                source = sample.header.publisher_id.value
                if self.publisher is not None and source != self.publisher:
                    sample.delete()
                    raise BadBlock(
                        PUBLISHERS[self.block.__name__],
                        f"a {self.block.__name__} block came from publisher {source:032x}, not "
                        f"the run's {self.publisher:032x}: another process publishes there"
                    )
                wrong = self.layout.check(view.header, self.block.__name__, tick)
                if wrong is not None:
                    sample.delete()
                    raise BadBlock(PUBLISHERS[self.block.__name__], wrong)
                return sample, view
            if waited:
                why = lifeline.check()
                if why is not None:
                    raise Stopped(why)
            elapsed = time.monotonic() - start
            if elapsed > timeout_s:
                raise Stopped(
                    f"no {self.block.__name__} for {elapsed:.3f} s (tick {tick} due): "
                    "the controller is hung, stopped or gone"
                )
            self.listener.timed_wait(WAIT_SLICE)
            waited = True

    def delete(self):
        self.listener.delete()
        self.subscriber.delete()


class Observer:
    """A monitor's view of a live run (docs/driver.md, "Observing a run"): the observer copy
    ``rodloop/observe/<topic>`` of one topic in the run's domain (prefix and root from
    ``rodloop runs``). It never holds the loop up: a full buffer loses its oldest block.
    ``latest()`` returns a copy of the newest block that has arrived (or ``None``)."""

    def __init__(self, prefix, root, block, name="monitor"):
        self.node, _ = node(prefix, name, root)
        self.block = block
        service = (
            self.node.service_builder(
                iox2.ServiceName.new(f"rodloop/observe/{block.__name__.lower()}")
            )
            .publish_subscribe(block)
            .open()
        )
        self.subscriber = service.subscriber_builder().create()

    def latest(self):
        newest = None
        while True:
            sample = self.subscriber.receive()
            if sample is None:
                return newest
            newest = self.block.from_buffer_copy(
                ctypes.string_at(sample.payload_ptr, ctypes.sizeof(self.block))
            )
            sample.delete()
