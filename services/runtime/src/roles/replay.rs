//! The replay driver process: the recorded run of `services.record` as the run's driver.
use crate::driving::drive;
use crate::process::{exit_with, ProcessArgs};
use rodloop_replay::ReplayDriver;

/// The exit code of bad input: a configuration that does not load, a record that cannot be
/// read, is corrupted, or does not hold what the run needs (docs/failures.md).
const EXIT_INPUT: i32 = 2;

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    let config = args.load().unwrap_or_else(|e| bad_input(e));
    let mut replay = ReplayDriver::open(&config).unwrap_or_else(|e| bad_input(e));
    exit_with("replay", drive(args, &config, "replay", &mut replay));
}

/// Bad input's one line and exit code.
fn bad_input(e: impl std::fmt::Display) -> ! {
    eprintln!("replay: error: {e}");
    std::process::exit(EXIT_INPUT);
}
