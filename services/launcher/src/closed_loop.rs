//! The paper scenario in one process: plant → noisy positions → estimator → controller → plant,
//! every tick, in the order of the design's tick (measure, update, control, step, predict).
//! Either role can be switched off: without the estimator the controller sees the true state;
//! without the controller the arm gets no input.
//!
//! Output in DIR: `summary.json`, `tip.csv` (as the plant alone), `errors.csv`
//! (`t,e_p,e_R,e_v,e_w,eps_p,eps_R,eps_v,eps_w`: sup-norms over the nodes of the tracking and
//! estimation errors; ε_R is the angle of R̂ᵀR), and the figures `errors.svg` and `tracking.svg`.

use crate::figures::{self, Snapshot};
use rodloop_controller::tracking::{Controller, Gains, SupErrors};
use rodloop_controller::trajectory::{ArcTrajectory, Profile, Shape};
use rodloop_estimator::ekf::{Ekf, FilterSettings};
use rodloop_plant::scenario::{
    energy_json, integrator_json, write_json, RunError, RunReport, Staged,
};
use rodloop_plant::sensor::PositionSensor;
use rodloop_plant::simulator::{AppliedLoads, Simulator};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{RodState, V3};
use rodloop_shared::so3;
use serde_json::json;
use std::io::{IsTerminal, Write};
use std::path::Path;
use std::time::Instant;

/// Estimation errors are summarized from this time on (the filter's transient is excluded).
const SETTLED_AFTER_S: f64 = 0.5;

/// The trajectory the configuration asks for.
pub fn trajectory(config: &Config) -> ArcTrajectory {
    let c = &config.control;
    ArcTrajectory {
        shape: if c.trajectory == "setpoint" {
            Shape::Setpoint
        } else {
            Shape::Swing
        },
        profile: if c.profile == "uniform" {
            Profile::Uniform
        } else {
            Profile::Tapered
        },
        length: config.rod.length,
        amplitude: c.amplitude,
        phase: c.phase,
        period: c.period,
        offset: c.offset,
    }
}

fn sup_json(e: &SupErrors) -> serde_json::Value {
    json!({ "p": e.p, "R": e.r, "v": e.v, "w": e.w })
}

/// Sup-norms over the nodes of the estimation errors of `x̂` against the truth `x`.
fn estimation_errors(estimate: &RodState, truth: &RodState) -> SupErrors {
    let mut e = SupErrors::default();
    for i in 0..truth.nodes() {
        e.p = e.p.max((estimate.position(i) - truth.position(i)).norm());
        e.r = e.r.max(so3::angle(
            &(estimate.rotation(i).transpose() * truth.rotation(i)),
        ));
        e.v = e.v.max((estimate.velocity(i) - truth.velocity(i)).norm());
        e.w =
            e.w.max((estimate.angular_velocity(i) - truth.angular_velocity(i)).norm());
    }
    e
}

fn max_errors(a: &mut SupErrors, b: &SupErrors) {
    a.p = a.p.max(b.p);
    a.r = a.r.max(b.r);
    a.v = a.v.max(b.v);
    a.w = a.w.max(b.w);
}

