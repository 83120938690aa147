//! The replay driver process: the recorded run of `services.record` as the run's driver.
use crate::driving::drive;
use crate::process::{exit_with, Ended, ProcessArgs};
use rodloop_replay::ReplayDriver;

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with(
        "replay",
        args.load().map_err(Ended::Failed).and_then(|config| {
            let mut replay =
                ReplayDriver::open(&config).map_err(|e| Ended::Failed(e.to_string()))?;
            drive(args, &config, "replay", &mut replay)
        }),
    );
}
