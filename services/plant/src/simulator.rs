//! The plant: time integration of the discrete Cosserat rod (paper eq. (9), operators in
//! `rodloop_shared::cosserat`) with a clamped base p(0) = p₀, R(0) = R₀ and a free tip.
//!
//! ## Integrator
//! Symplectic kick–drift–kick (Störmer–Verlet) on SE(3)ᴺ, sub-stepped inside the control tick:
//!
//! ```text
//! kick ½h      v += ½h F/m,  ω += ½h J⁻¹τ          (elastic + external loads, damping exact)
//! precess ½h   (ω₁, ω₂) rotated by α ω₃ ½h about the rod axis, α = (J₃ - J₁)/J₁
//! drift h      p += h v,  R ← R exp(h ω^)            (exponential map, never re-orthonormalized)
//! precess ½h
//! loads        F, τ at the new configuration
//! kick ½h
//! ```
//!
//! The gyroscopic term -ω × ρJω is not applied as a force: for the axisymmetric section
//! (J₁ = J₂) its flow is an exact rotation of (ω₁, ω₂) about the axis at rate αω₃ that keeps the
//! rotational kinetic energy, so it is split symmetrically around the drift. The design notes
//! measured an explicit gyroscopic kick gaining energy without bound (4 J → 50 J in 4 s) on a bent,
//! twisted rod; this split does not.
//!
//! ## Why sub-steps, and how many
//! Leapfrog is stable for h < 2/ω_max. ω_max is the largest natural frequency of the discrete
//! rod, computed at start-up from the Hessian of the discrete elastic energy at the straight
//! configuration (finite differences of the exact gradient, mass-normalized, symmetric
//! eigenvalues). It is the axial wave ≈ 2c/ds, c = √(E/ρ): at the paper's ds = 0.025 m,
//! 2/ω_max ≈ 2.04e-4 s, so the paper's dt = 2e-4 s sits at 98 % of the limit. Large deformation
//! and the nonlinear coupling raise the effective frequency, so sub-steps are kept at or below
//! [`STABILITY_SAFETY`]·2/ω_max; a dt that would need more than `sim.max_substeps` is refused
//! before the run.

use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{elastic_energy, internal_loads, Loads, RodModel, M3, V3};
use rodloop_shared::rod_state::RodState;
use rodloop_shared::so3;

/// Fraction of the leapfrog limit 2/ω_max a sub-step may use. The design notes found 2, 3 and 6
/// sub-steps of dt = 2e-4 robust at 21, 41 and 81 nodes (49–65 % of the limit) from a bent and
/// twisted start, while 98 % diverged; 0.7 gives exactly those counts.
pub const STABILITY_SAFETY: f64 = 0.7;

/// Largest squared angle for which the series paths of [`so3`] are exact to rounding.
const SERIES_LIMIT: f64 = 1e-2;

/// The stable-step analysis of one grid.
#[derive(Clone, Debug, PartialEq)]
pub struct StepBound {
    /// Largest natural angular frequency of the linearized discrete rod, rad/s.
    pub omega_max: f64,
    /// Leapfrog stability limit 2/ω_max, s.
    pub h_limit: f64,
    /// Sub-steps per control tick.
    pub substeps: u32,
    /// Sub-step length dt/substeps, s.
    pub h: f64,
}

/// Kinetic, elastic and gravitational potential energy, J.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Energy {
    pub kinetic: f64,
    pub elastic: f64,
    pub gravity: f64,
}

impl Energy {
    pub fn total(&self) -> f64 {
        self.kinetic + self.elastic + self.gravity
    }
}

/// Distributed loads applied to the rod besides the elastic ones, per node, as densities
/// (per unit undeformed length, like f and l of paper eqs. (5)–(6)), global frame, held constant
/// over a control tick.
#[derive(Clone, Debug, PartialEq)]
pub struct AppliedLoads {
    /// f_c, N/m.
    pub force: [Vec<f64>; 3],
    /// l_e + l_c, N·m/m.
    pub moment: [Vec<f64>; 3],
}

impl AppliedLoads {
    pub fn zeros(nodes: usize) -> AppliedLoads {
        let z = || [vec![0.0; nodes], vec![0.0; nodes], vec![0.0; nodes]];
        AppliedLoads { force: z(), moment: z() }
    }
}

