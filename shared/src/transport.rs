//! The transport every peer of a run shares (docs/architecture.md): iceoryx2
//! publish–subscribe services for the four block topics, each with an event service whose
//! notifications are only wake-ups (the data travels in the samples), in the run's own
//! [`Domain`] so that runs and parallel tests never meet. The launcher creates every service
//! ([`Topic::create`]) with exactly the ports the loop has and the run's secret; a role opens
//! them ([`Topic::open`]) only if they carry it. Monitors read the observer copies
//! ([`Observed`]), which never hold the loop up.
//!
//! Waiting is a short spin on the subscriber, then a blocking wait on the event with a deadline,
//! then another look — never "wait for the notification" alone, which deadlocks when the sample
//! came in on the fast path and its notification was already consumed.

use crate::blocks::{Block, Command, Estimate, Layout, Measurement, Truth};
pub use crate::domain::Domain;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use std::time::{Duration, Instant};

pub type Ipc = ipc::Service;

/// Samples a subscriber can hold before its publisher waits (backpressure: nothing is dropped,
/// so the launcher's recorder may lag the loop without losing a block).
const BUFFER: usize = 256;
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
    /// A block that broke the contract (its tick, grid or version), on `topic`: its
    /// publisher's fault.
    #[error("{reason}")]
    BadBlock { topic: TopicName, reason: String },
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

pub(crate) fn ipc_err(what: impl Into<String>, e: impl std::fmt::Debug) -> TransportError {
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

    /// The role that publishes the topic's blocks.
    pub fn role(self) -> crate::config::Role {
        use crate::config::Role;
        match self {
            TopicName::Measurement | TopicName::Truth => Role::Driver,
            TopicName::Estimate => Role::Estimator,
            TopicName::Command => Role::Controller,
        }
    }

    pub const ALL: [TopicName; 4] = [
        TopicName::Measurement,
        TopicName::Truth,
        TopicName::Estimate,
        TopicName::Command,
    ];

    /// Whether `config`'s run publishes the topic: Truth from a driver that has it, Estimate
    /// with an estimator, Command with a controller.
    pub fn published(self, config: &crate::config::Config) -> bool {
        match self {
            TopicName::Measurement => true,
            TopicName::Truth => config.services.truth,
            TopicName::Estimate => config.estimator.enabled,
            TopicName::Command => config.control.enabled,
        }
    }
}

/// A node of the run's `domain`: iceoryx2 from its built-in defaults (no config file on this
/// machine leaks in), the run's prefix and root folder, no signal handlers (the launcher owns
/// signals).
pub fn node(domain: &Domain, name: &str) -> Result<Node<Ipc>, TransportError> {
    // iceoryx2 logs its own warnings to stderr (e.g. while it removes a dead peer's ports); a
    // process of rodloop reports what went wrong in its one error line instead
    set_log_level(LogLevel::Error);
    let node_name = NodeName::new(name).map_err(|e| ipc_err(format!("node name `{name}`"), e))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(&iceoryx_config(domain)?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| ipc_err("node", e))
}

/// iceoryx2's configuration for the run's domain.
fn iceoryx_config(domain: &Domain) -> Result<iceoryx2::config::Config, TransportError> {
    let mut config = iceoryx2::config::Config::default();
    let prefix = &domain.prefix;
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|e| ipc_err(format!("prefix `{prefix}`"), e))?;
    // iceoryx2 joins its folders to the root as given: it ends with a separator
    let root = format!("{}/", domain.root.display());
    let path = iceoryx2::prelude::Path::new(root.as_bytes())
        .map_err(|e| ipc_err(format!("root folder `{root}`"), e))?;
    config.global.set_root_path(&path);
    Ok(config)
}

fn key() -> Result<AttributeKey, TransportError> {
    AttributeKey::new(b"rodloop.contract").map_err(|e| ipc_err("attribute key", e))
}

fn run_key() -> Result<AttributeKey, TransportError> {
    AttributeKey::new(b"rodloop.run").map_err(|e| ipc_err("attribute key", e))
}

fn value(text: &str) -> Result<AttributeValue, TransportError> {
    AttributeValue::new(text.as_bytes()).map_err(|e| ipc_err("attribute", e))
}

