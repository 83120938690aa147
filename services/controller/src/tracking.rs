//! The tracking law of paper section III: a feedforward transform (eq. (11)) that cancels the
//! rod's dynamics with the same discrete internal-load operator the plant integrates, then
//! f* = v*_t − k_p e_p − k_v e_v (eq. (16)) and the geometric
//! l* = RᵀR*ω*_t − k_R e_R − k_ω e_ω − ω^RᵀR*ω* (eq. (17)), gains free to vary along s.
//!
//! Two laws (`control.law`), the same feedback (16)–(17) on the state fed back (the estimate):
//! - "paper": eq. (11)'s internal loads at that state. With the discrete operator the plant's
//!   nodal equations become exactly v̇ = f*, ω̇ = l* for a control held over the tick (paper
//!   eqs. (12)–(15)), so the position error of every node obeys ë + k_v ė + k_p e = 0 and the
//!   rotation error Theorem 1's system (tested in `tests/`). It also turns every error of the
//!   estimated strains into loads: the stiff axial and shear terms amplify them, and the loop
//!   diverges from an uncertain start and in harsher swings
//!   (docs/decisions/0003-reference-feedforward.md).
//! - "reference" (the default): the internal loads of the *desired* arm, p*, R* of the
//!   trajectory. They do not depend on the estimate's strains; the difference between the
//!   actual and the desired arm's internal loads, the rod's own elasticity, acts on the error
//!   beside the PD terms (it is a restoring load about the desired shape), so Theorem 1's
//!   decoupled per-node ODEs do not hold: linearized, M(ë + k_v ė + k_p e) + K e = 0 with K
//!   the stiffness at the desired arm (its consequences are tested in `tests/closed_loop.rs`).

use crate::trajectory::{ArcTrajectory, RetargetError, Retargets};
use nalgebra::{Matrix3, Vector3};
use rodloop_shared::config::{Config, ConfigError, ControlLaw};
use rodloop_shared::cosserat::{
    internal_loads, AppliedLoads, Loads, RodModel, RodState, Section, V3,
};
use rodloop_shared::so3::{self, hat, vee};

/// Feedback gains per node (index = node), paper's k_p, k_v, k_R, k_ω.
#[derive(Clone, Debug, PartialEq)]
pub struct Gains {
    pub k_p: Vec<f64>,
    pub k_v: Vec<f64>,
    pub k_r: Vec<f64>,
    pub k_w: Vec<f64>,
}

impl Gains {
    pub fn uniform(nodes: usize, k_p: f64, k_v: f64, k_r: f64, k_w: f64) -> Gains {
        Gains {
            k_p: vec![k_p; nodes],
            k_v: vec![k_v; nodes],
            k_r: vec![k_r; nodes],
            k_w: vec![k_w; nodes],
        }
    }
}

/// The four tracking errors of one node (paper, section III).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NodeErrors {
    pub e_p: Vector3<f64>,
    pub e_r: Vector3<f64>,
    pub e_v: Vector3<f64>,
    pub e_w: Vector3<f64>,
}

/// Sup-norms over s of the tracking errors.
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct SupErrors {
    pub p: f64,
    #[serde(rename = "R")]
    pub r: f64,
    pub v: f64,
    pub w: f64,
}

/// e_p = p − p*, e_R = ½(R*ᵀR − RᵀR*)^∨, e_v = v − v*, e_ω = ω − RᵀR*ω*.
pub fn node_errors(
    p: &V3,
    r: &Matrix3<f64>,
    v: &V3,
    w: &V3,
    d: &crate::trajectory::Desired,
) -> NodeErrors {
    let rt_rd = r.tr_mul(&d.r);
    NodeErrors {
        e_p: p - d.p,
        // so3::vee takes the skew half, ½(A − Aᵀ)^∨, of A = R*ᵀR (and RᵀR* = Aᵀ)
        e_r: vee(&d.r.tr_mul(r)),
        e_v: v - d.v,
        e_w: w - rt_rd * d.w,
    }
}

