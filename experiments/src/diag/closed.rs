//! `rodloop diag closed`: the filter's covariance in the closed loop, and the spectral radius of
//! its tick map at a controlled state.
//!
//! The default arm tracks a tapered swing (period 2 s, `--amplitude`, `--offset`, `--phase`) under
//! uniform gains, the controller fed the EKF's estimate from noisy positions of every node, all
//! in this process with no run around it. Every 100 ticks it prints the tracking error, the
//! largest variance of each of p, η, v and ω in P with P's smallest diagonal entry, and the
//! estimate's largest position and angular-velocity errors. At tick `--at` it forms F, the
//! covariance's transition over one tick linearized at the estimate — with the tick's command
//! and with none — and prints its spectral radius and growth rate, against the plant's own tick
//! differentiated numerically. A radius above 1 is a mode in which the open-loop rod the filter
//! propagates is unstable about the states the controller drives the arm through: positions
//! alone cannot pin it, so the covariance grows there (docs/estimator.md, "Limits").
//! `--growing-mode` adds why: each edge's axial force, each node's tracking error, shear and
//! stretch, and the dominant mode of F per node.
//!
//! ```text
//! rodloop diag closed [--at 300] [--ticks 3000] [--truth] [--no-control] [--growing-mode]
//! ```
use super::{on_stdout, radius, Stop};
use rodloop_controller::tracking::{node_errors, Controller, Gains};
use rodloop_controller::trajectory::{ArcTrajectory, Profile, Shape};
use rodloop_estimator::covariance::Covariance;
use rodloop_estimator::ekf::{jacobian_by_differences, Ekf, FilterSettings};
use rodloop_estimator::linearization::{linearize, Linearization};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{internal_loads, Loads, RodState, V3};
use rodloop_shared::dynamics::{AppliedLoads, Simulator};
use rodloop_shared::sensor::PositionSensor;
use std::io::Write;

/// The measurement variance the filter assumes, m² per axis.
const MEASUREMENT_VARIANCE: f64 = 0.02;
/// Ticks between two lines of covariance and errors.
const PRINT_EVERY: u64 = 100;

#[derive(clap::Args, Debug, Clone)]
pub struct ClosedArgs {
    /// Ticks to run (at sim.dt = 0.2 ms).
    #[arg(long, default_value_t = 3000)]
    pub ticks: u64,
    /// The tick whose tick map is analysed; accepted: 0 to --ticks − 1.
    #[arg(long, default_value_t = 300)]
    pub at: u64,
    /// The swing's curvature amplitude, 1/m.
    #[arg(long, default_value_t = 2.0)]
    pub amplitude: f64,
    /// The swing's constant curvature offset, 1/m.
    #[arg(long, default_value_t = 1.0)]
    pub offset: f64,
    /// The swing's phase at t = 0, rad.
    #[arg(long, default_value_t = 0.0)]
    pub phase: f64,
    /// The filter's initial standard deviation of the positions (m) and rotations (rad).
    #[arg(long, value_name = "σ", default_value_t = 1e-6)]
    pub initial_std_pose: f64,
    /// The filter's initial standard deviation of the velocities (m/s) and angular velocities
    /// (rad/s).
    #[arg(long, value_name = "σ", default_value_t = 1e-6)]
    pub initial_std_rates: f64,
    /// The filter's white acceleration noise density on v, m²/s³.
    #[arg(long, default_value_t = 0.0)]
    pub process_noise_v: f64,
    /// The filter's white acceleration noise density on ω, rad²/s³.
    #[arg(long, default_value_t = 0.0)]
    pub process_noise_w: f64,
    /// The controller is fed the true state instead of the estimate.
    #[arg(long)]
    pub truth: bool,
    /// No control: the arm gets no input.
    #[arg(long)]
    pub no_control: bool,
    /// The filter's covariance is propagated along the true state (its mean along its own).
    #[arg(long)]
    pub linearize_about_truth: bool,
    /// At --at also print each edge's axial force, each node's tracking error, shear and
    /// stretch, and the dominant mode of F per node.
    #[arg(long)]
    pub growing_mode: bool,
}

