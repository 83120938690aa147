//! `rodloop bench riccati`: the per-tick cost of the EKF's covariance (Riccati) step, for each
//! variant the estimator has, pinned to one core and pipelined on two — as HDR percentiles, with
//! each variant's FLOP count and the machine's single-core dense-matmul peak measured in the same
//! run, so every figure is also a fraction of what this machine can do.
//!
//! The scenario every variant steps through: the arm moving under a swinging load (the plant
//! integrates it, untimed), each tick's covariance step linearized at the plant's state as the
//! filter linearizes at its estimate, and every tick's positions measured.

use crate::accuracy::{self, Rmse, Span};
use crate::hgrm::nanos;
use crate::{alloc_count, hgrm, pinning};
use anyhow::{anyhow, bail, Context, Result};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use hdrhistogram::Histogram;
use nalgebra::DMatrix;
use rodloop_estimator::covariance::{Covariance, CovarianceError};
use rodloop_estimator::ekf::{CovarianceSteps, FilterSettings};
use rodloop_estimator::form::{
    predict_dense_interval, CovarianceForm, CovarianceKind, IntervalScratch,
};
use rodloop_estimator::linearization::{linearize, Linearization};
use rodloop_estimator::subspace::Subspace;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::V3;
use rodloop_shared::dynamics::{AppliedLoads, Simulator};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug, Clone)]
pub struct RiccatiBenchArgs {
    /// Node counts to measure, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "21,41,81")]
    pub nodes: Vec<usize>,
    /// Covariance steps timed per variant at 21 nodes (fewer on larger grids: the cost grows
    /// with the cube of the node count).
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Refresh intervals of the multi-rate variant (gain every k ticks), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "2,5")]
    pub every: Vec<usize>,
    /// The CPU the variants run on (the estimator's covariance thread runs on core 1).
    #[arg(long, default_value_t = 0)]
    pub core: usize,
    /// Write the results as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Control node counts of the sparse (reduced subspace) variants, comma-separated (each
    /// capped at the grid's node count).
    #[arg(long, value_delimiter = ',', default_value = "11,16")]
    pub sparse_nodes: Vec<usize>,
    /// Refresh intervals of the sparse variants (one implicit step over k ticks).
    #[arg(long, value_delimiter = ',', default_value = "5,10")]
    pub sparse_every: Vec<usize>,
    /// Seconds of the accuracy scenario per variant (`rmse_ratio` against the exact filter
    /// with the same Q > 0, `rodloop_bench::accuracy`); 0 skips it.
    #[arg(long, default_value_t = 0.5)]
    pub accuracy_seconds: f64,
    /// Write one `.hgrm` per variant and `riccati.svg` (percentile plot) into this folder.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Variant {
    pub name: String,
    pub nodes: usize,
    pub states: usize,
    pub measurements: usize,
    /// Cores the variant runs on (the pipelined one: state thread + covariance thread).
    pub cores: usize,
    /// Per tick (the multi-rate variants: per refresh divided by k, a tick's share).
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    /// FLOPs per tick (multi-rate: per refresh / k).
    pub mflop: f64,
    /// mflop at the measured peak, in µs: the variant's floor on this machine.
    pub floor_us: f64,
    /// p50 over the floor.
    pub over_floor: f64,
    /// Allocations per tick in the timed loop (None: counting allocator not installed).
    pub allocations_per_tick: Option<f64>,
    /// RMSE of (p, R, v, ω) over the exact every-tick filter's with the same Q > 0, same
    /// truth and measurements (`--accuracy-seconds`); None where not measured.
    pub rmse_ratio: Option<Rmse>,
    /// The filter the variant is (for the accuracy run).
    #[serde(skip)]
    pub filter: Option<FilterSettings>,
    #[serde(skip)]
    pub histogram: Option<Histogram<u64>>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RiccatiReport {
    /// Single-core dense f64 matmul (faer, 512³, on the pinned core), best of several.
    pub peak_gflops: f64,
    pub variants: Vec<Variant>,
}

/// The moving-arm scenario a benchmark steps through.
struct Scenario {
    plant: Simulator,
    u: AppliedLoads,
    lin: Linearization,
    tick: u64,
    /// The scenario's configuration (the rod of `nodes` nodes, the paper's dt and sensor).
    config: Config,
    h: f64,
    substeps: u32,
    /// The fewest sub-steps with h < 2/ω_max (the estimator's default covariance transition).
    fewest: u32,
}