/// The ports a loop topic admits: its one publisher, exactly this many subscribers and, of
/// them, this many listeners (the recorder subscribes without one: it naps).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ports {
    pub subscribers: usize,
    pub listeners: usize,
}

/// How many observers a topic's observer service admits (`rodloop/observe/...`).
pub const MAX_OBSERVERS: usize = 8;

/// One topic of the contract as one peer sees it: the pub–sub service and its wake-up event.
pub struct Topic<B: Block + std::fmt::Debug> {
    name: TopicName,
    layout: Layout,
    service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, B, ()>,
    event: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
}

impl<B: Block + std::fmt::Debug> Topic<B> {
    /// Creates the topic for the run (the launcher, before any role starts): one publisher,
    /// exactly `ports` subscribers and listeners, the contract (block version and grid) and
    /// the run's secret as attributes. A service of that name that exists already is another
    /// process's, made before the run: refused.
    pub fn create(
        node: &Node<Ipc>,
        domain: &Domain,
        name: TopicName,
        layout: Layout,
        ports: Ports,
    ) -> Result<Topic<B>, TransportError> {
        let pubsub_name = service_name(name.service())?;
        let (contract, run, secret) = (key()?, run_key()?, value(domain.secret())?);
        let attributes = AttributeSpecifier::new()
            .define(&contract, &value(&layout.describe())?)
            .and_then(|a| a.define(&run, &secret))
            .map_err(|e| ipc_err("attribute", e))?;
        let squatted = |what: &str| {
            TransportError::Protocol(format!(
                "`{}`{what} of run `{}` exists before the run: another process made it; the run does not start",
                name.service(),
                domain.prefix
            ))
        };
        let service = node
            .service_builder(&pubsub_name)
            .publish_subscribe::<B>()
            .max_publishers(1)
            .max_subscribers(ports.subscribers.max(1))
            .history_size(0)
            .subscriber_max_buffer_size(BUFFER)
            .enable_safe_overflow(false)
            .create_with_attributes(&attributes)
            .map_err(|e| match e {
                iceoryx2::service::builder::publish_subscribe::PublishSubscribeCreateError::AlreadyExists => squatted(""),
                e => ipc_err(format!("service `{}`", name.service()), e),
            })?;
        let event = node
            .service_builder(&service_name(&format!("{}/ready", name.service()))?)
            .event()
            .max_notifiers(1)
            .max_listeners(ports.listeners.max(1))
            .create_with_attributes(&attributes)
            .map_err(|e| match e {
                iceoryx2::service::builder::event::EventCreateError::AlreadyExists => {
                    squatted("'s event")
                }
                e => ipc_err(format!("event of `{}`", name.service()), e),
            })?;
        Ok(Topic {
            name,
            layout,
            service,
            event,
        })
    }

    /// Opens the run's topic (a role). A service without the run's secret is not the
    /// launcher's and is refused; one of another grid, layout or block version is refused
    /// naming both; one of another block type, naming both sizes.
    pub fn open(
        node: &Node<Ipc>,
        domain: &Domain,
        name: TopicName,
        layout: Layout,
    ) -> Result<Topic<B>, TransportError> {
        let ours = layout.describe();
        let pubsub_name = service_name(name.service())?;
        let (contract, run, secret) = (key()?, run_key()?, value(domain.secret())?);
        let verifier = AttributeVerifier::new()
            .require(&contract, &value(&ours)?)
            .and_then(|v| v.require(&run, &secret))
            .map_err(|e| ipc_err("attribute", e))?;
        let builder = || node.service_builder(&pubsub_name).publish_subscribe::<B>();
        let service = match builder().open_with_attributes(&verifier) {
            Ok(s) => s,
            Err(e) => return Err(open_error::<B>(node, name, &ours, e)),
        };
        let event = node
            .service_builder(&service_name(&format!("{}/ready", name.service()))?)
            .event()
            .open_with_attributes(&verifier)
            .map_err(|e| ipc_err(format!("event of `{}`", name.service()), e))?;
        Ok(Topic {
            name,
            layout,
            service,
            event,
        })
    }

    /// Whether the topic has its publisher and every subscriber and listener `ports` says.
    pub fn complete(&self, ports: Ports) -> bool {
        let d = self.service.dynamic_config();
        d.number_of_publishers() == 1
            && d.number_of_subscribers() == ports.subscribers
            && self.event.dynamic_config().number_of_listeners() == ports.listeners
    }

