//! The paper scenario in one process (`--mode single`): the same role `step`s the three
//! processes run, called in the order of the design's tick — the driver publishes Measurement_k
//! and Truth_k, the estimator's update gives Estimate_k, the controller Command_k, the driver
//! steps to k + 1 and the estimator predicts. Either role can be switched off: without the
//! estimator the controller sees the true state; without the controller the arm gets no input.

use crate::record::Recorder;
use rodloop_controller::role::ControllerRole;
use rodloop_estimator::role::EstimatorRole;
use rodloop_plant::driver::SimDriver;
use rodloop_plant::scenario::{RunError, RunReport};
use rodloop_shared::blocks::{boxed, Command, Estimate, Measurement, Truth};
use rodloop_shared::config::{Config, ConfigError};
use serde_json::json;
use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

/// A progress bar on a terminal for runs longer than a second.
pub fn progress(config: &Config) -> Option<indicatif::ProgressBar> {
    (std::io::stderr().is_terminal() && config.sim.duration > 1.0).then(|| {
        let bar = indicatif::ProgressBar::new(config.ticks());
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} ticks, {eta} left")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar
    })
}

/// The three roles of a single-process run and the blocks they exchange, stepped in the order
/// of the design's tick.
pub struct SingleLoop {
    pub driver: SimDriver,
    pub estimator: Option<EstimatorRole>,
    pub controller: Option<ControllerRole>,
    pub m: Box<Measurement>,
    pub t: Box<Truth>,
    pub e: Box<Estimate>,
    pub c: Box<Command>,
    /// Whether `m` is a frame that arrived this tick (the sensor's rate and latency).
    pub framed: bool,
    ticks: u64,
}

impl SingleLoop {
    pub fn new(config: &Config) -> Result<SingleLoop, RunError> {
        if config.estimator.enabled {
            rodloop_estimator::role::check(config)?;
        }
        if config.services.driver != "sim" {
            return Err(RunError::Config(ConfigError::new(
                "services.driver",
                format!(
                    "= `{}` needs --mode multi (a driver is a process); accepted in --mode single: \"sim\"",
                    config.services.driver
                ),
            )));
        }
        Ok(SingleLoop {
            driver: SimDriver::new(config)?,
            estimator: match config.estimator.enabled {
                true => Some(EstimatorRole::new(config)?),
                false => None,
            },
            controller: match config.control.enabled {
                true => Some(ControllerRole::new(config)?),
                false => None,
            },
            m: boxed::<Measurement>(),
            t: boxed::<Truth>(),
            e: boxed::<Estimate>(),
            c: boxed::<Command>(),
            framed: false,
            ticks: config.ticks(),
        })
    }

    /// Whether tick `k` has a command (a controller, and not the last tick).
    pub fn commanding(&self, k: u64) -> bool {
        k < self.ticks && self.controller.is_some()
    }

    /// Tick k's blocks: the driver publishes Truth_k and the frame arriving at k (if one
    /// does), the estimator's update gives Estimate_k, the controller Command_k.
    pub fn blocks(&mut self, k: u64) -> Result<(), RunError> {
        self.framed = self.driver.measure(&mut self.m);
        self.driver.truth(&mut self.t);
        if let Some(est) = self.estimator.as_mut() {
            est.update(k, self.framed.then_some(&*self.m), &mut self.e)
                .map_err(|reason| RunError::Role {
                    role: "estimator",
                    tick: k,
                    reason,
                })?;
        }
        if let (Some(ctl), true) = (self.controller.as_mut(), k < self.ticks) {
            match self.estimator {
                Some(_) => ctl.command(&self.e, &mut self.c),
                None => ctl.command_from_truth(&self.t, &mut self.c),
            }
            .map_err(|reason| RunError::Role {
                role: "controller",
                tick: k,
                reason,
            })?;
        }
        Ok(())
    }

    /// From tick k to k + 1: the driver applies Command_k and steps, the estimator predicts.
    pub fn advance(&mut self) -> Result<(), RunError> {
        let command = self.controller.is_some().then_some(&*self.c);
        self.driver.apply(command)?;
        if let Some(est) = self.estimator.as_mut() {
            est.predict(command);
        }
        Ok(())
    }
}

/// Run the configured closed loop in this process and write its outputs to `out`.
pub fn run(config: &Config, out: &Path) -> Result<RunReport, RunError> {
    let mut l = SingleLoop::new(config)?;
    let mut rec = Recorder::create(config, out)?;
    let ticks = config.ticks();
    let bar = progress(config);
    let start = Instant::now();
    let result = (|| {
        for k in 0..=ticks {
            l.blocks(k)?;
            rec.record(
                k,
                l.framed.then_some(&*l.m),
                config.services.truth.then_some(&*l.t),
                l.estimator.is_some().then_some(&*l.e),
                l.commanding(k).then_some(&*l.c),
            )?;
            if k == ticks {
                break;
            }
            l.advance()?;
            if let (Some(bar), true) = (&bar, k % 500 == 0) {
                bar.set_position(k);
            }
        }
        Ok(())
    })();
    if let Some(bar) = bar {
        bar.finish_and_clear();
    }
    let wall = start.elapsed().as_secs_f64();
    if let Err(err) = result {
        rec.discard();
        return Err(err);
    }
    rec.finish(out, wall, json!({ "mode": "single" }), None)
}
