//! What the three role processes share: their command line, pinning, the "is my launcher still
//! there" check, and the one-line error and exit code a failing process leaves.

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use rodloop_report::RunError;
use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::domain::DomainError;
use rodloop_shared::transport::{Domain, Ipc, TopicName, TransportError};
use std::cell::Cell;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use std::time::Instant;

/// How long a peer may take for tick 0's block: start-up (a process, its filter, its
/// subscriptions) included. Every later block is due within `safety.peer_deadline_ms`.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);

/// How long a wait for tick `k`'s block lasts before its publisher is treated as gone.
pub fn deadline(config: &Config, k: u64) -> Duration {
    match k {
        0 => STARTUP_TIMEOUT,
        _ => Duration::from_secs_f64(config.safety.peer_deadline_ms * 1e-3),
    }
}

/// A role's exit code when it failed itself (its error line says how).
pub const EXIT_FAILED: i32 = 1;
/// A role's exit code when it stopped because a peer, or the launcher, was lost: not its fault
/// (the launcher names the role that was).
pub const EXIT_STOPPED: i32 = 3;
/// A role's exit code when it stopped on a peer's bad block (its tick, grid, version or
/// publisher): the peer's fault. Its line names the peer: `<role>: bad block from the <peer>:
/// ...`, and the launcher names that peer.
pub const EXIT_BAD_BLOCK: i32 = 4;

/// How a role's run ended, if not well.
#[derive(Debug)]
pub enum Ended {
    /// Its own failure.
    Failed(String),
    /// A peer or the launcher was lost, or the launcher stopped the run.
    Stopped(String),
    /// A peer sent a bad block: the peer ("the driver", ...) and what was wrong.
    BadBlock(&'static str, String),
}

impl From<String> for Ended {
    fn from(e: String) -> Ended {
        Ended::Failed(e)
    }
}

impl From<ConfigError> for Ended {
    fn from(e: ConfigError) -> Ended {
        Ended::Failed(e.to_string())
    }
}

impl From<DomainError> for Ended {
    fn from(e: DomainError) -> Ended {
        Ended::Failed(e.to_string())
    }
}

impl From<RunError> for Ended {
    fn from(e: RunError) -> Ended {
        Ended::Failed(e.to_string())
    }
}

impl From<TransportError> for Ended {
    fn from(e: TransportError) -> Ended {
        match e {
            TransportError::Stopped(_) | TransportError::Silent { .. } => {
                Ended::Stopped(e.to_string())
            }
            TransportError::BadBlock { topic, reason } => {
                Ended::BadBlock(topic.publisher(), reason)
            }
            other => Ended::Failed(other.to_string()),
        }
    }
}

/// The run's publishers, as the launcher's `go` named them.
pub struct Go(&'static [(TopicName, u128)]);

impl Go {
    /// The id of `topic`'s publisher: a receiver takes blocks of it only
    /// (`Receiver::from_publisher`).
    pub fn publisher(&self, topic: TopicName) -> Option<u128> {
        self.0.iter().find(|(t, _)| *t == topic).map(|(_, id)| *id)
    }
}

/// Set by SIGTERM or SIGINT: the launcher stops the run (a Ctrl-C reaches the whole process
/// group; the launcher, not each role, decides what happens).
static TERMINATE: AtomicBool = AtomicBool::new(false);
/// Set by the launcher's `end` line: the run is complete (its stdin closes next). A stdin that
/// closes without it is a launcher that is gone or gave up.
static ENDED: AtomicBool = AtomicBool::new(false);
/// Set once stdin reaches its end: the launcher has closed it (the run is over) or is gone.
static STDIN_CLOSED: AtomicBool = AtomicBool::new(false);
/// The launcher's `go` line, once it came: every port of the run is there and checked, and
/// these are the publishers of the run (`transport::go_line`).
static GO: std::sync::OnceLock<Vec<(TopicName, u128)>> = std::sync::OnceLock::new();
/// Whether [`Lifeline::start`] runs the stdin watcher.
static WATCHING: AtomicBool = AtomicBool::new(false);

extern "C" fn on_terminate(_: libc::c_int) {
    // async-signal-safe: one atomic store
    TERMINATE.store(true, Ordering::SeqCst);
}

/// Makes SIGTERM and SIGINT set a flag instead of ending the process.
pub fn catch_termination() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(
            libc::SIGTERM,
            on_terminate as *const () as libc::sighandler_t,
        );
        libc::signal(
            libc::SIGINT,
            on_terminate as *const () as libc::sighandler_t,
        );
    }
}

