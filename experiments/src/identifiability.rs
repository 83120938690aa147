//! `rodloop bench identifiability`: how well a scenario's sensor could ever know the arm's
//! material, whatever the estimator — the Cramér–Rao bound of its run.
//!
//! A row of the envelope runs as usual (single-process, the same configuration). Beside it,
//! four copies of the plant take the same command every tick, each with one material constant
//! of the arm moved by ±δ in its logarithm: θ = (ln E, ln ρ). Their markers at every frame that
//! arrives within the run give, by central differences, the sensitivity J_k = ∂y_k/∂θ of the
//! noise-free frame; the frames' noise is white with variance σ² per coordinate
//! (`sensor.noise_cov`), so the Fisher information of the run's frames is
//! 𝓘 = Σ_k J_kᵀ J_k / σ² (Kay, *Fundamentals of Statistical Signal Processing: Estimation
//! Theory*, §3.9, the Gaussian case with the parameters in the mean). A real arm's material is
//! known to perhaps ±10 % (docs/decisions/0006-material-estimation.md): a prior of that
//! standard deviation on each ln θ, 𝓘₀ = I / 0.1². The Bayesian bound for random parameters
//! (Van Trees, *Detection, Estimation, and Modulation Theory*, part I), with the data's
//! information taken at the truth, is C = (𝓘 + 𝓘₀)⁻¹.
//!
//! What that means for the arm: the state at the run's end moves with θ by G_i = ∂p_i(T)/∂θ at
//! each node i of the estimator's grid, so an estimate of it built from these frames is off by
//! at least √tr(G_i C G_iᵀ) (the bound carried through the map, Kay §3.8). Everything else is
//! given to the estimator for free — the arm's grid, its start, its shear modulus and the
//! command — so a real filter can only do worse. The controller makes the arm follow the
//! estimate, so the final tracking error of a run cannot be expected below that bound; it is
//! set beside the row's target (a fraction of the initial tracking error at the worst node).
//!
//! The commands are those of the run itself, fed to every copy: the bound is of the
//! experiment the run made (the closed loop's commands depend on the noise only through the
//! estimate, whose gain is what is being bounded).

use crate::envelope::{check, config, SCENARIOS};
use nalgebra::{Matrix2, Matrix3x2};
use rodloop_controller::tracking::Controller;
use rodloop_plant::driver::SimDriver;
use rodloop_recorder::estimation_errors;
use rodloop_runtime::closed_loop::SingleLoop;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{Grid, V3};
use rodloop_shared::driver::Driver;
use rodloop_shared::grids::Interpolation;
use std::ops::ControlFlow;
use std::path::PathBuf;

/// Parameters known to ±10 %: the prior's standard deviation of each ln θ.
pub const PRIOR_STD: f64 = 0.1;
/// The central differences' step in ln θ (0.1 %). Their error is O(δ²): the realistic row's
/// (13) 𝓘 moves by 2.5 % at 4× this step, so by ≈ 0.2 % at it (`tests/e2e/realistic.rs`
/// doubles it).
pub const STEP: f64 = 1e-3;

#[derive(clap::Args, Clone)]
pub struct IdentifiabilityArgs {
    /// The envelope's rows to bound, numbered as in its table, e.g. `--rows 10,13`.
    #[arg(long, value_delimiter = ',', default_value = "10,13")]
    pub rows: Vec<usize>,
    /// The seed of each run (sim.seed).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Simulated seconds of each run.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// The target the final tracking error is held to, as a fraction of the initial (5 %, the
    /// envelope's target for a model that is not the arm).
    #[arg(long, default_value_t = 0.05)]
    pub target: f64,
    /// Override one key in every row after its own, e.g. `--set sensor.noise_cov=1e-6`;
    /// repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Also write the table as JSON to FILE.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// The bound of one run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Bound {
    pub row: usize,
    pub scenario: String,
    pub seed: u64,
    pub duration_s: f64,
    /// Frames that arrived within the run, and the coordinates they carried.
    pub frames: u64,
    pub coordinates: u64,
    /// σ of one coordinate, m.
    pub sigma_m: f64,
    /// 𝓘 of θ = (ln E, ln ρ) from the frames alone (no prior).
    pub fisher: [[f64; 2]; 2],
    /// The bound's standard deviations of ln E and ln ρ (with the prior) and their correlation.
    pub std_ln_e: f64,
    pub std_ln_rho: f64,
    pub correlation: f64,
    /// The bound's standard deviation along the best- and the worst-determined direction of θ.
    pub std_best: f64,
    pub std_worst: f64,
    /// The bound on the final position at the worst node of the estimator's grid (rms over
    /// its three coordinates), m, and that node's arclength.
    pub final_position_std_m: f64,
    pub worst_node_s: f64,
    /// The run's own initial and final tracking error in p (sup over the nodes), m, and its
    /// final estimation error at the worst node, m.
    pub initial_tracking_p_m: f64,
    pub final_tracking_p_m: f64,
    pub final_estimation_p_m: f64,
    /// The target in m (`target` × the initial tracking error) and the bound over it.
    pub target_m: f64,
    pub bound_over_target: f64,
    /// The σ at which the frames alone (no prior) would bring the bound to the target, m.
    pub sigma_to_meet_m: f64,
}