    /// The processes that hold a port of the topic (its publisher, subscribers, listeners and
    /// notifier), by PID, with the port's kind.
    pub fn holders(&self) -> Vec<(u32, &'static str)> {
        let mut held = Vec::new();
        let pid = |id: &iceoryx2::identifiers::UniqueNodeId| {
            id.pid::<Ipc>().map_or(0, |p| p.value() as u32)
        };
        let d = self.service.dynamic_config();
        d.list_publishers(|p| {
            held.push((pid(&p.node_id), "publisher"));
            CallbackProgression::Continue
        });
        d.list_subscribers(|s| {
            held.push((pid(&s.node_id), "subscriber"));
            CallbackProgression::Continue
        });
        let e = self.event.dynamic_config();
        e.list_listeners(|l| {
            held.push((pid(&l.node_id), "listener"));
            CallbackProgression::Continue
        });
        e.list_notifiers(|n| {
            held.push((pid(&n.node_id), "notifier"));
            CallbackProgression::Continue
        });
        held
    }

    pub fn name(&self) -> TopicName {
        self.name
    }

    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// The id of the topic's one publisher, when it has exactly one.
    pub fn publisher_id(&self) -> Option<u128> {
        let mut ids = Vec::new();
        self.service.dynamic_config().list_publishers(|p| {
            ids.push(p.publisher_id.value());
            CallbackProgression::Continue
        });
        match ids[..] {
            [id] => Some(id),
            _ => None,
        }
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
            .map_err(|e| {
                // the one publisher slot is another process's
                let holders: Vec<String> = self
                    .holders()
                    .into_iter()
                    .filter(|(_, kind)| *kind == "publisher")
                    .map(|(pid, _)| pid.to_string())
                    .collect();
                match holders.is_empty() {
                    true => ipc_err(format!("publisher of `{}`", self.name.service()), e),
                    false => TransportError::Protocol(format!(
                        "the publisher of `{}` is held by process {}, not this one: another process publishes there",
                        self.name.service(),
                        holders.join(", ")
                    )),
                }
            })?;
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
            publisher: std::cell::Cell::new(None),
            spin: SPIN,
            subscriber,
            wait,
        })
    }
}

pub(crate) fn service_name(name: &str) -> Result<ServiceName, TransportError> {
    name.try_into().map_err(|e| ipc_err(name, e))
}

/// Why a role could not open `name`: the run's service is not there, is another run's or
/// another process's (no secret), has another contract (both named) or another block type
/// (both sizes).
fn open_error<B: Block>(
    node: &Node<Ipc>,
    name: TopicName,
    ours: &str,
    e: iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError,
) -> TransportError {
    use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as E;
    let details = service_name(name.service()).ok().and_then(|n| {
        <Ipc as iceoryx2::service::Service>::details(
            &n,
            node.config(),
            iceoryx2::service::messaging_pattern::MessagingPattern::PublishSubscribe,
        )
        .ok()
        .flatten()
    });
    let Some(details) = details else {
        return TransportError::Protocol(format!(
            "`{}` does not exist: the launcher creates every service of the run before it starts a role ({e:?})",
            name.service()
        ));
    };
    let stat = &details.static_details;
    let contract = key()
        .ok()
        .and_then(|k| stat.attributes().key_value(&k, 0).map(|v| v.to_string()));
    match e {
        E::IncompatibleTypes => {
            let theirs = stat.publish_subscribe().message_type_details().payload.size();
            TransportError::Protocol(format!(
                "`{}` carries blocks of {theirs} bytes, this peer's {} blocks are {} bytes: another block version or build",
                name.service(),
                name.block(),
                size_of::<B>()
            ))
        }
        E::IncompatibleAttributes => match contract {
            Some(theirs) if theirs != ours => TransportError::Mismatch {
                service: name.service().to_string(),
                theirs,
                ours: ours.to_string(),
            },
            _ => TransportError::Protocol(format!(
                "`{}` is not this run's: it lacks the run's secret (made by another process, or this peer has another run's {})",
                name.service(),
                crate::domain::SECRET_ENV
            )),
        },
        e => ipc_err(format!("service `{}`", name.service()), e),
    }
}

