//! `rodloop bench sim`: the cost of one simulated second of the plant at 21, 41 and 81 nodes, per
//! tick as HDR percentiles and per simulated second, on a pinned core — against PyElastica 1.0
//! (position Verlet, 20 elements, dt 1.6e-4, its largest stable step) measured in the same run by
//! `bench/pyelastica_baseline.py`.

use crate::{alloc_count, pinning};
use anyhow::{bail, Context, Result};
use hdrhistogram::Histogram;
use rodloop_shared::config::Config;
use rodloop_shared::dynamics::Simulator;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// The speed-up over PyElastica the plant must reach at 21 nodes.
pub const TARGET_RATIO: f64 = 30.0;

#[derive(clap::Args, Debug, Clone)]
pub struct SimBenchArgs {
    /// Node counts to measure, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "21,41,81")]
    pub nodes: Vec<usize>,
    /// Simulated seconds per repeat.
    #[arg(long, default_value_t = 1.0)]
    pub seconds: f64,
    /// Repeats per node count; the median is reported.
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// CPU to pin to (the PyElastica baseline inherits the pin).
    #[arg(long, default_value_t = 1)]
    pub core: usize,
    /// Skip the PyElastica baseline.
    #[arg(long)]
    pub no_pyelastica: bool,
    /// Write the results as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct SimResult {
    pub name: String,
    pub nodes: usize,
    pub substeps: u32,
    pub ticks_per_repeat: u64,
    pub ms_per_simulated_second_median: f64,
    pub ms_per_simulated_second_min: f64,
    pub us_per_tick_p50: f64,
    pub us_per_tick_p99: f64,
    pub us_per_tick_p999: f64,
    pub us_per_tick_max: f64,
    pub us_per_substep_median: f64,
    /// Allocations per tick in the timed loop; `None` if the counting allocator is not active.
    pub allocations_per_tick: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Baseline {
    pub library: String,
    pub version: String,
    pub elements: u64,
    pub dt: f64,
    pub us_per_step_median: f64,
    pub ms_per_simulated_second_median: f64,
    pub ms_per_simulated_second_best: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SimReport {
    pub pinned_core: Option<usize>,
    pub variants: Vec<SimResult>,
    pub pyelastica: Option<Baseline>,
    /// PyElastica's median time per simulated second over ours at 21 nodes.
    pub ratio_vs_pyelastica_21_nodes: Option<f64>,
    /// The same with the best repeat of each.
    pub ratio_best_vs_best_21_nodes: Option<f64>,
    pub target_ratio: f64,
}

/// The simulator alone at `nodes`, `repeats` times `seconds` simulated (the thread as it is:
/// [`run`] pins it first).
pub fn measure(nodes: usize, seconds: f64, repeats: usize) -> Result<SimResult> {
    let mut config = Config::default();
    config.rod.nodes = nodes;
    let mut sim = Simulator::new(&config).map_err(|e| anyhow::anyhow!("{e}"))?;
    let ticks = (seconds / config.sim.dt).round().max(1.0) as u64;
    // Warm-up: caches, branch predictors, CPU frequency.
    for _ in 0..ticks.min(2_000) {
        sim.step();
    }
    // Totals per simulated second with nothing but the steps in the loop, as the baseline is timed.
    let mut totals = Vec::with_capacity(repeats);
    let counting = alloc_count::counting_active();
    let mut allocs = 0u64;
    for _ in 0..repeats {
        let a0 = alloc_count::allocations();
        let start = Instant::now();
        for _ in 0..ticks {
            sim.step();
        }
        totals.push(start.elapsed().as_secs_f64());
        allocs += alloc_count::allocations() - a0;
    }
    // Then the per-tick distribution (each sample includes one clock read).
    let mut per_tick = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
    let mut last = Instant::now();
    for _ in 0..ticks * repeats as u64 {
        sim.step();
        let now = Instant::now();
        per_tick.saturating_record((now - last).as_nanos() as u64);
        last = now;
    }
    if !sim.state().is_finite() {
        bail!("the {nodes}-node benchmark run diverged");
    }
    totals.sort_by(f64::total_cmp);
    let median = totals[totals.len() / 2];
    let scale = 1.0 / seconds;
    let us = |q: f64| per_tick.value_at_quantile(q) as f64 / 1e3;
    Ok(SimResult {
        name: "rodloop-plant".into(),
        nodes,
        substeps: sim.bound().substeps,
        ticks_per_repeat: ticks,
        ms_per_simulated_second_median: median * 1e3 * scale,
        ms_per_simulated_second_min: totals[0] * 1e3 * scale,
        us_per_tick_p50: us(0.5),
        us_per_tick_p99: us(0.99),
        us_per_tick_p999: us(0.999),
        us_per_tick_max: per_tick.max() as f64 / 1e3,
        us_per_substep_median: median * 1e6 / (ticks as f64 * sim.bound().substeps as f64),
        allocations_per_tick: counting.then(|| allocs as f64 / (ticks * repeats as u64) as f64),
    })
}

fn pyelastica(seconds: f64) -> Result<Baseline> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("pyelastica_baseline.py");
    let out = Command::new("python3")
        .arg(&script)
        .args(["--seconds", &seconds.to_string(), "--repeats", "3"])
        .output()
        .with_context(|| format!("cannot start python3 {}", script.display()))?;
    if !out.status.success() {
        bail!(
            "PyElastica baseline failed ({}): {} — install it with `pip install pyelastica==1.0.0`",
            out.status,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).context("PyElastica baseline printed no JSON")?;
    let num = |k: &str| {
        v[k].as_f64()
            .with_context(|| format!("PyElastica JSON lacks {k}"))
    };
    Ok(Baseline {
        library: "pyelastica".into(),
        version: v["version"].as_str().unwrap_or("?").to_string(),
        elements: v["elements"].as_u64().unwrap_or(0),
        dt: num("dt")?,
        us_per_step_median: num("us_per_step_median")?,
        ms_per_simulated_second_median: num("ms_per_simulated_second_median")?,
        ms_per_simulated_second_best: num("ms_per_simulated_second_best")?,
    })
}

pub fn run(args: &SimBenchArgs) -> Result<SimReport> {
    if args.nodes.iter().any(|&n| n < 3)
        || args.repeats == 0
        || !args.seconds.is_finite()
        || args.seconds <= 0.0
    {
        bail!("--nodes must be >= 3 each, --repeats >= 1 and --seconds > 0");
    }
    let pinned = (args.core < pinning::cpus() && pinning::pin_to(args.core)).then_some(args.core);
    let mut variants = Vec::new();
    for &n in &args.nodes {
        variants.push(measure(n, args.seconds, args.repeats)?);
    }
    let baseline = if args.no_pyelastica {
        None
    } else {
        match pyelastica(args.seconds) {
            Ok(b) => Some(b),
            Err(e) => {
                eprintln!("rodloop bench: {e:#}");
                None
            }
        }
    };
    let at21 = variants.iter().find(|v| v.nodes == 21);
    let ratio = baseline
        .as_ref()
        .zip(at21)
        .map(|(b, v)| b.ms_per_simulated_second_median / v.ms_per_simulated_second_median);
    let ratio_best = baseline
        .as_ref()
        .zip(at21)
        .map(|(b, v)| b.ms_per_simulated_second_best / v.ms_per_simulated_second_min);
    let report = SimReport {
        pinned_core: pinned,
        variants,
        pyelastica: baseline,
        ratio_vs_pyelastica_21_nodes: ratio,
        ratio_best_vs_best_21_nodes: ratio_best,
        target_ratio: TARGET_RATIO,
    };
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(report)
}

pub fn print(report: &SimReport) {
    match report.pinned_core {
        Some(c) => println!("pinned to CPU {c}"),
        None => println!("not pinned (the requested CPU is not available)"),
    }
    println!(
        "{:>5} {:>4} {:>14} {:>10} {:>10} {:>10} {:>10} {:>12} {:>11}",
        "nodes",
        "sub",
        "ms/sim-second",
        "p50 µs",
        "p99 µs",
        "p99.9 µs",
        "max µs",
        "µs/substep",
        "allocs/tick"
    );
    for v in &report.variants {
        println!(
            "{:>5} {:>4} {:>14.3} {:>10.3} {:>10.3} {:>10.3} {:>10.1} {:>12.3} {:>11}",
            v.nodes,
            v.substeps,
            v.ms_per_simulated_second_median,
            v.us_per_tick_p50,
            v.us_per_tick_p99,
            v.us_per_tick_p999,
            v.us_per_tick_max,
            v.us_per_substep_median,
            v.allocations_per_tick
                .map_or("n/a".to_string(), |a| format!("{a}"))
        );
    }
    if let Some(b) = &report.pyelastica {
        println!(
            "baseline {} {} ({} elements, dt {}): {:.2} µs/step, {:.1} ms/sim-second",
            b.library,
            b.version,
            b.elements,
            b.dt,
            b.us_per_step_median,
            b.ms_per_simulated_second_median
        );
    }
    if let Some(r) = report.ratio_vs_pyelastica_21_nodes {
        println!(
            "speed-up per simulated second at 21 nodes vs PyElastica, median/median: {r:.1}× \
             (measured/target {r:.1}/{:.0} = {:.2}); best/best: {:.1}×",
            report.target_ratio,
            r / report.target_ratio,
            report.ratio_best_vs_best_21_nodes.unwrap_or(f64::NAN)
        );
    }
}
