//! The tracking laws on the simulated rod with true-state feedback, against theory.
//!
//! The paper's law (`control.law = "paper"`, section III): after the feedforward transform every
//! node's position error solves ë + k_v ė + k_p e = 0 (compared with its analytic solution), and
//! the rotation error follows Theorem 1's error system ė_R = C(R*ᵀR) e_ω,
//! ė_ω = −k_R e_R − k_ω e_ω with C = ½(tr(RᵀR*) I − RᵀR*) (checked along the measured motion),
//! decaying exponentially.
//!
//! The reference law (the default; eq. (11)'s internal loads at the desired arm): the error of a
//! node is not decoupled — the difference of the actual and desired internal loads, the
//! rod's elasticity about the desired shape, joins the PD terms. Linearized about the desired
//! arm, M(ë + k_v ė + k_p e) + K e = d with M the nodal masses and inertias, K the stiffness
//! there (≥ 0 near a stress-free shape) and d a disturbance: with d = 0 the energy
//! ½ėᵀMė + ½eᵀ(k_p M + K)e falls at the rate k_v ėᵀMė, so the error is bounded and decays; with
//! k_p = k_R and k_v = k_ω (the damping proportional to the mass) every mode of M⁻¹K is
//! ë + k_v ė + (k_p + λ)e = 0 with λ ≥ 0, so with the paper's gains (k_v² = 4k_p) it decays at
//! least as fast as the PD alone, (1 + k_v t/2)e^{−k_v t/2} from rest, and — λ ≫ k_p, the rod's
//! lowest bending mode alone is ≈ 17 rad/s — at the rate k_v/2;
//! and a constant d gives the static error (k_p M + K)⁻¹d, in the mass-weighted norm no larger
//! than the PD-only offset d/(ρσ k_p) (the tests below).

use nalgebra::Vector3;
use rodloop_controller::tracking::{node_errors, Controller, Gains, NodeErrors};
use rodloop_controller::trajectory::{ArcTrajectory, Profile, Shape};
use rodloop_shared::config::{Config, ControlLaw};
use rodloop_shared::cosserat::{Grid, RodState};
use rodloop_shared::dynamics::{AppliedLoads, Simulator};

/// e(t) for ë + k_v ė + k_p e = 0, e(0) = e0, ė(0) = de0 (under-, critically and over-damped).
fn second_order(kp: f64, kv: f64, e0: f64, de0: f64, t: f64) -> f64 {
    let disc = kv * kv - 4.0 * kp;
    let a = -0.5 * kv;
    if disc.abs() < 1e-12 {
        (e0 + (de0 - a * e0) * t) * (a * t).exp()
    } else if disc < 0.0 {
        let w = 0.5 * (-disc).sqrt();
        (a * t).exp() * (e0 * (w * t).cos() + (de0 - a * e0) / w * (w * t).sin())
    } else {
        let (r1, r2) = (a + 0.5 * disc.sqrt(), a - 0.5 * disc.sqrt());
        let c1 = (de0 - r2 * e0) / (r1 - r2);
        c1 * (r1 * t).exp() + (e0 - c1) * (r2 * t).exp()
    }
}

struct Recorded {
    t: Vec<f64>,
    /// errors[tick][node]
    errors: Vec<Vec<NodeErrors>>,
    /// C(R*ᵀR) per tick and node
    c: Vec<Vec<nalgebra::Matrix3<f64>>>,
}

/// `law` tracking `trajectory` for `seconds` from the straight arm at rest.
fn closed_loop(
    law: ControlLaw,
    gains: &Gains,
    trajectory: ArcTrajectory,
    seconds: f64,
) -> Recorded {
    run_loop(law, gains, trajectory, seconds, false, &Vector3::zeros())
}

/// The configuration of these tests with `control.law = law`.
fn config(law: ControlLaw) -> Config {
    let mut config = Config::default();
    config.control.law = law;
    config
}