/// The observers' copy of a topic, `rodloop/observe/<topic>` (docs/driver.md, "Observing a
/// run"): the launcher publishes every block it records there, and up to [`MAX_OBSERVERS`]
/// monitors subscribe. Its subscribers' buffers overflow safely — a full one loses its oldest
/// block — so an observer that falls behind or never reads loses blocks and stalls nobody;
/// the loop's own services admit no subscriber but the loop's.
pub struct Observed<B: Block + std::fmt::Debug> {
    service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, B, ()>,
    publisher: iceoryx2::port::publisher::Publisher<Ipc, B, ()>,
}

impl<B: Block + std::fmt::Debug> Observed<B> {
    pub fn service_name(topic: TopicName) -> String {
        format!("rodloop/observe/{}", topic.block().to_lowercase())
    }

    /// Creates the observer service of `topic` with its one publisher (the launcher).
    pub fn create(
        node: &Node<Ipc>,
        topic: TopicName,
        layout: Layout,
    ) -> Result<Observed<B>, TransportError> {
        let name = Self::service_name(topic);
        let attributes = AttributeSpecifier::new()
            .define(&key()?, &value(&layout.describe())?)
            .map_err(|e| ipc_err("attribute", e))?;
        let service = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<B>()
            .max_publishers(1)
            .max_subscribers(MAX_OBSERVERS)
            .history_size(0)
            .subscriber_max_buffer_size(BUFFER)
            .enable_safe_overflow(true)
            .create_with_attributes(&attributes)
            .map_err(|e| ipc_err(format!("service `{name}`"), e))?;
        let publisher = service
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| ipc_err(format!("publisher of `{name}`"), e))?;
        Ok(Observed { service, publisher })
    }

    /// Copies `block` to the observers, if any are there (a look at a counter otherwise); a
    /// block that cannot be loaned (every sample held by slow observers) is not sent.
    pub fn offer(&self, block: &B) {
        if self.service.dynamic_config().number_of_subscribers() == 0 {
            return;
        }
        if let Ok(sample) = self.publisher.loan_uninit() {
            let _ = sample.write_payload(*block).send();
        }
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
    /// The publisher whose blocks it takes, once the launcher named it ([`Receiver::from_publisher`]).
    publisher: std::cell::Cell<Option<u128>>,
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
    /// From now on only blocks of the publisher `id` are taken (the one the launcher checked
    /// and named at the start: [`go_line`]); a block of any other is a protocol error.
    pub fn from_publisher(&self, id: Option<u128>) {
        self.publisher.set(id);
    }

    /// A received sample's checks: its publisher, then its tick, grid and version.
    fn check(&self, sample: &Sample<Ipc, B, ()>, tick: u64) -> Result<(), TransportError> {
        if let Some(id) = self.publisher.get() {
            let from = sample.header().publisher_id().value();
            if from != id {
                return Err(TransportError::BadBlock {
                    topic: self.name,
                    reason: format!(
                        "a {} block of tick {} came from publisher {from:032x}, not the run's {id:032x}: another process publishes on `{}`",
                        self.name.block(),
                        Block::header(sample.payload()).tick,
                        self.name.service()
                    ),
                });
            }
        }
        self.layout
            .check(Block::header(sample.payload()), self.name.block(), tick)
            .map_err(|reason| TransportError::BadBlock {
                topic: self.name,
                reason: reason.to_string(),
            })
    }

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
        self.wait_for(Some(tick), timeout, stop)
    }

    /// The next block, of whatever tick it is (each is checked against its own): for a consumer
    /// that passes blocks on, such as the link to another host, whose peers check the ticks.
    pub fn next_any(
        &self,
        timeout: Duration,
        stop: &dyn Fn() -> Option<String>,
    ) -> Result<Sample<Ipc, B, ()>, TransportError> {
        self.wait_for(None, timeout, stop)
    }

    /// [`Receiver::next`], for tick `tick` or (`None`) the next block's own.
    fn wait_for(
        &self,
        tick: Option<u64>,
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
                let tick = tick.unwrap_or(Block::header(sample.payload()).tick);
                self.check(&sample, tick)?;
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
                    tick: tick.unwrap_or(0),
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
                    .map_err(|reason| TransportError::BadBlock {
                        topic: self.name,
                        reason: reason.to_string(),
                    })?;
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
    /// The topics of `config`'s run as a role opens them, each on its grid: Measurement on the
    /// sensor's markers, Truth on the plant's grid, Estimate and Command on the estimator's.
    pub fn open(
        node: &Node<Ipc>,
        domain: &Domain,
        config: &crate::config::Config,
    ) -> Result<Topics, TransportError> {
        let grid = |t| layout_of(t, config);
        use TopicName as T;
        Ok(Topics {
            measurement: Topic::open(node, domain, T::Measurement, grid(T::Measurement))?,
            truth: Topic::open(node, domain, T::Truth, grid(T::Truth))?,
            estimate: Topic::open(node, domain, T::Estimate, grid(T::Estimate))?,
            command: Topic::open(node, domain, T::Command, grid(T::Command))?,
        })
    }

    /// The topics of `config`'s run as the launcher creates them, with exactly the ports the
    /// run's roles and recorder take ([`loop_ports`]).
    pub fn create(
        node: &Node<Ipc>,
        domain: &Domain,
        config: &crate::config::Config,
    ) -> Result<Topics, TransportError> {
        // each topic on its grid, with its ports
        fn made<B: Block + std::fmt::Debug>(
            node: &Node<Ipc>,
            domain: &Domain,
            topic: TopicName,
            config: &crate::config::Config,
        ) -> Result<Topic<B>, TransportError> {
            let layout = layout_of(topic, config);
            Topic::create(node, domain, topic, layout, loop_ports(topic, config))
        }
        Ok(Topics {
            measurement: made(node, domain, TopicName::Measurement, config)?,
            truth: made(node, domain, TopicName::Truth, config)?,
            estimate: made(node, domain, TopicName::Estimate, config)?,
            command: made(node, domain, TopicName::Command, config)?,
        })
    }

    /// Every topic on one grid with one subscriber and listener each (the transport
    /// benchmarks, whose blocks carry headers only): created by the first peer...
    pub fn create_all(
        node: &Node<Ipc>,
        domain: &Domain,
        layout: Layout,
    ) -> Result<Topics, TransportError> {
        let one = Ports {
            subscribers: 1,
            listeners: 1,
        };
        Ok(Topics {
            measurement: Topic::create(node, domain, TopicName::Measurement, layout, one)?,
            truth: Topic::create(node, domain, TopicName::Truth, layout, one)?,
            estimate: Topic::create(node, domain, TopicName::Estimate, layout, one)?,
            command: Topic::create(node, domain, TopicName::Command, layout, one)?,
        })
    }

    /// ... and opened by the others.
    pub fn open_all(
        node: &Node<Ipc>,
        domain: &Domain,
        layout: Layout,
    ) -> Result<Topics, TransportError> {
        Ok(Topics {
            measurement: Topic::open(node, domain, TopicName::Measurement, layout)?,
            truth: Topic::open(node, domain, TopicName::Truth, layout)?,
            estimate: Topic::open(node, domain, TopicName::Estimate, layout)?,
            command: Topic::open(node, domain, TopicName::Command, layout)?,
        })
    }

    /// Whether every topic the run uses has all its ports.
    pub fn complete(&self, config: &crate::config::Config) -> bool {
        let used = |t| loop_ports(t, config).subscribers > 0;
        let ports = |t| loop_ports(t, config);
        use TopicName as T;
        (!used(T::Measurement) || self.measurement.complete(ports(T::Measurement)))
            && (!used(T::Truth) || self.truth.complete(ports(T::Truth)))
            && (!used(T::Estimate) || self.estimate.complete(ports(T::Estimate)))
            && (!used(T::Command) || self.command.complete(ports(T::Command)))
    }

    /// What the topics the run uses still lack: "`rodloop/command`: 0 of 1 publishers, 2 of 3
    /// subscribers, 1 of 2 listeners", one entry per incomplete topic.
    pub fn missing(&self, config: &crate::config::Config) -> Vec<String> {
        fn lack<B: Block + std::fmt::Debug>(t: &Topic<B>, ports: Ports) -> Option<String> {
            if ports.subscribers == 0 || t.complete(ports) {
                return None;
            }
            let d = t.service.dynamic_config();
            Some(format!(
                "`{}`: {} of 1 publishers, {} of {} subscribers, {} of {} listeners",
                t.name.service(),
                d.number_of_publishers(),
                d.number_of_subscribers(),
                ports.subscribers,
                t.event.dynamic_config().number_of_listeners(),
                ports.listeners
            ))
        }
        let ports = |t| loop_ports(t, config);
        use TopicName as T;
        [
            lack(&self.measurement, ports(T::Measurement)),
            lack(&self.truth, ports(T::Truth)),
            lack(&self.estimate, ports(T::Estimate)),
            lack(&self.command, ports(T::Command)),
        ]
        .into_iter()
        .flatten()
        .collect()
    }

    /// Every port of every topic, by the PID of the process that holds it: (topic, PID, kind).
    pub fn holders(&self) -> Vec<(TopicName, u32, &'static str)> {
        let tag = |t: TopicName, h: Vec<(u32, &'static str)>| {
            h.into_iter().map(move |(pid, kind)| (t, pid, kind))
        };
        tag(TopicName::Measurement, self.measurement.holders())
            .chain(tag(TopicName::Truth, self.truth.holders()))
            .chain(tag(TopicName::Estimate, self.estimate.holders()))
            .chain(tag(TopicName::Command, self.command.holders()))
            .collect()
    }
}