impl Scenario {
    /// The measurement noise variance (R = rI).
    fn r(&self) -> f64 {
        self.config.sensor.noise_cov
    }

    fn new(nodes: usize) -> Result<Scenario> {
        let mut config = Config::default();
        config.rod.nodes = nodes;
        let mut plant = Simulator::new(&config).map_err(|e| anyhow!("{e}"))?;
        let mut moving = plant.state().clone();
        for i in 1..nodes {
            let x = plant.model().grid.s(i) / config.rod.length;
            moving.set_velocity(i, &V3::new(0.0, 0.3 * x * x, 0.1 * x));
            moving.set_angular_velocity(i, &V3::new(-0.6 * x, 0.2 * x, 0.3));
        }
        plant.set_state(moving);
        let (h, substeps) = (plant.bound().h, plant.bound().substeps);
        Ok(Scenario {
            u: AppliedLoads::zeros(nodes),
            lin: Linearization::new(nodes),
            tick: 0,
            h,
            substeps,
            fewest: (config.sim.dt / plant.bound().h_limit).floor() as u32 + 1,
            config,
            plant,
        })
    }

    /// Advances the plant one tick (untimed) and linearizes at its new state.
    fn advance(&mut self) {
        let t = self.tick as f64 * self.config.sim.dt;
        let amp = 2.0 * (2.0 * std::f64::consts::PI * 1.5 * t).sin();
        let model = self.plant.model().clone();
        for i in 1..model.grid.nodes {
            let s = model.grid.s(i);
            self.u.set(
                i,
                &V3::new(0.0, amp * s, 0.3 * amp * s),
                &V3::new(0.0, 0.0, 0.1 * amp),
            );
        }
        self.plant.set_applied(&self.u);
        self.plant.step();
        self.tick += 1;
        linearize(&model, self.plant.state(), &self.u, &mut self.lin);
    }
}

// FLOP counts of the operations `Covariance` performs, by their structure (a multiply-add
// is 2), `m` free nodes.

/// The prediction: X = P Fᵀ and F X by right multiplications, 2 × (substeps + 1) kicks (6m
/// columns of 18 terms against n rows) and 2 × substeps drifts.
fn predict_flops(m: usize, substeps: u32) -> f64 {
    let (mf, n) = (m as f64, 12.0 * m as f64);
    let s = substeps as f64;
    let kick = 2.0 * (2.0 * 6.0 * mf * 18.0 * n);
    let drift = 2.0 * drift_flops_one_side(mf, n);
    (s + 1.0) * kick + s * drift
}

/// The update: Cholesky of S (m3³/3), W L⁻ᵀ (n m3²), P − W Wᵀ on the lower triangle (n² m3).
fn update_flops(m: usize) -> f64 {
    let (n, m3) = (12.0 * m as f64, 3.0 * m as f64);
    m3 * m3 * m3 / 3.0 + n * m3 * m3 + n * n * m3
}

/// One side of a drift (D P or P Dᵀ) as `Covariance` applies it: per node and column, the
/// δp += hδv and δη += hδω axpys and the two 3×3 blocks (I − hω^, I + hG).
fn drift_flops_one_side(m: f64, n: f64) -> f64 {
    m * n * (2.0 * 6.0 + 2.0 * 2.0 * 9.0)
}

/// FLOPs of the naive dense step: building F (one chain of the structured factors, applied
/// to the identity), F P Fᵀ as two dense n³ products, and the update K = P Cᵀ S⁻¹, P − K (C P).
pub fn naive_flops(m: usize, substeps: u32) -> f64 {
    let (n, m3) = (12.0 * m as f64, 3.0 * m as f64);
    predict_flops(m, substeps) / 2.0
        + 4.0 * n * n * n
        + m3 * m3 * m3 / 3.0
        + 2.0 * n * m3 * m3
        + 2.0 * n * n * m3
}

fn histogram() -> Result<Histogram<u64>> {
    hgrm::latency_histogram().map_err(|e| anyhow!(e))
}

/// A dense SPD start with the correlations a running filter has: 200 exact steps from P₀.
fn warmed_covariance(sc: &mut Scenario) -> Result<Covariance> {
    let m = sc.plant.model().grid.nodes - 1;
    let mut cov = Covariance::new(m, [1e-3, 1e-3, 1e-2, 1e-1]);
    for _ in 0..200 {
        sc.advance();
        cov.predict(&sc.lin, sc.h, sc.substeps, (1e-4, 1e-4));
        cov.factor(sc.r()).map_err(cov_err)?;
        cov.downdate();
    }
    Ok(cov)
}

