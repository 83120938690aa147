//! The standalone simulation run behind `rodloop run`: the configured rod, released along +z
//! under `sim.gravity` from the start `sim.initial_curvature` and `sim.initial_spin` give
//! ([`initial_state`]; straight and at rest by default), stepped for `sim.duration`, recorded to
//! an output folder.
//!
//! Output (names later issues and users build on):
//! - `tip.csv` — header `t,x,y,z`: the true tip position at t = k·dt, one row every
//!   `output.tip_every` ticks from k = 0;
//! - `summary.json` — the full configuration used, `ticks`, the wall time, the final tip position
//!   and the integrator's step bound.
//!
//! Files are written as `*.tmp` and renamed when complete, so a failed run leaves no half-written
//! result under the final names.

use crate::simulator::{Energy, Simulator, StepBound};
use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{Grid, RodState, V3};
use serde_json::json;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    Config(#[from] ConfigError),
    #[error("output folder `{path}`: {reason}")]
    Output { path: PathBuf, reason: String },
    #[error(
        "the simulation diverged at tick {tick} (t = {time} s): the state is no longer finite"
    )]
    Diverged { tick: u64, time: f64 },
    #[error("{role} failed at tick {tick}: {reason}")]
    Role {
        role: &'static str,
        tick: u64,
        reason: String,
    },
    /// A multi-process run could not start, or a peer process failed or went silent.
    #[error("{0}")]
    Process(String),
}

impl RunError {
    /// 2 for bad input (configuration, output folder), 1 for a run that failed.
    pub fn exit_code(&self) -> i32 {
        match self {
            RunError::Config(_) | RunError::Output { .. } => 2,
            RunError::Diverged { .. } | RunError::Role { .. } | RunError::Process(_) => 1,
        }
    }
}

/// The arm the plant starts from — the truth, not what the estimator believes (that is the
/// straight arm at rest, `estimator.initial_std_*` about it): the arc of body curvature
/// `sim.initial_curvature` turning rigidly about its base at `sim.initial_spin`
/// ([`RodState::arc`]).
pub fn initial_state(config: &Config) -> RodState {
    let grid = Grid::new(config.rod.length, config.rod.nodes);
    RodState::arc(
        &grid,
        &V3::from(config.sim.initial_curvature),
        &V3::from(config.sim.initial_spin),
    )
}

/// The configured plant at its [`initial_state`].
pub fn plant(config: &Config) -> Result<Simulator, ConfigError> {
    // validated first: a non-finite start is named by its key, not as a bad state
    config.validate()?;
    Simulator::with_state(config, initial_state(config))
}

/// What a finished run produced.
#[derive(Debug, Clone)]
pub struct RunReport {
    pub out_dir: PathBuf,
    /// The files written to `out_dir`.
    pub files: Vec<&'static str>,
    pub ticks: u64,
    pub wall_time_s: f64,
    pub final_tip: [f64; 3],
}

/// A file written under a temporary name and renamed into place by [`Staged::commit`].
pub struct Staged {
    tmp: PathBuf,
    path: PathBuf,
    pub writer: BufWriter<File>,
}

impl Staged {
    pub fn create(dir: &Path, name: &str) -> Result<Staged, RunError> {
        let path = dir.join(name);
        let tmp = dir.join(format!("{name}.tmp"));
        let file = File::create(&tmp).map_err(|e| RunError::Output {
            path: dir.to_path_buf(),
            reason: format!("cannot write {name}: {e}"),
        })?;
        Ok(Staged {
            tmp,
            path,
            writer: BufWriter::new(file),
        })
    }

    /// One CSV row of `values`, each the shortest decimal that reads back to the same f64
    /// (as std's `{}`, but in exponent form for very small and large magnitudes; NaN as
    /// "NaN"), comma-separated.
    pub fn row(&mut self, values: &[f64]) -> Result<(), RunError> {
        let mut digits = zmij::Buffer::new();
        let written = (|| {
            for (i, x) in values.iter().enumerate() {
                if i > 0 {
                    self.writer.write_all(b",")?;
                }
                self.writer.write_all(digits.format(*x).as_bytes())?;
            }
            self.writer.write_all(b"\n")
        })();
        written.map_err(|e| self.io_error(e))
    }

    pub fn io_error(&self, e: std::io::Error) -> RunError {
        RunError::Output {
            path: self.path.clone(),
            reason: format!("write failed: {e}"),
        }
    }

    pub fn commit(mut self) -> Result<(), RunError> {
        self.writer.flush().map_err(|e| self.io_error(e))?;
        fs::rename(&self.tmp, &self.path).map_err(|e| self.io_error(e))
    }

    pub fn discard(self) {
        drop(self.writer);
        let _ = fs::remove_file(&self.tmp);
    }
}