/// Where eq. (11)'s internal loads are taken (`control.law`, module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Law {
    /// At the desired arm (p*, R*, v*, ω* of the trajectory) at t, t + ½dt, t + dt.
    Reference,
    /// At the state fed back and the motion the command is meant to give it, as in the paper.
    Paper,
}

impl Law {
    /// The law a validated `control.law` names.
    pub fn from_config(config: &Config) -> Law {
        match config.control.law {
            ControlLaw::Reference => Law::Reference,
            ControlLaw::Paper => Law::Paper,
        }
    }
}

pub struct Controller {
    law: Law,
    model: RodModel,
    /// The configured section, and the factors of its bending stiffness and density that
    /// `model` has now ([`Controller::set_material`]).
    nominal: Section,
    material: [f64; 2],
    /// g, m/s².
    gravity: V3,
    trajectory: ArcTrajectory,
    gains: Gains,
    /// ρσ g, the gravity force density f_e.
    f_e: V3,
    /// The control tick over which a command is held.
    dt: f64,
    /// Scratch: the predicted states at ½dt and dt and the loads at τ = 0, ½dt, dt.
    ahead: [RodState; 2],
    /// Scratch of the reference law: the desired arm at τ = 0, ½dt, dt.
    desired: [RodState; 3],
    loads: [Loads; 3],
    /// The nodes' arclengths, and the trajectory there at τ = 0, ½dt, dt.
    arclengths: Vec<f64>,
    sampled: [Vec<crate::trajectory::Desired>; 3],
    /// The time whose x-independent work (`sampled`, and for the reference law `desired` and
    /// `loads`) is done: [`Controller::prepare`] ran for it and [`Controller::step`] has not.
    prepared: Option<f64>,
    /// The time at which the last preparation of the reference law sampled its third point
    /// (t + dt): a preparation for exactly that time takes the point, its desired arm and its
    /// loads as its first instead of computing them again.
    third_at: Option<f64>,
    /// Preparations that took their first point from the one before.
    reused: u64,
    /// The prepared internal loads were made with a bending stiffness the model no longer has
    /// ([`Controller::set_material`]): the next preparation or step makes them again from the
    /// prepared desired arm, which does not depend on the material.
    loads_stale: bool,
    /// Scratch of [`Controller::errors`] (it must not overwrite a prepared `sampled`).
    probe: Vec<crate::trajectory::Desired>,
    f_star: Vec<V3>,
    l_star: Vec<V3>,
}

impl Controller {
    /// A controller for the configured rod and tick, tracking `trajectory` with `gains`.
    pub fn new(
        config: &Config,
        trajectory: ArcTrajectory,
        gains: Gains,
    ) -> Result<Controller, ConfigError> {
        config.validate()?;
        let model = RodModel::new(&config.rod);
        let n = model.grid.nodes;
        let gravity = V3::from(config.sim.gravity);
        let f_e = gravity * model.section.weight_area;
        let straight = RodState::straight(&model.grid, &V3::zeros(), &Matrix3::identity());
        let arclengths: Vec<f64> = (0..n).map(|i| model.grid.s(i)).collect();
        let at_rest = trajectory.at(0.0, 0.0);
        Ok(Controller {
            sampled: std::array::from_fn(|_| vec![at_rest; n]),
            prepared: None,
            third_at: None,
            reused: 0,
            loads_stale: false,
            probe: vec![at_rest; n],
            arclengths,
            law: Law::from_config(config),
            desired: std::array::from_fn(|_| straight.clone()),
            ahead: [straight.clone(), straight],
            loads: [Loads::new(n), Loads::new(n), Loads::new(n)],
            f_star: vec![V3::zeros(); n],
            l_star: vec![V3::zeros(); n],
            dt: config.sim.dt,
            nominal: model.section.clone(),
            material: [1.0, 1.0],
            gravity,
            model,
            trajectory,
            gains,
            f_e,
        })
    }