/// The desired arm of `trajectory` at time `t` as a rod state.
fn desired_state(trajectory: &ArcTrajectory, grid: &Grid, t: f64) -> RodState {
    let mut st = RodState::straight(grid, &Vector3::zeros(), &nalgebra::Matrix3::identity());
    for i in 0..grid.nodes {
        let d = trajectory.at(grid.s(i), t);
        st.set_position(i, &d.p);
        st.set_rotation(i, &d.r);
        st.set_velocity(i, &d.v);
        st.set_angular_velocity(i, &d.w);
    }
    st
}

/// The closed loop on the true state: from the straight arm at rest, or (`exact`) from the
/// desired arm at t = 0; `disturbance` a constant force density (N/m, global) on every free node
/// on top of the command.
fn run_loop(
    law: ControlLaw,
    gains: &Gains,
    trajectory: ArcTrajectory,
    seconds: f64,
    exact: bool,
    disturbance: &Vector3<f64>,
) -> Recorded {
    let config = config(law);
    let mut sim = Simulator::new(&config).expect("valid config");
    let model = sim.model().clone();
    if exact {
        sim.set_state(desired_state(&trajectory, &model.grid, 0.0));
    }
    let mut ctl = Controller::new(&config, trajectory, gains.clone()).expect("valid config");
    let mut u = AppliedLoads::zeros(model.grid.nodes);
    let ticks = (seconds / config.sim.dt).round() as usize;
    let mut rec = Recorded {
        t: Vec::new(),
        errors: Vec::new(),
        c: Vec::new(),
    };
    for _ in 0..=ticks {
        let (x, t) = (sim.state().clone(), sim.time());
        let mut row = Vec::new();
        let mut crow = Vec::new();
        for i in 0..model.grid.nodes {
            let d = trajectory.at(model.grid.s(i), t);
            let r = x.rotation(i);
            row.push(node_errors(
                &x.position(i),
                &r,
                &x.velocity(i),
                &x.angular_velocity(i),
                &d,
            ));
            let a = r.tr_mul(&d.r);
            crow.push((nalgebra::Matrix3::identity() * a.trace() - a) * 0.5);
        }
        rec.t.push(t);
        rec.errors.push(row);
        rec.c.push(crow);
        ctl.step(&x, t, &mut u);
        for i in 1..model.grid.nodes {
            u.set(i, &(u.force(i) + disturbance), &u.moment(i));
        }
        sim.set_applied(&u);
        sim.step();
    }
    rec
}

fn swing() -> ArcTrajectory {
    // Starts as an arc of curvature 1.5 1/m (tip turned 0.75 rad) while the arm is straight.
    ArcTrajectory {
        shape: Shape::Swing,
        profile: Profile::Tapered,
        length: 0.5,
        amplitude: 2.0,
        period: 2.0,
        offset: 1.5,
        phase: 0.0,
        switch: None,
    }
}

fn check_position_errors(gains: &Gains, rec: &Recorded, label: &str) {
    let nodes = rec.errors[0].len();
    let e0_max = (1..nodes)
        .map(|i| rec.errors[0][i].e_p.norm())
        .fold(0.0, f64::max);
    assert!(
        e0_max > 0.05,
        "{label}: the test needs a real initial error, got {e0_max}"
    );
    let mut worst = 0.0f64;
    let mut worst_sup = 0.0f64;
    let mut worst_interior = 0.0f64;
    for (k, &t) in rec.t.iter().enumerate() {
        let mut sup_measured = 0.0f64;
        let mut sup_theory = 0.0f64;
        for i in 1..nodes {
            let (e0, de0) = (rec.errors[0][i].e_p, rec.errors[0][i].e_v);
            let theory =
                Vector3::from_fn(|c, _| second_order(gains.k_p[i], gains.k_v[i], e0[c], de0[c], t));
            let dev = (rec.errors[k][i].e_p - theory).norm();
            if i < nodes - 1 {
                worst_interior = worst_interior.max(dev);
            }
            worst = worst.max(dev);
            sup_measured = sup_measured.max(rec.errors[k][i].e_p.norm());
            sup_theory = sup_theory.max(theory.norm());
        }
        worst_sup = worst_sup.max((sup_measured - sup_theory).abs());
    }
    eprintln!("{label}: position error vs analytic ODE, worst node {worst:.3e} (without the tip {worst_interior:.3e}), worst sup-norm {worst_sup:.3e}, of initial {e0_max:.3}");
    assert!(worst < 5e-3 * e0_max, "{label}: {worst}");
}

