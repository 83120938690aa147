//! Diagnostic for the open problem of issue 3 (not part of the suite): the filter's covariance
//! in the closed loop, and the spectral radius of its tick map at a controlled state.
//! `cargo run --release -p rodloop-launcher --example closed_diag` (TRUTH=1: the controller sees
//! the true state; NOCTL=1: no control; S0=σ: the initial velocity standard deviations;
//! AMP, OFF: the swing; AT=k: the tick analysed; MODE=1: print the growing mode and axial forces).
use rodloop_controller::tracking::{Controller, Gains};
use rodloop_controller::trajectory::{ArcTrajectory, Profile, Shape};
use rodloop_estimator::ekf::{Ekf, FilterSettings};
use rodloop_shared::sensor::PositionSensor;
use rodloop_shared::dynamics::{AppliedLoads, Simulator};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::V3;
fn env_or(key: &str, default: f64) -> f64 {
    std::env::var(key)
        .ok()
        .and_then(|x| x.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let config = Config::default();
    let n = config.rod.nodes;
    let Ok(mut plant) = Simulator::new(&config) else {
        return;
    };
    let tr = ArcTrajectory {
        shape: Shape::Swing,
        profile: Profile::Tapered,
        length: 0.5,
        amplitude: env_or("AMP", 2.0),
        period: 2.0,
        offset: env_or("OFF", 1.0),
        phase: env_or("PHASE", 0.0),
    };
    let Ok(mut ctl) = Controller::new(&config, tr, Gains::uniform(n, 1.0, 2.0, 1.0, 2.0)) else {
        return;
    };
    let s0: f64 = std::env::var("S0")
        .ok()
        .and_then(|x| x.parse().ok())
        .unwrap_or(1e-6);
    let settings = FilterSettings {
        measurement_variance: 0.02,
        process_noise: (env_or("QV", 0.0), env_or("QW", 0.0)),
        initial_std: [env_or("P0", 1e-6), env_or("P0", 1e-6), s0, s0],
        shape_prior: None,
        gain_delay: 0,
        gain_every: 1,
        covariance_steps: rodloop_estimator::ekf::CovarianceSteps::Plant,
        covariance_core: None,
        covariance: rodloop_estimator::form::CovarianceKind::Dense,
        estimate_material: false,
        catch_up_ticks: 0,
    };
    let Ok(mut ekf) = Ekf::new(&config, plant.state().clone(), settings) else {
        return;
    };
    let Ok(mut sensor) = PositionSensor::new(config.sensor.noise_cov, config.sim.seed) else {
        return;
    };
    let mut u = AppliedLoads::zeros(n);
    let mut y = vec![V3::zeros(); n];
    let use_truth = std::env::var("TRUTH").is_ok();
    for k in 0..(env_or("TICKS", 3000.0) as usize) {
        sensor.measure(plant.state(), &mut y);
        if let Err(e) = ekf.update(&y) {
            println!("tick {k}: {e}");
            return;
        }
        if k % 100 == 0 {
            let te = ctl.errors(plant.state(), plant.time());
            println!("tick {k}: tracking e_p {:.3e} e_R {:.3e}", te.p, te.r);
            let p = &ekf.covariance().p;
            let m = n - 1;
            let blk = |b: usize| {
                (0..m)
                    .flat_map(|a| {
                        (0..3)
                            .map(move |c| 6 * a + 3 * (b % 2) + c + if b >= 2 { 6 * m } else { 0 })
                    })
                    .map(|i| p[(i, i)])
                    .fold(f64::MIN, f64::max)
            };
            let minneg = (0..12 * m).map(|i| p[(i, i)]).fold(f64::MAX, f64::min);
            let x = ekf.estimate();
            let ep = (1..n)
                .map(|i| (x.position(i) - plant.state().position(i)).norm())
                .fold(0.0, f64::max);
            let ew = (1..n)
                .map(|i| (x.angular_velocity(i) - plant.state().angular_velocity(i)).norm())
                .fold(0.0, f64::max);
            println!("tick {k}: max var p {:.2e} η {:.2e} v {:.2e} ω {:.2e}, min diag {:.2e}; ε_p {ep:.2e} ε_ω {ew:.2e}", blk(0), blk(1), blk(2), blk(3), minneg);
        }
        if k as f64 == env_or("AT", 300.0) {
            use rodloop_estimator::covariance::Covariance;
            use rodloop_estimator::linearization::{linearize, Linearization};
            let x = ekf.estimate().clone();
            for (label, uu) in [("with u", u.clone()), ("u = 0", AppliedLoads::zeros(n))] {
                let mut lin = Linearization::new(n);
                linearize(ekf.model(), &x, &uu, &mut lin);
                let mut cov = Covariance::new(n - 1, [1.0; 4]);
                let mut f = faer::Mat::zeros(1, 1);
                cov.transition(&lin, plant.bound().h, plant.bound().substeps, &mut f);
                let fm = nalgebra::DMatrix::from_fn(f.nrows(), f.ncols(), |i, j| f[(i, j)]);
                let eig = fm.complex_eigenvalues();
                let rho = eig.iter().map(|c| c.norm()).fold(0.0, f64::max);
                println!(
                    "{label}: spectral radius of F per tick {rho:.6} (growth rate {:.1}/s)",
                    rho.ln() / config.sim.dt
                );
                let m = n - 1;
                let Ok(mut model_sim) = Simulator::new(&config) else {
                    return;
                };
                let mut tick_of = |s: &rodloop_shared::cosserat::RodState| {
                    model_sim.load_state(s);
                    model_sim.set_applied(&uu);
                    model_sim.step();
                    model_sim.state().clone()
                };
                let fd = rodloop_estimator::ekf::jacobian_by_differences(&x, 1e-7, &mut tick_of);
                let rho_fd = fd
                    .clone()
                    .complex_eigenvalues()
                    .iter()
                    .map(|c| c.norm())
                    .fold(0.0, f64::max);
                let diff = (&fd - &fm).amax() / fd.amax();
                println!("{label}: plant tick by differences: spectral radius {rho_fd:.6}; |F - FD|/max {diff:.2e}");
                if std::env::var("MODE").is_ok() {
                    // axial internal force of each edge, n · tangent (negative: compression)
                    let mut loads = rodloop_shared::cosserat::Loads::new(n);
                    rodloop_shared::cosserat::internal_loads(ekf.model(), &x, &mut loads);
                    let axial: Vec<f64> = (0..m)
                        .map(|j| {
                            let t = (x.position(j + 1) - x.position(j)).normalize();
                            let e = &loads.edges;
                            V3::new(e.n[0][j], e.n[1][j], e.n[2][j]).dot(&t)
                        })
                        .collect();
                    println!(
                        "  axial force per edge [N]: {:?}",
                        axial
                            .iter()
                            .map(|a| (a * 10.0).round() / 10.0)
                            .collect::<Vec<_>>()
                    );
                    for i in 1..n {
                        let truth = plant.state();
                        let d = tr.at(ekf.model().grid.s(i), plant.time());
                        let e = rodloop_controller::tracking::node_errors(
                            &truth.position(i),
                            &truth.rotation(i),
                            &truth.velocity(i),
                            &truth.angular_velocity(i),
                            &d,
                        );
                        let chord = (truth.position(i) - truth.position(i - 1)).normalize();
                        let shear = truth
                            .rotation(i)
                            .column(2)
                            .into_owned()
                            .cross(&chord)
                            .norm();
                        let stretch = (truth.position(i) - truth.position(i - 1)).norm()
                            / ekf.model().grid.ds
                            - 1.0;
                        println!("  node {i:2}: |e_p| {:.2e} |e_R| {:.2e} shear {shear:.2e} stretch {stretch:.2e}", e.e_p.norm(), e.e_r.norm());
                    }
                    // the dominant mode by power iteration on F (real part of the growth)
                    let mut v = nalgebra::DVector::<f64>::from_fn(12 * m, |i, _| {
                        ((i * 7919) % 13) as f64 - 6.0
                    });
                    for _ in 0..3000 {
                        v = &fm * &v;
                        let nv = v.norm();
                        v /= nv;
                    }
                    for a in 0..m {
                        let g = |o: usize| (0..3).map(|k| v[o + k] * v[o + k]).sum::<f64>().sqrt();
                        println!(
                            "  node {:2}: |δp| {:.2e} |δη| {:.2e} |δv| {:.2e} |δω| {:.2e}",
                            a + 1,
                            g(6 * a),
                            g(6 * a + 3),
                            g(6 * m + 6 * a),
                            g(6 * m + 6 * a + 3)
                        );
                    }
                }
            }
        }
        let state = if use_truth {
            plant.state().clone()
        } else {
            ekf.estimate().clone()
        };
        if std::env::var("NOCTL").is_err() {
            ctl.step(&state, plant.time(), &mut u);
        }
        let before = plant.state().clone();
        plant.set_applied(&u);
        plant.step();
        if std::env::var("LINTRUTH").is_ok() {
            ekf.predict_about(&u, &before);
        } else {
            ekf.predict(&u);
        }
    }
}
