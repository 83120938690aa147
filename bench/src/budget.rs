//! `rodloop bench budget`: where the roles' core's tick goes, part by part, at each estimator
//! grid. The single-process loop runs the three roles' steps in the loop's order on one pinned
//! core (the covariance thread on its own, `estimator.covariance_core`), with the run's default
//! filter, and times each part of every tick ([`rodloop_runtime::closed_loop::PARTS`]): the
//! driver's bookkeeping, the estimator's update, the controller's command, the guard and the
//! plant's step, the estimator's prediction, the controller's preparation. The grids alternate
//! round by round, so that the host's drift falls on all of them alike.
//!
//! Beside each part its floor on this machine: the part's FLOPs at the single-core matmul peak
//! or the bytes it must move at the copy bandwidth, whichever is longer ([`Floor`]), both rates
//! measured in the same run, so that each part's distance from what the machine can do is read
//! off the table.
//!
//! What this does not hold: the hops and wake-ups between the role processes (`rodloop bench
//! loop` measures them; a real-time run's `*_wait.hgrm` and `driver_wake.hgrm` hold them) and
//! the work a real-time run's roles do to publish and take blocks.

use anyhow::{bail, Result};
use hdrhistogram::Histogram;
use rodloop_estimator::form::CovarianceKind;
use rodloop_runtime::closed_loop::{Laps, SingleLoop, PARTS};
use rodloop_shared::config::Config;
use rodloop_shared::dynamics::Simulator;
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
    /// The part's operation count ([`part_floors`]) and its floor on this machine.
    pub mflop: f64,
    pub kbytes: f64,
    pub floor_us: f64,
    /// The p50 over the floor.
    pub over_floor: f64,
}

/// The machine's rates, measured in the same run on the pinned core.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Machine {
    /// Single-core dense f64 matmul (faer, 512³), best of several.
    pub peak_gflops: f64,
    /// `copy_from_slice` of 1 MiB (cache-resident, as every part's working set is), best of
    /// several, bytes read + written per second.
    pub copy_gbps: f64,
}