fn check_rotation_errors(gains: &Gains, rec: &Recorded, label: &str) {
    let nodes = rec.errors[0].len();
    let dt = rec.t[1] - rec.t[0];
    let (mut worst_r, mut worst_w, mut scale) = (0.0f64, 0.0f64, 0.0f64);
    for k in 1..rec.t.len() - 1 {
        for i in 1..nodes {
            let (prev, now, next) = (
                &rec.errors[k - 1][i],
                &rec.errors[k][i],
                &rec.errors[k + 1][i],
            );
            let de_r = (next.e_r - prev.e_r) / (2.0 * dt);
            let de_w = (next.e_w - prev.e_w) / (2.0 * dt);
            let rhs_r = rec.c[k][i] * now.e_w;
            let rhs_w = -now.e_r * gains.k_r[i] - now.e_w * gains.k_w[i];
            worst_r = worst_r.max((de_r - rhs_r).norm());
            worst_w = worst_w.max((de_w - rhs_w).norm());
            scale = scale.max(rhs_w.norm()).max(rhs_r.norm());
        }
    }
    eprintln!("{label}: Theorem 1 error system residuals ė_R {worst_r:.3e}, ė_ω {worst_w:.3e} (scale {scale:.3})");
    assert!(scale > 0.1, "{label}: the test needs a real rotation error");
    // ė_R follows closely; ė_ω misses by up to 2 % of the scale, at the free tip where the
    // commanded motion is fastest: the in-tick quadratic part of the loads, which the
    // first-order hold does not follow.
    assert!(
        worst_r < 1e-3 * scale && worst_w < 2e-2 * scale,
        "{label}: {worst_r} {worst_w} of {scale}"
    );
    // and it decays exponentially: near R* the error system is ë + k_ω ė + k_R e ≈ 0, whose
    // slowest rate is r = (k_ω − √(k_ω² − 4k_R))/2 (or k_ω/2 when under-damped), with the
    // polynomial factor (1 + rT) of the critically damped case. From 0.25 rad, ‖C(R*ᵀR)‖ < 1
    // slows the first seconds to several times the linear prediction at the default gains,
    // so allow 10×, and at least a halving.
    let rate = (1..nodes)
        .map(|i| {
            let (kr, kw) = (gains.k_r[i], gains.k_w[i]);
            let disc = kw * kw - 4.0 * kr;
            if disc > 0.0 {
                0.5 * (kw - disc.sqrt())
            } else {
                0.5 * kw
            }
        })
        .fold(f64::INFINITY, f64::min);
    let horizon = rec.t[rec.t.len() - 1];
    let bound = (10.0 * (1.0 + rate * horizon) * (-rate * horizon).exp()).min(0.5);
    let sup = |k: usize| {
        (1..nodes)
            .map(|i| rec.errors[k][i].e_r.norm())
            .fold(0.0, f64::max)
    };
    let end = rec.t.len() - 1;
    assert!(
        sup(end) < bound * sup(0),
        "{label}: e_R {} -> {}",
        sup(0),
        sup(end)
    );
}

// Why the command is a first-order hold: held constant over the 2e-4 s tick, the cancellation
// of eq. (11) is right only on average, and the stiff local modes of the discrete rod (a
// section against its neighbours, ω ≈ 7–9e3 rad/s, ω·dt ≈ 1.5–2) respond within the tick to
// the pointwise residual: the errors then leave these ODEs, the tip rotation stalls and the
// loop diverges on finer grids. With the rate over the tick in the command the position errors
// follow the ODE.
#[test]
fn default_gains_follow_the_error_dynamics_of_theorem_1() {
    let gains = Gains::uniform(21, 1.0, 2.0, 1.0, 2.0); // the paper's k_p = k_R = 1, k_v = k_ω = 2
    let rec = closed_loop(ControlLaw::Paper, &gains, swing(), 8.0);
    check_position_errors(&gains, &rec, "default gains");
    check_rotation_errors(&gains, &rec, "default gains");
}

