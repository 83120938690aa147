//! The transport every peer of a run shares (docs/architecture.md): iceoryx2
//! publish–subscribe services for the four block topics, each with an event service whose
//! notifications are only wake-ups (the data travels in the samples), opened with the same
//! settings by every peer through [`Topic::open`], under a per-run prefix so that runs and
//! parallel tests never meet.
//!
//! Waiting is a short spin on the subscriber, then a blocking wait on the event with a deadline,
//! then another look — never "wait for the notification" alone, which deadlocks when the sample
//! came in on the fast path and its notification was already consumed.

use crate::blocks::{Block, Command, Estimate, Layout, Measurement, Truth};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use std::time::{Duration, Instant};

pub type Ipc = ipc::Service;

/// Samples a subscriber can hold before its publisher waits (backpressure: nothing is dropped,
/// so the launcher's recorder may lag the loop without losing a block).
const BUFFER: usize = 256;
/// Peers per topic: one publisher; the loop's consumers and the recorder subscribe.
const MAX_SUBSCRIBERS: usize = 4;
/// How long a receiver spins on its subscriber before the blocking wait, by default: none. The
/// loop's roles share the critical core, where a spinner only holds the core its peer needs,
/// and the recorder must not burn the covariance thread's core. A consumer on another core
/// than its publisher spins longer ([`Receiver::with_spin`]): there a spin takes the block
/// far sooner than the blocking wait's wake-up (docs/benchmarks.md, `bench loop`).
const SPIN: Duration = Duration::ZERO;
/// How long one blocking wait lasts before the caller's checks (is a peer gone?) run again:
/// a dead peer is noticed within about this long (docs/failures.md).
const WAIT_SLICE: Duration = Duration::from_millis(2);
/// How long a publisher retries a subscriber whose buffer is full before it gives up on it
/// (a subscriber that takes nothing for this long is hung or gone).
const DELIVERY_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a publisher sleeps before it retries a full subscriber.
const BACKPRESSURE_PAUSE: Duration = Duration::from_micros(50);

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("iceoryx2: {what}: {reason}")]
    Ipc { what: String, reason: String },
    #[error("service `{service}` is for another run: it carries {theirs}, this peer {ours}")]
    Mismatch {
        service: String,
        theirs: String,
        ours: String,
    },
    #[error("{0}")]
    Protocol(String),
    #[error("no {what} for {seconds:.3} s (tick {tick} due): {peer} is hung, stopped or gone")]
    Silent {
        what: &'static str,
        topic: TopicName,
        tick: u64,
        seconds: f64,
        peer: &'static str,
    },
    #[error("{0}")]
    Stopped(String),
}

/// Role processes report errors as one line of text.
impl From<TransportError> for String {
    fn from(e: TransportError) -> String {
        e.to_string()
    }
}

fn ipc_err(what: impl Into<String>, e: impl std::fmt::Debug) -> TransportError {
    TransportError::Ipc {
        what: what.into(),
        reason: format!("{e:?}"),
    }
}

/// The topics of the contract, their service names and the role that publishes each.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TopicName {
    Measurement,
    Truth,
    Estimate,
    Command,
}

impl TopicName {
    pub fn service(self) -> &'static str {
        match self {
            TopicName::Measurement => "rodloop/measurement",
            TopicName::Truth => "rodloop/truth",
            TopicName::Estimate => "rodloop/estimate",
            TopicName::Command => "rodloop/command",
        }
    }

    pub fn block(self) -> &'static str {
        match self {
            TopicName::Measurement => "Measurement",
            TopicName::Truth => "Truth",
            TopicName::Estimate => "Estimate",
            TopicName::Command => "Command",
        }
    }

    pub fn publisher(self) -> &'static str {
        match self {
            TopicName::Measurement | TopicName::Truth => "the driver",
            TopicName::Estimate => "the estimator",
            TopicName::Command => "the controller",
        }
    }
}

/// A node of the run `prefix`: iceoryx2 from its built-in defaults (no config file on this
/// machine leaks in), the run's prefix, no signal handlers (the launcher owns signals).
pub fn node(prefix: &str, name: &str) -> Result<Node<Ipc>, TransportError> {
    // iceoryx2 logs its own warnings to stderr (e.g. while it removes a dead peer's ports); a
    // process of rodloop reports what went wrong in its one error line instead
    set_log_level(LogLevel::Error);
    let mut config = iceoryx2::config::Config::default();
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|e| ipc_err(format!("prefix `{prefix}`"), e))?;
    let node_name = NodeName::new(name).map_err(|e| ipc_err(format!("node name `{name}`"), e))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| ipc_err("node", e))
}

