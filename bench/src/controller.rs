//! `rodloop bench controller`: the controller's step on the loop's critical path, per tick as
//! HDR percentiles on a pinned core. The step after a preparation (the loop's tick: the role
//! prepares the work that does not wait for the estimate once it sent the previous command) is
//! the baseline; against it, in the same rounds, alternated round by round:
//!
//! - the step when a new material arrives with the estimate (`estimator.material =
//!   "estimated"`, at every frame): the bending factor changed (the prepared loads are made
//!   again), or the density factor alone (nothing prepared is made again);
//! - the unprepared step, the whole preparation on the critical path (what every change of the
//!   material would cost if a change dropped the prepared work).
//!
//! The estimate is the configured arm at rest, the times tick × dt, so that the reference law's
//! preparation takes its first point over from the tick before as in the loop.

use crate::alloc_count;
use anyhow::{bail, Result};
use hdrhistogram::Histogram;
use rodloop_controller::tracking::Controller;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::RodState;
use rodloop_shared::dynamics::{AppliedLoads, Simulator};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug, Clone)]
pub struct ControllerBenchArgs {
    /// Nodes of the controller's grid (`estimator.nodes`).
    #[arg(long, default_value_t = 21)]
    pub nodes: usize,
    /// The control law (`control.law`): "reference" or "paper".
    #[arg(long, default_value = "reference")]
    pub law: String,
    /// Timed steps of each variant per round.
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Rounds; each runs every variant once, in turn.
    #[arg(long, default_value_t = 5)]
    pub rounds: usize,
    /// CPU to pin to.
    #[arg(long, default_value_t = 0)]
    pub core: usize,
    /// Write the results as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// What arrives between the preparation and the step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Prepared,
    BendingChanged,
    DensityChanged,
    Unprepared,
}

const KINDS: [(Kind, &str); 4] = [
    (
        Kind::Prepared,
        "prepared, material unchanged (the baseline)",
    ),
    (Kind::BendingChanged, "prepared, a new bending factor"),
    (Kind::DensityChanged, "prepared, a new density factor"),
    (
        Kind::Unprepared,
        "unprepared (the whole preparation in the step)",
    ),
];

#[derive(Debug, Clone, Serialize)]
pub struct StepCost {
    pub name: String,
    pub steps: u64,
    pub us_p50: f64,
    pub us_p99: f64,
    pub us_max: f64,
    /// p50 over the baseline's p50 (same rounds).
    pub p50_ratio: f64,
    /// Allocations per timed step; `None` if the counting allocator is not active.
    pub allocations_per_step: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ControllerReport {
    pub pinned_core: usize,
    pub nodes: usize,
    pub law: String,
    pub rounds: usize,
    pub variants: Vec<StepCost>,
}

pub fn run(args: &ControllerBenchArgs) -> Result<ControllerReport> {
    if !(3..=161).contains(&args.nodes) {
        bail!("--nodes takes 3 to 161, got {}", args.nodes);
    }
    if args.steps == 0 || args.rounds == 0 {
        bail!("--steps and --rounds must be at least 1");
    }
    let mut config = Config::default();
    config.estimator.nodes = args.nodes;
    config.control.law = args.law.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
    config.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    crate::pin_to_core(args.core)?;
    let model = config.model_config();
    let mut ctl =
        rodloop_controller::role::controller(&config).map_err(|e| anyhow::anyhow!("{e}"))?;
    let x = Simulator::new(&model)
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .state()
        .clone();
    let mut out = AppliedLoads::zeros(args.nodes);
    let dt = config.sim.dt;
    let mut hist = KINDS
        .iter()
        .map(|_| crate::hgrm::latency_histogram().map_err(anyhow::Error::msg))
        .collect::<Result<Vec<_>>>()?;
    let mut allocs = [0u64; 4];
    let mut tick = 0u64;
    // warm-up: every variant once, untimed
    for (kind, _) in KINDS {
        round(&mut ctl, &x, &mut out, kind, 200, dt, &mut tick, None);
    }
    for _ in 0..args.rounds {
        for (v, (kind, _)) in KINDS.iter().enumerate() {
            let before = alloc_count::thread_allocations();
            round(
                &mut ctl,
                &x,
                &mut out,
                *kind,
                args.steps,
                dt,
                &mut tick,
                Some(&mut hist[v]),
            );
            allocs[v] += alloc_count::thread_allocations() - before;
        }
    }
    let base = hist[0].value_at_quantile(0.5) as f64;
    let us = |h: &Histogram<u64>, q: f64| h.value_at_quantile(q) as f64 / 1e3;
    let counting = alloc_count::counting_active();
    let variants = KINDS
        .iter()
        .zip(&hist)
        .zip(allocs)
        .map(|(((_, name), h), a)| StepCost {
            name: name.to_string(),
            steps: h.len(),
            us_p50: us(h, 0.5),
            us_p99: us(h, 0.99),
            us_max: h.max() as f64 / 1e3,
            p50_ratio: h.value_at_quantile(0.5) as f64 / base,
            allocations_per_step: counting.then(|| a as f64 / h.len() as f64),
        })
        .collect();
    let report = ControllerReport {
        pinned_core: args.core,
        nodes: args.nodes,
        law: args.law.clone(),
        rounds: args.rounds,
        variants,
    };
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)?;
    }
    Ok(report)
}

/// `steps` ticks of one variant: the untimed preparation (or, unprepared, one for another time),
/// the material that arrives, then the timed step.
#[allow(clippy::too_many_arguments)]
fn round(
    ctl: &mut Controller,
    x: &RodState,
    out: &mut AppliedLoads,
    kind: Kind,
    steps: usize,
    dt: f64,
    tick: &mut u64,
    mut hist: Option<&mut Histogram<u64>>,
) {
    for _ in 0..steps {
        let t = *tick as f64 * dt;
        // two values in turn, so that every tick brings a change
        let flip = if tick.is_multiple_of(2) { 0.95 } else { 0.96 };
        match kind {
            Kind::Unprepared => ctl.prepare(t + 1.0),
            _ => ctl.prepare(t),
        }
        let m = ctl.material();
        match kind {
            Kind::BendingChanged => ctl.set_material([flip, m[1]]),
            Kind::DensityChanged => ctl.set_material([m[0], flip + 0.1]),
            _ => {}
        }
        let start = Instant::now();
        ctl.step(x, t, out);
        let ns = crate::hgrm::nanos(start.elapsed()).max(1);
        if let Some(h) = hist.as_deref_mut() {
            // a step beyond the histogram's 100 s is clamped
            h.saturating_record(ns);
        }
        *tick += 1;
    }
}

pub fn print(r: &ControllerReport) {
    println!(
        "controller step, {} nodes, law {:?}, core {}, {} rounds alternated",
        r.nodes, r.law, r.pinned_core, r.rounds
    );
    println!(
        "{:<50} {:>9} {:>9} {:>9} {:>9} {:>8}",
        "variant", "p50 µs", "p99 µs", "max µs", "p50 / base", "allocs"
    );
    for v in &r.variants {
        println!(
            "{:<50} {:>9.2} {:>9.2} {:>9.1} {:>9.2} {:>8}",
            v.name,
            v.us_p50,
            v.us_p99,
            v.us_max,
            v.p50_ratio,
            v.allocations_per_step
                .map_or("n/a".into(), |a| format!("{a:.0}"))
        );
    }
}
