//! The replay driver process: the recorded run of `services.record` as the run's driver.
use crate::driving::drive;
use crate::process::{exit_with, Ended, ProcessArgs};
use rodloop_replay::ReplayDriver;

/// The exit code of bad input: a record that cannot be read, is corrupted, or does not hold
/// what the run needs (docs/failures.md).
const EXIT_INPUT: i32 = 2;

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    let config = match args.load() {
        Ok(c) => c,
        Err(e) => exit_with("replay", Err(Ended::Failed(e))),
    };
    let mut replay = match ReplayDriver::open(&config) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("replay: error: {e}");
            std::process::exit(EXIT_INPUT);
        }
    };
    exit_with("replay", drive(args, &config, "replay", &mut replay));
}