/// Write `value` as pretty JSON to `dir/name`, staged and renamed into place.
pub fn write_json(dir: &Path, name: &str, value: &serde_json::Value) -> Result<(), RunError> {
    let mut file = Staged::create(dir, name)?;
    let text = serde_json::to_string_pretty(value).map_err(|e| RunError::Output {
        path: dir.join(name),
        reason: e.to_string(),
    })?;
    writeln!(file.writer, "{text}").map_err(|e| file.io_error(e))?;
    file.commit()
}

/// The integrator's step analysis, as the summaries record it.
pub fn integrator_json(b: &StepBound) -> serde_json::Value {
    json!({
        "scheme": "kick-drift-kick, split gyroscopic precession, exponential map",
        "substeps": b.substeps,
        "substep_s": b.h,
        "stable_step_limit_s": b.h_limit,
        "omega_max_rad_s": b.omega_max,
    })
}

pub fn energy_json(e: &Energy) -> serde_json::Value {
    json!({ "kinetic": e.kinetic, "elastic": e.elastic, "gravity": e.gravity, "total": e.total() })
}

/// Run the configured simulation of the plant alone — no controller, no estimator: the rod
/// released from its [`initial_state`] under gravity — and write its outputs to `out`. The summary records the
/// configuration with both roles off, as run.
pub fn run(config: &Config, out: &Path) -> Result<RunReport, RunError> {
    let mut config = config.clone();
    config.control.enabled = false;
    config.estimator.enabled = false;
    let config = &config;
    // Everything that can be refused is refused before anything is written.
    let mut sim = plant(config)?;
    fs::create_dir_all(out).map_err(|e| RunError::Output {
        path: out.to_path_buf(),
        reason: format!("cannot create it: {e}"),
    })?;
    let mut tip = Staged::create(out, "tip.csv")?;
    let result = simulate(config, &mut sim, &mut tip);
    match result {
        Ok((ticks, wall, rows, energy0)) => {
            tip.commit()?;
            let b = sim.bound();
            let final_tip = sim.tip();
            let summary = json!({
                "config": config,
                "mode": "single",
                "ticks": ticks,
                "dt": config.sim.dt,
                "final_time": sim.time(),
                "wall_time_s": wall,
                "realtime_factor": sim.time() / wall,
                "final_tip_position": [final_tip.x, final_tip.y, final_tip.z],
                "tip_csv": { "every_ticks": config.output.tip_every, "rows": rows },
                "integrator": integrator_json(b),
                "energy_initial": energy_json(&energy0),
                "energy_final": energy_json(&sim.energy()),
            });
            write_json(out, "summary.json", &summary)?;
            Ok(RunReport {
                out_dir: out.to_path_buf(),
                files: vec!["summary.json", "tip.csv"],
                ticks,
                wall_time_s: wall,
                final_tip: [final_tip.x, final_tip.y, final_tip.z],
            })
        }
        Err(e) => {
            tip.discard();
            Err(e)
        }
    }
}

fn simulate(
    config: &Config,
    sim: &mut Simulator,
    tip: &mut Staged,
) -> Result<(u64, f64, u64, Energy), RunError> {
    let ticks = config.ticks();
    let every = config.output.tip_every;
    let energy0 = sim.energy();
    let mut rows = 0u64;
    let row = |sim: &Simulator, tip: &mut Staged| -> Result<(), RunError> {
        let p = sim.tip();
        tip.row(&[sim.time(), p.x, p.y, p.z])
    };
    writeln!(tip.writer, "t,x,y,z").map_err(|e| tip.io_error(e))?;
    row(sim, tip)?;
    rows += 1;
    let start = Instant::now();
    for k in 1..=ticks {
        sim.step();
        let p = sim.tip();
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Err(RunError::Diverged {
                tick: k,
                time: sim.time(),
            });
        }
        if k % every == 0 {
            row(sim, tip)?;
            rows += 1;
        }
    }
    let wall = start.elapsed().as_secs_f64();
    if !sim.state().is_finite() {
        return Err(RunError::Diverged {
            tick: ticks,
            time: sim.time(),
        });
    }
    Ok((ticks, wall, rows, energy0))
}

/// `runs/<UTC time>` under the current folder: a new folder per run, never overwriting one.
pub fn default_out_dir() -> PathBuf {
    let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now())
        .to_string()
        .replace(':', "-");
    let base = PathBuf::from("runs").join(stamp.trim_end_matches('Z'));
    let mut candidate = base.clone();
    let mut k = 1;
    while candidate.exists() {
        k += 1;
        candidate = PathBuf::from(format!("{}-{k}", base.display()));
    }
    candidate
}