fn key() -> Result<AttributeKey, TransportError> {
    AttributeKey::new(b"rodloop.contract").map_err(|e| ipc_err("attribute key", e))
}

/// One topic of the contract as one peer sees it: the pub–sub service and its wake-up event.
pub struct Topic<B: Block + std::fmt::Debug> {
    name: TopicName,
    layout: Layout,
    service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, B, ()>,
    event: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
}

impl<B: Block + std::fmt::Debug> Topic<B> {
    /// Opens (or creates) the topic with the settings every peer uses. A service created by a
    /// peer with another grid, layout or block version is refused here, naming both.
    pub fn open(
        node: &Node<Ipc>,
        name: TopicName,
        layout: Layout,
    ) -> Result<Topic<B>, TransportError> {
        // what a peer of this run expects of the topic: the block version and the grid
        let ours = layout.describe();
        let value = AttributeValue::new(ours.as_bytes()).map_err(|e| ipc_err("attribute", e))?;
        let verifier = AttributeVerifier::new()
            .require(&key()?, &value)
            .map_err(|e| ipc_err("attribute", e))?;
        let service_name: ServiceName = name
            .service()
            .try_into()
            .map_err(|e| ipc_err(name.service(), e))?;
        let builder = || {
            node.service_builder(&service_name)
                .publish_subscribe::<B>()
                .max_publishers(1)
                .max_subscribers(MAX_SUBSCRIBERS)
                .history_size(0)
                .subscriber_max_buffer_size(BUFFER)
                .enable_safe_overflow(false)
        };
        let service = match builder().open_or_create_with_attributes(&verifier) {
            Ok(s) => s,
            Err(e) => {
                // say what differs: read the existing service's contract, if it has one
                let theirs = builder().open().ok().and_then(|s| {
                    s.attributes()
                        .key_value(&key().ok()?, 0)
                        .map(|v| v.to_string())
                });
                return Err(match theirs {
                    Some(theirs) if theirs != ours => TransportError::Mismatch {
                        service: name.service().to_string(),
                        theirs,
                        ours,
                    },
                    _ => ipc_err(
                        format!(
                            "service `{}` ({} blocks; another block type or build?)",
                            name.service(),
                            name.block()
                        ),
                        e,
                    ),
                });
            }
        };
        let event_name: ServiceName = format!("{}/ready", name.service())
            .as_str()
            .try_into()
            .map_err(|e| ipc_err(name.service(), e))?;
        let event = node
            .service_builder(&event_name)
            .event()
            .max_notifiers(1)
            .max_listeners(MAX_SUBSCRIBERS)
            .open_or_create()
            .map_err(|e| ipc_err(format!("event of `{}`", name.service()), e))?;
        Ok(Topic {
            name,
            layout,
            service,
            event,
        })
    }