fn cov_err(e: CovarianceError) -> anyhow::Error {
    anyhow!("covariance step: {e}")
}

/// The structured step as the estimator takes it, in refresh cycles of `every` = k ticks: the
/// prediction over the k ticks, each tick's sub-steps (the plant's, or, `fewest`, the fewest
/// stable ones) linearized at the mean predicted from the refresh tick
/// ([`predict_dense_interval`]), the measurement update. Timed per cycle and recorded per
/// tick, divided by k (k = 1: the exact step).
fn structured(
    name: &str,
    nodes: usize,
    steps: usize,
    every: usize,
    fewest: bool,
) -> Result<Variant> {
    let mut sc = Scenario::new(nodes)?;
    let mut cov = warmed_covariance(&mut sc)?;
    let substeps = if fewest { sc.fewest } else { sc.substeps };
    let h = sc.config.sim.dt / substeps as f64;
    let mut scratch = IntervalScratch::new(Simulator::new(&sc.config)?);
    let mut hist = histogram()?;
    let a0 = alloc_count::thread_allocations();
    let cycles = steps.div_ceil(every);
    for _ in 0..cycles {
        sc.advance();
        let began = Instant::now();
        let point = (sc.plant.model(), sc.plant.state(), &sc.u, [1.0, 1.0]);
        predict_dense_interval(
            &mut cov,
            point,
            &mut scratch,
            (h, substeps),
            every as u32,
            (1e-4, 1e-4),
        );
        cov.factor(sc.r()).map_err(cov_err)?;
        cov.downdate();
        let took = began.elapsed();
        for _ in 1..every {
            sc.advance();
        }
        hist.saturating_record(nanos(took) / every as u64);
    }
    let allocs = alloc_count::thread_allocations() - a0;
    let m = nodes - 1;
    let flops = (predict_flops(m, substeps * every as u32) + update_flops(m)) / every as f64;
    let mut v = variant(
        name,
        nodes,
        1,
        hist,
        flops,
        allocations(allocs, cycles * every),
    );
    let mut filter = accuracy::exact_settings(sc.r());
    filter.gain_every = every;
    if fewest {
        filter.covariance_steps = CovarianceSteps::FewestStable;
    }
    v.filter = Some(filter);
    Ok(v)
}

/// The sparse form (the reduced error subspace of `control_nodes` control nodes, one
/// Crank–Nicolson step over the `every` ticks between refreshes) on one core, in refresh
/// cycles as the covariance thread runs it: linearize, predict, factor, downdate; per tick.
fn sparse(nodes: usize, steps: usize, every: usize, control_nodes: usize) -> Result<Variant> {
    let mut sc = Scenario::new(nodes)?;
    let warmed = warmed_covariance(&mut sc)?;
    let kind = CovarianceKind::Subspace { control_nodes };
    let mut form = CovarianceForm::new(kind, warmed);
    let mut scratch = IntervalScratch::new(Simulator::new(&sc.config)?);
    let mut hist = histogram()?;
    let a0 = alloc_count::thread_allocations();
    let cycles = steps.div_ceil(every);
    let h = sc.config.sim.dt / sc.fewest as f64;
    for _ in 0..cycles {
        sc.advance();
        let began = Instant::now();
        let point = (sc.plant.model(), sc.plant.state(), &sc.u, [1.0, 1.0]);
        form.predict_interval(
            point,
            &mut scratch,
            (h, sc.fewest),
            every as u32,
            (1e-4, 1e-4),
        );
        form.factor_interval(sc.r(), every).map_err(cov_err)?;
        form.downdate_interval(sc.r(), every).map_err(cov_err)?;
        let took = began.elapsed();
        for _ in 1..every {
            sc.advance();
        }
        hist.saturating_record(nanos(took) / every as u64);
    }
    let allocs = alloc_count::thread_allocations() - a0;
    let mut v = variant(
        &format!("sparse-c{control_nodes}-k{every}"),
        nodes,
        1,
        hist,
        Subspace::refresh_flops(nodes - 1, control_nodes, every) / every as f64,
        allocations(allocs, cycles * every),
    );
    let mut filter = accuracy::exact_settings(sc.r());
    filter.gain_delay = 1;
    filter.gain_every = every;
    filter.covariance_steps = CovarianceSteps::FewestStable;
    filter.covariance = kind;
    v.filter = Some(filter);
    Ok(v)
}