#[test]
fn underdamped_and_overdamped_gains_varying_along_the_arm() {
    // k_p from 4 to 9 along s with k_v = 1.5 (under-damped); k_R = 2, k_ω from 3 to 6 (over-damped)
    let n = 21;
    let ramp = |a: f64, b: f64| {
        (0..n)
            .map(|i| a + (b - a) * i as f64 / (n - 1) as f64)
            .collect::<Vec<_>>()
    };
    let gains = Gains {
        k_p: ramp(4.0, 9.0),
        k_v: vec![1.5; n],
        k_r: vec![2.0; n],
        k_w: ramp(3.0, 6.0),
    };
    let rec = closed_loop(ControlLaw::Paper, &gains, swing(), 6.0);
    check_position_errors(&gains, &rec, "varying gains");
    check_rotation_errors(&gains, &rec, "varying gains");
}

#[test]
fn a_setpoint_is_reached_and_held_by_either_law() {
    let gains = Gains::uniform(21, 1.0, 2.0, 1.0, 2.0);
    let target = ArcTrajectory {
        shape: Shape::Setpoint,
        profile: Profile::Tapered,
        length: 0.5,
        amplitude: 0.0,
        period: 1.0,
        offset: -2.0,
        phase: 0.0,
        switch: None,
    };
    for law in [ControlLaw::Paper, ControlLaw::Reference] {
        let rec = closed_loop(law, &gains, target, 10.0);
        let last = rec.errors.last().expect("recorded");
        let worst = last
            .iter()
            .map(|e| e.e_p.norm().max(e.e_r.norm()))
            .fold(0.0, f64::max);
        eprintln!("{law:?}: setpoint error after 10 s {worst:.3e}");
        // critically damped from an initial error ≈ 0.12 m: (1 + t)e^{−t} at t = 10 is 5e-4
        // (the reference law: at least as fast, module docs)
        assert!(worst < 1e-3, "{law:?}: setpoint error after 10 s: {worst}");
    }
}

/// One 1e-8 s tick of the paper's law at a bent, twisted, moving state, on a plant whose bending
/// stiffness and density are `arm` times the configured ones, the controller told `told` (None:
/// nothing): the largest miss over the free nodes of v̇ against f* and of ω̇ against l*, each
/// relative to 1 + |f*|, 1 + |l*|.
fn double_integrator_miss(arm: [f64; 2], told: Option<[f64; 2]>) -> (f64, f64) {
    let mut config = config(ControlLaw::Paper);
    config.sim.dt = 1e-8;
    let mut sim = Simulator::new(&config).expect("valid config");
    sim.scale_material(arm[0], arm[1]);
    let grid = sim.model().grid.clone();
    let mut st = sim.state().clone();
    for i in 1..21 {
        let s = grid.s(i);
        st.set_position(i, &Vector3::new(0.02 * s, 0.1 * s * s, 0.99 * s));
        st.set_rotation(
            i,
            &rodloop_shared::so3::exp(&Vector3::new(-0.4 * s, 0.1 * s, 0.3 * s)),
        );
        st.set_velocity(i, &Vector3::new(0.1 * s, -0.2, 0.05 * s));
        st.set_angular_velocity(i, &Vector3::new(1.0 * s, -0.5, 2.0 * s));
    }
    sim.set_state(st.clone());
    let gains = Gains::uniform(21, 1.0, 2.0, 1.0, 2.0);
    let tr = swing();
    let mut ctl = Controller::new(&config, tr, gains).expect("valid config");
    if let Some(m) = told {
        ctl.set_material(m);
        assert_eq!(ctl.material(), m);
    }
    let mut u = AppliedLoads::zeros(21);
    ctl.step(&st, 0.3, &mut u);
    sim.set_applied(&u);
    sim.step();
    let after = sim.state();
    let (mut worst_v, mut worst_w) = (0.0f64, 0.0f64);
    for i in 1..21 {
        let d = tr.at(grid.s(i), 0.3);
        let r = st.rotation(i);
        let w = st.angular_velocity(i);
        let e = node_errors(&st.position(i), &r, &st.velocity(i), &w, &d);
        let f_star = d.v_t - e.e_p - e.e_v * 2.0;
        let rt_rd = r.tr_mul(&d.r);
        let l_star = rt_rd * d.w_t - e.e_r - e.e_w * 2.0 - w.cross(&(rt_rd * d.w));
        let vdot = (after.velocity(i) - st.velocity(i)) / config.sim.dt;
        let wdot = (after.angular_velocity(i) - w) / config.sim.dt;
        worst_v = worst_v.max((vdot - f_star).norm() / (1.0 + f_star.norm()));
        worst_w = worst_w.max((wdot - l_star).norm() / (1.0 + l_star.norm()));
    }
    (worst_v, worst_w)
}

