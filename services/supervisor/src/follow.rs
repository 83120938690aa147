//! Phase 2 of a multi-process run: the record loop. The launcher takes every tick's blocks
//! from its subscriptions and records them; while it waits it watches its peers, and a block
//! that does not come ends the loop with what came of that tick recorded.

use super::memory::Memory;
use super::setpoints::Intake;
use super::start::Ports;
use super::watch::Watch;
use iceoryx2::sample::Sample;
use rodloop_recorder::Recorder;
use rodloop_report::RunError;
use rodloop_runtime::closed_loop::progress;
use rodloop_runtime::process::deadline;
use rodloop_shared::blocks::Block;
use rodloop_shared::config::Config;
use rodloop_shared::schedule::{Schedule, Tick};
use rodloop_shared::transport::{Ipc, Receiver, TransportError};
use std::time::{Duration, Instant};

/// What the record loop saw.
pub(super) struct Followed {
    /// The last tick recorded whole.
    pub(super) last_complete: Option<u64>,
    /// The tick the loop broke at, and why.
    pub(super) failure: Option<(u64, TransportError)>,
    /// Seconds of wall time the loop took.
    pub(super) wall: f64,
    pub(super) memory: Memory,
}

/// Tick `k`'s block from `r`: waited for (up to `wait`, giving up when the run is broken), or,
/// once the run is `draining`, only if it is already there.
fn take<B: Block + std::fmt::Debug>(
    r: &Receiver<B>,
    k: u64,
    wait: Duration,
    draining: &Option<String>,
    watch: &Watch,
) -> Result<Sample<Ipc, B, ()>, TransportError> {
    match draining {
        None => r.next(k, wait, &|| watch.broken()),
        Some(why) => r
            .try_next(k)
            .and_then(|b| b.ok_or_else(|| TransportError::Stopped(why.clone()))),
    }
}

/// Records ticks 0..=ticks until the run ends or breaks.
pub(super) fn follow(
    config: &Config,
    ports: &Ports,
    watch: &Watch,
    rec: &mut Recorder,
    intake: &mut Intake,
) -> Result<Followed, RunError> {
    let ticks = config.ticks();
    let bar = progress(config);
    let start = Instant::now();
    let mut last_complete: Option<u64> = None;
    let mut failure: Option<(u64, TransportError)> = None;
    // the recorder may run behind the loop (its subscriptions buffer 256 ticks): it looks at
    // its peers every millisecond of its own work too, not only when it waits, and once one has
    // failed it takes only what is already there — the last complete tick is the loop's
    let mut looked = Instant::now();
    let mut draining: Option<String> = None;
    let second = ((1.0 / config.sim.dt).round() as u64).max(1);
    let mut memory = Memory::new(&watch.peers(), ticks, config.sim.dt);
    for t in Schedule::new(config).ticks() {
        let k = t.k;
        if k % second == 0 {
            memory.sample(k);
        }
        let wait = deadline(config, k);
        if draining.is_none() && looked.elapsed() >= Duration::from_millis(1) {
            looked = Instant::now();
            draining = watch.broken();
        }
        match record_tick(ports, rec, &t, wait, &draining, watch)? {
            Ok(()) => {
                last_complete = Some(k);
                // a setpoint taken now applies LEAD_TICKS later, a tick the loop has not reached
                intake.tick(k, ticks, rec)?;
            }
            Err(e) => {
                failure = Some((k, e));
                break;
            }
        }
        if let (Some(bar), true) = (&bar, k % 500 == 0) {
            bar.set_position(k);
        }
    }
    if let Some(bar) = bar {
        bar.finish_and_clear();
    }
    Ok(Followed {
        last_complete,
        failure,
        wall: start.elapsed().as_secs_f64(),
        memory,
    })
}

/// Takes and records tick `k`'s blocks. A block that does not come is the inner error; what
/// came of the tick before it is recorded if it can be (a tick without its estimate only
/// against the truth).
fn record_tick(
    ports: &Ports,
    rec: &mut Recorder,
    tick: &Tick,
    wait: Duration,
    draining: &Option<String>,
    watch: &Watch,
) -> Result<Result<(), TransportError>, RunError> {
    let k = tick.k;
    // a frame only in the ticks one arrives (the sensor's rate and latency)
    let m = match tick
        .frame
        .map(|_| take(&ports.measurements, k, wait, draining, watch))
    {
        None => None,
        Some(Ok(m)) => Some(m),
        Some(Err(e)) => return Ok(Err(e)),
    };
    // Truth taken last when the driver sends it after the command
    // (`Tick::truth_after_command`); a tick cut short keeps the truth that came anyway
    let commanded = ports.commands.as_ref().filter(|_| !tick.last);
    let truth_last = tick.truth_after_command;
    let truth_now = || {
        ports
            .truths
            .as_ref()
            .and_then(|r| r.try_next(k).ok().flatten())
    };
    let t = match ports.truths.as_ref().filter(|_| !truth_last) {
        None => None,
        Some(r) => match take(r, k, wait, draining, watch) {
            Ok(t) => Some(t),
            Err(e) => return Ok(Err(e)),
        },
    };
    let e = match ports
        .estimates
        .as_ref()
        .map(|r| take(r, k, wait, draining, watch))
    {
        None => None,
        Some(Ok(e)) => Some(e),
        Some(Err(error)) => {
            let t = t.or_else(|| truth_last.then(truth_now).flatten());
            if t.is_some() {
                rec.record(k, m.as_deref(), t.as_deref(), None, None)?;
            }
            return Ok(Err(error));
        }
    };
    let c = match commanded.map(|r| take(r, k, wait, draining, watch)) {
        None => None,
        Some(Ok(c)) => Some(c),
        Some(Err(error)) => {
            let t = t.or_else(|| truth_last.then(truth_now).flatten());
            rec.record(k, m.as_deref(), t.as_deref(), e.as_deref(), None)?;
            return Ok(Err(error));
        }
    };
    let t = match ports.truths.as_ref().filter(|_| truth_last) {
        None => t,
        Some(r) => match take(r, k, wait, draining, watch) {
            Ok(t) => Some(t),
            // as when it came second: a tick without its truth is not recorded
            Err(error) => return Ok(Err(error)),
        },
    };
    rec.record(k, m.as_deref(), t.as_deref(), e.as_deref(), c.as_deref())?;
    ports
        .observed
        .offer(m.as_deref(), t.as_deref(), e.as_deref(), c.as_deref());
    Ok(Ok(()))
}