/// Copy bandwidth over `bytes` bytes (read + written), best of 50.
fn copy_gbps(bytes: usize) -> f64 {
    let n = bytes / 8;
    let a: Vec<f64> = (0..n).map(|i| i as f64).collect();
    let mut b = vec![0.0f64; n];
    let mut best = f64::INFINITY;
    for _ in 0..50 {
        let t = std::time::Instant::now();
        b.copy_from_slice(std::hint::black_box(&a));
        std::hint::black_box(&mut b);
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (n * 8) as f64 / best / 1e9
}

/// A part's operation count: FLOPs, and the bytes it must read and write at least.
#[derive(Debug, Clone, Copy)]
pub struct Floor {
    pub flop: f64,
    pub bytes: f64,
}

impl Floor {
    /// The longer of its FLOPs at the peak and its bytes at the copy bandwidth, µs.
    pub fn us(&self, m: &Machine) -> f64 {
        (self.flop / (m.peak_gflops * 1e3)).max(self.bytes / (m.copy_gbps * 1e3))
    }
}

/// FLOPs per edge of the internal-load kernel (`cosserat::edge_math`, counted from its
/// operations: the chord 6, RᵀE twice 30, the force 12 + 9 + 15 + 3, Q = R_aᵀR_b 45, its axial
/// vector, trace and 1/(1 + tr) 7, the moment 9 + 6 + 6, QᵀM and QM 30, the two crosses 18, the
/// two couples 25).
pub const EDGE_FLOP: f64 = 221.0;
/// FLOPs per free node of one kick–drift–kick sub-step's node pass (`dynamics::node_kernel`
/// and `flight`: the two kicks 3 × 18, the precession ≈ 16, the drift 6, Rodrigues' E ≈ 34 and
/// R·E 45).
pub const NODE_FLOP: f64 = 155.0;
/// FLOPs per free node of the controller's command (`Controller::step`, the reference law):
/// the feedback of eqs. (16)–(17) (the errors with RᵀR* twice, e_R's vee, f*, l*: ≈ 160), the
/// motion ahead at ½dt and dt (2 × (exp 40 + R·E 45 + 12)), the loads at the three τ
/// (3 × (two rotations of a vector 30, the gyroscopic cross 12, the rest 18)) and the two
/// Simpson fits (≈ 50). Sines, cosines and square roots are counted as 20 FLOPs each.
pub const COMMAND_FLOP: f64 = 585.0;
/// FLOPs per free node of the controller's preparation (`Controller::prepare`, the tapered
/// arc): two new points of the desired arm a tick (the third is taken over), each the
/// 6-point Gauss–Legendre sum of the tangent and its rates (6 × ≈ 70, a sine and cosine
/// among them), R* = exp (40), and the internal loads at it ([`EDGE_FLOP`] + 6).
pub const PREPARATION_FLOP: f64 = 2.0 * (6.0 * 70.0 + 40.0 + EDGE_FLOP + 6.0);
/// FLOPs per free node of the correction's retraction (the rotation's exp map 34, R·E 45, the
/// rest of the state's 12 additions).
pub const RETRACT_FLOP: f64 = 91.0;

/// Each part's floor ([`PARTS`] order) at a grid: the plant of `plant` nodes stepped in
/// `plant_substeps` sub-steps (each an edge pass and a node pass, and one more node pass);
/// the estimator's model of `est` nodes likewise in `est_substeps`; the held-gain correction
/// W(L⁻ᵀ(L⁻¹ν_z)) with ν_z the restriction of the 3M innovations to the M_c control nodes
/// (`Subspace::factor`; 2·3M·M_c + 2·(3M_c)² + 2·12M·3M_c FLOPs, the W of 12M × 3M_c read);
/// the controller's command (per node, the Estimate read, the Command written) and its
/// preparation (the desired arm's points and their internal loads per node). Bytes are
/// the blocks and state each part must read and write: a state of n nodes is 18n f64
/// (p, R, v, ω), a frame 3n.
pub fn part_floors(
    (plant, plant_substeps): (usize, u32),
    (est, est_substeps): (usize, u32),
    control_free_nodes: usize,
) -> [Floor; 6] {
    let step = |n: usize, s: u32| (n - 1) as f64 * ((EDGE_FLOP + NODE_FLOP) * s as f64 + NODE_FLOP);
    let state = |n: usize| 18.0 * 8.0 * n as f64;
    let (m, mc) = ((est - 1) as f64, control_free_nodes as f64);
    [
        // the frame (3n) and the truth (18n) written, the state read
        Floor {
            flop: 3.0 * (plant - 1) as f64,
            bytes: 2.0 * state(plant) + 3.0 * 8.0 * plant as f64,
        },
        Floor {
            flop: 2.0 * 3.0 * m * mc
                + 2.0 * (3.0 * mc).powi(2)
                + 2.0 * 12.0 * m * 3.0 * mc
                + RETRACT_FLOP * m,
            bytes: 8.0 * (12.0 * m * 3.0 * mc) + 2.0 * state(est),
        },
        Floor {
            flop: COMMAND_FLOP * m,
            bytes: state(est) + 6.0 * 8.0 * est as f64,
        },
        Floor {
            flop: step(plant, plant_substeps),
            bytes: 2.0 * state(plant),
        },
        Floor {
            flop: step(est, est_substeps),
            bytes: 2.0 * state(est),
        },
        Floor {
            flop: PREPARATION_FLOP * m,
            bytes: state(est),
        },
    ]
}

/// The sub-steps of a rod of the configuration's at `nodes` nodes.
fn substeps(config: &Config, nodes: usize) -> Result<u32> {
    let mut c = config.clone();
    c.rod.nodes = nodes;
    let sim = Simulator::new(&c).map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(sim.bound().substeps)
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
    /// The parts' floors summed, µs, and the rates they are at.
    pub floor_us: f64,
    pub machine: Machine,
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
    let machine = Machine {
        peak_gflops: crate::riccati::peak_gflops(),
        copy_gbps: copy_gbps(1 << 20),
    };
    let us = |ns: f64| ns / 1e3;
    configs
        .iter()
        .zip(&hists)
        .map(|(c, (parts, whole))| {
            let tick_mean = whole.mean();
            let ne = c.estimator.nodes;
            let mc = match CovarianceKind::from_config(
                c.estimator.covariance,
                c.estimator.covariance_nodes,
                ne,
            ) {
                CovarianceKind::Subspace { control_nodes } => control_nodes.saturating_sub(1),
                CovarianceKind::Dense => ne - 1,
            };
            let floors = part_floors(
                (c.rod.nodes, substeps(c, c.rod.nodes)?),
                (ne, substeps(c, ne)?),
                mc,
            );
            Ok(GridBudget {
                estimator_nodes: c.estimator.nodes,
                plant_nodes: c.rod.nodes,
                ticks: whole.len(),
                parts: PARTS
                    .iter()
                    .zip(parts)
                    .zip(&floors)
                    .map(|((name, h), f)| PartCost {
                        part: name,
                        us_p50: us(h.value_at_quantile(0.5) as f64),
                        us_p99: us(h.value_at_quantile(0.99) as f64),
                        us_mean: us(h.mean()),
                        share: h.mean() / tick_mean,
                        mflop: f.flop / 1e6,
                        kbytes: f.bytes / 1e3,
                        floor_us: f.us(&machine),
                        over_floor: us(h.value_at_quantile(0.5) as f64) / f.us(&machine),
                    })
                    .collect(),
                tick_us_p50: us(whole.value_at_quantile(0.5) as f64),
                tick_us_p99: us(whole.value_at_quantile(0.99) as f64),
                tick_us_mean: us(tick_mean),
                of_period: tick_mean * 1e-9 / c.sim.dt,
                floor_us: floors.iter().map(|f| f.us(&machine)).sum(),
                machine,
            })
        })
        .collect()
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
            "estimator {} nodes (plant {}), {} ticks: the tick p50 {:.1} µs, p99 {:.1} µs, mean {:.1} µs = {:.0} % of dt; floor {:.1} µs (peak {:.1} GFLOP/s, copy {:.1} GB/s)",
            b.estimator_nodes,
            b.plant_nodes,
            b.ticks,
            b.tick_us_p50,
            b.tick_us_p99,
            b.tick_us_mean,
            100.0 * b.of_period,
            b.floor_us,
            b.machine.peak_gflops,
            b.machine.copy_gbps
        );
        for p in &b.parts {
            println!(
                "  {:32} p50 {:7.1} µs  p99 {:7.1} µs  mean {:7.1} µs  {:4.0} %  floor {:6.2} µs ({:.3} MFLOP, {:.1} kB)  p50/floor {:5.1}",
                p.part,
                p.us_p50,
                p.us_p99,
                p.us_mean,
                100.0 * p.share,
                p.floor_us,
                p.mflop,
                p.kbytes,
                p.over_floor
            );
        }
    }
}