/// Whether the launcher said the run is complete (its `end` line).
pub fn launcher_ended() -> bool {
    ENDED.load(Ordering::SeqCst)
}

/// Whether SIGTERM or SIGINT came.
pub fn terminated() -> bool {
    TERMINATE.load(Ordering::SeqCst)
}

/// How often a waiting role asks iceoryx2 whether a peer's process died (each look lists the
/// run's nodes: tens of µs).
const DEAD_NODE_EVERY: Duration = Duration::from_millis(2);

/// What a role watches while it waits: the launcher (stdin closed early, or a SIGTERM from it)
/// and, through iceoryx2's dead-node detection, every other process of the run.
pub struct Lifeline {
    config: iceoryx2::config::Config,
    looked: Cell<Option<Instant>>,
}

impl Lifeline {
    /// Starts watching stdin (a thread that waits for its end) and catches SIGTERM/SIGINT.
    pub fn start() {
        catch_termination();
        if !WATCHING.swap(true, Ordering::SeqCst) {
            std::thread::spawn(|| {
                let mut stdin = std::io::stdin().lock();
                let mut line = String::new();
                if std::io::BufRead::read_line(&mut stdin, &mut line).is_ok_and(|n| n > 0) {
                    if let Some(ids) = rodloop_shared::transport::parse_go(&line) {
                        let _ = GO.set(ids);
                    }
                }
                // then `end` when the launcher ends a complete run, before it closes stdin
                line.clear();
                while std::io::BufRead::read_line(&mut stdin, &mut line).is_ok_and(|n| n > 0) {
                    if line.trim() == "end" {
                        ENDED.store(true, Ordering::SeqCst);
                    }
                    line.clear();
                }
                STDIN_CLOSED.store(true, Ordering::SeqCst);
            });
        }
    }

    /// The watch over the peers of `node`'s run ([`Lifeline::start`] must have run).
    pub fn new(node: &Node<Ipc>) -> Lifeline {
        Lifeline {
            config: node.config().clone(),
            looked: Cell::new(None),
        }
    }

