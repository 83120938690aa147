//! The plant process: the simulator as the run's driver and clock. Each tick it publishes
//! Measurement_k and Truth_k, then waits for Command_k (when the run has a controller) and steps.
use crate::driving::drive;
use crate::process::{exit_with, Ended, ProcessArgs};
use rodloop_plant::driver::SimDriver;

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with(
        "plant",
        args.load().map_err(Ended::from).and_then(|config| {
            let mut sim = SimDriver::new(&config).map_err(|e| Ended::Failed(e.to_string()))?;
            drive(args, &config, "plant", &mut sim)
        }),
    );
}