impl ClosedArgs {
    fn check(&self) -> Result<(), String> {
        if self.ticks == 0 {
            return Err("--ticks 0: accepted: a positive number of ticks".into());
        }
        if self.at >= self.ticks {
            return Err(format!(
                "--at {}: beyond the run; accepted: 0 to {} (--ticks − 1)",
                self.at,
                self.ticks - 1
            ));
        }
        for (flag, v) in [
            ("--amplitude", self.amplitude),
            ("--offset", self.offset),
            ("--phase", self.phase),
        ] {
            if !v.is_finite() {
                return Err(format!("{flag} {v}: accepted: a finite number"));
            }
        }
        for (flag, v) in [
            ("--initial-std-pose", self.initial_std_pose),
            ("--initial-std-rates", self.initial_std_rates),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{flag} {v}: accepted: a finite number > 0"));
            }
        }
        for (flag, v) in [
            ("--process-noise-v", self.process_noise_v),
            ("--process-noise-w", self.process_noise_w),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{flag} {v}: accepted: a finite number ≥ 0"));
            }
        }
        Ok(())
    }
}

/// Runs the diagnostic, printing as it goes.
pub fn run(args: &ClosedArgs) -> Result<(), String> {
    on_stdout(|out| run_to(args, out))
}

fn run_to(args: &ClosedArgs, out: &mut dyn Write) -> Result<(), Stop> {
    args.check()?;
    let config = Config::default();
    let n = config.rod.nodes;
    let mut plant = Simulator::new(&config).map_err(|e| e.to_string())?;
    let tr = ArcTrajectory {
        shape: Shape::Swing,
        profile: Profile::Tapered,
        length: 0.5,
        amplitude: args.amplitude,
        period: 2.0,
        offset: args.offset,
        phase: args.phase,
        switch: None,
    };
    let mut ctl = Controller::new(&config, tr, Gains::uniform(n, 1.0, 2.0, 1.0, 2.0))
        .map_err(|e| e.to_string())?;
    let (pose, rates) = (args.initial_std_pose, args.initial_std_rates);
    let settings = FilterSettings::exact(
        MEASUREMENT_VARIANCE,
        (args.process_noise_v, args.process_noise_w),
        [pose, pose, rates, rates],
    );
    let mut ekf = Ekf::new(&config, plant.state().clone(), settings).map_err(|e| e.to_string())?;
    let mut sensor =
        PositionSensor::new(config.sensor.noise_cov, config.sim.seed).map_err(|e| e.to_string())?;
    let mut u = AppliedLoads::zeros(n);
    let mut y = vec![V3::zeros(); n];
    for k in 0..args.ticks {
        sensor.measure(plant.state(), &mut y);
        if let Err(e) = ekf.update(&y) {
            writeln!(out, "tick {k}: {e}")?;
            return Ok(());
        }
        if k % PRINT_EVERY == 0 {
            print_errors(out, k, &mut ctl, &ekf, &plant)?;
        }
        if k == args.at {
            analyse(out, args, &config, &ekf, &plant, &tr, &u)?;
        }
        let state = match args.truth {
            true => plant.state().clone(),
            false => ekf.estimate().clone(),
        };
        if !args.no_control {
            ctl.step(&state, plant.time(), &mut u);
        }
        let before = plant.state().clone();
        plant.set_applied(&u);
        plant.step();
        match args.linearize_about_truth {
            true => ekf.predict_about(&u, &before),
            false => ekf.predict(&u),
        }
    }
    Ok(())
}

/// Tick k's tracking error, P's largest variance per block and smallest diagonal entry, and
/// the estimate's largest errors.
fn print_errors(
    out: &mut dyn Write,
    k: u64,
    ctl: &mut Controller,
    ekf: &Ekf,
    plant: &Simulator,
) -> std::io::Result<()> {
    let n = plant.model().grid.nodes;
    let te = ctl.errors(plant.state(), plant.time());
    writeln!(out, "tick {k}: tracking e_p {:.3e} e_R {:.3e}", te.p, te.r)?;
    let p = &ekf.covariance().p;
    let m = n - 1;
    // the largest variance of block b: p, η, v, ω
    let blk = |b: usize| {
        (0..m)
            .flat_map(|a| {
                (0..3).map(move |c| 6 * a + 3 * (b % 2) + c + if b >= 2 { 6 * m } else { 0 })
            })
            .map(|i| p[(i, i)])
            .fold(f64::MIN, f64::max)
    };
    let min_diag = (0..12 * m).map(|i| p[(i, i)]).fold(f64::MAX, f64::min);
    let x = ekf.estimate();
    let truth = plant.state();
    let ep = (1..n)
        .map(|i| (x.position(i) - truth.position(i)).norm())
        .fold(0.0, f64::max);
    let ew = (1..n)
        .map(|i| (x.angular_velocity(i) - truth.angular_velocity(i)).norm())
        .fold(0.0, f64::max);
    writeln!(
        out,
        "tick {k}: max var p {:.2e} η {:.2e} v {:.2e} ω {:.2e}, min diag {min_diag:.2e}; ε_p {ep:.2e} ε_ω {ew:.2e}",
        blk(0),
        blk(1),
        blk(2),
        blk(3)
    )
}