/// The start signal the launcher sends each role once every port of the run is there and
/// checked: `go`, then `<topic>=<publisher id, 32 hex digits>` for each topic with a publisher
/// (`go measurement=… truth=… estimate=… command=…`), one line.
pub fn go_line(topics: &Topics) -> String {
    let mut line = "go".to_string();
    let ids = [
        (TopicName::Measurement, topics.measurement.publisher_id()),
        (TopicName::Truth, topics.truth.publisher_id()),
        (TopicName::Estimate, topics.estimate.publisher_id()),
        (TopicName::Command, topics.command.publisher_id()),
    ];
    for (topic, id) in ids {
        if let Some(id) = id {
            line.push_str(&format!(" {}={id:032x}", topic.block().to_lowercase()));
        }
    }
    line
}

/// The publisher ids of a [`go_line`], by topic: `None` for a line that is not one.
pub fn parse_go(line: &str) -> Option<Vec<(TopicName, u128)>> {
    let mut words = line.split_whitespace();
    if words.next()? != "go" {
        return None;
    }
    let mut ids = Vec::new();
    for word in words {
        let (topic, id) = word.split_once('=')?;
        let topic = [
            TopicName::Measurement,
            TopicName::Truth,
            TopicName::Estimate,
            TopicName::Command,
        ]
        .into_iter()
        .find(|t| t.block().to_lowercase() == topic)?;
        ids.push((topic, u128::from_str_radix(id, 16).ok()?));
    }
    Some(ids)
}

