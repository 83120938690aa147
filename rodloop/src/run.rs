//! `rodloop run`'s arguments, and what the terminal shows of a run.

use rodloop_report::{default_out_dir, RunError, RunReport};
use rodloop_shared::config::Config;
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone, Default)]
pub struct RunArgs {
    /// TOML configuration file; its keys are the ones `--set` takes ([rod], [sim], ...).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override one key after the file, e.g. `--set rod.nodes=41` or
    /// `--set sim.gravity=[0,-9.81,0]`; repeatable. Keys ([rod], [sim], [control], [sensor],
    /// [estimator], [output], [safety], [services]) are listed in docs/reference/config.md;
    /// an unknown key lists them all.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Output folder [default: runs/<UTC time>].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// A run: the configuration and the output folder in, a report out.
pub type Runner<'a> = &'a dyn Fn(&Config, &std::path::Path) -> Result<RunReport, RunError>;

/// Load the configuration, run it with `runner` and report on the terminal; returns the
/// process exit code (0 done, 1 the run failed, 2 bad input).
pub fn execute_with(args: &RunArgs, runner: Runner) -> i32 {
    match try_execute(args, runner) {
        Ok(report) => {
            // a closed stdout (`| head`) is not an error of the run
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            let _ = writeln!(
                out,
                "rodloop: {} ticks in {:.3} s wall; final tip ({:.6}, {:.6}, {:.6}) m",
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
    let out = args.out.clone().unwrap_or_else(default_out_dir);
    runner(&config, &out)
}