    /// Waits for the launcher's `go` (its start gate: every port of the run is there and held
    /// by the run's own processes); returns the run's publishers it names.
    pub fn await_go(&self) -> Result<Go, Ended> {
        loop {
            if let Some(ids) = GO.get() {
                return Ok(Go(ids));
            }
            if let Some(why) = self.check() {
                return Err(Ended::Stopped(why));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// The launcher's `go`, if it has come (no wait).
    pub fn go(&self) -> Option<Go> {
        GO.get().map(|ids| Go(ids))
    }

    /// `Some(why)` once the launcher stopped the run or is gone: two atomic loads, for every
    /// tick.
    pub fn quick(&self) -> Option<String> {
        if terminated() {
            return Some("the launcher stopped the run".to_string());
        }
        if STDIN_CLOSED.load(Ordering::SeqCst) {
            return Some("the launcher is gone".to_string());
        }
        None
    }

    /// `Some(why)` once the role must stop: [`Lifeline::quick`], or a peer process of the run
    /// died (for a wait that has lasted: the look costs tens of µs to a millisecond).
    pub fn check(&self) -> Option<String> {
        if let Some(why) = self.quick() {
            return Some(why);
        }
        let now = Instant::now();
        if self
            .looked
            .get()
            .is_some_and(|t| now.duration_since(t) < DEAD_NODE_EVERY)
        {
            return None;
        }
        self.looked.set(Some(now));
        dead_peer(&self.config)
    }
}

/// Whether a node of this name only observes the run (`ros`, `monitor…`, `observer…`): it holds
/// no port of the loop, and the loop does not stop when it dies.
pub fn is_observer(name: &str) -> bool {
    name == "ros" || name.starts_with("monitor") || name.starts_with("observer")
}

/// The name of a node of the run (prefix of `config`) whose process died, if one did.
pub fn dead_peer(config: &iceoryx2::config::Config) -> Option<String> {
    let mut dead = None;
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            // an observer's node (the ROS 2 role, a monitor on the observer copies) is no peer
            // of the loop: its death stops nothing
            if view
                .details()
                .as_ref()
                .is_some_and(|d| is_observer(d.name().as_str()))
            {
                return CallbackProgression::Continue;
            }
            let name = view.details().as_ref().map_or("a peer".to_string(), |d| {
                format!("the {}", d.name().as_str())
            });
            dead = Some(format!("{name} process died"));
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    dead
}

pub use rodloop_telemetry::host::monotonic_ns;

#[derive(clap::Parser, Debug)]
pub struct ProcessArgs {
    /// The run's configuration (the launcher writes it to DIR/config.toml).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The run's iceoryx2 prefix (every peer of one run uses the same).
    #[arg(long)]
    pub prefix: String,
    /// The run's iceoryx2 root folder (`rodloop_shared::domain`).
    #[arg(long, value_name = "DIR")]
    pub root: PathBuf,
    /// Pin this process to this CPU.
    #[arg(long)]
    pub core: Option<usize>,
    /// The run's output folder (latency histograms go there).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The driver ticks on the wall clock at 1/dt (late commands are counted deadline misses).
    #[arg(long)]
    pub realtime: bool,
}

impl ProcessArgs {
    pub fn load(&self) -> Result<Config, ConfigError> {
        Config::load(Some(&self.config), &[])
    }

    /// The run's domain: prefix, root and the secret from the environment.
    pub fn domain(&self) -> Result<Domain, DomainError> {
        Domain::join(&self.prefix, &self.root)
    }

    /// A role's start: pinned to its core and, in a `--realtime` run, first-in-first-out
    /// scheduled ([`realtime_scheduling`]); returns the policy it runs under.
    pub fn settle(&self, priority: i32) -> String {
        pin(self.core);
        match self.realtime {
            true => realtime_scheduling(priority),
            false => "SCHED_OTHER".to_string(),
        }
    }
}

/// Pins the calling thread to CPU `core` (built directly: `get_core_ids()` would only list the
/// cores of the current mask, and a child of a pinned parent would see one).
pub fn pin(core: Option<usize>) {
    if let Some(id) = core {
        let _ = rodloop_telemetry::pinning::pin_to(id);
    }
}

/// A role that has published the block the loop waits for, and has work left that the loop
/// does not wait for, lets the peer it just woke run first. Under the ordinary scheduler
/// (lockstep) and at one SCHED_FIFO priority a woken peer does not preempt its publisher:
/// without this, the controller's preparation of the next tick and the estimator's prediction
/// run before the driver takes its command, on the critical path. In a `--realtime` run the
/// priorities rise along the loop ([`DRIVER_PRIORITY`]) and the woken peer has preempted the
/// publisher already; the yield then returns at once. sched_yield(2) puts the caller behind
/// the runnable threads of its priority and returns at once when there are none.
pub fn after_the_critical_path() {
    std::thread::yield_now();
}

/// The SCHED_FIFO priorities of the roles of a `--realtime` run: above every ordinary process
/// (the recorder among them), below the threaded interrupt handlers of a PREEMPT_RT kernel (50),
/// and rising along the loop — estimator, controller, driver — so that the role a block wakes
/// preempts the role that published it. On their shared core each block is then taken the
/// moment it is sent, and what a publisher does after sending (the notifications to the other
/// listeners, its yield, the controller's preparation, the estimator's prediction) waits until
/// the loop has come round to the driver. With one priority for all three a woken peer waits
/// for its publisher to block or yield, and the estimator's work can come before the driver's
/// command (docs/decisions/0010-realtime-clock.md).
pub const ESTIMATOR_PRIORITY: i32 = 40;
pub const CONTROLLER_PRIORITY: i32 = 41;
pub const DRIVER_PRIORITY: i32 = 42;
/// The link of a run split across two hosts: on a core of its own (the launcher gives it the
/// recorder's), above ordinary work — it is on the loop's path between the hosts.
pub const LINK_PRIORITY: i32 = 39;

/// Asks the kernel to schedule this process first-in-first-out at `priority` (a woken role
/// preempts ordinary work on its core at once, as a control loop runs on a robot). Returns what
/// it got, for the run summary: "SCHED_FIFO 42", or the refusal (without the privilege,
/// CAP_SYS_NICE, the role stays under the ordinary scheduler and the run goes on). The
/// kernel's real-time throttling (95 % of each second by default) keeps a spinning role from
/// locking the core up.
pub fn realtime_scheduling(priority: i32) -> String {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: sched_setscheduler reads `param` and changes only this process's policy.
    let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if r == 0 {
        format!("SCHED_FIFO {priority}")
    } else {
        format!(
            "SCHED_OTHER (SCHED_FIFO refused: {})",
            std::io::Error::last_os_error()
        )
    }
}

/// Writes a role's report `DIR/<name>` whole or not at all (a temporary file renamed): the
/// launcher may read it the moment the role ends.
pub fn write_report(
    dir: &std::path::Path,
    name: &str,
    value: &serde_json::Value,
) -> Result<(), RunError> {
    let path = dir.join(name);
    let staged = dir.join(format!("{name}.tmp"));
    std::fs::write(&staged, value.to_string())
        .and_then(|()| std::fs::rename(&staged, &path))
        .map_err(|e| RunError::Write {
            reason: rodloop_report::io_reason(&e),
            path,
        })
}

/// Writes a latency histogram (nanoseconds) to `DIR/<name>.hgrm` in microseconds.
pub fn write_histogram(
    dir: &std::path::Path,
    name: &str,
    h: &hdrhistogram::Histogram<u64>,
) -> Result<(), RunError> {
    let path = dir.join(format!("{name}.hgrm"));
    let written = std::fs::File::create(&path).and_then(|f| {
        let mut w = std::io::BufWriter::new(f);
        rodloop_telemetry::hgrm::write_hgrm(h, &mut w).and_then(|()| std::io::Write::flush(&mut w))
    });
    written.map_err(|e| RunError::Write {
        reason: rodloop_report::io_reason(&e),
        path,
    })
}

/// The end of a role's run, called while its publishers are still open: waits until the
/// launcher closes our stdin, which it does once it has every block (or when it is gone).
/// Samples a subscriber has not yet taken are lost when their publisher goes (iceoryx2 #337),
/// and a fast driver without a controller can be done before a peer's first `receive`.
pub fn linger() {
    if WATCHING.load(Ordering::SeqCst) {
        while !STDIN_CLOSED.load(Ordering::SeqCst) && !terminated() {
            std::thread::sleep(Duration::from_millis(1));
        }
    } else {
        let _ = std::io::copy(&mut std::io::stdin().lock(), &mut std::io::sink());
    }
}

/// Runs a role's `main`: its end is one line on stderr (`<role>: error: ...` and
/// [`EXIT_FAILED`], `<role>: stopped: ...` and [`EXIT_STOPPED`], or `<role>: bad block from
/// the <peer>: ...` and [`EXIT_BAD_BLOCK`]).
pub fn exit_with(role: &str, result: Result<(), Ended>) -> ! {
    match result {
        Ok(()) => std::process::exit(0),
        Err(Ended::Failed(e)) => {
            eprintln!("{role}: error: {e}");
            std::process::exit(EXIT_FAILED)
        }
        Err(Ended::Stopped(e)) => {
            eprintln!("{role}: stopped: {e}");
            std::process::exit(EXIT_STOPPED)
        }
        Err(Ended::BadBlock(peer, e)) => {
            eprintln!("{role}: bad block from {peer}: {e}");
            std::process::exit(EXIT_BAD_BLOCK)
        }
    }
}