/// The grid of `topic` in `config`'s run: Measurement on the sensor's markers, Truth on the
/// plant's grid, Estimate and Command on the estimator's.
pub fn layout_of(topic: TopicName, config: &crate::config::Config) -> Layout {
    match topic {
        TopicName::Measurement => Layout::sensor(config),
        TopicName::Truth => Layout::plant(config),
        TopicName::Estimate | TopicName::Command => Layout::model(config),
    }
}

/// The ports of `topic` in `config`'s run on this host: each consumer role's subscriber (with
/// a listener) and the recorder's (without: it naps, [`Topic::napping_subscriber`]); in a run
/// split across two hosts (`services.here`), only the consumers that run here, and the link's
/// subscriber (with a listener) for a topic published here, which it carries to the other host.
/// A topic nobody publishes in this run (Truth from a driver without it, Estimate without an
/// estimator, Command without a controller) has none.
pub fn loop_ports(topic: TopicName, config: &crate::config::Config) -> Ports {
    use crate::config::Role;
    if !topic.published(config) {
        return Ports {
            subscribers: 0,
            listeners: 0,
        };
    }
    let here = |r: Role| config.runs_here(r);
    let estimator = config.estimator.enabled && here(Role::Estimator);
    let controller = config.control.enabled && here(Role::Controller);
    let consumers = match topic {
        TopicName::Measurement => usize::from(estimator),
        TopicName::Truth => usize::from(controller && !config.estimator.enabled),
        TopicName::Estimate => usize::from(controller),
        TopicName::Command => usize::from(here(Role::Driver)) + usize::from(estimator),
    };
    let link = usize::from(config.split() && here(topic.role()));
    Ports {
        subscribers: consumers + link + 1,
        listeners: consumers + link,
    }
}
