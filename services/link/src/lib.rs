//! `rodloop role link`: one host's side of a run split across two (`services.here`). It
//! carries every block this host's roles publish to the other host, and publishes here, into
//! this host's iceoryx2 topics, every block the other host's roles publish — so that each
//! host's roles and recorder see the whole run, as in a run on one host.
//!
//! It is a role of the run like the others: the launcher starts it, checks its ports at the
//! start gate, and it ends when the launcher closes its stdin. Its life:
//!
//! 1. the Zenoh peer ([`peer`]: on `link.listen` / `link.connect`, no scouting);
//! 2. a Zenoh subscriber and an iceoryx2 publisher for each topic published on the other host,
//!    an iceoryx2 subscriber for each published here;
//! 3. its liveliness token, `rodloop/<run>/host/<roles>/<host>/<contract>` ([`keys`]), once all
//!    of those exist: a peer that sees it may send;
//! 4. the wait for the other host's token (`link.wait_s`): it must run the roles this host does
//!    not, and have the same contract; then `linked <host> <roles>` on stdout, which the
//!    launcher waits for before it lets its roles begin;
//! 5. the run: a thread per topic and direction. A block from here is taken from iceoryx2,
//!    encoded (`Block::encode`) and put on its key; a block from there is checked (the
//!    contract in its attachment, its sequence number) and decoded into a loaned iceoryx2
//!    sample. No role's thread sends on the network: the link is a process of its own, on the
//!    core the launcher gives it;
//! 6. the end: `done` on its end key when the launcher ended the run (an `end` line before its
//!    stdin closed), or why it stopped otherwise; it fails (exit 1) with one line naming the
//!    other host when that host's token goes (its link ended, its host or the network is gone,
//!    its lease — `safety.peer_deadline_ms` — ran out) before that host said its run was done.
//!
//! In a lockstep run a block is never dropped (the send waits for room: determinism). In a
//! `--realtime` run a block a role of the other host waits for (Measurement, Command, the
//! controller's Estimate) goes at Zenoh's real-time priority, and a send that finds the queue
//! full (16 batches) waits at most 50 µs and drops it: the role that waits for it then ends the
//! run on the missing tick, as for a peer that fell silent. A block only the other host's
//! recorder takes goes at the data priority and is never dropped.

pub mod keys;
pub mod peer;
pub mod ros;

use rodloop_runtime::process::{self, exit_with, Ended, Lifeline, ProcessArgs, STARTUP_TIMEOUT};
use rodloop_shared::blocks::{Block, Command, Estimate, Measurement, Truth};
use rodloop_shared::config::Config;
use rodloop_shared::transport::{
    layout_of, loop_ports, node, Domain, Topic, TopicName, TransportError,
};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::{Sample, SampleKind};
use zenoh::Wait;

/// How many blocks of one topic wait in the link, received and not yet published here.
const INBOX: usize = 1024;
/// How long a thread of the link waits before it looks at the run's state again.
const SLICE: Duration = Duration::from_millis(2);

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with("link", run(args));
}

/// What the link's threads share.
struct Shared {
    config: Config,
    domain: Domain,
    zenoh: peer::Peer,
    contract: u64,
    realtime: bool,
    /// Set when a thread ends: the others end too.
    over: AtomicBool,
    /// The highest tick of a block carried, either way (for the lines that say when).
    last_tick: AtomicU64,
}

/// A topic's blocks from the other host, as Zenoh delivered them.
struct Inbox {
    rx: mpsc::Receiver<Sample>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

/// What the link hears of the other host: its token coming or going, its end message.
enum Heard {
    Token(SampleKind, String),
    End(String),
}

impl Shared {
    /// A topic thread's node, lifeline and topic.
    fn open<B: Block + std::fmt::Debug>(
        &self,
        topic: TopicName,
    ) -> Result<
        (
            iceoryx2::node::Node<rodloop_shared::transport::Ipc>,
            Lifeline,
            Topic<B>,
        ),
        Ended,
    > {
        let node = node(
            &self.domain,
            &format!("link-{}", topic.block().to_lowercase()),
        )?;
        let lifeline = Lifeline::new(&node);
        let t = Topic::<B>::open(&node, &self.domain, topic, layout_of(topic, &self.config))?;
        Ok((node, lifeline, t))
    }

