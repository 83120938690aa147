//! `rodloop bench budget`: where the roles' core's tick goes, part by part, at each estimator
//! grid. The single-process loop runs the three roles' steps in the loop's order on one pinned
//! core (the covariance thread on its own, `estimator.covariance_core`), with the run's default
//! filter, and times each part of every tick ([`rodloop_runtime::closed_loop::PARTS`]): the
//! driver's bookkeeping, the estimator's update, the controller's command, the guard and the
//! plant's step, the estimator's prediction, the controller's preparation. The grids alternate
//! round by round, so that the host's drift falls on all of them alike.
//!
//! What this does not hold: the hops and wake-ups between the role processes (`rodloop bench
//! loop` measures them) and the work a real-time run's roles do to publish and take blocks.

use anyhow::{bail, Result};
use hdrhistogram::Histogram;
use rodloop_runtime::closed_loop::{Laps, SingleLoop, PARTS};
use rodloop_shared::config::Config;
use serde::Serialize;
use std::ops::ControlFlow;
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct BudgetBenchArgs {
    /// The estimator's grids (`estimator.nodes`), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "21,41,81")]
    pub nodes: Vec<usize>,
    /// The plant's grid (`rod.nodes`).
    #[arg(long, default_value_t = 81)]
    pub plant_nodes: usize,
    /// Timed ticks per grid and round (after 1000 untimed ones).
    #[arg(long, default_value_t = 5000)]
    pub ticks: u64,
    /// Rounds; each runs every grid once, in turn.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// CPU the roles run on (the covariance thread runs on `estimator.covariance_core`).
    #[arg(long, default_value_t = 0)]
    pub core: usize,
    /// `KEY=VALUE` overrides of the configuration, as `rodloop run --set`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Write the results as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// One part of the tick at one grid.
#[derive(Debug, Clone, Serialize)]
pub struct PartCost {
    pub part: &'static str,
    pub us_p50: f64,
    pub us_p99: f64,
    pub us_mean: f64,
    /// Its mean over the whole tick's mean.
    pub share: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct GridBudget {
    pub estimator_nodes: usize,
    pub plant_nodes: usize,
    pub ticks: u64,
    pub parts: Vec<PartCost>,
    /// The tick's parts summed, per tick.
    pub tick_us_p50: f64,
    pub tick_us_p99: f64,
    pub tick_us_mean: f64,
    /// The tick's mean over the period dt.
    pub of_period: f64,
}

const WARMUP: u64 = 1000;

fn config(args: &BudgetBenchArgs, nodes: usize) -> Result<Config> {
    let mut sets = vec![
        format!("rod.nodes={}", args.plant_nodes),
        format!("estimator.nodes={nodes}"),
    ];
    sets.extend(args.set.iter().cloned());
    let mut c = Config::load(None, &sets).map_err(|e| anyhow::anyhow!("{e}"))?;
    c.sim.duration = (WARMUP + args.ticks) as f64 * c.sim.dt;
    c.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(c)
}

fn histogram() -> Result<Histogram<u64>> {
    rodloop_telemetry::hgrm::latency_histogram().map_err(|e| anyhow::anyhow!(e))
}

/// One grid's run: the parts' histograms and the whole tick's.
fn run_grid(
    config: &Config,
    parts: &mut [Histogram<u64>],
    whole: &mut Histogram<u64>,
) -> Result<()> {
    let mut l = SingleLoop::new(config).map_err(|e| anyhow::anyhow!("{e}"))?;
    l.laps = Some(Laps::default());
    let ran = l.run(|l, t| {
        // at tick k: its blocks' parts, and the step that led to it (none before tick 0)
        if let (Some(laps), true) = (l.laps.as_ref(), t.k > WARMUP) {
            let mut sum = 0;
            for (h, ns) in parts.iter_mut().zip(laps.ns) {
                h.saturating_record(ns);
                sum += ns;
            }
            whole.saturating_record(sum.max(1));
        }
        ControlFlow::Continue(())
    });
    ran.map_err(|b| anyhow::anyhow!("tick {}: {}", b.tick, b.error))
}

pub fn run(args: &BudgetBenchArgs) -> Result<Vec<GridBudget>> {
    if args.nodes.is_empty() || args.rounds == 0 || args.ticks == 0 {
        bail!("--nodes, --rounds and --ticks need at least one each");
    }
    let configs = args
        .nodes
        .iter()
        .map(|&n| config(args, n))
        .collect::<Result<Vec<_>>>()?;
    crate::pin_to_core(args.core)?;
    let mut hists = Vec::new();
    for _ in &configs {
        let parts = (0..PARTS.len())
            .map(|_| histogram())
            .collect::<Result<Vec<_>>>()?;
        hists.push((parts, histogram()?));
    }
    for _ in 0..args.rounds {
        for (c, (parts, whole)) in configs.iter().zip(hists.iter_mut()) {
            run_grid(c, parts, whole)?;
        }
    }
    let us = |ns: f64| ns / 1e3;
    Ok(configs
        .iter()
        .zip(&hists)
        .map(|(c, (parts, whole))| {
            let tick_mean = whole.mean();
            GridBudget {
                estimator_nodes: c.estimator.nodes,
                plant_nodes: c.rod.nodes,
                ticks: whole.len(),
                parts: PARTS
                    .iter()
                    .zip(parts)
                    .map(|(name, h)| PartCost {
                        part: name,
                        us_p50: us(h.value_at_quantile(0.5) as f64),
                        us_p99: us(h.value_at_quantile(0.99) as f64),
                        us_mean: us(h.mean()),
                        share: h.mean() / tick_mean,
                    })
                    .collect(),
                tick_us_p50: us(whole.value_at_quantile(0.5) as f64),
                tick_us_p99: us(whole.value_at_quantile(0.99) as f64),
                tick_us_mean: us(tick_mean),
                of_period: tick_mean * 1e-9 / c.sim.dt,
            }
        })
        .collect())
}

pub fn run_and_write(args: &BudgetBenchArgs) -> Result<Vec<GridBudget>> {
    let out = run(args)?;
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&out)?)?;
    }
    Ok(out)
}

pub fn print(budgets: &[GridBudget]) {
    for b in budgets {
        println!(
            "estimator {} nodes (plant {}), {} ticks: the tick p50 {:.1} µs, p99 {:.1} µs, mean {:.1} µs = {:.0} % of dt",
            b.estimator_nodes,
            b.plant_nodes,
            b.ticks,
            b.tick_us_p50,
            b.tick_us_p99,
            b.tick_us_mean,
            100.0 * b.of_period
        );
        for p in &b.parts {
            println!(
                "  {:32} p50 {:7.1} µs  p99 {:7.1} µs  mean {:7.1} µs  {:4.0} %",
                p.part,
                p.us_p50,
                p.us_p99,
                p.us_mean,
                100.0 * p.share
            );
        }
    }
}
