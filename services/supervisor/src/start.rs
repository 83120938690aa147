//! Phase 1 of a multi-process run: the configuration file the roles read, the launcher's
//! read-only subscriptions (made before any role starts, so the start-up barriers count the
//! recorder), and the role processes.

use super::peers::{builtin, spawn, Exe, Launch, Peer, Peers};
use super::setpoints::Intake;
use rodloop_report::RunError;
use rodloop_shared::blocks::{Block, Command, Estimate, Measurement, Truth};
use rodloop_shared::config::{Config, DriverProcess, Role};
use rodloop_shared::transport::{
    self, Domain, Observed, Receiver, TopicName, Topics, TransportError,
};
use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

/// How long the recorder sleeps when it has caught up with the loop before it looks again:
/// it lags by at most this (its subscriptions hold 256 ticks, 51 ms at 5 kHz).
const RECORDER_NAP: Duration = Duration::from_millis(1);

/// The launcher's read-only subscriptions: every block of the run passes through them; and
/// the observer copies it offers each block to.
pub(super) struct Ports {
    pub(super) measurements: Receiver<Measurement>,
    pub(super) truths: Option<Receiver<Truth>>,
    pub(super) estimates: Option<Receiver<Estimate>>,
    pub(super) commands: Option<Receiver<Command>>,
    pub(super) observed: Observers,
}

/// The observer services of the run's topics (`rodloop/observe/...`).
pub(super) struct Observers {
    measurement: Observed<Measurement>,
    truth: Observed<Truth>,
    estimate: Observed<Estimate>,
    command: Observed<Command>,
}

impl Observers {
    fn create(
        node: &iceoryx2::node::Node<transport::Ipc>,
        topics: &Topics,
    ) -> Result<Observers, RunError> {
        Ok(Observers {
            measurement: Observed::create(
                node,
                TopicName::Measurement,
                topics.measurement.layout(),
            )
            .map_err(transport)?,
            truth: Observed::create(node, TopicName::Truth, topics.truth.layout())
                .map_err(transport)?,
            estimate: Observed::create(node, TopicName::Estimate, topics.estimate.layout())
                .map_err(transport)?,
            command: Observed::create(node, TopicName::Command, topics.command.layout())
                .map_err(transport)?,
        })
    }

    /// Offers a recorded tick's blocks to whoever observes.
    pub(super) fn offer(
        &self,
        m: Option<&Measurement>,
        t: Option<&Truth>,
        e: Option<&Estimate>,
        c: Option<&Command>,
    ) {
        if let Some(b) = m {
            self.measurement.offer(b);
        }
        if let Some(b) = t {
            self.truth.offer(b);
        }
        if let Some(b) = e {
            self.estimate.offer(b);
        }
        if let Some(b) = c {
            self.command.offer(b);
        }
    }
}

/// A started run: its iceoryx2 node and topics (kept open while it runs), the subscriptions and
/// the role processes.
pub(super) struct Started {
    /// Declared first: it ends before the launcher's services go.
    _ros: Option<Companion>,
    _node: iceoryx2::node::Node<transport::Ipc>,
    _topics: Topics,
    pub(super) ports: Ports,
    pub(super) peers: Peers,
    pub(super) intake: Intake,
}

pub(super) fn transport(e: TransportError) -> RunError {
    RunError::Process(e.to_string())
}

/// The recorder's subscription to `topic`: taken in batches, a nap of [`RECORDER_NAP`] apart,
/// and never woken ([`transport::Topic::napping_subscriber`]).
fn recording<B: Block + std::fmt::Debug>(
    topic: &transport::Topic<B>,
) -> Result<Receiver<B>, RunError> {
    topic.napping_subscriber(RECORDER_NAP).map_err(transport)
}