    /// Why a topic thread stops, once it must: the link ends ([`Shared::over`]) or the launcher
    /// does. The launcher watches this host's processes and stops the link when one dies: the
    /// threads look only at it (two atomic loads), not at the process list.
    fn stop(&self, lifeline: &Lifeline) -> Option<String> {
        match self.over.load(Ordering::SeqCst) {
            true => Some(LINK_ENDING.to_string()),
            false => lifeline.quick(),
        }
    }
}

/// The counts of one topic's blocks, for `link_timing.json`.
#[derive(Default)]
struct Counts {
    blocks: AtomicU64,
    /// Sequence numbers skipped: blocks the other host sent that never came.
    lost: AtomicU64,
}

/// The link's life: its peer, the other host's token and contract, a thread per topic, the
/// end word. Long because the start-up order is the protocol (the contract is checked before
/// any block crosses, the `linked` line comes after every subscription): one body keeps the
/// order in view.
fn run(args: &ProcessArgs) -> Result<(), Ended> {
    Lifeline::start();
    let config = args.load()?;
    let _ = args.settle(process::LINK_PRIORITY);
    let domain = args.domain()?;
    let contract = keys::contract(&config);
    let zenoh = peer::open(&config).map_err(|e| Ended::Failed(e.to_string()))?;
    let shared = Arc::new(Shared {
        config,
        domain,
        zenoh,
        contract,
        realtime: args.realtime,
        over: AtomicBool::new(false),
        last_tick: AtomicU64::new(0),
    });
    let config = &shared.config;
    let run_name = config.link.run.clone();
    let (ours, theirs) = (keys::roles_here(config), keys::roles_there(config));
    let host = host_name(config);
    let (ready_tx, ready_rx) = mpsc::channel::<Result<(), Ended>>();
    let mut threads = Vec::new();
    let mut counts = Vec::new();
    for topic in TopicName::ALL.into_iter().filter(|t| t.published(config)) {
        let c = Arc::new(Counts::default());
        counts.push((topic, config.runs_here(topic.role()), c.clone()));
        let (s, ready) = (shared.clone(), ready_tx.clone());
        let here = config.runs_here(topic.role());
        // the other host's topics: subscribed on the network before the token says we listen
        let inbox = match here {
            true => None,
            false => {
                // Zenoh's receiving thread hands each block over and returns (it waits only when
                // INBOX blocks wait here already); the topic's thread sleeps until one is there
                let (tx, rx) = mpsc::sync_channel::<Sample>(INBOX);
                let subscriber = shared
                    .zenoh
                    .declare_subscriber(keys::data(&run_name, topic))
                    .callback(move |sample| {
                        let _ = tx.send(sample);
                    })
                    .wait()
                    .map_err(|e| {
                        Ended::Failed(format!(
                            "cannot subscribe to the other host's {}: {e}",
                            topic.block()
                        ))
                    })?;
                Some(Inbox {
                    rx,
                    _subscriber: subscriber,
                })
            }
        };
        threads.push(std::thread::spawn(move || {
            let result = match (topic, inbox) {
                (TopicName::Measurement, None) => outbound::<Measurement>(&s, topic, &ready, &c),
                (TopicName::Truth, None) => outbound::<Truth>(&s, topic, &ready, &c),
                (TopicName::Estimate, None) => outbound::<Estimate>(&s, topic, &ready, &c),
                (TopicName::Command, None) => outbound::<Command>(&s, topic, &ready, &c),
                (TopicName::Measurement, Some(i)) => {
                    inbound::<Measurement>(&s, topic, i, &ready, &c)
                }
                (TopicName::Truth, Some(i)) => inbound::<Truth>(&s, topic, i, &ready, &c),
                (TopicName::Estimate, Some(i)) => inbound::<Estimate>(&s, topic, i, &ready, &c),
                (TopicName::Command, Some(i)) => inbound::<Command>(&s, topic, i, &ready, &c),
            };
            s.over.store(true, Ordering::SeqCst);
            // a thread that failed before it was ready says so there
            let _ = ready.send(result.as_ref().map(|_| ()).map_err(clone_ended));
            result
        }));
    }
    drop(ready_tx);
    let main_node = node(&shared.domain, "link")?;
    let lifeline = Lifeline::new(&main_node);
    let ended = (|| {
        // every port of this host's side exists before the other host may send
        for _ in 0..threads.len() {
            match ready_rx.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return Err(e),
                Err(_) => {
                    return Err(Ended::Failed(
                        "a thread of the link ended at its start".into(),
                    ))
                }
            }
        }
        let _token = shared
            .zenoh
            .liveliness()
            .declare_token(keys::host_token(&run_name, &ours, &host, contract))
            .wait()
            .map_err(|e| Ended::Failed(format!("cannot declare the link's token: {e}")))?;
        let (heard_tx, heard) = mpsc::channel::<Heard>();
        let tokens = heard_tx.clone();
        let _peers = shared
            .zenoh
            .liveliness()
            .declare_subscriber(keys::host_tokens(&run_name))
            .history(true)
            .callback(move |s| {
                let _ = tokens.send(Heard::Token(s.kind(), s.key_expr().as_str().to_string()));
            })
            .wait()
            .map_err(|e| Ended::Failed(format!("cannot watch for the other host: {e}")))?;
        let _said = shared
            .zenoh
            .declare_subscriber(keys::ends(&run_name))
            .callback(move |s| {
                let word = s
                    .payload()
                    .try_to_string()
                    .map(|w| w.into_owned())
                    .unwrap_or_default();
                let _ = heard_tx.send(Heard::End(word));
            })
            .wait()
            .map_err(|e| Ended::Failed(format!("cannot watch for the other host's end: {e}")))?;
        let peer = wait_for_peer(&shared, &heard, &theirs, &lifeline)?;
        {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "linked {} {}", peer.host, peer.roles);
            let _ = out.flush();
        }
        watch(&shared, &heard, &peer, &lifeline)
    })();
    shared.over.store(true, Ordering::SeqCst);
    // a thread's own failure (or stop) says more than the watch's
    let mut first_error = None;
    for t in threads {
        match t.join() {
            Ok(Err(e)) if first_error.is_none() => first_error = Some(e),
            Err(_) if first_error.is_none() => {
                first_error = Some(Ended::Failed("a thread of the link panicked".into()))
            }
            _ => {}
        }
    }
    let first_error = first_error.or(ended.err());
    // this host's side is over: the other host hears why (after every block: blocks go at a
    // higher priority)
    let word = match &first_error {
        None => "done".to_string(),
        // as the other host's line says it: "... ended its side of the run: its launcher is gone"
        Some(Ended::Failed(e)) | Some(Ended::Stopped(e)) | Some(Ended::BadBlock(_, e)) => {
            e.replacen("the launcher", "its launcher", 1)
        }
    };
    let _ = shared
        .zenoh
        .put(keys::end(&run_name, &ours), word)
        .congestion_control(CongestionControl::Block)
        .wait();
    let report = serde_json::json!({
        "host": host,
        "roles": ours,
        "contract": format!("{contract:016x}"),
        "topics": counts.iter().map(|(t, here, c)| serde_json::json!({
            "topic": t.block(),
            "direction": if *here { "sent" } else { "received" },
            "blocks": c.blocks.load(Ordering::SeqCst),
            "lost": c.lost.load(Ordering::SeqCst),
        })).collect::<Vec<_>>(),
    });
    let _ = process::write_report(&args.out, "link_timing.json", &report);
    let _ = shared.zenoh.close().wait();
    match first_error {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Whether a role of the other host takes `topic`'s blocks (it is published here): the
/// estimator the Measurement, the controller the Estimate (or the Truth, in a run without an
/// estimator), the driver and the estimator the Command.
fn critical(config: &Config, topic: TopicName) -> bool {
    use rodloop_shared::config::Role;
    let there = |r: Role| !config.runs_here(r);
    let (estimator, controller) = (config.estimator.enabled, config.control.enabled);
    match topic {
        TopicName::Measurement => estimator && there(Role::Estimator),
        TopicName::Truth => controller && !estimator && there(Role::Controller),
        TopicName::Estimate => controller && there(Role::Controller),
        TopicName::Command => there(Role::Driver) || (estimator && there(Role::Estimator)),
    }
}

/// How a thread that was told to stop ends: well when the link ends (the launcher ended the
/// run, or another thread ended it), stopped otherwise (a peer of this host died).
fn ended_as(why: String) -> Result<(), Ended> {
    match why.as_str() {
        LINK_ENDING => Ok(()),
        _ if process::launcher_ended() => Ok(()),
        _ => Err(Ended::Stopped(why)),
    }
}

/// What [`Shared::over`] makes a thread's stop say.
const LINK_ENDING: &str = "the link is ending";

fn clone_ended(e: &Ended) -> Ended {
    match e {
        Ended::Failed(s) => Ended::Failed(s.clone()),
        Ended::Stopped(s) => Ended::Stopped(s.clone()),
        Ended::BadBlock(p, s) => Ended::BadBlock(p, s.clone()),
    }
}

/// This host's name in the other host's lines: `link.host`, or the kernel's host name.
fn host_name(config: &Config) -> String {
    if !config.link.host.is_empty() {
        return config.link.host.clone();
    }
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most buf.len() bytes into buf.
    let r = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    let name = match r {
        0 => {
            let end = buf.iter().position(|b| *b == 0).unwrap_or(buf.len());
            String::from_utf8_lossy(&buf[..end]).into_owned()
        }
        _ => String::new(),
    };
    // a key chunk takes no `/`, `*`, `$`, `?` or `#`
    let clean: String = name
        .chars()
        .map(|c| match c.is_ascii_alphanumeric() || "-_.".contains(c) {
            true => c,
            false => '_',
        })
        .take(64)
        .collect();
    match clean.is_empty() {
        true => "host".into(),
        false => clean,
    }
}

/// The other host, as its token named it.
struct Peer {
    roles: String,
    host: String,
    key: String,
}

impl Peer {
    fn named(&self) -> String {
        format!(
            "the host `{}` ({})",
            self.host,
            self.roles.replace('+', ", ")
        )
    }
}

/// Waits up to `link.wait_s` for the other host's token: it must run `theirs` and have this
/// host's contract.
fn wait_for_peer(
    shared: &Shared,
    heard: &mpsc::Receiver<Heard>,
    theirs: &str,
    lifeline: &Lifeline,
) -> Result<Peer, Ended> {
    let began = Instant::now();
    let wait = Duration::from_secs_f64(shared.config.link.wait_s);
    let ours = keys::roles_here(&shared.config);
    loop {
        if let Some(why) = lifeline.quick() {
            return Err(Ended::Stopped(why));
        }
        if shared.over.load(Ordering::SeqCst) {
            return Err(Ended::Failed(
                "a thread of the link ended before the other host came".into(),
            ));
        }
        if began.elapsed() > wait {
            return Err(Ended::Failed(format!(
                "no other host came within link.wait_s = {} s (run `{}`, the {} to run there; listen {:?}, connect {:?})",
                shared.config.link.wait_s,
                shared.config.link.run,
                theirs.replace('+', " and "),
                shared.config.link.listen,
                shared.config.link.connect
            )));
        }
        let Ok(Heard::Token(SampleKind::Put, key)) = heard.recv_timeout(SLICE) else {
            continue;
        };
        let Some((roles, host, contract)) = keys::parse_host_token(&key) else {
            continue;
        };
        if roles == ours && contract == shared.contract && host == host_name(&shared.config) {
            // our own token
            continue;
        }
        if roles != theirs {
            return Err(Ended::Failed(format!(
                "the host `{host}` of run `{}` runs the {}, and this host the {}: the two hosts' services.here must split the run's roles ({}) between them",
                shared.config.link.run,
                roles.replace('+', " and "),
                ours.replace('+', " and "),
                shared.config.roles().map(|r| r.name()).collect::<Vec<_>>().join(", ")
            )));
        }
        if contract != shared.contract {
            return Err(Ended::Failed(format!(
                "the host `{host}` runs another configuration (contract {contract:016x} there, {:016x} here): both hosts of a split run take the same one, but for services.here, services.driver, services.record, services.critical_core, services.idle_poll, [output], [link] and [ros]",
                shared.contract
            )));
        }
        return Ok(Peer { roles, host, key });
    }
}

/// Watches the run until this host's side ends: `Ok` when the launcher ended it (its `end`
/// line), the other host's loss or its stop as an error naming it, a thread's failure as its
/// own.
fn watch(
    shared: &Shared,
    heard: &mpsc::Receiver<Heard>,
    peer: &Peer,
    lifeline: &Lifeline,
) -> Result<(), Ended> {
    let mut peer_done = false;
    let mut gone: Option<Instant> = None;
    loop {
        if process::launcher_ended() {
            return Ok(());
        }
        if let Some(why) = lifeline.quick() {
            return Err(Ended::Stopped(why));
        }
        if shared.over.load(Ordering::SeqCst) {
            // a thread ended: its error is the link's
            return Err(Ended::Stopped("a thread of the link ended".into()));
        }
        // a token that went may have said why just before: its word is waited for a little
        if gone.is_some_and(|t| t.elapsed() > FINAL_WORD) && !peer_done {
            return Err(Ended::Failed(format!(
                "{} went away: its link closed or fell silent for safety.peer_deadline_ms = {} ms (the host, its link process or the network between is gone)",
                peer.named(),
                shared.config.safety.peer_deadline_ms
            )));
        }
        match heard.recv_timeout(SLICE) {
            Ok(Heard::End(word)) => match word.as_str() {
                "done" => peer_done = true,
                why => {
                    return Err(Ended::Failed(format!(
                        "{} ended its side of the run: {why}",
                        peer.named()
                    )))
                }
            },
            Ok(Heard::Token(SampleKind::Delete, key)) if key == peer.key => {
                gone.get_or_insert_with(Instant::now);
            }
            _ => {}
        }
    }
}

/// How long the link waits, once the other host's token went, for the word that says why.
const FINAL_WORD: Duration = Duration::from_millis(200);

/// A topic published here: each block taken from iceoryx2, encoded and put on its key.
fn outbound<B: Block + std::fmt::Debug>(
    s: &Shared,
    topic: TopicName,
    ready: &mpsc::Sender<Result<(), Ended>>,
    counts: &Counts,
) -> Result<(), Ended> {
    let (_node, lifeline, t) = s.open::<B>(topic)?;
    let rx = t.subscriber()?;
    // on the loop's path when a role of the other host takes it (Truth and Estimate otherwise
    // go to its recorder only): at Zenoh's real-time priority, and in a --realtime run dropped
    // rather than waited for when the queue is full. Everything else is never dropped: a lockstep
    // run's blocks, and the recorder's
    let critical = critical(&s.config, topic);
    let publisher = s
        .zenoh
        .declare_publisher(keys::data(&s.config.link.run, topic))
        .congestion_control(match s.realtime && critical {
            true => CongestionControl::Drop,
            false => CongestionControl::Block,
        })
        .priority(match critical {
            true => Priority::RealTime,
            false => Priority::Data,
        })
        .express(true)
        .wait()
        .map_err(|e| Ended::Failed(format!("cannot publish {} on the link: {e}", topic.block())))?;
    let _ = ready.send(Ok(()));
    let stop = || s.stop(&lifeline);
    // the launcher's go, once the other host is there; or the link's end, if it never is
    let go = loop {
        if let Some(go) = lifeline.go() {
            break go;
        }
        if let Some(why) = stop() {
            return ended_as(why);
        }
        std::thread::sleep(Duration::from_micros(200));
    };
    rx.from_publisher(go.publisher(topic));
    let mut encoded = Vec::with_capacity(std::mem::size_of::<B>());
    let mut seq = 0u64;
    loop {
        let sample = match rx.next_any(Duration::MAX, &stop) {
            Ok(sample) => sample,
            // every block that came was carried: the run is over here, or it stopped
            Err(TransportError::Stopped(why)) => return ended_as(why),
            Err(e) => return Err(e.into()),
        };
        encoded.clear();
        sample.payload().encode(&mut encoded);
        let tick = sample.payload().header().tick;
        drop(sample);
        seq += 1;
        publisher
            .put(encoded.as_slice())
            .attachment(&keys::attachment(seq, s.contract)[..])
            .wait()
            .map_err(|e| {
                Ended::Failed(format!(
                    "cannot send {} of tick {tick} to the other host: {e}",
                    topic.block()
                ))
            })?;
        counts.blocks.fetch_add(1, Ordering::Relaxed);
        s.last_tick.fetch_max(tick, Ordering::Relaxed);
    }
}

/// A topic published on the other host: each block from the network checked and published
/// here.
fn inbound<B: Block + std::fmt::Debug>(
    s: &Shared,
    topic: TopicName,
    inbox: Inbox,
    ready: &mpsc::Sender<Result<(), Ended>>,
    counts: &Counts,
) -> Result<(), Ended> {
    let (_node, lifeline, t) = s.open::<B>(topic)?;
    let ports = loop_ports(topic, &s.config);
    let stop = || s.stop(&lifeline);
    let tx = t.publisher_for(ports.subscribers, ports.listeners, STARTUP_TIMEOUT, &stop)?;
    let _ = ready.send(Ok(()));
    let from = || {
        format!(
            "the other host's {}",
            topic.publisher().trim_start_matches("the ")
        )
    };
    let mut seq = 0u64;
    loop {
        let sample = match inbox.rx.recv_timeout(SLICE) {
            Ok(sample) => sample,
            // what came before the end is published first
            Err(_) => match stop() {
                Some(why) => return ended_as(why),
                None => continue,
            },
        };
        let Some((n, contract)) = sample
            .attachment()
            .and_then(|a| keys::parse_attachment(&a.to_bytes()))
        else {
            return Err(Ended::BadBlock(
                "the link",
                format!("a {} from the network has no rodloop attachment (sequence number, contract): another program publishes on `{}`", topic.block(), keys::data(&s.config.link.run, topic)),
            ));
        };
        if contract != s.contract {
            return Err(Ended::BadBlock(
                "the link",
                format!("a {} of contract {contract:016x} came, where this run's is {:016x}: another run publishes on `{}`", topic.block(), s.contract, keys::data(&s.config.link.run, topic)),
            ));
        }
        if n > seq + 1 {
            counts.lost.fetch_add(n - seq - 1, Ordering::Relaxed);
        }
        seq = n;
        let bytes = sample.payload().to_bytes();
        let mut tick = 0;
        tx.try_send(|b: &mut B| {
            b.decode(&bytes).map_err(|e| {
                Ended::BadBlock("the link", format!("{} of {}: {e}", topic.block(), from()))
            })?;
            tick = b.header().tick;
            Ok::<(), Ended>(())
        })?;
        counts.blocks.fetch_add(1, Ordering::Relaxed);
        s.last_tick.fetch_max(tick, Ordering::Relaxed);
    }
}
