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

/// Run the configured closed loop in this process and write its outputs to `out`.
pub fn run(config: &Config, out: &Path) -> Result<RunReport, RunError> {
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
    let mut driver = SimDriver::new(config)?;
    let mut estimator = if config.estimator.enabled {
        Some(EstimatorRole::new(config)?)
    } else {
        None
    };
    let mut controller = if config.control.enabled {
        Some(ControllerRole::new(config)?)
    } else {
        None
    };
    let mut rec = Recorder::create(config, out)?;
    let (mut m, mut t) = (boxed::<Measurement>(), boxed::<Truth>());
    let (mut e, mut c) = (boxed::<Estimate>(), boxed::<Command>());
    let ticks = config.ticks();
    let bar = progress(config);
    let start = Instant::now();
    let result = (|| {
        for k in 0..=ticks {
            driver.measure(&mut m);
            driver.truth(&mut t);
            if let Some(est) = estimator.as_mut() {
                est.update(&m, &mut e).map_err(|err| RunError::Role {
                    role: "estimator",
                    tick: k,
                    reason: err,
                })?;
            }
            let commanding = k < ticks && controller.is_some();
            if let (Some(ctl), true) = (controller.as_mut(), commanding) {
                match estimator {
                    Some(_) => ctl.command(&e, &mut c),
                    None => ctl.command_from_truth(&t, &mut c),
                }
                .map_err(|reason| RunError::Role {
                    role: "controller",
                    tick: k,
                    reason,
                })?;
            }
            rec.record(
                &m,
                config.services.truth.then_some(&*t),
                estimator.is_some().then_some(&*e),
                commanding.then_some(&*c),
            )?;
            if k == ticks {
                break;
            }
            let command = controller.is_some().then_some(&*c);
            driver.apply(command)?;
            if let Some(est) = estimator.as_mut() {
                est.predict(command);
            }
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
