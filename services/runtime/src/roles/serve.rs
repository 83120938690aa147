//! A role's process loop over shared memory, the same for the estimator and the controller:
//! for each tick of the [`Schedule`], the input block the role takes (waited for within the
//! peer deadline), its answer sent, then — off the loop's critical path — the command the arm
//! got (judged as the driver judges it) and the role's work after the tick ([`Role::after`]).

use crate::process::{after_the_critical_path, deadline, Ended, Lifeline};
use hdrhistogram::Histogram;
use rodloop_shared::blocks::Command;
use rodloop_shared::config::Config;
use rodloop_shared::guard::{Applied, CommandGuard};
use rodloop_shared::role::Role;
use rodloop_shared::schedule::Schedule;
use rodloop_shared::transport::{Receiver, Sender};
use rodloop_telemetry::hgrm::nanos;
use std::time::{Duration, Instant};

/// A role's ports: the blocks it takes, the blocks it sends, and the commands the arm gets
/// (for a role that [takes them](Role::takes_applied), in a run with a controller).
pub struct Ports<'a, R: Role> {
    pub input: &'a Receiver<R::Input>,
    pub output: &'a Sender<R::Output>,
    pub commands: Option<&'a Receiver<Command>>,
}

/// A role's time per tick, part by part (ns): `work` its `process` and `after` together,
/// `process` the answer (on the loop's critical path), `after` the work after the tick, `wait`
/// the time blocked for the tick's input (idle time and the wake-up together). Made before the
/// loop: recording into a histogram does not allocate within its bounds.
pub struct Parts {
    pub work: Histogram<u64>,
    pub process: Histogram<u64>,
    pub after: Histogram<u64>,
    pub wait: Histogram<u64>,
}

impl Parts {
    pub fn new() -> Result<Parts, String> {
        let h = rodloop_telemetry::hgrm::latency_histogram;
        Ok(Parts {
            work: h()?,
            process: h()?,
            after: h()?,
            wait: h()?,
        })
    }

    /// Writes `DIR/<role>_process.hgrm`, `_after`, `_wait`; their percentiles for the role's
    /// timing report.
    pub fn write(&self, dir: &std::path::Path, role: &str) -> Result<serde_json::Value, Ended> {
        let mut parts = serde_json::Map::new();
        for (name, h) in [
            ("process", &self.process),
            ("after", &self.after),
            ("wait", &self.wait),
        ] {
            crate::process::write_histogram(dir, &format!("{role}_{name}"), h)?;
            parts.insert(name.to_string(), rodloop_telemetry::hgrm::percentiles_us(h));
        }
        Ok(serde_json::Value::Object(parts))
    }
}

/// Runs `role` through every tick; `parts` gets each tick's time in `process` and `after`, and
/// `inputs` hands the role what else came for it (the controller's setpoints) before each
/// `after`. The role's `start` comes first and its `stop` last, however the loop ends.
pub fn serve<R: Role>(
    role: &mut R,
    config: &Config,
    lifeline: &Lifeline,
    ports: Ports<'_, R>,
    parts: &mut Parts,
    inputs: impl FnMut(&mut R) -> Result<(), Ended>,
) -> Result<(), Ended> {
    let failed = |k: u64| move |e| Ended::Failed(format!("tick {k}: {e}"));
    role.start().map_err(failed(0))?;
    let result = ticks(role, config, lifeline, ports, parts, inputs);
    role.stop();
    result
}

fn ticks<R: Role>(
    role: &mut R,
    config: &Config,
    lifeline: &Lifeline,
    ports: Ports<'_, R>,
    parts: &mut Parts,
    mut inputs: impl FnMut(&mut R) -> Result<(), Ended>,
) -> Result<(), Ended> {
    let stop = || lifeline.check();
    // the driver's judgement of each command, made here alike: what comes after the tick
    // uses what the arm got (the safe command for a rejected one)
    let mut guard = CommandGuard::new(config);
    for t in Schedule::new(config).ticks() {
        let input_at = role.input_at(&t);
        // a tick with nothing to do for this role (the controller's last) is not waited in:
        // the launcher may end the run once the other roles are through it
        if !(input_at.is_some() || role.answers(&t)) && t.last {
            break;
        }
        if let Some(why) = lifeline.quick() {
            return Err(Ended::Stopped(why));
        }
        let waited = Instant::now();
        let input = match input_at {
            Some(j) => Some(ports.input.next(j, deadline(config, j), &stop)?),
            None => None,
        };
        if input_at.is_some() {
            parts.wait.saturating_record(nanos(waited.elapsed()));
        }
        let began = Instant::now();
        let mut worked = Duration::ZERO;
        if role.answers(&t) {
            ports.output.try_send(|out| {
                let r = role
                    .process(&t, input.as_deref(), out)
                    .map_err(|e| Ended::Failed(format!("tick {}: {e}", t.k)));
                worked = began.elapsed();
                r
            })?;
        }
        drop(input);
        if role.answers(&t) {
            parts.process.saturating_record(nanos(worked));
        }
        if t.last {
            parts.work.saturating_record(nanos(worked));
            break;
        }
        let applied = match (role.takes_applied(), t.applies, ports.commands) {
            (true, Some(j), Some(r)) => Some(r.next(j, deadline(config, j), &stop)?),
            _ => None,
        };
        // the driver, woken by the same command, goes first: the work after the tick is off
        // the critical path (`process::after_the_critical_path`)
        if t.applies.is_some() {
            after_the_critical_path();
        }
        let began = Instant::now();
        inputs(role)?;
        match applied.as_deref() {
            Some(c) => match guard.admit(c) {
                Ok(Applied::Command) => role.after(&t, Some(c)),
                Ok(Applied::Safe(safe, _)) => role.after(&t, safe),
                // the driver stops the run at this one; until then the arm gets the safe
                // command
                Err(_) => role.after(&t, guard.safe()),
            },
            None => role.after(&t, None),
        }
        let after = began.elapsed();
        parts.after.saturating_record(nanos(after));
        parts.work.saturating_record(nanos(worked + after));
    }
    Ok(())
}
