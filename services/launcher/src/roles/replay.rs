//! The replay driver process: plays the measurements (and truth) of a recorded run
//! (`services.record`) back tick by tick and consumes the commands, so an estimator and a
//! controller run against it exactly as against the simulator.
use crate::driving::{drive, Driver};
use crate::process::{exit_with, Ended, ProcessArgs};
use rodloop_replay::Recording;
use rodloop_shared::blocks::{Command, Layout, Measurement, Truth};

struct Replay {
    recording: Recording,
    /// Truth: the plant's grid; Measurement: the sensor's markers.
    grid: Layout,
    sensor: Layout,
}

impl Driver for Replay {
    fn measure(&mut self, k: u64, out: &mut Measurement) -> Result<bool, String> {
        self.recording.measurement(k, &self.sensor, out)
    }
    fn truth(&mut self, k: u64, out: &mut Truth) -> Result<(), String> {
        self.recording.truth(k, &self.grid, out)
    }
    /// Tick k's frame is the record's, there before the tick.
    fn measures_ahead(&self) -> bool {
        true
    }
    fn apply(&mut self, _command: Option<&Command>) -> Result<(), String> {
        // a recording cannot be steered: the command is consumed (and recorded by the launcher)
        Ok(())
    }
}

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with(
        "replay",
        args.load().map_err(Ended::Failed).and_then(|config| {
            let recording = Recording::open(std::path::Path::new(&config.services.record))?;
            if config.services.truth && !recording.has_truth() {
                let every = recording.truth_every();
                return Err(Ended::Failed(match every {
                    1 => format!(
                        "{} holds no Truth (its run's driver had none): replay it with services.truth = false",
                        config.services.record
                    ),
                    _ => format!(
                        "{} holds the Truth of every {every}th tick only (its run had output.record_every = {every}): replay it with services.truth = false, or record the run with output.record_every = 1",
                        config.services.record
                    ),
                }));
            }
            if (recording.ticks() as u64) < config.ticks() + 1 {
                let held = recording.ticks() as u64 - 1;
                return Err(Ended::Failed(format!(
                    "{} holds ticks 0 to {held}{}; this run needs {} (sim.duration = {} s): set sim.duration at most {} s",
                    config.services.record,
                    recording
                        .cut_short()
                        .map_or(String::new(), |why| format!(" (cut short: {why})")),
                    config.ticks() + 1,
                    config.sim.duration,
                    held as f64 * config.sim.dt
                )));
            }
            let mut replay = Replay {
                recording,
                grid: Layout::plant(&config),
                sensor: Layout::sensor(&config),
            };
            drive(args, &config, "replay", &mut replay)
        }),
    );
}
