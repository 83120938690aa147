//! The driver contract: whoever holds the driver role — the simulator, a replay of a recorded
//! run, the arm's own driver — publishes each tick's frame (and, if it has one, the true state),
//! then applies that tick's command. The loop around it (the clock, the barrier, publication,
//! the safe command) is the runtime's; a driver only answers these calls, in this order, each
//! tick k: `measure(k)`, `truth(k)` (with `services.truth`), `apply(u_k)`.

use crate::blocks::{Command, Imu, Measurement, Truth};

/// Why a driver could not go on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    /// The simulated arm left the finite numbers (a load or a configuration it cannot bear).
    #[error(
        "the plant's state is non-finite at tick {tick} (t = {time} s): the simulation diverged"
    )]
    Diverged { tick: u64, time: f64 },
    /// The device or the record behind the driver failed: a sensor, an actuator, a file.
    #[error("{0}")]
    Device(String),
}

impl From<String> for DriverError {
    fn from(reason: String) -> DriverError {
        DriverError::Device(reason)
    }
}

/// What a driver can say of the arm once it has held the safe command (the run's summary).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DriverState {
    /// The tick the arm is at.
    pub tick: u64,
    /// The tip's position, m.
    pub tip: [f64; 3],
}

/// The calls a driver answers each tick k (docs/driver.md).
pub trait Driver {
    /// Writes the frame that arrives at tick k, if one does (`true`). The frames must arrive
    /// as the configuration says (`sensor.rate_hz`, `sensor.latency_ms`): the estimator waits
    /// for them in those ticks.
    fn measure(&mut self, k: u64, out: &mut Measurement) -> Result<bool, DriverError>;
    /// Writes the IMU frame that arrives at tick k, if one does (`true`): with `sensor.imus`,
    /// called after `measure(k)`; the samples arrive as the configuration says
    /// (`sensor.imu_rate_hz`, as late as the marker frames). A driver without IMUs keeps the
    /// default (none).
    fn imu(&mut self, _k: u64, _out: &mut Imu) -> Result<bool, DriverError> {
        Ok(false)
    }
    /// Tick k's actual state (called only with `services.truth = true`).
    fn truth(&mut self, k: u64, out: &mut Truth) -> Result<(), DriverError>;
    /// Applies u_k; `None`: no control input (a run without controller, or the zero safe
    /// command).
    fn apply(&mut self, command: Option<&Command>) -> Result<(), DriverError>;
    /// Whether tick k's frame is known once u_{k−1} is applied (a simulator, a replay): the
    /// loop then calls `measure(k)` right after `apply`, before tick k is due, and publishes
    /// the frame the moment it is — the calls in the same order, the sensor's work off the
    /// critical path. A driver that reads a sensor at tick k says `false` (the default).
    fn measures_ahead(&self) -> bool {
        false
    }
    /// The arm's tick and tip after the safe command, if the driver knows them.
    fn state(&self) -> Option<DriverState> {
        None
    }
}
