//! A recorded run as the run's driver: its frames (and truth) played back tick by tick, the
//! commands consumed, so an estimator and a controller run against it exactly as against the
//! simulator.

use crate::Recording;
use rodloop_shared::blocks::{Command, Layout, Measurement, Truth};
use rodloop_shared::config::Config;
use rodloop_shared::driver::{Driver, DriverError};

pub struct ReplayDriver {
    recording: Recording,
    /// Truth: the plant's grid; Measurement: the sensor's markers.
    grid: Layout,
    sensor: Layout,
}

impl ReplayDriver {
    /// The record of `services.record`, refused unless it holds what this run needs: the
    /// truth of every tick (with `services.truth`) and ticks 0 to `sim.duration`.
    pub fn open(config: &Config) -> Result<ReplayDriver, DriverError> {
        let path = &config.services.record;
        let recording = Recording::open(std::path::Path::new(path))?;
        if config.services.truth && !recording.has_truth() {
            let every = recording.truth_every();
            return Err(DriverError::Device(match every {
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
            return Err(DriverError::Device(format!(
                "{path} holds ticks 0 to {held}{}; this run needs {} (sim.duration = {} s): set sim.duration at most {} s",
                recording
                    .cut_short()
                    .map_or(String::new(), |why| format!(" (cut short: {why})")),
                config.ticks() + 1,
                config.sim.duration,
                held as f64 * config.sim.dt
            )));
        }
        Ok(ReplayDriver {
            recording,
            grid: Layout::plant(config),
            sensor: Layout::sensor(config),
        })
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