    /// The startup barrier and the publisher: waits until `subscribers` subscribers and
    /// `listeners` listeners of this topic exist (a subscriber that naps has none: see
    /// [`Topic::napping_subscriber`]), then creates the publisher. Samples sent before a
    /// subscriber exists are lost. Creating the publisher last also keeps it out of a race its
    /// own code shows: in iceoryx2 0.10 a connection that fails while a publisher is created is
    /// only warned about and not retried until the subscriber list changes again. A publisher
    /// created after every subscriber has registered makes each connection before it registers.
    pub fn publisher_for(
        &self,
        subscribers: usize,
        listeners: usize,
        timeout: Duration,
        stop: &dyn Fn() -> Option<String>,
    ) -> Result<Sender<B>, TransportError> {
        let start = Instant::now();
        loop {
            let have = self.service.dynamic_config().number_of_subscribers();
            let listening = self.event.dynamic_config().number_of_listeners();
            if have >= subscribers && listening >= listeners {
                break;
            }
            if let Some(why) = stop() {
                return Err(TransportError::Stopped(why));
            }
            if start.elapsed() > timeout {
                return Err(TransportError::Protocol(format!(
                    "{have} of {subscribers} subscribers ({listening} of {listeners} listening) of `{}` came within {:.0} s",
                    self.name.service(),
                    timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let publisher = self
            .service
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            // a full subscriber is waited for, but not forever: one that takes nothing for
            // DELIVERY_TIMEOUT is hung or dead, and the send fails instead of blocking the loop
            .set_backpressure_handler(|info: &iceoryx2::port::BackpressureInfo| {
                if info.elapsed_time > DELIVERY_TIMEOUT {
                    iceoryx2::port::BackpressureAction::DiscardDataAndFail
                } else {
                    // Sleep between retries. iceoryx2 itself retries with 10 000 sched_yield
                    // calls before it sleeps, and a yield gives the core only to threads of
                    // the same or a higher real-time priority: a SCHED_FIFO role waiting for
                    // the recorder (an ordinary process on its core) would keep the recorder
                    // from running until the kernel's real-time throttle stopped the role, and
                    // the loop would stand still for tens of milliseconds
                    // (docs/decisions/0010-realtime-clock.md).
                    std::thread::sleep(BACKPRESSURE_PAUSE);
                    iceoryx2::port::BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| ipc_err(format!("publisher of `{}`", self.name.service()), e))?;
        let notifier = self
            .event
            .notifier_builder()
            .create()
            .map_err(|e| ipc_err(format!("notifier of `{}`", self.name.service()), e))?;
        Ok(Sender {
            spare: std::cell::RefCell::new(None),
            filled: std::cell::RefCell::new(None),
            publisher,
            notifier,
        })
    }

    pub fn subscriber(&self) -> Result<Receiver<B>, TransportError> {
        let listener = self
            .event
            .listener_builder()
            .create()
            .map_err(|e| ipc_err(format!("listener of `{}`", self.name.service()), e))?;
        self.receiver(Wait::Listener(Box::new(listener)))
    }

    /// A subscriber that is not woken for each block: when none is there it sleeps `nap` and
    /// looks again, taking whatever arrived meanwhile in one go. For a consumer off the
    /// critical path that may lag behind (the launcher's recorder). It has no listener, so a
    /// publisher's notification does not reach it: woken by every block of four topics it
    /// would switch in 20 000 times a second at 5 kHz, and each notification would be a
    /// `sendto` more on the roles' core (docs/decisions/0009-record-off-the-loop.md).
    pub fn napping_subscriber(&self, nap: Duration) -> Result<Receiver<B>, TransportError> {
        self.receiver(Wait::Nap(nap))
    }

    /// The topic's subscriber port, waiting for blocks as `wait` says.
    fn receiver(&self, wait: Wait) -> Result<Receiver<B>, TransportError> {
        let subscriber = self
            .service
            .subscriber_builder()
            .buffer_size(BUFFER)
            .create()
            .map_err(|e| ipc_err(format!("subscriber of `{}`", self.name.service()), e))?;
        Ok(Receiver {
            name: self.name,
            layout: self.layout,
            spin: SPIN,
            subscriber,
            wait,
        })
    }
}

pub struct Sender<B: Block + std::fmt::Debug> {
    /// The next block's sample, loaned and zeroed once the last was sent ([`Sender::try_send`]).
    /// Declared first: it is dropped before the ports.
    spare: std::cell::RefCell<Option<iceoryx2::sample_mut::SampleMut<Ipc, B, ()>>>,
    /// The next block, written ahead of its send ([`Sender::fill_next`]).
    filled: std::cell::RefCell<Option<iceoryx2::sample_mut::SampleMut<Ipc, B, ()>>>,
    publisher: iceoryx2::port::publisher::Publisher<Ipc, B, ()>,
    notifier: iceoryx2::port::notifier::Notifier<Ipc>,
}

impl<B: Block + std::fmt::Debug> Sender<B> {
    /// Loans a zeroed sample, lets `fill` write the block, sends it and wakes the subscribers.
    pub fn send(&self, fill: impl FnOnce(&mut B)) -> Result<(), TransportError> {
        self.try_send(|b| {
            fill(b);
            Ok::<(), TransportError>(())
        })
    }

    /// As [`Sender::send`], but a `fill` that fails sends nothing (the loaned sample is returned
    /// unsent) and its error is passed on.
    ///
    /// The sample of the next block is loaned and zeroed right after this one is sent and its
    /// subscribers woken: a block is 5–33 kB (sized for 161 nodes), and zeroing it is the
    /// largest part of a send. A subscriber of a higher priority on the same core (the loop's
    /// next role, `--realtime`) preempts the publisher at the wake-up, so this happens after it
    /// has taken the block, off the critical path.
    pub fn try_send<E: From<TransportError>>(
        &self,
        fill: impl FnOnce(&mut B) -> Result<(), E>,
    ) -> Result<(), E> {
        self.fill_next(fill)?;
        Ok(self.send_filled()?)
    }

    /// The first half of [`Sender::try_send`]: `fill` writes the next block now, into its
    /// loaned sample, and [`Sender::send_filled`] sends it later (a driver that knows its next
    /// frame before the tick is due writes it while it waits). A `fill` that fails leaves
    /// nothing to send; a block filled again replaces the one before.
    pub fn fill_next<E: From<TransportError>>(
        &self,
        fill: impl FnOnce(&mut B) -> Result<(), E>,
    ) -> Result<(), E> {
        let spare = self.spare.borrow_mut().take();
        let mut sample = match spare {
            Some(sample) => sample,
            None => self.zeroed()?,
        };
        fill(sample.payload_mut())?;
        *self.filled.borrow_mut() = Some(sample);
        Ok(())
    }

    /// Sends the block [`Sender::fill_next`] wrote and wakes the subscribers, then loans and
    /// zeroes the sample of the next one.
    pub fn send_filled(&self) -> Result<(), TransportError> {
        let Some(sample) = self.filled.borrow_mut().take() else {
            return Err(TransportError::Protocol(
                "no block was filled to send".to_string(),
            ));
        };
        sample.send().map_err(|e| ipc_err("send", e))?;
        self.notifier.notify().map_err(|e| ipc_err("notify", e))?;
        // no spare (the publisher's samples all loaned or in flight): the next send loans its own
        *self.spare.borrow_mut() = self.zeroed().ok();
        Ok(())
    }

    /// A loaned sample, every byte zero.
    fn zeroed(&self) -> Result<iceoryx2::sample_mut::SampleMut<Ipc, B, ()>, TransportError> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| ipc_err("loan", e))?;
        // SAFETY: a block is #[repr(C)] of integers and floats only, for which all-zero bits
        // are a valid value; writing zeros initializes every byte before `assume_init`.
        Ok(unsafe {
            std::ptr::write_bytes(sample.payload_mut().as_mut_ptr(), 0, 1);
            sample.assume_init()
        })
    }
}

pub struct Receiver<B: Block + std::fmt::Debug> {
    name: TopicName,
    layout: Layout,
    spin: Duration,
    subscriber: iceoryx2::port::subscriber::Subscriber<Ipc, B, ()>,
    wait: Wait,
}

/// How a receiver waits for a block that is not there yet.
enum Wait {
    /// On the topic's event, which the publisher notifies after each block.
    Listener(Box<iceoryx2::port::listener::Listener<Ipc>>),
    /// Sleeps this long, then looks again ([`Topic::napping_subscriber`]).
    Nap(Duration),
}

impl<B: Block + std::fmt::Debug> Receiver<B> {
    /// This receiver spins `spin` on its subscriber before each blocking wait (for a consumer
    /// on a core of its own: see [`SPIN`]).
    pub fn with_spin(mut self, spin: Duration) -> Receiver<B> {
        self.spin = spin;
        self
    }

    /// The block of tick `tick`: spins briefly, then waits on the event in slices of
    /// [`WAIT_SLICE`], asking `stop` between slices whether to give up (a peer is gone). A block
    /// of another tick, grid or version is a protocol error; silence longer than `timeout` is
    /// reported as such.
    pub fn next(
        &self,
        tick: u64,
        timeout: Duration,
        stop: &dyn Fn() -> Option<String>,
    ) -> Result<Sample<Ipc, B, ()>, TransportError> {
        let start = Instant::now();
        // `stop` is asked only once a whole slice has passed without the block: a look at the
        // peers costs more than a lockstep tick's wait
        let mut waited = false;
        loop {
            if let Some(sample) = self
                .subscriber
                .receive()
                .map_err(|e| ipc_err(format!("receive on `{}`", self.name.service()), e))?
            {
                self.layout
                    .check(Block::header(sample.payload()), self.name.block(), tick)
                    .map_err(TransportError::Protocol)?;
                return Ok(sample);
            }
            if start.elapsed() < self.spin {
                std::hint::spin_loop();
                continue;
            }
            if waited {
                if let Some(why) = stop() {
                    return Err(TransportError::Stopped(why));
                }
            }
            if start.elapsed() > timeout {
                return Err(TransportError::Silent {
                    what: self.name.block(),
                    topic: self.name,
                    tick,
                    seconds: start.elapsed().as_secs_f64(),
                    peer: self.name.publisher(),
                });
            }
            let listener = match &self.wait {
                Wait::Listener(listener) => listener,
                Wait::Nap(nap) => {
                    std::thread::sleep(*nap);
                    waited = start.elapsed() >= WAIT_SLICE;
                    continue;
                }
            };
            // the blocking wait: poll(2) on the listener's socket, then take its wake-ups. Not
            // the listener's own timed_wait: that is a socket receive timeout, which the kernel
            // counts in jiffies — a 2 ms slice would last several times as long, and so would
            // noticing a dead peer. poll's timeout is a high-resolution timer.
            // SAFETY: the descriptor belongs to the listener, which outlives this call.
            let fd = unsafe { listener.file_descriptor().native_handle() };
            let mut ready = libc::pollfd {
                fd,
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: poll reads and writes the one pollfd it is given.
            let r = unsafe { libc::poll(&mut ready, 1, WAIT_SLICE.as_millis() as libc::c_int) };
            self.take_wakeups()?;
            // a signal (the launcher's SIGTERM, a debugger attaching) only ends the wait
            // early: the checks above decide at once what it means
            waited = r < 0 || start.elapsed() >= WAIT_SLICE;
        }
    }
}

impl<B: Block + std::fmt::Debug> Receiver<B> {
    /// Takes the event's pending wake-ups without waiting (a signal that interrupts it is not
    /// an error: the caller's checks decide what it means).
    fn take_wakeups(&self) -> Result<(), TransportError> {
        let Wait::Listener(listener) = &self.wait else {
            return Ok(());
        };
        match listener.try_wait(|_| {}) {
            Ok(_) | Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(ipc_err(format!("wait on `{}`", self.name.service()), e)),
        }
    }

    /// The block of tick `tick` if it has arrived (no wait): for taking what is left after a
    /// peer is lost.
    pub fn try_next(&self, tick: u64) -> Result<Option<Sample<Ipc, B, ()>>, TransportError> {
        match self
            .subscriber
            .receive()
            .map_err(|e| ipc_err(format!("receive on `{}`", self.name.service()), e))?
        {
            Some(sample) => {
                self.layout
                    .check(Block::header(sample.payload()), self.name.block(), tick)
                    .map_err(TransportError::Protocol)?;
                Ok(Some(sample))
            }
            None => Ok(None),
        }
    }
}

/// The four topics of a run, opened by one peer.
pub struct Topics {
    pub measurement: Topic<Measurement>,
    pub truth: Topic<Truth>,
    pub estimate: Topic<Estimate>,
    pub command: Topic<Command>,
}

impl Topics {
    /// The topics of `config`'s run, each on its grid: Measurement on the sensor's markers,
    /// Truth on the plant's grid, Estimate and Command on the estimator's.
    pub fn open(
        node: &Node<Ipc>,
        config: &crate::config::Config,
    ) -> Result<Topics, TransportError> {
        Ok(Topics {
            measurement: Topic::open(node, TopicName::Measurement, Layout::sensor(config))?,
            truth: Topic::open(node, TopicName::Truth, Layout::plant(config))?,
            estimate: Topic::open(node, TopicName::Estimate, Layout::model(config))?,
            command: Topic::open(node, TopicName::Command, Layout::model(config))?,
        })
    }

    /// Every topic on one grid (the transport benchmarks, whose blocks carry headers only).
    pub fn open_all(node: &Node<Ipc>, layout: Layout) -> Result<Topics, TransportError> {
        Ok(Topics {
            measurement: Topic::open(node, TopicName::Measurement, layout)?,
            truth: Topic::open(node, TopicName::Truth, layout)?,
            estimate: Topic::open(node, TopicName::Estimate, layout)?,
            command: Topic::open(node, TopicName::Command, layout)?,
        })
    }
}

/// Who subscribes to what in a run with these roles (the launcher's recorder always does): the
/// subscriber count each publisher's startup barrier waits for.
pub fn subscribers(topic: TopicName, estimator: bool, controller: bool) -> usize {
    1 + match topic {
        TopicName::Measurement => usize::from(estimator),
        TopicName::Truth => usize::from(controller && !estimator),
        TopicName::Estimate => usize::from(controller),
        TopicName::Command => 1 + usize::from(estimator),
    }
}

/// The listeners of `topic` in a run with these roles: its subscribers but the recorder, which
/// naps ([`Topic::napping_subscriber`]); the listener count each startup barrier waits for.
pub fn listeners(topic: TopicName, estimator: bool, controller: bool) -> usize {
    subscribers(topic, estimator, controller) - 1
}

/// Where iceoryx2 (with its built-in defaults, as [`node`] configures it) keeps the files of a
/// run besides /dev/shm: event sockets, service descriptions, node monitors and tags.
const ICEORYX_DIRS: [&str; 3] = [
    "/tmp/iceoryx2",
    "/tmp/iceoryx2/services",
    "/tmp/iceoryx2/nodes",
];

/// The process id in a rodloop prefix (`rl<pid>_…`, `rlb<pid>_…`, `rlt<pid>…`), and the
/// name's part up to it.
fn prefix_pid(name: &str) -> Option<(&str, u32)> {
    let rest = name.strip_prefix("rl")?;
    let digits_at = 2 + rest.find(|c: char| !c.is_ascii_lowercase())?;
    let digits = &name[digits_at..];
    let len = digits.find(|c: char| !c.is_ascii_digit())?;
    let pid = digits[..len].parse().ok()?;
    Some((&name[..digits_at + len], pid))
}

/// Removes the iceoryx2 resources of earlier rodloop runs whose launcher is gone (a run that was
/// killed leaves them: shared memory, sockets, node records). A run is recognized by the process
/// id in its prefix; while that process lives its files are left alone, so concurrent runs
/// never touch each other's. Returns the runs cleaned (`rl<pid>` of each).
pub fn remove_stale_runs() -> Vec<String> {
    let alive = |pid: u32| std::path::Path::new(&format!("/proc/{pid}")).exists();
    let mut dirs: Vec<std::path::PathBuf> = std::iter::once("/dev/shm")
        .chain(ICEORYX_DIRS)
        .map(std::path::PathBuf::from)
        .collect();
    // node records live in one folder per node, named by its id, under nodes/
    let node_dirs = dirs.len();
    if let Ok(entries) = std::fs::read_dir("/tmp/iceoryx2/nodes") {
        dirs.extend(entries.flatten().map(|e| e.path()).filter(|p| p.is_dir()));
    }
    let mut stale = std::collections::BTreeSet::new();
    let mut emptied = Vec::new();
    for (d, dir) in dirs.iter().enumerate() {
        let Ok(entries) = std::fs::read_dir(dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name();
            let name = name.to_string_lossy();
            match prefix_pid(&name) {
                Some((run, pid))
                    if !alive(pid)
                        && !entry.path().is_dir()
                        && std::fs::remove_file(entry.path()).is_ok() =>
                {
                    stale.insert(run.to_string());
                    if d >= node_dirs {
                        emptied.push(dir);
                    }
                }
                _ => {}
            }
        }
    }
    // node folders this emptied (only those: a folder a starting run has just made is empty
    // for a moment, and a folder with files of a live run is not empty)
    for dir in emptied {
        let _ = std::fs::remove_dir(dir);
    }
    stale.into_iter().collect()
}

/// Removes what iceoryx2 leaves in /dev/shm for a prefix after every node is gone: its global
/// management segment outlives the last node.
pub fn remove_leftovers(prefix: &str) {
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for entry in dir.flatten() {
            if entry.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
}

#[cfg(test)]
mod prefix_tests {
    #[test]
    fn the_pid_of_each_kind_of_prefix() {
        use super::prefix_pid;
        assert_eq!(
            prefix_pid("rl30020_11901f88_0354a2.data"),
            Some(("rl30020", 30020))
        );
        assert_eq!(
            prefix_pid("rlb5473_ipc_1_1584.node_monitor"),
            Some(("rlb5473", 5473))
        );
        assert_eq!(prefix_pid("rlt77cov_x"), Some(("rlt77", 77)));
        assert_eq!(prefix_pid("iox2_something"), None);
        assert_eq!(prefix_pid("rl_x"), None);
    }
}