    /// Takes the material of the model behind the estimate: factors of the configured rod's
    /// bending stiffness and density (the Estimate block's `material`; 1, 1 at start). The
    /// feedforward of eq. (11) — the internal loads it cancels, ρσ f*, f_e = ρσ g and the
    /// inertial terms ρJ — is then that model's: an estimator that learns the arm's material
    /// (`estimator.material = "estimated"`) has the controller cancel the arm's loads, not the
    /// configured model's. The prepared work stays: the desired arm does not depend on the
    /// material, nor do the internal loads on the density (they are the section's elastic
    /// response, [`internal_loads`]; ρσ and ρJ are read by the step itself), so a change of the
    /// bending factor remakes only the prepared loads, and one of the density nothing. The
    /// command is the same bits as an unprepared step's either way. Factors that are not finite
    /// and positive are not taken (the last good material stays).
    ///
    /// So a new bending factor costs a step little more than a prepared one, and a new density
    /// factor nothing, where dropping the prepared work would cost an unprepared step
    /// (docs/benchmarks.md, `rodloop bench controller`).
    pub fn set_material(&mut self, factors: [f64; 2]) {
        if factors == self.material || !factors.iter().all(|f| f.is_finite() && *f > 0.0) {
            return;
        }
        self.loads_stale |= self.law == Law::Reference && factors[0] != self.material[0];
        self.material = factors;
        self.model.section = self.nominal.scaled(factors[0], factors[1]);
        self.f_e = self.gravity * self.model.section.weight_area;
    }

    /// The factors of the configured bending stiffness and density the feedforward uses.
    pub fn material(&self) -> [f64; 2] {
        self.material
    }

    pub fn trajectory(&self) -> &ArcTrajectory {
        &self.trajectory
    }

    /// The motion about to be sampled from time `now` on, with the setpoints waiting in
    /// `queue` ([`Retargets::advance`]). A setpoint that goes in drops the prepared work: a
    /// point prepared for `now` was sampled without it.
    pub fn advance_motion(&mut self, queue: &mut Retargets, now: f64) -> Result<(), RetargetError> {
        let before = self.trajectory.switch;
        queue.advance(&mut self.trajectory, now)?;
        if self.trajectory.switch.is_some() && self.trajectory.switch != before {
            self.prepared = None;
            self.third_at = None;
        }
        Ok(())
    }

    pub fn model(&self) -> &RodModel {
        &self.model
    }

    pub fn law(&self) -> Law {
        self.law
    }

    /// The part of [`Controller::step`] at time `t` that does not depend on the arm fed back:
    /// the desired arm at τ = 0 (both laws) and at ½dt, dt (the reference law), and the
    /// reference law's internal loads there. A role calls it for the next tick right after it
    /// sent a command, so that this work is off the loop's critical path; `step` at another
    /// time (or unprepared) does it itself, with the same result bit for bit.
    ///
    /// The reference law's point at t + dt is the next tick's first when that tick's time is
    /// t + dt to the bit (most ticks at dt = 2e-4; at the others (k + 1)·dt and k·dt + dt
    /// differ in the last bit): then it is taken over, not sampled again, and the
    /// command is the same bit for bit.
    pub fn prepare(&mut self, t: f64) {
        let times = match self.law {
            Law::Paper => 1,
            Law::Reference => 3,
        };
        let first = match self.third_at == Some(t) {
            true => {
                self.sampled.swap(0, 2);
                self.desired.swap(0, 2);
                self.loads.swap(0, 2);
                self.reused += 1;
                1
            }
            false => 0,
        };
        for (k, out) in self.sampled.iter_mut().enumerate().take(times).skip(first) {
            self.trajectory
                .at_all(&self.arclengths, t + 0.5 * self.dt * k as f64, out);
        }
        if self.law == Law::Reference {
            for (k, desired) in self.desired.iter_mut().enumerate().skip(first) {
                for (i, d) in self.sampled[k].iter().enumerate() {
                    set_desired(desired, i, d);
                }
            }
            // a point taken over keeps its loads unless the bending stiffness changed since
            let from = if self.loads_stale { 0 } else { first };
            self.remake_loads(from);
            self.third_at = Some(t + 0.5 * self.dt * 2.0);
        }
        self.prepared = Some(t);
    }