fn allocations(allocs: u64, steps: usize) -> Option<f64> {
    alloc_count::counting_active().then(|| allocs as f64 / steps as f64)
}

fn variant(
    name: &str,
    nodes: usize,
    cores: usize,
    h: Histogram<u64>,
    flops: f64,
    allocations_per_tick: Option<f64>,
) -> Variant {
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
    Variant {
        name: name.into(),
        nodes,
        states: 12 * (nodes - 1),
        measurements: 3 * (nodes - 1),
        cores,
        p50_us: us(0.5),
        p99_us: us(0.99),
        p999_us: us(0.999),
        max_us: h.max() as f64 / 1e3,
        mflop: flops / 1e6,
        floor_us: 0.0,
        over_floor: 0.0,
        allocations_per_tick,
        rmse_ratio: None,
        filter: None,
        histogram: Some(h),
    }
}

/// The naive dense step with nalgebra: F built explicitly, P ← F P Fᵀ, K = P Cᵀ S⁻¹,
/// P ← P − K C P.
fn naive(nodes: usize, steps: usize) -> Result<Variant> {
    let mut sc = Scenario::new(nodes)?;
    let mut cov = warmed_covariance(&mut sc)?;
    let n = cov.states();
    let m3 = 3 * (nodes - 1);
    let mut p = DMatrix::from_fn(n, n, |i, j| cov.p[(i, j)]);
    let mut f = Mat::<f64>::zeros(n, n);
    let pos = |k: usize| 6 * (k / 3) + k % 3;
    let mut h = histogram()?;
    for _ in 0..steps {
        sc.advance();
        let began = Instant::now();
        linearize(sc.plant.model(), sc.plant.state(), &sc.u, &mut sc.lin);
        cov.transition(&sc.lin, sc.h, sc.substeps, &mut f);
        let fd = DMatrix::from_fn(n, n, |i, j| f[(i, j)]);
        p = &fd * &p * fd.transpose();
        let pct = DMatrix::from_fn(n, m3, |i, j| p[(i, pos(j))]);
        let s =
            DMatrix::from_fn(m3, m3, |i, j| pct[(pos(i), j)]) + DMatrix::identity(m3, m3) * sc.r();
        let chol = s
            .cholesky()
            .ok_or_else(|| anyhow!("naive step: S not positive definite"))?;
        // K = P Cᵀ S⁻¹  ⇔  S Kᵀ = C P
        let k = chol.solve(&pct.transpose()).transpose();
        p -= &k * pct.transpose();
        h.saturating_record(nanos(began.elapsed()));
    }
    Ok(variant(
        "naive-dense-nalgebra",
        nodes,
        1,
        h,
        naive_flops(nodes - 1, sc.substeps),
        None,
    ))
}