/// Writes the run's configuration as the roles read it, pins the recorder, subscribes and
/// starts the roles: the driver, then the estimator and the controller if the run has them.
///
/// Long because the order is the start-up barrier: every service before any role, the roles
/// in the loop's order, the gate last. One body keeps that order in view.
pub(super) fn start(
    config: &Config,
    out: &Path,
    domain: &Domain,
    realtime: bool,
) -> Result<Started, RunError> {
    let (estimating, controlling) = (config.estimator.enabled, config.control.enabled);
    let config_file = out.join("config.toml");
    let text = toml::to_string(config)
        .map_err(|e| RunError::Process(format!("cannot write the configuration: {e}")))?;
    std::fs::write(&config_file, text).map_err(|e| RunError::Output {
        path: config_file.clone(),
        reason: e.to_string(),
    })?;
    let launch = Launch {
        config_file: &config_file,
        domain,
        out,
        realtime,
    };
    let critical = config.services.critical_core as usize;
    rodloop_runtime::process::pin(Some(rodloop_recorder::recorder_core(config, realtime)));
    let node = transport::node(domain, "launcher").map_err(transport)?;
    rodloop_shared::domain::seal_global_segment(&domain.prefix)
        .map_err(|e| RunError::Process(e.to_string()))?;
    // every service of the run, with exactly the loop's ports, before any role starts
    let topics = Topics::create(&node, domain, config).map_err(transport)?;
    let observed = Observers::create(&node, &topics)?;
    let ports = Ports {
        measurements: recording(&topics.measurement)?,
        truths: (config.services.truth)
            .then(|| recording(&topics.truth))
            .transpose()?,
        estimates: estimating
            .then(|| recording(&topics.estimate))
            .transpose()?,
        commands: controlling
            .then(|| recording(&topics.command))
            .transpose()?,
        observed,
    };
    // the critical path on one core (driver, estimator's update, controller)
    let driver = match &config.services.driver {
        DriverProcess::Sim => builtin("plant")?,
        DriverProcess::Replay => builtin("replay")?,
        DriverProcess::Executable(path) => Exe {
            path: path.clone(),
            role: None,
        },
    };
    // the roles of this host (`services.here`), and the link to the other host's if it has some
    let mut peers = Vec::new();
    if config.runs_here(Role::Driver) {
        peers.push(spawn("driver", &driver, &launch, critical)?);
    }
    if estimating && config.runs_here(Role::Estimator) {
        peers.push(spawn(
            "estimator",
            &builtin("estimator")?,
            &launch,
            critical,
        )?);
    }
    if controlling && config.runs_here(Role::Controller) {
        peers.push(spawn(
            "controller",
            &builtin("controller")?,
            &launch,
            critical,
        )?);
    }
    if config.split() {
        // off the critical core: the recorder's (on the roles' core a split --realtime run on
        // one two-core machine measured twice the late commands: docs/two-hosts.md)
        let core = rodloop_recorder::recorder_core(config, realtime);
        peers.push(spawn("link", &builtin("link")?, &launch, core)?);
    }
    // the arm on ROS 2 topics, on the recorder's core: beside the run, not of its loop; its
    // stdout says which setpoints it took
    let mut ros = match config.ros.enabled {
        true => {
            let core = rodloop_recorder::recorder_core(config, realtime);
            Some(Companion(spawn("ros", &builtin("ros")?, &launch, core)?))
        }
        false => None,
    };
    let ros_stdout = ros.as_mut().and_then(|c| c.0.child.stdout.take());
    let intake = Intake::new(config, &node, ros_stdout)?;
    let mut peers = Peers(peers);
    admit(config, &topics, &mut peers)?;
    // the recorder, too, takes only the blocks of the publishers it checked
    ports
        .measurements
        .from_publisher(topics.measurement.publisher_id());
    if let Some(r) = &ports.truths {
        r.from_publisher(topics.truth.publisher_id());
    }
    if let Some(r) = &ports.estimates {
        r.from_publisher(topics.estimate.publisher_id());
    }
    if let Some(r) = &ports.commands {
        r.from_publisher(topics.command.publisher_id());
    }
    Ok(Started {
        _ros: ros,
        _node: node,
        _topics: topics,
        ports,
        peers,
        intake,
    })
}