/// Run the configured closed loop and write its outputs to `out`.
pub fn run(config: &Config, out: &Path) -> Result<RunReport, RunError> {
    let n = config.rod.nodes;
    let mut plant = Simulator::new(config)?;
    let tr = trajectory(config);
    let c = &config.control;
    let mut controller = if c.enabled {
        Some(Controller::new(
            config,
            tr,
            Gains::uniform(n, c.k_p, c.k_v, c.k_r, c.k_w),
        )?)
    } else {
        None
    };
    let e = &config.estimator;
    let settings = FilterSettings {
        measurement_variance: config.sensor.noise_cov,
        process_noise: (e.process_noise_v, e.process_noise_w),
        // The estimate starts at the actual initial arm (undeformed and at rest, known
        // precisely: paper, section V) with the configured uncertainty.
        initial_std: [
            e.initial_std_p,
            e.initial_std_eta,
            e.initial_std_v,
            e.initial_std_w,
        ],
    };
    let mut estimator = if e.enabled {
        Some(Ekf::new(config, plant.state().clone(), settings)?)
    } else {
        None
    };
    let mut sensor = PositionSensor::new(config.sensor.noise_cov, config.sim.seed)?;

    std::fs::create_dir_all(out).map_err(|err| RunError::Output {
        path: out.to_path_buf(),
        reason: format!("cannot create it: {err}"),
    })?;
    let mut tip = Staged::create(out, "tip.csv")?;
    let mut errors = Staged::create(out, "errors.csv")?;
    let result = (|| {
        writeln!(tip.writer, "t,x,y,z").map_err(|err| tip.io_error(err))?;
        writeln!(errors.writer, "t,e_p,e_R,e_v,e_w,eps_p,eps_R,eps_v,eps_w")
            .map_err(|err| errors.io_error(err))?;
        let ticks = config.ticks();
        let every = config.output.tip_every;
        // seven snapshots, the run's start, end and five between (a sixth of the run apart: not
        // a multiple of a typical swing period)
        let snapshot_at = |j: u64| (j * ticks) / 6;
        let mut next_snapshot = 0u64;
        let progress = (std::io::stderr().is_terminal() && config.sim.duration > 1.0).then(|| {
            let bar = indicatif::ProgressBar::new(ticks);
            bar.set_style(
                indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} ticks, {eta} left")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar
        });
        let energy0 = plant.energy();
        let mut u = AppliedLoads::zeros(n);
        let mut y = vec![V3::zeros(); n];
        let mut series = figures::Series::with_capacity(ticks as usize + 1);
        let mut snapshots = Vec::new();
        let (mut initial, mut last) = (SupErrors::default(), SupErrors::default());
        let mut max_estimation = SupErrors::default();
        let start = Instant::now();
        for k in 0..=ticks {
            let t = plant.time();
            let truth = plant.state();
            sensor.measure(truth, &mut y);
            if let Some(ekf) = estimator.as_mut() {
                ekf.update(&y).map_err(|err| RunError::Role {
                    role: "estimator",
                    tick: k,
                    reason: err.to_string(),
                })?;
            }
            let estimate = estimator.as_ref().map_or(truth, |ekf| ekf.estimate());
            let tracking = controller
                .as_ref()
                .map_or(SupErrors::default(), |ctl| ctl.errors(truth, t));
            let estimation = estimator.as_ref().map_or(SupErrors::default(), |ekf| {
                estimation_errors(ekf.estimate(), truth)
            });
            if k == 0 {
                initial = tracking;
            }
            last = tracking;
            if t >= SETTLED_AFTER_S {
                max_errors(&mut max_estimation, &estimation);
            }
            writeln!(
                errors.writer,
                "{t},{},{},{},{},{},{},{},{}",
                tracking.p,
                tracking.r,
                tracking.v,
                tracking.w,
                estimation.p,
                estimation.r,
                estimation.v,
                estimation.w
            )
            .map_err(|err| errors.io_error(err))?;
            series.push(t, &tracking, &estimation);
            if k % every == 0 {
                let p = plant.tip();
                writeln!(tip.writer, "{t},{},{},{}", p.x, p.y, p.z)
                    .map_err(|err| tip.io_error(err))?;
            }
            if k == snapshot_at(next_snapshot) {
                snapshots.push(Snapshot::take(t, truth, &tr, plant.model()));
                // a run shorter than six ticks has coinciding snapshot times: take each once
                while next_snapshot <= 6 && snapshot_at(next_snapshot) <= k {
                    next_snapshot += 1;
                }
            }
            if k == ticks {
                break;
            }
            if let Some(ctl) = controller.as_mut() {
                ctl.step(estimate, t, &mut u);
            }
            plant.set_applied(&u);
            plant.step();
            if !plant.state().is_finite() {
                return Err(RunError::Diverged {
                    tick: k + 1,
                    time: plant.time(),
                });
            }
            if let Some(ekf) = estimator.as_mut() {
                ekf.predict(&u);
            }
            if let Some(bar) = &progress {
                if k % 500 == 0 {
                    bar.set_position(k);
                }
            }
        }
        if let Some(bar) = progress {
            bar.finish_and_clear();
        }
        let wall = start.elapsed().as_secs_f64();
        Ok((
            ticks,
            wall,
            energy0,
            initial,
            last,
            max_estimation,
            series,
            snapshots,
        ))
    })();
    let (ticks, wall, energy0, initial, last, max_estimation, series, snapshots) = match result {
        Ok(r) => r,
        Err(err) => {
            tip.discard();
            errors.discard();
            return Err(err);
        }
    };
    tip.commit()?;
    errors.commit()?;
    figures::errors_svg(
        &out.join("errors.svg"),
        &series,
        controller.is_some(),
        estimator.is_some(),
    )
    .map_err(|reason| RunError::Output {
        path: out.join("errors.svg"),
        reason,
    })?;
    figures::tracking_svg(&out.join("tracking.svg"), &snapshots).map_err(|reason| {
        RunError::Output {
            path: out.join("tracking.svg"),
            reason,
        }
    })?;
    let b = plant.bound();
    let final_tip = plant.tip();
    let summary = json!({
        "config": config,
        "mode": "single",
        "ticks": ticks,
        "dt": config.sim.dt,
        "final_time": plant.time(),
        "wall_time_s": wall,
        "realtime_factor": plant.time() / wall,
        "final_tip_position": [final_tip.x, final_tip.y, final_tip.z],
        "tip_csv": { "every_ticks": config.output.tip_every },
        "measurement_noise": {
            "reading": "the paper's N(0, 0.02 I) read as a covariance: per-axis variance sensor.noise_cov",
            "variance_m2": config.sensor.noise_cov,
            "std_m": config.sensor.noise_cov.sqrt(),
        },
        "roles": { "controller": controller.is_some(), "estimator": estimator.is_some() },
        "initial_tracking_error": sup_json(&initial),
        "final_tracking_error": sup_json(&last),
        "max_estimation_error": sup_json(&max_estimation),
        "max_estimation_error_after_s": SETTLED_AFTER_S,
        "integrator": integrator_json(b),
        "energy_initial": energy_json(&energy0),
        "energy_final": energy_json(&plant.energy()),
    });
    write_json(out, "summary.json", &summary)?;
    Ok(RunReport {
        out_dir: out.to_path_buf(),
        files: vec![
            "summary.json",
            "tip.csv",
            "errors.csv",
            "errors.svg",
            "tracking.svg",
        ],
        ticks,
        wall_time_s: wall,
        final_tip: [final_tip.x, final_tip.y, final_tip.z],
    })
}