/// The multi-rate form as the estimator runs it on two cores: an [`Ekf`] with its covariance
/// thread (gain delay 1, a gain every `every` ticks, the fewest stable sub-steps) pinned to
/// `covariance_core`, its state thread on this one, filtering the plant's noisy positions
/// under the swinging load. Two figures: the covariance thread's refresh cycles (per tick, ÷ k)
/// and the state thread's whole tick (correction + prediction + waiting for its gain), which is
/// what bounds the loop's rate. Measured in the same run as the single-core variants, so the
/// cost of the threads' handover and of the other core is visible against them.
fn pipelined(
    nodes: usize,
    steps: usize,
    every: usize,
    covariance_core: usize,
    kind: CovarianceKind,
) -> Result<(Variant, Variant)> {
    use rodloop_estimator::ekf::Ekf;
    let mut sc = Scenario::new(nodes)?;
    let settings = FilterSettings {
        measurement_variance: sc.r(),
        process_noise: (0.0, 0.0),
        initial_std: [1e-6, 1e-6, 0.3, 1.0],
        shape_prior: None,
        gain_delay: 1,
        gain_every: every,
        covariance_steps: CovarianceSteps::FewestStable,
        covariance_core: Some(covariance_core),
        covariance: kind,
        estimate_material: false,
        catch_up_ticks: 0,
    };
    let mut ekf = Ekf::new(&sc.config, sc.plant.state().clone(), settings)
        .map_err(|e| anyhow!("pipelined filter: {e}"))?;
    let mut sensor = rodloop_shared::sensor::PositionSensor::new(sc.r(), 7)
        .map_err(|e| anyhow!("sensor: {e}"))?;
    let mut y = vec![V3::zeros(); nodes];
    let mut ticks = histogram()?;
    let warm = 200;
    for k in 0..steps + warm {
        sensor.measure(sc.plant.state(), &mut y);
        let began = Instant::now();
        ekf.update(&y).map_err(cov_err)?;
        ekf.predict(&sc.u);
        if k >= warm {
            ticks.saturating_record(nanos(began.elapsed()));
        }
        sc.advance();
    }
    let mut cycles = histogram()?;
    if let Some(h) = ekf.riccati_steps() {
        for v in h.iter_recorded() {
            cycles.saturating_record_n(v.value_iterated_to() / every as u64, v.count_at_value());
        }
    }
    let m = nodes - 1;
    let (flops, name) = match kind {
        CovarianceKind::Dense => (
            (predict_flops(m, sc.fewest * every as u32) + update_flops(m)) / every as f64,
            format!("multirate-k{every}"),
        ),
        CovarianceKind::Subspace { control_nodes } => (
            Subspace::refresh_flops(m, control_nodes, every) / every as f64,
            format!("sparse-c{control_nodes}-k{every}"),
        ),
    };
    let mut filter = settings;
    filter.process_noise = accuracy::PROCESS_NOISE;
    filter.initial_std = accuracy::exact_settings(sc.r()).initial_std;
    filter.covariance_core = None;
    let mut thread = variant(
        &format!("{name}-covariance-thread"),
        nodes,
        2,
        cycles,
        flops,
        None,
    );
    thread.filter = Some(filter);
    Ok((
        thread,
        variant(
            &format!("{name}-pipelined-tick"),
            nodes,
            2,
            ticks,
            flops,
            None,
        ),
    ))
}

/// Single-core dense matmul rate (faer, Par::Seq), best of several 512³ products.
pub fn peak_gflops() -> f64 {
    let n = 512;
    let a = Mat::<f64>::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 13) as f64 * 0.1);
    let b = a.clone();
    let mut c = Mat::<f64>::zeros(n, n);
    let mut best = f64::INFINITY;
    for _ in 0..12 {
        let t = Instant::now();
        matmul(
            c.as_mut(),
            Accum::Replace,
            a.as_ref(),
            b.as_ref(),
            1.0,
            Par::Seq,
        );
        best = best.min(t.elapsed().as_secs_f64());
    }
    std::hint::black_box(&c);
    2.0 * (n as f64).powi(3) / best / 1e9
}

/// Each variant's `rmse_ratio`: its filter against the exact every-tick filter with the same
/// Q > 0 on the accuracy scenario, per node count (the same filter measured once).
fn accuracy_ratios(variants: &mut [Variant], seconds: f64) -> Result<()> {
    let span = Span::seconds(seconds, Config::default().sim.dt);
    let seed = 15;
    let mut done: Vec<(usize, String, Rmse)> = vec![];
    let mut nodes: Vec<usize> = variants.iter().map(|v| v.nodes).collect();
    nodes.dedup();
    for n in nodes {
        let r = Config::default().sensor.noise_cov;
        let exact = accuracy::run(n, accuracy::exact_settings(r), span, seed)
            .with_context(|| format!("accuracy: the exact filter at {n} nodes"))?;
        for v in variants.iter_mut().filter(|v| v.nodes == n) {
            let Some(f) = v.filter else { continue };
            let key = format!("{f:?}");
            let got = match done.iter().find(|(m, k, _)| *m == n && *k == key) {
                Some((_, _, e)) => *e,
                None => {
                    let e = accuracy::run(n, f, span, seed)
                        .with_context(|| format!("accuracy: {} at {n} nodes", v.name))?;
                    done.push((n, key, e));
                    e
                }
            };
            v.rmse_ratio = Some(got.ratio(&exact));
        }
    }
    Ok(())
}