#[test]
fn the_feedforward_turns_every_node_into_a_double_integrator() {
    // At a bent, twisted, moving state, one very short tick of the plant under the command must
    // give v̇ = f* and ω̇ = l* at every node (paper eqs. (12)–(15)).
    let (v, w) = double_integrator_miss([1.0, 1.0], None);
    assert!(v < 1e-4 && w < 1e-4, "v̇ against f* {v}, ω̇ against l* {w}");
}

/// The same tick on an arm whose material is not the configured one: bending stiffness × 0.9
/// and density × 1.05 (`Simulator::scale_material`, the plant's own, as a filter that learned the
/// arm would report it). Told the material (`Controller::set_material`, what the Estimate block
/// carries), the feedforward cancels that arm's loads and every node is again a double
/// integrator, v̇ = f*, ω̇ = l*, to the same 1e-4; not told, it cancels the configured arm's and
/// misses by far more (the residual is the loads' difference over ρσ, ρJ).
#[test]
fn told_the_arm_s_material_the_feedforward_cancels_that_arm_s_loads() {
    let arm = [0.9, 1.05];
    let (told_v, told_w) = double_integrator_miss(arm, Some(arm));
    let (not_v, not_w) = double_integrator_miss(arm, None);
    eprintln!(
        "v̇, ω̇ against f*, l*: told {told_v:.2e}, {told_w:.2e}; not told {not_v:.2e}, {not_w:.2e}"
    );
    assert!(told_v < 1e-4 && told_w < 1e-4, "told: {told_v} {told_w}");
    assert!(not_v.max(not_w) > 1e-2, "not told: {not_v} {not_w}");
    // factors no arm has are not taken
    let config = config(ControlLaw::Paper);
    let gains = Gains::uniform(21, 1.0, 2.0, 1.0, 2.0);
    let mut ctl = Controller::new(&config, swing(), gains).expect("valid config");
    ctl.set_material(arm);
    ctl.set_material([f64::NAN, 1.0]);
    ctl.set_material([0.0, 1.0]);
    assert_eq!(ctl.material(), arm);
}

/// Sup-norms over the free nodes of e_p and e_R at tick k.
fn sup_errors(rec: &Recorded, k: usize) -> (f64, f64) {
    rec.errors[k][1..]
        .iter()
        .fold((0.0f64, 0.0f64), |(p, r), e| {
            (p.max(e.e_p.norm()), r.max(e.e_r.norm()))
        })
}

/// The largest e_p and e_R sup-norms over the ticks with t in [from, to).
fn envelope(rec: &Recorded, from: f64, to: f64) -> (f64, f64) {
    (0..rec.t.len())
        .filter(|&k| rec.t[k] >= from && rec.t[k] < to)
        .map(|k| sup_errors(rec, k))
        .fold((0.0f64, 0.0f64), |(p, r), (a, b)| (p.max(a), r.max(b)))
}

#[test]
fn the_reference_law_tracks_a_swing_from_the_desired_arm_and_stays_on_it() {
    // From the desired arm itself (a swing through straight at full speed, phase 0), the
    // reference feedforward holds the arm on the trajectory: only the in-tick residual of the
    // first-order hold is left to the feedback.
    let gains = Gains::uniform(21, 1.0, 2.0, 1.0, 2.0);
    let tr = swing();
    let rec = run_loop(
        ControlLaw::Reference,
        &gains,
        tr,
        6.0,
        true,
        &Vector3::zeros(),
    );
    let (p0, r0) = sup_errors(&rec, 0);
    assert!(p0 < 1e-15 && r0 < 1e-15, "starts exact: {p0} {r0}");
    let (p, r) = envelope(&rec, 0.0, 6.1);
    eprintln!("reference law from the desired arm: sup over 6 s e_p {p:.3e} m, e_R {r:.3e} rad");
    assert!(p < 1e-4 && r < 1e-3, "{p} {r}");
}

