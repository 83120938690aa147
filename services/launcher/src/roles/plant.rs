//! The plant process: the simulator as the run's driver and clock. Each tick it publishes
//! Measurement_k and Truth_k, then waits for Command_k (when the run has a controller) and steps.
use crate::driving::{drive, Driver};
use crate::process::{exit_with, Ended, ProcessArgs};
use rodloop_plant::driver::SimDriver;
use rodloop_shared::blocks::{Command, Measurement, Truth};

struct Sim(SimDriver);

impl Driver for Sim {
    fn measure(&mut self, _k: u64, out: &mut Measurement) -> Result<bool, String> {
        Ok(self.0.measure(out))
    }
    fn truth(&mut self, _k: u64, out: &mut Truth) -> Result<(), String> {
        self.0.truth(out);
        Ok(())
    }
    /// Tick k's frame is of the state that applying u_{k−1} made.
    fn measures_ahead(&self) -> bool {
        true
    }
    fn apply(&mut self, command: Option<&Command>) -> Result<(), String> {
        self.0.apply(command).map_err(|e| e.to_string())
    }
    /// The tick the rod is at and its tip (how the safe command left it).
    fn state_report(&self) -> serde_json::Value {
        let tip = self.0.simulator().tip();
        serde_json::json!({ "tick": self.0.tick(), "tip": [tip.x, tip.y, tip.z] })
    }
}

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with(
        "plant",
        args.load().map_err(Ended::Failed).and_then(|config| {
            let mut sim = Sim(SimDriver::new(&config).map_err(|e| e.to_string())?);
            drive(args, &config, "plant", &mut sim)
        }),
    );
}