pub struct Simulator {
    model: RodModel,
    state: RodState,
    /// Loads from the applied densities, gravity and elasticity at the current state.
    loads: Loads,
    applied: AppliedLoads,
    gravity: V3,
    inv_mass: Vec<f64>,
    inv_inertia: [Vec<f64>; 3],
    node_weight: Vec<f64>,
    bound: StepBound,
    /// exp(-damping·h/2): the exact decay of the damping term over a half kick.
    damping_half: f64,
    /// α = (J₃ - J₁)/J₁ of the gyroscopic precession.
    alpha: f64,
    dt: f64,
    tick: u64,
}

impl Simulator {
    /// A simulator of the configured rod, undeformed and at rest along +z from the origin.
    pub fn new(config: &Config) -> Result<Simulator, ConfigError> {
        let model = RodModel::new(&config.rod);
        let state = RodState::straight(&model.grid, &V3::zeros(), &M3::identity());
        Simulator::with_state(config, state)
    }

    /// A simulator starting from `state` (node 0 is the clamped base and stays where it is).
    pub fn with_state(config: &Config, state: RodState) -> Result<Simulator, ConfigError> {
        config.validate()?;
        let model = RodModel::new(&config.rod);
        let n = model.grid.nodes;
        if state.nodes() != n || !state.is_finite() {
            return Err(ConfigError::new(
                "initial state",
                format!("must be {n} finite nodes, got {} nodes", state.nodes()),
            ));
        }
        let bound = step_bound(&model, config.sim.dt, config.sim.max_substeps)?;
        let mut inv_mass = vec![0.0; n];
        let mut inv_inertia = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        let mut node_weight = vec![0.0; n];
        for i in 1..n {
            inv_mass[i] = 1.0 / model.mass(i);
            let j = model.inertia(i);
            for k in 0..3 {
                inv_inertia[k][i] = 1.0 / j[k];
            }
            node_weight[i] = model.grid.weight(i);
        }
        let rj = model.section.rho_inertia;
        let mut sim = Simulator {
            loads: Loads::new(n),
            applied: AppliedLoads::zeros(n),
            gravity: V3::from(config.sim.gravity),
            inv_mass,
            inv_inertia,
            node_weight,
            damping_half: (-config.rod.damping * 0.5 * bound.h).exp(),
            alpha: (rj.z - rj.x) / rj.x,
            dt: config.sim.dt,
            tick: 0,
            bound,
            model,
            state,
        };
        sim.update_loads();
        Ok(sim)
    }

    pub fn model(&self) -> &RodModel {
        &self.model
    }

    pub fn state(&self) -> &RodState {
        &self.state
    }

    /// Replace the state (e.g. initial velocities of a test); loads are recomputed.
    pub fn set_state(&mut self, state: RodState) {
        self.state = state;
        self.update_loads();
    }

    pub fn bound(&self) -> &StepBound {
        &self.bound
    }

    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Simulated time, tick × dt.
    pub fn time(&self) -> f64 {
        self.tick as f64 * self.dt
    }

    pub fn tip(&self) -> V3 {
        self.state.position(self.model.grid.nodes - 1)
    }

    /// Applied load densities (control input and environment moments) for the next tick.
    pub fn applied_mut(&mut self) -> &mut AppliedLoads {
        &mut self.applied
    }

    /// Set the applied densities and refresh the loads the next kick uses.
    pub fn set_applied(&mut self, applied: &AppliedLoads) {
        for k in 0..3 {
            self.applied.force[k].copy_from_slice(&applied.force[k]);
            self.applied.moment[k].copy_from_slice(&applied.moment[k]);
        }
        self.update_loads();
    }

    /// Change gravity (e.g. release a statically loaded rod); loads are recomputed.
    pub fn set_gravity(&mut self, g: V3) {
        self.gravity = g;
        self.update_loads();
    }

    pub fn energy(&self) -> Energy {
        let st = &self.state;
        let mut kinetic = 0.0;
        let mut gravity = 0.0;
        for i in 1..self.model.grid.nodes {
            let m = self.model.mass(i);
            let j = self.model.inertia(i);
            let (v, w) = (st.velocity(i), st.angular_velocity(i));
            kinetic += 0.5 * m * v.norm_squared() + 0.5 * w.dot(&j.component_mul(&w));
            gravity -= m * self.gravity.dot(&st.position(i));
        }
        Energy { kinetic, elastic: elastic_energy(&self.model, st), gravity }
    }