pub fn run(args: &RiccatiBenchArgs) -> Result<RiccatiReport> {
    if args.nodes.iter().any(|&n| !(3..=161).contains(&n)) {
        bail!(
            "--nodes takes node counts from 3 to 161, got {:?}",
            args.nodes
        );
    }
    if args.steps == 0 {
        bail!("--steps must be at least 1");
    }
    if args.every.iter().any(|&k| k < 1) {
        bail!("--every takes refresh intervals ≥ 1 ticks");
    }
    // counted before pinning: a pinned thread sees one CPU
    let cpus = pinning::cpus();
    crate::pin_to_core(args.core)?;
    let peak = peak_gflops();
    let mut variants = vec![];
    for &nodes in &args.nodes {
        // the cost grows with nodes³: keep each variant to seconds
        let scale = ((nodes as f64 / 21.0).powi(3)).max(1.0);
        let steps = ((args.steps as f64 / scale).round() as usize).max(10);
        variants.push(structured("exact-structured", nodes, steps, 1, false).context("exact")?);
        variants.push(
            structured("structured-fewest-substeps", nodes, steps, 1, true)
                .context("fewest sub-steps")?,
        );
        for &k in &args.every {
            let name = format!("multirate-k{k}");
            variants.push(structured(&name, nodes, steps, k, false).context("multi-rate")?);
            let name = format!("multirate-k{k}-fewest-substeps");
            variants.push(structured(&name, nodes, steps, k, true).context("multi-rate")?);
        }
        let controls: Vec<usize> = {
            let mut c: Vec<usize> = args.sparse_nodes.iter().map(|&c| c.min(nodes)).collect();
            c.dedup();
            c
        };
        for &c in &controls {
            for &k in &args.sparse_every {
                variants.push(sparse(nodes, steps, k, c).context("sparse")?);
            }
        }
        if cpus >= 2 {
            let other = usize::from(args.core == 0);
            for &k in &args.every {
                let (thread, tick) = pipelined(nodes, steps, k, other, CovarianceKind::Dense)
                    .context("pipelined multi-rate")?;
                variants.push(thread);
                variants.push(tick);
            }
            for &c in &controls {
                for &k in &args.sparse_every {
                    let kind = CovarianceKind::Subspace { control_nodes: c };
                    let (thread, tick) =
                        pipelined(nodes, steps, k, other, kind).context("pipelined sparse")?;
                    variants.push(thread);
                    variants.push(tick);
                }
            }
        }
        let naive_steps = (steps / 20).max(5);
        variants.push(naive(nodes, naive_steps).context("naive")?);
    }
    if args.accuracy_seconds > 0.0 {
        accuracy_ratios(&mut variants, args.accuracy_seconds)?;
    }
    for v in &mut variants {
        // MFLOP / (GFLOP/s) is ms
        v.floor_us = 1e3 * v.mflop / peak;
        v.over_floor = v.p50_us / v.floor_us;
    }
    Ok(RiccatiReport {
        peak_gflops: peak,
        variants,
    })
}

pub fn print(r: &RiccatiReport) {
    println!(
        "single-core dense matmul peak: {:.1} GFLOP/s",
        r.peak_gflops
    );
    println!(
        "{:<34} {:>5} {:>6} {:>5} {:>9} {:>9} {:>9} {:>9} {:>8} {:>9} {:>6} {:>8}",
        "variant",
        "nodes",
        "states",
        "cores",
        "p50 µs",
        "p99 µs",
        "p99.9 µs",
        "max µs",
        "MFLOP",
        "floor µs",
        "×floor",
        "p RMSE×"
    );
    for v in &r.variants {
        println!(
            "{:<34} {:>5} {:>6} {:>5} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>8.2} {:>9.1} {:>6.2} {:>8}",
            v.name,
            v.nodes,
            v.states,
            v.cores,
            v.p50_us,
            v.p99_us,
            v.p999_us,
            v.max_us,
            v.mflop,
            v.floor_us,
            v.over_floor,
            v.rmse_ratio
                .map_or("-".to_string(), |r| format!("{:.3}", r.p))
        );
    }
}

/// [`run`], then the JSON summary and the `.hgrm` files (and the plot) where asked.
pub fn run_and_write(args: &RiccatiBenchArgs) -> Result<RiccatiReport> {
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let report = run(args)?;
    if let Some(dir) = &args.out {
        for v in &report.variants {
            if let Some(h) = &v.histogram {
                let path = dir.join(format!("riccati-{}-{}.hgrm", v.name, v.nodes));
                let mut w = std::io::BufWriter::new(
                    std::fs::File::create(&path)
                        .with_context(|| format!("cannot write {}", path.display()))?,
                );
                hgrm::write_hgrm(h, &mut w)
                    .and_then(|()| std::io::Write::flush(&mut w))
                    .with_context(|| format!("cannot write {}", path.display()))?;
            }
        }
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(report)
}