#[test]
fn the_reference_law_error_is_bounded_and_decays_at_the_damping_rate() {
    // The swing of the Theorem 1 tests, from the straight arm (0.094 m and e_R 0.25 off).
    let gains = Gains::uniform(21, 1.0, 2.0, 1.0, 2.0);
    let rec = closed_loop(ControlLaw::Reference, &gains, swing(), 8.0);
    let (p0, r0) = sup_errors(&rec, 0);
    assert!(p0 > 0.05 && r0 > 0.2, "a real initial error: {p0} {r0}");
    // bounded: energy ½ėᵀMė + ½eᵀ(k_p M + K)e does not grow (module docs); the sup-norm is not
    // that energy, so allow the transient to exceed its start by a margin
    let (p_max, r_max) = envelope(&rec, 0.0, 8.1);
    // decays at least as e^{−t}(1 + t) (k_v = 2, module docs), checked on the envelope of each
    // second against its start
    let mut worst = 0.0f64;
    for second in 1..8 {
        let t = second as f64;
        let (p, r) = envelope(&rec, t, t + 1.0);
        let theory = (1.0 + t) * (-t).exp();
        worst = worst.max((p / p0) / theory).max((r / r0) / theory);
        eprintln!(
            "t {t}: e_p {:.3e}, e_R {:.3e} of initial; (1 + t)e^(-t) {theory:.3e}",
            p / p0,
            r / r0
        );
    }
    // the rate itself: every mode is under-damped (λ ≫ k_p: the rod's lowest bending mode alone
    // is ≈ 17 rad/s), so the envelope falls as e^{−k_v t/2}, 1/s, from the first second to the
    // seventh
    let ((p1, r1), (p7, r7)) = (envelope(&rec, 1.0, 2.0), envelope(&rec, 7.0, 8.0));
    let (rate_p, rate_r) = ((p1 / p7).ln() / 6.0, (r1 / r7).ln() / 6.0);
    eprintln!("reference law: max e_p {p_max:.3e} (initial {p0:.3e}), max e_R {r_max:.3e} (initial {r0:.3e}); envelope over (1 + t)e^(-t) at most {worst:.3}; decay rate e_p {rate_p:.3}/s, e_R {rate_r:.3}/s");
    assert!(p_max < 1.5 * p0 && r_max < 1.5 * r0, "bounded");
    assert!(worst < 1.0, "decays at least as the PD alone: {worst}");
    for rate in [rate_p, rate_r] {
        assert!(
            (rate - 0.5 * gains.k_v[1]).abs() < 0.1,
            "decay rate {rate}/s"
        );
    }
}

#[test]
fn a_constant_disturbance_gives_a_bounded_error_no_larger_than_the_pd_offset() {
    // A constant force density on every free node, from the desired arm of a setpoint: the
    // static error (k_p M + K)⁻¹d is at most the PD-only offset |d|/(ρσ k_p) (module docs), and
    // the PD transient with k_v² = 4k_p does not overshoot it.
    let gains = Gains::uniform(21, 1.0, 2.0, 1.0, 2.0);
    let target = ArcTrajectory {
        shape: Shape::Setpoint,
        profile: Profile::Tapered,
        length: 0.5,
        amplitude: 0.0,
        period: 1.0,
        offset: 1.0,
        phase: 0.0,
        switch: None,
    };
    let config = config(ControlLaw::Reference);
    let rho_a = rodloop_shared::cosserat::RodModel::new(&config.rod)
        .section
        .rho_area;
    let d = Vector3::new(0.3, -0.5, 0.2) * rho_a; // 0.62 m/s² of acceleration
    let pd_offset = d.norm() / (rho_a * gains.k_p[1]);
    let rec = run_loop(ControlLaw::Reference, &gains, target, 8.0, true, &d);
    let (p_all, r_all) = envelope(&rec, 0.0, 8.1);
    let (p_late, r_late) = envelope(&rec, 6.0, 8.1);
    let (p_mid, r_mid) = envelope(&rec, 3.0, 5.0);
    eprintln!("disturbance: PD-only offset {pd_offset:.3e} m; e_p max {p_all:.3e}, in [3,5) s {p_mid:.3e}, in [6,8] s {p_late:.3e}; e_R max {r_all:.3e}, late {r_late:.3e}");
    assert!(
        p_all < pd_offset,
        "bounded by the PD offset: {p_all} of {pd_offset}"
    );
    assert!(r_all < 0.1, "rotation error bounded: {r_all}");
    // and settled: the late error no larger than a little above the middle's
    assert!(
        p_late < 1.05 * p_mid && r_late < 1.05 * r_mid,
        "settles: {p_mid} -> {p_late}, {r_mid} -> {r_late}"
    );
}

