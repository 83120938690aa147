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
mod start;
mod watch;

use rodloop_recorder::Recorder;
use rodloop_report::{RunError, RunReport};
use rodloop_shared::config::Config;
use rodloop_shared::transport;
use std::path::Path;

pub fn run(config: &Config, out: &Path, realtime: bool) -> Result<RunReport, RunError> {
    // a Ctrl-C (or SIGTERM) stops the run cleanly: the roles stop, the record is finished
    rodloop_runtime::process::catch_termination();
    // what runs killed mid-run left in /dev/shm and /tmp/iceoryx2
    let stale = transport::remove_stale_runs();
    let prefix = run_prefix();
    let result = supervise(config, out, &prefix, realtime, &stale);
    transport::remove_leftovers(&prefix);
    result
}

/// A per-run iceoryx2 prefix: short (the event socket path must stay under the Unix limit) and
/// unique among concurrent runs on this machine.
fn run_prefix() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    format!("rl{}_{:x}_", std::process::id(), nanos)
}

/// One multi-process run, phase by phase.
fn supervise(
    config: &Config,
    out: &Path,
    prefix: &str,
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
    let started = match start::start(config, out, prefix, realtime) {
        Ok(s) => s,
        Err(e) => {
            stop_polling(polling);
            rec.discard();
            return Err(e);
        }
    };
    let watch = watch::Watch::new(started.peers);
    let followed = follow::follow(config, &started.ports, &watch, &mut rec);
    let idle_poll = stop_polling(polling);
    let followed = followed?;
    let (peers, culprit, noticed) = watch.into_parts();
    let ending = end::Ending {
        config,
        out,
        prefix,
        realtime,
        stale,
        culprit,
        noticed,
        idle_poll,
    };
    ending.finish(peers, followed, rec)
}
