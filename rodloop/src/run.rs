//! `rodloop run`'s arguments, its checks, and what the terminal shows of a run.
//!
//! A run checks everything it was given before it writes anything: the configuration (every key
//! in range, [`Config::load`]), then what needs the models (the integrator's stable step for
//! the plant and the estimator's model, the controller), then the output folder — which it
//! locks for the whole run and refuses when another run holds it or it holds another run's
//! record ([`OutputLock`]). Each refusal is one line and exit code 2, the folder untouched.

use crate::output_folder::OutputLock;
use rodloop_report::{default_out_dir, RunError, RunReport};
use rodloop_shared::config::{Config, ConfigError, DriverProcess};
use std::io::Write;
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone, Default)]
pub struct RunArgs {
    /// TOML configuration file; its keys are the ones `--set` takes ([rod], [sim], ...).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override one key after the file, e.g. `--set rod.nodes=41` or
    /// `--set sim.gravity=[0,-9.81,0]`; repeatable. Keys ([rod], [sim], [control], [sensor],
    /// [estimator], [output], [safety], [services]) are listed in docs/reference/config.md;
    /// an unknown key names the closest ones and its section's.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Output folder [default: runs/<UTC time>]. A folder that holds another run's record
    /// (`summary.json` or `run.mcap`) is refused unless `--overwrite` is given.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Replace the record of an earlier run in `--out`: its files are removed first.
    #[arg(long)]
    pub overwrite: bool,
    /// The run is one process (`--mode single`): every role runs on this host.
    #[arg(skip)]
    pub one_process: bool,
}

/// A run: the configuration and the output folder in, a report out.
pub type Runner<'a> = &'a dyn Fn(&Config, &std::path::Path) -> Result<RunReport, RunError>;

/// Load the configuration, run it with `runner` and report on the terminal; returns the
/// process exit code (0 done, 1 the run failed, 2 bad input).
pub fn execute_with(args: &RunArgs, runner: Runner) -> i32 {
    match try_execute(args, runner) {
        Ok(report) => {
            // a closed stdout (`| head`) is not an error of the run
            let mut out = std::io::stdout().lock();
            // without Truth (`services.truth = false`) the tip the run knows is the estimate's
            let whose = match report.tip_is_estimate {
                true => "final tip (estimate: the driver has no Truth)",
                false => "final tip",
            };
            let _ = writeln!(
                out,
                "rodloop: {} ticks in {:.3} s wall; {whose} ({:.6}, {:.6}, {:.6}) m",
                report.ticks,
                report.wall_time_s,
                report.final_tip[0],
                report.final_tip[1],
                report.final_tip[2]
            );
            let _ = writeln!(
                out,
                "rodloop: output in {} ({})",
                report.out_dir.display(),
                report.files.join(", ")
            );
            0
        }
        Err(e) => {
            eprintln!("rodloop: error: {e}");
            e.exit_code()
        }
    }
}

fn try_execute(args: &RunArgs, runner: Runner) -> Result<RunReport, RunError> {
    let config = Config::load(args.config.as_deref(), &args.set)?;
    if args.one_process && config.split() {
        return Err(ConfigError::new(
            "services.here",
            "leaves roles to another host, and a --mode single run is one process on this host; accepted: --mode multi (the default), or every role here",
        )
        .into());
    }
    if !args.one_process && !config.sensor.imus.is_empty() {
        return Err(ConfigError::new(
            "sensor.imus",
            "needs --mode single: the processes' topics carry no IMU frames; accepted: --mode single, or no IMUs",
        )
        .into());
    }
    check_models(&config)?;
    let out = args.out.clone().unwrap_or_else(default_out_dir);
    // a replay's record (the built-in replay's, or a driver of one's own that plays
    // services.record) is input: checked, and never written over, before the output folder is
    // touched (its run.mcap would truncate the record it plays)
    if config.services.driver != DriverProcess::Sim && !config.services.record.is_empty() {
        rodloop_replay::check_source(&config, &out).map_err(|e| RunError::Input(e.to_string()))?;
    }
    let lock = OutputLock::take(&out, args.overwrite, &config)?;
    let result = runner(&config, &out);
    lock.release();
    result
}

/// The checks that need the models, made before the output folder is touched: the plant's and
/// the estimator's model's stable integrator step within `sim.max_substeps`, the estimator's
/// covariance sub-steps, the controller's model and trajectory, the simulator's start.
fn check_models(config: &Config) -> Result<(), ConfigError> {
    use rodloop_shared::cosserat::RodModel;
    use rodloop_shared::dynamics::step_bound;
    let (dt, substeps) = (config.sim.dt, config.sim.max_substeps);
    step_bound(&RodModel::new(&config.rod), dt, substeps)?;
    step_bound(&RodModel::new(&config.model_rod()), dt, substeps)?;
    if config.services.driver == DriverProcess::Sim {
        rodloop_plant::driver::SimDriver::new(config)?;
    }
    if config.estimator.enabled {
        rodloop_estimator::role::check(config)?;
    }
    if config.control.enabled {
        rodloop_controller::role::controller(config)?;
    }
    Ok(())
}
