//! `rodloop diag stiff`: where the estimate's angular-velocity error lives along the arm.
//!
//! The stiff modes of a rod are its fast node-to-node rotations: a gain that puts the sensor's
//! noise into them shows as an angular-velocity error that grows at some nodes while the
//! positions stay tracked. This runs the configured scenario (`--set`) single-process and every
//! `--every` ticks prints a line: the time, then per free estimator node |ω̂ − ω| in rad/s, the
//! difference taken in the estimate's body frame (bending x, y, twist z) with the truth read at
//! the same arclength, and the worst node with its body-frame components. The truth is read at
//! the plant's nodes, so the plant's edges must divide the estimator's.
//!
//! ```text
//! rodloop diag stiff [--every 500] [--set KEY=VALUE]…
//! ```
use super::{on_stdout, Stop};
use rodloop_runtime::closed_loop::SingleLoop;
use rodloop_shared::blocks::{Estimate, Truth};
use rodloop_shared::config::Config;
use std::io::Write;
use std::ops::ControlFlow;

#[derive(clap::Args, Debug, Clone)]
pub struct StiffArgs {
    /// Ticks between two printed lines (the first at tick 0).
    #[arg(long, default_value_t = 500)]
    pub every: u64,
    /// Override one key of the configuration, e.g. `--set sim.duration=3`; repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

/// The configuration, checked for what this diagnostic can analyse; the stride from an
/// estimator node to the plant's node at its arclength.
fn checked(args: &StiffArgs) -> Result<(Config, usize), String> {
    if args.every == 0 {
        return Err("--every 0: accepted: a positive number of ticks".into());
    }
    let config = Config::load(None, &args.sets).map_err(|e| e.to_string())?;
    if !config.estimator.enabled {
        return Err(
            "estimator.enabled = false: this diagnostic reads the estimate; accepted: true".into(),
        );
    }
    let n = config.estimator.nodes;
    if (config.rod.nodes - 1) % (n - 1) != 0 {
        return Err(format!(
            "rod.nodes = {}: this diagnostic reads the truth at the estimator's nodes, so the \
             plant's edges must divide the estimator's ({} nodes); accepted: 1 + j·{}",
            config.rod.nodes,
            n,
            n - 1
        ));
    }
    let stride = (config.rod.nodes - 1) / (n - 1);
    Ok((config, stride))
}

/// Runs the diagnostic, printing a line every `--every` ticks.
pub fn run(args: &StiffArgs) -> Result<(), String> {
    on_stdout(|out| run_to(args, out))
}

fn run_to(args: &StiffArgs, out: &mut dyn Write) -> Result<(), Stop> {
    let (config, stride) = checked(args)?;
    let mut l = SingleLoop::new(&config).map_err(|e| e.to_string())?;
    let mut written = Ok(());
    let ran = l.run(|l, t| {
        if t.k % args.every == 0 {
            let time = t.k as f64 * config.sim.dt;
            let text = line(time, config.estimator.nodes, stride, &l.e, &l.t);
            written = writeln!(out, "{text}");
        }
        match written.is_ok() {
            true => ControlFlow::Continue(()),
            false => ControlFlow::Break(()),
        }
    });
    written?;
    if let Err(b) = ran {
        writeln!(out, "tick {}: {}", b.tick, b.error)?;
    }
    Ok(())
}

/// The line of time `t`: per free estimator node |ω̂ − ω| in the estimate's body frame, and the
/// worst node's components.
fn line(t: f64, n: usize, stride: usize, e: &Estimate, truth: &Truth) -> String {
    let mut line = format!("{t:6.3}");
    let mut worst = (0.0, 0, [0.0; 3]);
    for i in 1..n {
        let j = i * stride;
        // R row-major in r[3·row + col]
        let re = |c: usize| e.r[c][i];
        let rt = |c: usize| truth.r[c][j];
        let we = [e.w[0][i], e.w[1][i], e.w[2][i]];
        let wt = [truth.w[0][j], truth.w[1][j], truth.w[2][j]];
        // both body-frame rates to the world (R ω), then back into the estimate's body frame
        let world = |r: &dyn Fn(usize) -> f64, w: [f64; 3]| {
            [0, 1, 2].map(|a| (0..3).map(|b| r(3 * a + b) * w[b]).sum::<f64>())
        };
        let (ae, at) = (world(&re, we), world(&rt, wt));
        let d = [ae[0] - at[0], ae[1] - at[1], ae[2] - at[2]];
        let db = [0, 1, 2].map(|b| (0..3).map(|a| re(3 * a + b) * d[a]).sum::<f64>());
        let norm = (db[0] * db[0] + db[1] * db[1] + db[2] * db[2]).sqrt();
        line.push_str(&format!(" {norm:6.1}"));
        if norm > worst.0 {
            worst = (norm, i, db);
        }
    }
    format!(
        "{line} | worst node {} body ({:.1}, {:.1}, {:.1})",
        worst.1, worst.2[0], worst.2[1], worst.2[2]
    )
}