    /// Advance one control tick (dt) in `substeps` kick–drift–kick sub-steps. No allocation.
    pub fn step(&mut self) {
        let h = self.bound.h;
        for _ in 0..self.bound.substeps {
            self.kick(0.5 * h);
            self.precess(0.5 * h);
            self.drift(h);
            self.precess(0.5 * h);
            self.update_loads();
            self.kick(0.5 * h);
        }
        self.tick += 1;
    }

    /// Total nodal loads at the current state: elastic (exact gradient), gravity ρσ w g, applied
    /// densities times the node's length w (force global, moment turned into the body frame).
    fn update_loads(&mut self) {
        internal_loads(&self.model, &self.state, &mut self.loads);
        let n = self.model.grid.nodes;
        let st = &self.state;
        let rho_a = self.model.section.rho_area;
        let (f, c) = (&mut self.loads.force, &mut self.loads.couple);
        let (af, am) = (&self.applied.force, &self.applied.moment);
        let r = &st.r;
        for i in 1..n {
            let w = self.node_weight[i];
            for k in 0..3 {
                f[k][i] += w * (rho_a * self.gravity[k] + af[k][i]);
            }
            let (lx, ly, lz) = (w * am[0][i], w * am[1][i], w * am[2][i]);
            // τ += Rᵀ l
            c[0][i] += r[0][i] * lx + r[3][i] * ly + r[6][i] * lz;
            c[1][i] += r[1][i] * lx + r[4][i] * ly + r[7][i] * lz;
            c[2][i] += r[2][i] * lx + r[5][i] * ly + r[8][i] * lz;
        }
    }

    fn kick(&mut self, tau: f64) {
        let d = self.damping_half;
        let n = self.model.grid.nodes;
        for k in 0..3 {
            let (v, f) = (&mut self.state.v[k][1..n], &self.loads.force[k][1..n]);
            let im = &self.inv_mass[1..n];
            for ((v, f), im) in v.iter_mut().zip(f).zip(im) {
                *v = d * *v + tau * im * f;
            }
            let (w, c) = (&mut self.state.w[k][1..n], &self.loads.couple[k][1..n]);
            let ii = &self.inv_inertia[k][1..n];
            for ((w, c), ii) in w.iter_mut().zip(c).zip(ii) {
                *w = d * *w + tau * ii * c;
            }
        }
    }

    /// Exact flow of the gyroscopic term of an axisymmetric section over `tau`.
    fn precess(&mut self, tau: f64) {
        let n = self.model.grid.nodes;
        let a = self.alpha * tau;
        let [w1, w2, w3] = &mut self.state.w;
        let max_sq = w3[1..n].iter().fold(0.0f64, |m, x| m.max(x * x)) * a * a;
        let series = max_sq < SERIES_LIMIT;
        for i in 1..n {
            let phi = a * w3[i];
            let (s, c) = if series { sin_cos_series(phi) } else { phi.sin_cos() };
            let (x, y) = (w1[i], w2[i]);
            w1[i] = c * x - s * y;
            w2[i] = s * x + c * y;
        }
    }

    /// p += h v; R ← R exp(h ω^) by the Rodrigues formula, series coefficients when h|ω| < 0.1.
    fn drift(&mut self, h: f64) {
        let n = self.model.grid.nodes;
        let st = &mut self.state;
        for k in 0..3 {
            let (p, v) = (&mut st.p[k][1..n], &st.v[k][1..n]);
            for (p, v) in p.iter_mut().zip(v) {
                *p += h * v;
            }
        }
        let [wx, wy, wz] = &st.w;
        let max_sq =
            (1..n).fold(0.0f64, |m, i| m.max(wx[i] * wx[i] + wy[i] * wy[i] + wz[i] * wz[i])) * h * h;
        let series = max_sq < SERIES_LIMIT;
        let r = &mut st.r;
        for i in 1..n {
            let (x, y, z) = (h * wx[i], h * wy[i], h * wz[i]);
            let t = x * x + y * y + z * z;
            let (a, b) = if series { rodrigues_series(t) } else { so3::rodrigues_coefficients(t) };
            // E = I + a W + b W², W = (x, y, z)^ (Rodrigues).
            let e = [
                1.0 - b * (y * y + z * z),
                -a * z + b * x * y,
                a * y + b * x * z,
                a * z + b * x * y,
                1.0 - b * (x * x + z * z),
                -a * x + b * y * z,
                -a * y + b * x * z,
                a * x + b * y * z,
                1.0 - b * (x * x + y * y),
            ];
            for row in 0..3 {
                let (r0, r1, r2) = (r[3 * row][i], r[3 * row + 1][i], r[3 * row + 2][i]);
                r[3 * row][i] = r0 * e[0] + r1 * e[3] + r2 * e[6];
                r[3 * row + 1][i] = r0 * e[1] + r1 * e[4] + r2 * e[7];
                r[3 * row + 2][i] = r0 * e[2] + r1 * e[5] + r2 * e[8];
            }
        }
    }
}