/// The reference law's preparation takes the point t + dt it sampled for the tick before as its
/// first when the tick's time is t + dt to the bit: the commands are then those of a
/// controller that samples every point afresh, bit for bit, over ticks where the times meet
/// and ticks where they do not — and over ticks where a new material (`set_material`) arrives
/// between the preparation and the step (both factors, the bending stiffness alone, the density
/// alone: only the first two remake the prepared loads) or between a step and the next
/// preparation (the point taken over then carries loads of the former stiffness).
#[test]
fn a_prepared_point_taken_over_from_the_tick_before_gives_the_same_command_bit_for_bit() {
    let config = config(ControlLaw::Reference);
    let model = Simulator::new(&config)
        .expect("valid config")
        .model()
        .clone();
    let gains = Gains::uniform(model.grid.nodes, 1.0, 2.0, 1.0, 2.0);
    let mut reusing = Controller::new(&config, swing(), gains.clone()).expect("valid config");
    let mut fresh = Controller::new(&config, swing(), gains).expect("valid config");
    let n = model.grid.nodes;
    let (mut a, mut b) = (AppliedLoads::zeros(n), AppliedLoads::zeros(n));
    let bits = |u: &AppliedLoads| -> Vec<u64> {
        [&u.force, &u.moment, &u.force_rate, &u.moment_rate]
            .iter()
            .flat_map(|c| c.iter().flatten().map(|x| x.to_bits()))
            .collect()
    };
    let dt = config.sim.dt;
    for k in 0..400u32 {
        let t = f64::from(k) * dt;
        // an arm off the desired one, moving
        let mut x = desired_state(&swing(), &model.grid, t + 0.01);
        for i in 0..n {
            x.set_position(
                i,
                &(x.position(i) + Vector3::new(1e-3, -2e-3, 0.0) * (i as f64)),
            );
        }
        reusing.prepare(t);
        // a new material comes with the estimate, after the preparation (as a frame's does in
        // the role): what was prepared with the former stiffness must not be used
        let step = 0.01 * f64::from(k / 50 + 1);
        let before = reusing.material();
        let material = match k % 50 {
            25 => Some([1.0 - step, 1.0 + 0.5 * step]),
            10 => Some([before[0], before[1] + 0.3 * step]),
            40 => Some([before[0] - 0.2 * step, before[1]]),
            _ => None,
        };
        if let Some(m) = material {
            reusing.set_material(m);
            fresh.set_material(m);
        }
        reusing.step(&x, t, &mut a);
        // a preparation for another time first: nothing of the tick before can be taken over
        fresh.prepare(-1.0);
        fresh.step(&x, t, &mut b);
        assert_eq!(bits(&a), bits(&b), "tick {k}");
        if k % 50 == 45 {
            // after the step: the next preparation takes over a point made with this stiffness
            let m = reusing.material();
            reusing.set_material([m[0] * 1.02, m[1]]);
            fresh.set_material([m[0] * 1.02, m[1]]);
        }
    }
    let reused = reusing.reused_points();
    assert!(
        (200..400).contains(&reused),
        "{reused} of 400 preparations took a point over"
    );
    assert_eq!(fresh.reused_points(), 0);
}