/// The spectral radius of one tick's F at the estimate, with the tick's command `u` and with
/// none, against the plant's tick by central differences; the growing mode if asked.
fn analyse(
    out: &mut dyn Write,
    args: &ClosedArgs,
    config: &Config,
    ekf: &Ekf,
    plant: &Simulator,
    tr: &ArcTrajectory,
    u: &AppliedLoads,
) -> Result<(), Stop> {
    let n = plant.model().grid.nodes;
    let m = n - 1;
    let x = ekf.estimate().clone();
    for (label, uu) in [("with u", u.clone()), ("u = 0", AppliedLoads::zeros(n))] {
        let mut lin = Linearization::new(n);
        linearize(ekf.model(), &x, &uu, &mut lin);
        let mut cov = Covariance::new(m, [1.0; 4]);
        let mut f = faer::Mat::zeros(1, 1);
        cov.transition(&lin, plant.bound().h, plant.bound().substeps, &mut f);
        let fm = nalgebra::DMatrix::from_fn(f.nrows(), f.ncols(), |i, j| f[(i, j)]);
        let rho = radius(&fm);
        writeln!(
            out,
            "{label}: spectral radius of F per tick {rho:.6} (growth rate {:.1}/s)",
            rho.ln() / config.sim.dt
        )?;
        let mut model_sim = Simulator::new(config).map_err(|e| e.to_string())?;
        let mut tick_of = |s: &RodState| {
            model_sim.load_state(s);
            model_sim.set_applied(&uu);
            model_sim.step();
            model_sim.state().clone()
        };
        let fd = jacobian_by_differences(&x, 1e-7, &mut tick_of);
        let rho_fd = radius(&fd);
        let diff = (&fd - &fm).amax() / fd.amax();
        writeln!(
            out,
            "{label}: plant tick by differences: spectral radius {rho_fd:.6}; |F - FD|/max {diff:.2e}"
        )?;
        if args.growing_mode {
            print_growing_mode(out, ekf, &x, plant, tr, &fm)?;
        }
    }
    Ok(())
}

/// Each edge's axial force in the estimate, each node's tracking error, shear and stretch in
/// the truth, and the dominant mode of F (by power iteration) per node.
fn print_growing_mode(
    out: &mut dyn Write,
    ekf: &Ekf,
    x: &RodState,
    plant: &Simulator,
    tr: &ArcTrajectory,
    fm: &nalgebra::DMatrix<f64>,
) -> std::io::Result<()> {
    let n = x.nodes();
    let m = n - 1;
    // axial internal force of each edge, n · tangent (negative: compression)
    let mut loads = Loads::new(n);
    internal_loads(ekf.model(), x, &mut loads);
    let axial: Vec<f64> = (0..m)
        .map(|j| {
            let t = (x.position(j + 1) - x.position(j)).normalize();
            let e = &loads.edges;
            V3::new(e.n[0][j], e.n[1][j], e.n[2][j]).dot(&t)
        })
        .map(|a| (a * 10.0).round() / 10.0)
        .collect();
    writeln!(out, "  axial force per edge [N]: {axial:?}")?;
    let truth = plant.state();
    for i in 1..n {
        let d = tr.at(ekf.model().grid.s(i), plant.time());
        let e = node_errors(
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
        let stretch =
            (truth.position(i) - truth.position(i - 1)).norm() / ekf.model().grid.ds - 1.0;
        writeln!(
            out,
            "  node {i:2}: |e_p| {:.2e} |e_R| {:.2e} shear {shear:.2e} stretch {stretch:.2e}",
            e.e_p.norm(),
            e.e_r.norm()
        )?;
    }
    // the dominant mode by power iteration on F (the real part of the growth)
    let mut v = nalgebra::DVector::<f64>::from_fn(12 * m, |i, _| ((i * 7919) % 13) as f64 - 6.0);
    for _ in 0..3000 {
        v = fm * &v;
        let nv = v.norm();
        if nv == 0.0 {
            break;
        }
        v /= nv;
    }
    for a in 0..m {
        let g = |o: usize| (0..3).map(|k| v[o + k] * v[o + k]).sum::<f64>().sqrt();
        writeln!(
            out,
            "  node {:2}: |δp| {:.2e} |δη| {:.2e} |δv| {:.2e} |δω| {:.2e}",
            a + 1,
            g(6 * a),
            g(6 * a + 3),
            g(6 * m + 6 * a),
            g(6 * m + 6 * a + 3)
        )?;
    }
    Ok(())
}
