//! Phase 1 of a multi-process run: the configuration file the roles read, the launcher's
//! read-only subscriptions (made before any role starts, so the start-up barriers count the
//! recorder), and the role processes.

use super::peers::{builtin, spawn, Exe, Launch, Peers};
use rodloop_report::RunError;
use rodloop_shared::blocks::{Block, Command, Estimate, Measurement, Truth};
use rodloop_shared::config::{Config, DriverProcess};
use rodloop_shared::transport::{self, Receiver, Topics, TransportError};
use std::path::Path;
use std::time::Duration;

/// How long the recorder sleeps when it has caught up with the loop before it looks again:
/// it lags by at most this (its subscriptions hold 256 ticks, 51 ms at 5 kHz).
const RECORDER_NAP: Duration = Duration::from_millis(1);

/// The launcher's read-only subscriptions: every block of the run passes through them.
pub(super) struct Ports {
    pub(super) measurements: Receiver<Measurement>,
    pub(super) truths: Option<Receiver<Truth>>,
    pub(super) estimates: Option<Receiver<Estimate>>,
    pub(super) commands: Option<Receiver<Command>>,
}

/// A started run: its iceoryx2 node and topics (kept open while it runs), the subscriptions and
/// the role processes.
pub(super) struct Started {
    _node: iceoryx2::node::Node<transport::Ipc>,
    _topics: Topics,
    pub(super) ports: Ports,
    pub(super) peers: Peers,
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
pub(super) fn start(
    config: &Config,
    out: &Path,
    prefix: &str,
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
        prefix,
        out,
        realtime,
    };
    let critical = config.services.critical_core as usize;
    rodloop_runtime::process::pin(Some(rodloop_recorder::recorder_core(config, realtime)));
    let node = transport::node(prefix, "launcher").map_err(transport)?;
    let topics = Topics::open(&node, config).map_err(transport)?;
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
    let mut peers = vec![spawn("driver", &driver, &launch, critical)?];
    if estimating {
        peers.push(spawn(
            "estimator",
            &builtin("estimator")?,
            &launch,
            critical,
        )?);
    }
    if controlling {
        peers.push(spawn(
            "controller",
            &builtin("controller")?,
            &launch,
            critical,
        )?);
    }
    Ok(Started {
        _node: node,
        _topics: topics,
        ports,
        peers: Peers(peers),
    })
}
