//! `rodloop diag held-gain`: whether a gain held over the next tick is a stable filter for the
//! estimator's stiff modes.
//!
//! A filter that makes a gain every few ticks corrects the ticks between with a gain made for
//! another. Kalman's error dynamics, e⁺ = (I − KH)F e⁺ (Anderson & Moore, *Optimal Filtering*,
//! §4.4), say whether that can grow by itself: this runs an envelope row (`--row`, `--seed`, its
//! own keys then `--set`) single-process and, at each tick of `--at`, before that tick's update,
//! takes the filter's P⁻ and its gain K = P⁻Hᵀ(HP⁻Hᵀ + R)⁻¹, F one tick of the estimator's own
//! integrator linearized at its estimate with the tick's command, and H the positions of the
//! free nodes. It prints the spectral radius of F, of one exact tick (I − KH)F, of two ticks
//! with K held, (I − KH)F(I − KH)F, and of the exact filter's two, (I − K₁H)F(I − KH)F with K₁
//! the gain of FP⁺Fᵀ + Q dt, and the largest entry of K's angular-velocity rows. Equal radii
//! say the held gain is as stable as the exact filter, and that a divergence comes from the
//! covariance that makes the gain, not from holding it (docs/decisions/0008).
//!
//! ```text
//! rodloop diag held-gain [--row 10] [--seed 1] [--at 5000,10000] [--set KEY=VALUE]…
//! ```
use super::{on_stdout, radius, Stop};
use crate::envelope::{config, SCENARIOS};
use nalgebra::DMatrix;
use rodloop_estimator::covariance::Covariance;
use rodloop_estimator::ekf::jacobian_by_differences;
use rodloop_estimator::linearization::{linearize, Linearization};
use rodloop_estimator::role;
use rodloop_runtime::closed_loop::SingleLoop;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::RodState;
use rodloop_shared::dynamics::{step_bound, AppliedLoads, Simulator};
use std::io::Write;

/// The length of every run, s (the envelope's).
const DURATION: f64 = 10.0;