/// The start gate: waits until every topic has its loop's ports, checks that each port is
/// held by the launcher or a role process it started (or a process those started), then tells
/// each role to begin (a `go` line on its stdin). A port of any other process refuses the run,
/// naming the PID: nothing has been sent by then. A role that fails before the gate opens
/// leaves it shut: the run then ends as a failed one ([`super::follow`] finds the role).
fn admit(config: &Config, topics: &Topics, peers: &mut Peers) -> Result<(), RunError> {
    let began = Instant::now();
    while !topics.complete(config) {
        // a role that failed while it started: the record loop finds it at once and ends the
        // run as for any failure (its summary names the role)
        if peers.culprit().is_some() {
            return Ok(());
        }
        if rodloop_runtime::process::terminated() {
            return Err(RunError::Process(
                "the run was interrupted (SIGINT or SIGTERM) before it started".into(),
            ));
        }
        if began.elapsed() > rodloop_runtime::process::STARTUP_TIMEOUT {
            return Err(RunError::Process(format!(
                "the roles did not connect within {:.0} s (hung at start-up?): {}",
                rodloop_runtime::process::STARTUP_TIMEOUT.as_secs_f64(),
                topics.missing(config).join("; ")
            )));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let ours: Vec<u32> = std::iter::once(std::process::id())
        .chain(peers.0.iter().map(|p| p.child.id()))
        .collect();
    for (topic, pid, kind) in topics.holders() {
        if !descends_from(pid, &ours) {
            return Err(RunError::Process(format!(
                "process {pid} holds a {kind} of `{}`, and it is not a process of this run: the run does not start",
                topic.service()
            )));
        }
    }
    // the other host's link is there and agrees on the run: blocks may cross (a link that
    // ended instead leaves the gate shut, as a role that failed does)
    if config.split() && !peers.await_link(config)? {
        return Ok(());
    }
    let go = format!("{}\n", transport::go_line(topics));
    for p in &mut peers.0 {
        let told = p
            .child
            .stdin
            .as_mut()
            .map(|i| i.write_all(go.as_bytes()).and_then(|()| i.flush()));
        if let Some(Err(e)) = told {
            return Err(RunError::Process(format!(
                "cannot tell the {} process to begin: {e}",
                p.role
            )));
        }
    }
    Ok(())
}

/// Whether process `pid` is one of `roots` or a descendant of one (a driver started through
/// a shell script runs its program as the script's child).
fn descends_from(pid: u32, roots: &[u32]) -> bool {
    let mut at = pid;
    for _ in 0..16 {
        if roots.contains(&at) {
            return true;
        }
        // the parent is the 4th field of /proc/PID/stat, after the parenthesized name
        let Some(parent) = std::fs::read_to_string(format!("/proc/{at}/stat"))
            .ok()
            .and_then(|s| {
                let rest = s.rsplit_once(')')?.1;
                rest.split_whitespace().nth(1)?.parse::<u32>().ok()
            })
        else {
            return false;
        };
        if parent <= 1 {
            return false;
        }
        at = parent;
    }
    false
}

/// How long the ros role has to end once its stdin is closed before it is killed.
const COMPANION_GRACE: Duration = Duration::from_secs(5);

/// A process beside the run that is not one of its roles: the ros role (`[ros]`). It holds no
/// port of the loop's services (it reads the observer copies, whose buffers overflow safely),
/// so it is not in the start gate and gets no `go`; it does not fail the run, and no role waits
/// for it. Dropped after the run's report: its stdin closes (its cue to end), it has
/// [`COMPANION_GRACE`] to end, and a failure is one line on stdout. One killed by a signal
/// leaves its iceoryx2 node behind, which the roles take for a dead process of the run, as
/// for any observer that is killed (docs/ros2.md).
pub(super) struct Companion(Peer);

impl Drop for Companion {
    fn drop(&mut self) {
        let (role, child) = (self.0.role, &mut self.0.child);
        drop(child.stdin.take());
        let began = Instant::now();
        let status = loop {
            match child.try_wait() {
                Ok(Some(status)) => break Some(status),
                Ok(None) if began.elapsed() < COMPANION_GRACE => {
                    std::thread::sleep(Duration::from_millis(2))
                }
                _ => {
                    let _ = child.kill();
                    let _ = child.wait();
                    break None;
                }
            }
        };
        let line = match status {
            Some(s) if s.success() => return,
            Some(s) => {
                let mut err = String::new();
                if let Some(mut e) = child.stderr.take() {
                    let _ = std::io::Read::read_to_string(&mut e, &mut err);
                }
                match err.lines().last().map(str::trim) {
                    Some(l) if !l.is_empty() => l.to_string(),
                    _ => format!("the {role} process ended ({s})"),
                }
            }
            None => format!(
                "the {role} process did not end within {} s of the run's end and was killed",
                COMPANION_GRACE.as_secs()
            ),
        };
        let _ = writeln!(
            std::io::stdout().lock(),
            "rodloop: the {role} role failed (the run does not depend on it): {line}"
        );
    }
}