/// Runs the row's scenario once with the four material copies beside it, θ moved by ±`step`.
///
/// Long because the five runs (the nominal and four material copies) step in lockstep in one
/// loop, and the sensitivities, the Fisher information and the carried bound follow from it.
pub fn bound(
    row: usize,
    seed: u64,
    duration: f64,
    target: f64,
    extra: &[String],
    step: f64,
) -> Result<Bound, String> {
    let scenario = SCENARIOS
        .get(row.wrapping_sub(1))
        .ok_or_else(|| format!("--rows: no row {row}; accepted: 1 to {}", SCENARIOS.len()))?;
    let config = config(scenario, seed, duration, extra)?;
    let mut l = SingleLoop::new(&config).map_err(|e| e.to_string())?;
    if l.controller.is_none() {
        return Err("control.enabled=false: the bound is of a controlled run's commands".into());
    }
    let mut tracker: Controller =
        rodloop_controller::role::controller(&config).map_err(|e| e.to_string())?;
    // the copies: ln E + δ, ln E − δ, ln ρ + δ, ln ρ − δ
    let copies: Vec<Config> = [(0, step), (0, -step), (1, step), (1, -step)]
        .iter()
        .map(|&(which, d)| {
            let mut c = config.clone();
            match which {
                0 => c.rod.youngs_modulus *= f64::exp(d),
                _ => c.rod.density *= f64::exp(d),
            }
            c
        })
        .collect();
    let mut plants = copies
        .iter()
        .map(SimDriver::new)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    let plant_grid = Grid::new(config.rod.length, config.rod.nodes);
    let markers = config.marker_arclengths();
    let at_markers = Interpolation::at(&plant_grid, &markers);
    let model = config.model_rod();
    let model_grid = Grid::new(model.length, model.nodes);
    let at_nodes = Interpolation::nodes_of(&plant_grid, &model_grid);
    let mut y = vec![vec![V3::zeros(); markers.len()]; 4];
    let (every, latency, ticks) = (config.frame_every(), config.latency_ticks(), config.ticks());
    let dt = config.sim.dt;
    let mut fisher = Matrix2::<f64>::zeros();
    let (mut frames, mut initial_p, mut final_p) = (0u64, 0.0, 0.0);
    let mut truth = rodloop_shared::cosserat::RodState::straight(
        &model_grid,
        &V3::zeros(),
        &nalgebra::Matrix3::identity(),
    );
    let mut failed: Option<String> = None;
    l.run(|l, t| {
        let k = t.k;
        // the tracking error is read at the run's two ends only
        if k == 0 || t.last {
            at_nodes.state(l.driver.simulator().state(), &mut truth);
            let p = tracker.errors(&truth, k as f64 * dt).p;
            match k {
                0 => initial_p = p,
                _ => final_p = p,
            }
        }
        // a frame captured at k that arrives within the run
        if k % every == 0 && k + latency <= ticks {
            for (p, yp) in plants.iter().zip(y.iter_mut()) {
                at_markers.positions(p.simulator().state(), yp);
            }
            for m in 0..markers.len() {
                // J (3×2): the columns ∂y/∂ln E, ∂y/∂ln ρ, central differences
                let j = Matrix3x2::from_columns(&[
                    (y[0][m] - y[1][m]) / (2.0 * step),
                    (y[2][m] - y[3][m]) / (2.0 * step),
                ]);
                fisher += j.transpose() * j;
            }
            frames += 1;
        }
        // the copies step with the arm, under Command_k (the loop's own step follows)
        if !t.last {
            for p in plants.iter_mut() {
                if let Err(e) = p.apply(Some(&l.c)) {
                    failed = Some(e.to_string());
                    return ControlFlow::Break(());
                }
            }
        }
        ControlFlow::Continue(())
    })
    .map_err(|b| b.error.to_string())?;
    if let Some(e) = failed {
        return Err(e);
    }
    let sigma2 = config.sensor.noise_cov;
    fisher /= sigma2;
    let prior = Matrix2::identity() / (PRIOR_STD * PRIOR_STD);
    let c = (fisher + prior)
        .try_inverse()
        .ok_or("the Fisher information is singular")?;
    let c_data = fisher.try_inverse();
    // the final state's sensitivity at the estimator's nodes, and the bound carried through it
    let mut finals = vec![vec![V3::zeros(); model.nodes]; 4];
    for (p, f) in plants.iter().zip(finals.iter_mut()) {
        at_nodes.positions(p.simulator().state(), f);
    }
    let (mut worst, mut worst_data, mut worst_s) = (0.0f64, 0.0f64, 0.0);
    for i in 1..model.nodes {
        let g = Matrix3x2::from_columns(&[
            (finals[0][i] - finals[1][i]) / (2.0 * step),
            (finals[2][i] - finals[3][i]) / (2.0 * step),
        ]);
        let v = (g * c * g.transpose()).trace().sqrt();
        if v > worst {
            (worst, worst_s) = (v, model_grid.s(i));
        }
        if let Some(cd) = c_data {
            worst_data = worst_data.max((g * cd * g.transpose()).trace().sqrt());
        }
    }
    let final_estimation = match &l.estimator {
        Some(est) => estimation_errors(est.ekf().estimate(), &truth).p,
        None => 0.0,
    };
    let eig = c.symmetric_eigen();
    let (lo, hi) = (eig.eigenvalues.min(), eig.eigenvalues.max());
    let target_m = target * initial_p;
    Ok(Bound {
        row,
        scenario: scenario.name.to_string(),
        seed,
        duration_s: duration,
        frames,
        coordinates: frames * 3 * markers.len() as u64,
        sigma_m: sigma2.sqrt(),
        fisher: [
            [fisher[(0, 0)], fisher[(0, 1)]],
            [fisher[(1, 0)], fisher[(1, 1)]],
        ],
        std_ln_e: c[(0, 0)].sqrt(),
        std_ln_rho: c[(1, 1)].sqrt(),
        correlation: c[(0, 1)] / (c[(0, 0)] * c[(1, 1)]).sqrt(),
        std_best: lo.max(0.0).sqrt(),
        std_worst: hi.max(0.0).sqrt(),
        final_position_std_m: worst,
        worst_node_s: worst_s,
        initial_tracking_p_m: initial_p,
        final_tracking_p_m: final_p,
        final_estimation_p_m: final_estimation,
        target_m,
        bound_over_target: worst / target_m,
        // without the prior the bound scales with σ
        sigma_to_meet_m: match worst_data > 0.0 {
            true => sigma2.sqrt() * target_m / worst_data,
            false => f64::INFINITY,
        },
    })
}