#[derive(clap::Args, Debug, Clone)]
pub struct HeldGainArgs {
    /// The envelope's row to run, numbered as in its table (`rodloop bench envelope`).
    #[arg(long, default_value_t = 10)]
    pub row: usize,
    /// The run's seed (sim.seed).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The ticks analysed, e.g. `--at 5000,10000`; accepted: 0 to the run's ticks − 1 (the
    /// run lasts 10 s).
    #[arg(long, value_delimiter = ',', default_value = "5000")]
    pub at: Vec<u64>,
    /// F linearized with no applied loads instead of the tick's command.
    #[arg(long)]
    pub no_command: bool,
    /// F by central differences of the estimator's integrator instead of the covariance's
    /// transition (and how far the two are apart).
    #[arg(long)]
    pub by_differences: bool,
    /// Override one key after the row's own, e.g. `--set estimator.rod.density=1897.5`;
    /// repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

/// The row's configuration, checked for what this diagnostic can analyse.
fn checked(args: &HeldGainArgs) -> Result<Config, String> {
    let row = args.row;
    if row == 0 || row > SCENARIOS.len() {
        return Err(format!(
            "--row {row}: no row {row}; accepted: 1 to {} (the envelope's rows)",
            SCENARIOS.len()
        ));
    }
    let cfg = config(&SCENARIOS[row - 1], args.seed, DURATION, &args.sets)
        .map_err(|e| format!("row {row}: {e}"))?;
    if !cfg.estimator.enabled {
        return Err(format!(
            "row {row}: estimator.enabled = false: this diagnostic analyses the filter; \
             accepted: true"
        ));
    }
    if cfg.frame_every() > 1 || cfg.latency_ticks() > 0 || role::sensor(&cfg).markers.is_some() {
        return Err(format!(
            "row {row}: this diagnostic's H is every free node's position every tick; accepted: \
             a row whose sensor is the default (sensor.markers, sensor.rate_hz and \
             sensor.latency_ms unset)"
        ));
    }
    if args.at.is_empty() {
        return Err("--at: no tick; accepted: one or more ticks, e.g. --at 5000,10000".into());
    }
    let ticks = cfg.ticks();
    if ticks == 0 {
        return Err(format!(
            "row {row}: sim.dt = {}: the 10 s run has no tick; accepted: sim.dt ≤ 20 s",
            cfg.sim.dt
        ));
    }
    if let Some(bad) = args.at.iter().find(|&&k| k >= ticks) {
        return Err(format!(
            "--at {bad}: beyond the run; accepted: 0 to {} (the run's {ticks} ticks − 1)",
            ticks - 1
        ));
    }
    Ok(cfg)
}

/// Runs the diagnostic, printing a line per tick analysed.
pub fn run(args: &HeldGainArgs) -> Result<(), String> {
    on_stdout(|out| run_to(args, out))
}

fn run_to(args: &HeldGainArgs, out: &mut dyn Write) -> Result<(), Stop> {
    let cfg = checked(args)?;
    let mut l = SingleLoop::new(&cfg).map_err(|e| format!("row {}: {e}", args.row))?;
    let last = args.at.iter().copied().max().unwrap_or(0);
    // to the last tick analysed, each tick as the run's schedule has it, with the prior taken
    // before the tick's update
    let schedule = l.schedule;
    for t in schedule.ticks().take_while(|t| t.k <= last) {
        let k = t.k;
        let at = args.at.contains(&k);
        // P⁻_k before the tick's update; the tick's command (the loads over k → k + 1) after
        let prior = match (at, l.estimator.as_ref()) {
            (true, Some(est)) => Some(est.ekf().covariance().p.clone()),
            _ => None,
        };
        if let Err(e) = l.blocks(&t) {
            writeln!(out, "tick {k}: the run ended: {e}")?;
            return Ok(());
        }
        if let Some(p) = prior {
            analyse(out, args, &cfg, &l, k, &p)?;
        }
        if k < last && !t.last {
            if let Err(e) = l.advance(&t) {
                writeln!(out, "tick {k}: the run ended: {e}")?;
                return Ok(());
            }
        }
    }
    Ok(())
}

/// Tick k's line: the radii of F, one exact tick, two with the gain held and the exact
/// filter's two, from the prior `p`.
///
/// Long because the line's five quantities share one set of matrices built from `p`; split,
/// each part would rebuild them or take all of them as arguments.
fn analyse(
    out: &mut dyn Write,
    args: &HeldGainArgs,
    cfg: &Config,
    l: &SingleLoop,
    k: u64,
    p: &faer::Mat<f64>,
) -> Result<(), Stop> {
    let Some(est) = l.estimator.as_ref() else {
        return Err(Stop::Input(
            "the run has no estimator; accepted: estimator.enabled = true".into(),
        ));
    };
    let q = (cfg.estimator.process_noise_v, cfg.estimator.process_noise_w);
    let r = cfg.sensor.noise_cov;
    let dt = cfg.sim.dt;
    let ekf = est.ekf();
    let model = ekf.model();
    let n = model.grid.nodes;
    let m = n - 1;
    let dim = 12 * m;
    let pm = DMatrix::from_fn(dim, dim, |i, j| p[(i, j)]);
    let bound = step_bound(model, dt, cfg.sim.max_substeps).map_err(|e| e.to_string())?;
    let mut lin = Linearization::new(n);
    let mut u = AppliedLoads::zeros(n);
    if !args.no_command && l.schedule.tick(k).commands {
        l.c.loads(&mut u);
    }
    linearize(model, ekf.estimate(), &u, &mut lin);
    let mut tmp = Covariance::new(m, [1.0; 4]);
    let mut f = faer::Mat::zeros(1, 1);
    tmp.transition(&lin, bound.h, bound.substeps, &mut f);
    let fcov = DMatrix::from_fn(dim, dim, |i, j| f[(i, j)]);
    let fm = match args.by_differences {
        false => fcov,
        true => {
            let x = ekf.estimate().clone();
            let mut sim =
                Simulator::with_state(&cfg.model_config(), x.clone()).map_err(|e| e.to_string())?;
            let mut tick_of = |s: &RodState| {
                sim.load_state(s);
                sim.set_applied(&u);
                sim.step();
                sim.state().clone()
            };
            let fd = jacobian_by_differences(&x, 1e-7, &mut tick_of);
            writeln!(
                out,
                "  |F_cov − F_fd| / max|F_fd| = {:.2e}; radius F_cov {:.6}, F_fd {:.6}",
                (&fcov - &fd).amax() / fd.amax(),
                radius(&fcov),
                radius(&fd)
            )?;
            fd
        }
    };
    let mut h = DMatrix::<f64>::zeros(3 * m, dim);
    for a in 0..m {
        for c in 0..3 {
            h[(3 * a + c, 6 * a + c)] = 1.0;
        }
    }
    let gain = |p: &DMatrix<f64>| {
        let s = &h * p * h.transpose() + DMatrix::identity(3 * m, 3 * m) * r;
        let Some(si) = s.try_inverse() else {
            return DMatrix::zeros(dim, 3 * m);
        };
        p * h.transpose() * si
    };
    let id = DMatrix::<f64>::identity(dim, dim);
    let kk = gain(&pm);
    let a = &id - &kk * &h;
    let mut qd = DMatrix::<f64>::zeros(dim, dim);
    for b in 0..m {
        for c in 0..3 {
            qd[(6 * m + 6 * b + c, 6 * m + 6 * b + c)] = q.0 * dt;
            qd[(6 * m + 6 * b + 3 + c, 6 * m + 6 * b + 3 + c)] = q.1 * dt;
        }
    }
    let p_plus = &a * &pm * a.transpose() + &kk * kk.transpose() * r;
    let p1 = &fm * p_plus * fm.transpose() + qd;
    let k1 = gain(&p1);
    let a1 = &id - &k1 * &h;
    let held = &a * &fm * &a * &fm;
    let exact2 = &a1 * &fm * &a * &fm;
    let one = &a * &fm;
    // the largest entry of K's angular-velocity rows
    let k_w = (6 * m..dim)
        .filter(|i| (i - 6 * m) % 6 >= 3)
        .flat_map(|i| (0..3 * m).map(move |j| (i, j)))
        .map(|(i, j)| kk[(i, j)].abs())
        .fold(0.0, f64::max);
    let (r_held, r_exact) = (radius(&held), radius(&exact2));
    writeln!(
        out,
        "tick {k}: F {:.6} | one exact tick (I-KH)F {:.6} | two ticks, gain held {r_held:.6}, exact {r_exact:.6} (per tick {:.6}, {:.6}) | ω rows of K max {k_w:.3e}",
        radius(&fm),
        radius(&one),
        r_held.sqrt(),
        r_exact.sqrt(),
    )?;
    Ok(())
}