/// Branch-free series of (sin θ/θ, (1-cos θ)/θ²) for θ² < 1e-2 (see `so3::rodrigues_coefficients`).
#[inline(always)]
fn rodrigues_series(t: f64) -> (f64, f64) {
    let a = 1.0 - t / 6.0 * (1.0 - t / 20.0 * (1.0 - t / 42.0 * (1.0 - t / 72.0 * (1.0 - t / 110.0))));
    let b = 0.5
        * (1.0 - t / 12.0 * (1.0 - t / 30.0 * (1.0 - t / 56.0 * (1.0 - t / 90.0 * (1.0 - t / 132.0)))));
    (a, b)
}

#[inline(always)]
fn sin_cos_series(phi: f64) -> (f64, f64) {
    let t = phi * phi;
    let (a, b) = rodrigues_series(t);
    (phi * a, 1.0 - t * b)
}

/// The stable sub-step of `model` for the control tick `dt` (module docs), or the error that
/// names the bound.
pub fn step_bound(model: &RodModel, dt: f64, max_substeps: u32) -> Result<StepBound, ConfigError> {
    let omega_max = max_frequency(model);
    let h_limit = 2.0 / omega_max;
    let h_safe = STABILITY_SAFETY * h_limit;
    let needed = (dt / h_safe).ceil().max(1.0);
    if needed > max_substeps as f64 {
        return Err(ConfigError::new(
            "sim.dt",
            format!(
                "= {dt} s is above the stable bound at {} nodes: the integrator's step limit is \
                 2/ω_max = {h_limit:.4e} s, sub-steps stay below {STABILITY_SAFETY}× that, and \
                 sim.max_substeps = {max_substeps} accepts sim.dt <= {:.4e} s",
                model.grid.nodes,
                h_safe * max_substeps as f64
            ),
        ));
    }
    let substeps = needed as u32;
    Ok(StepBound { omega_max, h_limit, substeps, h: dt / substeps as f64 })
}

/// Largest natural angular frequency of the discrete rod linearized at the straight, stress-free
/// configuration: √λ_max of M^{-½} K M^{-½}, K the Hessian of the elastic energy by central
/// differences of its exact gradient (6 DOF per free node: δp, and δθ of R exp(δθ^)).
pub fn max_frequency(model: &RodModel) -> f64 {
    let n = model.grid.nodes;
    let dofs = 6 * (n - 1);
    let base = RodState::straight(&model.grid, &V3::zeros(), &M3::identity());
    let mut loads = Loads::new(n);
    let mut k = nalgebra::DMatrix::<f64>::zeros(dofs, dofs);
    let eps = 1e-7;
    let column = |col: usize, sign: f64, loads: &mut Loads| {
        let (node, comp) = (col / 6 + 1, col % 6);
        let mut st = base.clone();
        let mut d = V3::zeros();
        d[comp % 3] = sign * eps;
        if comp < 3 {
            st.set_position(node, &(base.position(node) + d));
        } else {
            st.set_rotation(node, &(base.rotation(node) * so3::exp(&d)));
        }
        internal_loads(model, &st, loads);
        (0..dofs)
            .map(|row| {
                let (rn, rc) = (row / 6 + 1, row % 6);
                if rc < 3 { loads.force[rc][rn] } else { loads.couple[rc - 3][rn] }
            })
            .collect::<Vec<f64>>()
    };
    let scale: Vec<f64> = (0..dofs)
        .map(|d| {
            let node = d / 6 + 1;
            let m = if d % 6 < 3 { model.mass(node) } else { model.inertia(node)[d % 3] };
            1.0 / m.sqrt()
        })
        .collect();
    for col in 0..dofs {
        let plus = column(col, 1.0, &mut loads);
        let minus = column(col, -1.0, &mut loads);
        for row in 0..dofs {
            // K = -∂(load)/∂x, mass-normalized.
            k[(row, col)] = -(plus[row] - minus[row]) / (2.0 * eps) * scale[row] * scale[col];
        }
    }
    let sym = (&k + k.transpose()) * 0.5;
    let lambda = sym.symmetric_eigenvalues().max();
    lambda.max(0.0).sqrt()
}
