//! A recorded run as the run's driver: its frames (and truth) played back tick by tick, the
//! commands consumed, so an estimator and a controller run against it exactly as against the
//! simulator.

use crate::{Recording, ReplayError};
use rodloop_shared::blocks::{Command, Layout, Measurement, Truth};
use rodloop_shared::config::Config;
use rodloop_shared::driver::{Driver, DriverError};
use std::path::Path;

pub struct ReplayDriver {
    recording: Recording,
    /// Truth: the plant's grid; Measurement: the sensor's markers.
    grid: Layout,
    sensor: Layout,
}

impl ReplayDriver {
    /// The record of `services.record`, refused unless it holds what this run needs: the
    /// truth of every tick (with `services.truth`) and ticks 0 to `sim.duration`. Every error
    /// is bad input (the role exits 2).
    pub fn open(config: &Config) -> Result<ReplayDriver, ReplayError> {
        let recording = Recording::open(std::path::Path::new(&config.services.record))?;
        fits(config, &recording)?;
        Ok(ReplayDriver {
            recording,
            grid: Layout::plant(config),
            sensor: Layout::sensor(config),
        })
    }
}

/// Whether `recording` holds what a replay of `config` needs (see [`ReplayDriver::open`]).
fn fits(config: &Config, recording: &Recording) -> Result<(), ReplayError> {
    let path = &config.services.record;
    if config.services.truth && !recording.has_truth() {
        let every = recording.truth_every();
        return Err(ReplayError::Unfit(match every {
            1 => format!(
                "{path} holds no Truth (its run's driver had none): replay it with services.truth = false"
            ),
            _ => format!(
                "{path} holds the Truth of every {every}th tick only (its run had output.record_every = {every}): replay it with services.truth = false, or record the run with output.record_every = 1"
            ),
        }));
    }
    if (recording.ticks() as u64) < config.ticks() + 1 {
        let held = recording.ticks() as u64 - 1;
        return Err(ReplayError::Unfit(format!(
            "{path} holds ticks 0 to {held}{}; this run needs {} (sim.duration = {} s): set sim.duration at most {} s",
            recording
                .cut_short()
                .map_or(String::new(), |why| format!(" (cut short: {why})")),
            config.ticks() + 1,
            config.sim.duration,
            held as f64 * config.sim.dt
        )));
    }
    Ok(())
}

/// What the launcher checks of a run that replays `services.record` into `out`, before it
/// writes anything: that the run's own record, `out/run.mcap`, is not the file it plays (the
/// same file by any path — `..`, a symlink, a hard link — would be truncated as the run
/// starts), and that the record reads whole and fits the run ([`ReplayDriver::open`]'s checks).
/// The error is one line of bad input.
pub fn check_source(config: &Config, out: &Path) -> Result<(), ReplayError> {
    let record = Path::new(&config.services.record);
    let own = out.join("run.mcap");
    if same_file(record, &own) {
        let whole = std::fs::canonicalize(record).unwrap_or_else(|_| record.to_path_buf());
        return Err(ReplayError::OwnRecord {
            record: record.to_path_buf(),
            own,
            whole,
        });
    }
    let recording = Recording::check(record)?;
    fits(config, &recording)
}

/// Whether `a` and `b` name one existing file: the same canonical path, or the same device and
/// inode (a hard link).
fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    if let (Ok(x), Ok(y)) = (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        if x == y {
            return true;
        }
    }
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
        _ => false,
    }
}

impl Driver for ReplayDriver {
    fn measure(&mut self, k: u64, out: &mut Measurement) -> Result<bool, DriverError> {
        Ok(self.recording.measurement(k, &self.sensor, out)?)
    }
    fn truth(&mut self, k: u64, out: &mut Truth) -> Result<(), DriverError> {
        Ok(self.recording.truth(k, &self.grid, out)?)
    }
    /// Tick k's frame is the record's, there before the tick.
    fn measures_ahead(&self) -> bool {
        true
    }
    fn apply(&mut self, _command: Option<&Command>) -> Result<(), DriverError> {
        // a recording cannot be steered: the command is consumed (and recorded by the launcher)
        Ok(())
    }
}