    /// The reference law's internal loads at the prepared desired arm from point `from` on, with
    /// the model's section now.
    fn remake_loads(&mut self, from: usize) {
        for (desired, loads) in self.desired.iter().zip(&mut self.loads).skip(from) {
            internal_loads(&self.model, desired, loads);
        }
        self.loads_stale = false;
    }

    /// Preparations that took their first point from the one before ([`Controller::prepare`]).
    pub fn reused_points(&self) -> u64 {
        self.reused
    }

    /// The control densities (f_c, l_c) and their rates over the tick for the state (estimate)
    /// `x` at time `t`. No allocation.
    ///
    /// Eq. (11) makes v̇ = f*, ω̇ = l* in continuous time by cancelling the internal loads at the
    /// current state. A command lasts a tick, though, and the loads change within it — at the
    /// paper's tick the stiff shear and axial terms of the discrete rod (a section against its
    /// neighbours, ω ≈ 7–9e3 rad/s, ω·dt ≈ 1.5–2) by as much as the control acceleration
    /// itself. So the loads to cancel are taken along the motion the command is meant to
    /// produce, x(τ) = x + vτ + ½f*τ², R(τ) = R exp((ωτ + ½l*τ²)^), at τ = 0, ½dt, dt, and the
    /// command is a first-order hold u(τ) = u + u̇τ whose rate follows them from the start to the
    /// end of the tick and whose mean is their mean (Simpson's rule, exact for loads quadratic in
    /// τ); the moment is turned into the global frame with each τ's rotation.
    /// Held constant, even tick-averaged, the pointwise residual excites the stiff modes: the
    /// errors leave the ODEs of eqs. (12)–(15) and the loop diverges on finer grids; with the
    /// first-order hold the position errors follow the ODE (`tests/closed_loop.rs`).
    ///
    /// The reference law keeps that structure and takes the internal loads at the desired arm
    /// at t, t + ½dt, t + dt instead (sampled from the trajectory, no prediction); its couple
    /// density is in the desired section's frame, so it is turned into the global frame with
    /// R*(τ), while the inertial terms of eq. (11), ω^ρJω and ρJl*, stay those of the arm fed
    /// back.
    pub fn step(&mut self, x: &RodState, t: f64, out: &mut AppliedLoads) {
        if self.prepared != Some(t) {
            self.prepare(t);
        } else if self.loads_stale {
            self.remake_loads(0);
        }
        self.prepared = None;
        let grid = &self.model.grid;
        let n = grid.nodes;
        let rho_a = self.model.section.rho_area;
        let rho_j = self.model.section.rho_inertia;
        for i in 1..n {
            let d = self.sampled[0][i];
            let (r, w) = (x.rotation(i), x.angular_velocity(i));
            let e = node_errors(&x.position(i), &r, &x.velocity(i), &w, &d);
            let (kp, kv, kr, kw) = (
                self.gains.k_p[i],
                self.gains.k_v[i],
                self.gains.k_r[i],
                self.gains.k_w[i],
            );
            // eq. (16)
            self.f_star[i] = d.v_t - e.e_p * kp - e.e_v * kv;
            // eq. (17)
            let rt_rd = r.tr_mul(&d.r);
            self.l_star[i] = rt_rd * d.w_t - e.e_r * kr - e.e_w * kw - hat(&w) * (rt_rd * d.w);
        }
        // The motion the command is meant to produce over the tick, at τ = ½dt and dt. The
        // reference law uses the free nodes' rotations only, to turn the inertial terms: it
        // neither copies the state nor moves the positions (what it reads is the same bits).
        let whole = self.law == Law::Paper;
        for (k, tau) in [0.5 * self.dt, self.dt].into_iter().enumerate() {
            let ahead = &mut self.ahead[k];
            if whole {
                ahead.load_from(x);
            }
            for i in 1..n {
                if whole {
                    let dp = x.velocity(i) * tau + self.f_star[i] * (0.5 * tau * tau);
                    ahead.set_position(i, &(x.position(i) + dp));
                }
                let dr = x.angular_velocity(i) * tau + self.l_star[i] * (0.5 * tau * tau);
                ahead.set_rotation(i, &(x.rotation(i) * so3::exp(&dr)));
            }
        }
        let loaded: [&RodState; 3] = match self.law {
            Law::Paper => [x, &self.ahead[0], &self.ahead[1]],
            Law::Reference => [&self.desired[0], &self.desired[1], &self.desired[2]],
        };
        let [l0, l1, l2] = &mut self.loads;
        // the paper's law loads the arm fed back; the reference law's loads were prepared
        if self.law == Law::Paper {
            internal_loads(&self.model, loaded[0], l0);
            internal_loads(&self.model, loaded[1], l1);
            internal_loads(&self.model, loaded[2], l2);
        }
        // the clamped base takes no input
        out.set(0, &V3::zeros(), &V3::zeros());
        // The command is a first-order hold, u(τ) = u + u̇τ: its rate follows the loads it
        // cancels from the start to the end of the tick, and its mean is their mean by
        // Simpson's rule (exact for loads quadratic in τ).
        let simpson = |a: V3, b: V3, c: V3| (a + b * 4.0 + c) / 6.0;
        let dt = self.dt;
        let fit = |a: V3, b: V3, c: V3| {
            let rate = (c - a) / dt;
            (simpson(a, b, c) - rate * (0.5 * dt), rate)
        };
        let states = [x, &self.ahead[0], &self.ahead[1]];
        let loads = [&*l0, &*l1, &*l2];
        for i in 1..n {
            // eq. (11): f_c = −n_s + ρσ f* − f_e,
            //           l_c = −R[Rᵀ(m_s + p_s × n) − ω^ρJω − ρJ l*] − l_e   (l_e = 0)
            let f_at =
                |k: usize| -loads[k].force_density(grid, i) + self.f_star[i] * rho_a - self.f_e;
            let l_at = |k: usize| {
                let tau = 0.5 * dt * k as f64;
                let w = x.angular_velocity(i) + self.l_star[i] * tau;
                let couple = loads[k].couple_density(grid, i);
                let gyro = w.cross(&rho_j.component_mul(&w));
                let inertia = rho_j.component_mul(&self.l_star[i]);
                match self.law {
                    Law::Paper => -(states[k].rotation(i) * (couple - gyro - inertia)),
                    // the desired section's couple in the global frame, and the moving arm's
                    // inertial terms turned with its own rotation
                    Law::Reference => {
                        states[k].rotation(i) * (gyro + inertia) - loaded[k].rotation(i) * couple
                    }
                }
            };
            let (f_c, f_rate) = fit(f_at(0), f_at(1), f_at(2));
            let (l_c, l_rate) = fit(l_at(0), l_at(1), l_at(2));
            out.set(i, &f_c, &l_c);
            out.set_rates(i, &f_rate, &l_rate);
        }
    }

    /// Sup-norms over the nodes of the tracking errors of state `x` at time `t`.
    pub fn errors(&mut self, x: &RodState, t: f64) -> SupErrors {
        let grid = &self.model.grid;
        let mut sup = SupErrors::default();
        self.trajectory.at_all(&self.arclengths, t, &mut self.probe);
        for i in 0..grid.nodes {
            let d = self.probe[i];
            let e = node_errors(
                &x.position(i),
                &x.rotation(i),
                &x.velocity(i),
                &x.angular_velocity(i),
                &d,
            );
            sup.p = sup.p.max(e.e_p.norm());
            sup.r = sup.r.max(e.e_r.norm());
            sup.v = sup.v.max(e.e_v.norm());
            sup.w = sup.w.max(e.e_w.norm());
        }
        sup
    }
}

/// Node `i` of `state` set to the desired `d` (p*, R*, v*, ω*).
fn set_desired(state: &mut RodState, i: usize, d: &crate::trajectory::Desired) {
    state.set_position(i, &d.p);
    state.set_rotation(i, &d.r);
    state.set_velocity(i, &d.v);
    state.set_angular_velocity(i, &d.w);
}
