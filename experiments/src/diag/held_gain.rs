//! Diagnostic (not part of the suite): is a gain held over the next tick a stable filter for the
//! estimator's stiff modes? At tick AT of an envelope row's run (ROW, default 10; SEED; extra
//! `KEY=VALUE` overrides as arguments), before that tick's update, the filter's P⁻ gives
//! K = P⁻Hᵀ(HP⁻Hᵀ + R)⁻¹; F is one tick of the estimator's own integrator linearized at its
//! estimate (the tick's command; U0=1: none), H the positions of the free nodes. Prints the spectral radius of the error
//! map over two ticks with K held, (I − KH)F(I − KH)F, against the exact filter's
//! (I − K₁H)F(I − KH)F (K₁ of FP⁺Fᵀ + Q dt) and of one exact tick (I − KH)F — Kalman's error
//! dynamics, e⁺ = (I − KH)F e⁺ (Anderson & Moore, Optimal Filtering, §4.4).
use nalgebra::DMatrix;
use rodloop_estimator::covariance::Covariance;
use rodloop_estimator::ekf::jacobian_by_differences;
use rodloop_estimator::linearization::{linearize, Linearization};
use rodloop_estimator::role;
use rodloop_runtime::closed_loop::SingleLoop;
use crate::envelope::{config, SCENARIOS};
use rodloop_shared::cosserat::{AppliedLoads, RodState};
use rodloop_shared::dynamics::Simulator;

fn env_or(key: &str, default: f64) -> f64 {
    std::env::var(key)
        .ok()
        .and_then(|x| x.parse().ok())
        .unwrap_or(default)
}

fn radius(m: &DMatrix<f64>) -> f64 {
    m.clone()
        .complex_eigenvalues()
        .iter()
        .map(|c| c.norm())
        .fold(0.0, f64::max)
}

fn main() {
    let row = env_or("ROW", 10.0) as usize;
    let extra: Vec<String> = std::env::args().skip(1).collect();
    let cfg = match config(
        &SCENARIOS[row - 1],
        env_or("SEED", 1.0) as u64,
        10.0,
        &extra,
    ) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    if cfg.frame_every() > 1 || cfg.latency_ticks() > 0 || role::sensor(&cfg).markers.is_some() {
        eprintln!(
            "row {row}: this diagnostic's H is every free node's position every tick; accepted: \
             a row whose sensor is the default (sensor.markers, sensor.rate_hz and \
             sensor.latency_ms unset)"
        );
        std::process::exit(2);
    }
    let Ok(mut l) = SingleLoop::new(&cfg) else {
        eprintln!("the loop could not start");
        std::process::exit(2);
    };
    let ats: Vec<u64> = std::env::var("AT")
        .unwrap_or("5000".into())
        .split(',')
        .filter_map(|s| s.parse().ok())
        .collect();
    let q = (cfg.estimator.process_noise_v, cfg.estimator.process_noise_w);
    let r = cfg.sensor.noise_cov;
    let dt = cfg.sim.dt;
    for k in 0..=*ats.iter().max().unwrap_or(&0) {
        // P⁻_k before the tick's update; the tick's command (the loads over k → k + 1) after
        let prior = ats
            .contains(&k)
            .then(|| l.estimator.as_ref().map(|e| e.ekf().covariance().p.clone()))
            .flatten();
        if l.blocks(k).is_err() {
            println!("tick {k}: the run ended");
            return;
        }
        if ats.contains(&k) {
            let Some(est) = l.estimator.as_ref() else {
                return;
            };
            let Some(p) = prior.as_ref() else { return };
            let ekf = est.ekf();
            let model = ekf.model().clone();
            let n = model.grid.nodes;
            let m = n - 1;
            let dim = 12 * m;
            let pm = DMatrix::from_fn(dim, dim, |i, j| p[(i, j)]);
            let Ok(bound) = rodloop_shared::dynamics::step_bound(&model, dt, cfg.sim.max_substeps)
            else {
                return;
            };
            let mut lin = Linearization::new(n);
            let mut u = AppliedLoads::zeros(n);
            if std::env::var("U0").is_err() {
                l.c.loads(&mut u);
            }
            linearize(&model, ekf.estimate(), &u, &mut lin);
            let mut tmp = Covariance::new(m, [1.0; 4]);
            let mut f = faer::Mat::zeros(1, 1);
            tmp.transition(&lin, bound.h, bound.substeps, &mut f);
            let fcov = DMatrix::from_fn(dim, dim, |i, j| f[(i, j)]);
            // the integrator's own tick by central differences (FD=1), else the covariance's F
            let fm = match std::env::var("FD").is_ok() {
                false => fcov.clone(),
                true => {
                    let x = ekf.estimate().clone();
                    let Ok(mut sim) = Simulator::with_state(&cfg.model_config(), x.clone()) else {
                        return;
                    };
                    let mut tick_of = |s: &RodState| {
                        sim.load_state(s);
                        sim.set_applied(&u);
                        sim.step();
                        sim.state().clone()
                    };
                    let fd = jacobian_by_differences(&x, 1e-7, &mut tick_of);
                    println!(
                        "  |F_cov − F_fd| / max|F_fd| = {:.2e}; radius F_cov {:.6}, F_fd {:.6}",
                        (&fcov - &fd).amax() / fd.amax(),
                        radius(&fcov),
                        radius(&fd)
                    );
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
            println!(
                "tick {k}: F {:.6} | one exact tick (I-KH)F {:.6} | two ticks, gain held {:.6}, exact {:.6} (per tick {:.6}, {:.6}) | ω rows of K max {:.3e}",
                radius(&fm),
                radius(&one),
                radius(&held),
                radius(&exact2),
                radius(&held).sqrt(),
                radius(&exact2).sqrt(),
                (6 * m..dim).flat_map(|i| (0..3 * m).map(move |j| (i, j))).filter(|(i, _)| (i - 6 * m) % 6 >= 3).map(|(i, j)| kk[(i, j)].abs()).fold(0.0, f64::max)
            );
        }
        if k < cfg.ticks() && l.advance().is_err() {
            println!("tick {k}: the run ended");
            return;
        }
    }
}
