//! The plant as a *driver* (ARCHITECTURE.md, "Roles"): each tick it publishes what the sensor
//! sees (a [`Measurement`]) and, being a simulator, the ground truth (a [`Truth`]); then it takes
//! the tick's [`Command`] and advances the rod by one tick. Pure: blocks in, blocks out, so the
//! single-process run and the plant process call exactly this.

use crate::scenario::{self, RunError};
use crate::sensor::PositionSensor;
use crate::simulator::Simulator;
use rodloop_shared::blocks::{Command, Layout, Measurement, Truth};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{AppliedLoads, V3};

pub struct SimDriver {
    sim: Simulator,
    sensor: PositionSensor,
    y: Vec<V3>,
    u: AppliedLoads,
    tick: u64,
    dt: f64,
    layout: Layout,
}

impl SimDriver {
    pub fn new(config: &Config) -> Result<SimDriver, RunError> {
        let sim = scenario::plant(config)?;
        let n = config.rod.nodes;
        Ok(SimDriver {
            sim,
            sensor: PositionSensor::new(config.sensor.noise_cov, config.sim.seed)?,
            y: vec![V3::zeros(); n],
            u: AppliedLoads::zeros(n),
            tick: 0,
            dt: config.sim.dt,
            layout: Layout::new(n),
        })
    }

    /// The tick the rod is at.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    pub fn simulator(&self) -> &Simulator {
        &self.sim
    }

    /// Measurement_k of the current tick k (draws the tick's sensor noise: call once per tick).
    pub fn measure(&mut self, measurement: &mut Measurement) {
        let header = self.layout.header(self.tick, self.dt);
        self.sensor.measure(self.sim.state(), &mut self.y);
        measurement.fill(header, &self.y);
    }

    /// Truth_k of the current tick k.
    pub fn truth(&self, truth: &mut Truth) {
        truth.fill(self.layout.header(self.tick, self.dt), self.sim.state());
    }

    /// x_{k+1} = step(x_k, u_k); `None` applies no loads (no controller in the run).
    pub fn apply(&mut self, command: Option<&Command>) -> Result<(), RunError> {
        match command {
            Some(c) => c.loads(&mut self.u),
            None => self.u.clear(),
        }
        self.sim.set_applied(&self.u);
        self.sim.step();
        self.tick += 1;
        if !self.sim.state().is_finite() {
            return Err(RunError::Diverged {
                tick: self.tick,
                time: self.sim.time(),
            });
        }
        Ok(())
    }
}
