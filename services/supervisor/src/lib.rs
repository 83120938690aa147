//! `--mode multi`: the run as three processes — driver (the simulator, or the executable
//! `[services] driver` names), estimator, controller — exchanging blocks over iceoryx2 in
//! lockstep, started and watched by the launcher, which subscribes to every topic read-only and
//! records the run from what it receives: the same blocks, the same [`Recorder`], the same files
//! as `--mode single`.
//!
//! The supervisor works in phases, one module each: [`start`] (the configuration file, the
//! recorder's subscriptions, the role processes), [`follow`] (the record loop, watching the
//! peers while it waits), [`end`] (the roles' end — joined, or stopped when the loop broke — and
//! the report: the summary of a complete run, or who broke it, where, and what the arm got).
//! [`peers`] is the processes themselves, [`watch`] what the launcher knows of their failures.

mod end;
mod follow;
mod idle;
mod memory;
mod peers;
mod setpoints;
mod start;
mod watch;

use rodloop_recorder::Recorder;
use rodloop_report::{RunError, RunReport};
use rodloop_shared::config::Config;
use rodloop_shared::domain::{self, DomainError, Registration};
use rodloop_shared::transport::Domain;
use std::path::Path;

/// A multi-process run in a domain of its own (`rodloop_shared::domain`): `prefix` as given
/// (`--prefix`) or a random one, registered while the run lives, its files removed at its end.
pub fn run(
    config: &Config,
    out: &Path,
    realtime: bool,
    prefix: Option<&str>,
) -> Result<RunReport, RunError> {
    if !config.sensor.imus.is_empty() {
        // refused before anything is written or spawned
        return Err(RunError::Config(rodloop_shared::config::ConfigError::new(
            "sensor.imus",
            "needs --mode single: the processes' topics carry no IMU frames; accepted: --mode single, or no IMUs",
        )));
    }
    // a Ctrl-C (or SIGTERM) stops the run cleanly: the roles stop, the record is finished
    rodloop_runtime::process::catch_termination();
    // what runs that were killed left: each one's registered files
    let stale = domain::remove_stale_runs();
    let registration = Registration::register(prefix, out, "multi").map_err(|e| match e {
        DomainError::Prefix(line) => RunError::Input(line),
        DomainError::Io(line) => RunError::Process(line),
    })?;
    let domain = &registration.domain;
    // where a monitor finds the run (`rodloop runs` lists it too); stderr is for the one
    // error line, and a closed stdout is not an error of the run
    {
        use std::io::Write;
        let _ = writeln!(
            std::io::stdout().lock(),
            "rodloop: run {} (iceoryx2 root {})",
            domain.prefix,
            domain.root.display()
        );
    }
    supervise(config, out, domain, realtime, &stale)
}

/// One multi-process run, phase by phase.
fn supervise(
    config: &Config,
    out: &Path,
    domain: &Domain,
    realtime: bool,
    stale: &[String],
) -> Result<RunReport, RunError> {
    if config.estimator.enabled {
        rodloop_estimator::role::check(config)?;
    }
    let mut rec = Recorder::create(config, out)?;
    let polling = (realtime && config.services.idle_poll)
        .then(|| idle::IdlePoll::start(rodloop_telemetry::pinning::cpus()));
    let stop_polling = |polling: Option<idle::IdlePoll>| match polling {
        Some(p) => p.stop(),
        None => None,
    };
    // nothing is recorded of a run that did not start: its files are removed
    let started = match start::start(config, out, domain, realtime) {
        Ok(s) => s,
        Err(e) => {
            stop_polling(polling);
            rec.discard();
            return Err(e);
        }
    };
    let mut intake = started.intake;
    let watch = watch::Watch::new(started.peers);
    let followed = follow::follow(config, &started.ports, &watch, &mut rec, &mut intake);
    let idle_poll = stop_polling(polling);
    let followed = followed?;
    let (peers, culprit, noticed) = watch.into_parts();
    let ending = end::Ending {
        config,
        out,
        prefix: &domain.prefix,
        realtime,
        stale,
        culprit,
        noticed,
        idle_poll,
    };
    ending.finish(peers, followed, rec)
}