/// Every row asked for, checked before any runs; two at a time, one on each core.
pub fn run(args: &IdentifiabilityArgs) -> Result<Vec<Bound>, String> {
    if !(args.target.is_finite() && args.target > 0.0) {
        return Err(format!(
            "--target {}: accepted: a positive fraction of the initial tracking error",
            args.target
        ));
    }
    check(&args.rows, args.seed, args.duration, &args.sets)?;
    let mut bounds = Vec::with_capacity(args.rows.len());
    for pair in args.rows.chunks(2) {
        let results: Vec<Result<Bound, String>> = std::thread::scope(|s| {
            let handles: Vec<_> = pair
                .iter()
                .map(|&r| {
                    s.spawn(move || {
                        bound(r, args.seed, args.duration, args.target, &args.sets, STEP)
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|_| Err("a run panicked".into())))
                .collect()
        });
        for r in results {
            bounds.push(r?);
        }
    }
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&bounds).map_err(|e| e.to_string())?;
        std::fs::write(path, text).map_err(|e| format!("--json {}: {e}", path.display()))?;
    }
    Ok(bounds)
}

/// The table: one line a row.
pub fn markdown(bounds: &[Bound]) -> String {
    let mut s = String::from(
        "| # | scenario | frames × coordinates, σ | bound: σ(ln E), σ(ln ρ), corr | \
         final position bound at the worst node | target | bound / target | σ that would meet it \
         | the run: final tracking, final ε_p |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for b in bounds {
        s += &format!(
            "| {} | {} | {} × {}, {:.3} m | {:.2} %, {:.2} %, {:+.2} | {:.2} mm (s = {:.3} m) | \
             {:.2} mm | {:.2} | {:.1} mm | {:.2} mm, {:.2} mm |\n",
            b.row,
            b.scenario,
            b.frames,
            b.coordinates / b.frames.max(1),
            b.sigma_m,
            100.0 * b.std_ln_e,
            100.0 * b.std_ln_rho,
            b.correlation,
            1e3 * b.final_position_std_m,
            b.worst_node_s,
            1e3 * b.target_m,
            b.bound_over_target,
            1e3 * b.sigma_to_meet_m,
            1e3 * b.final_tracking_p_m,
            1e3 * b.final_estimation_p_m,
        );
    }
    s
}
