//! The discrete Cosserat dynamics both the plant and the estimator integrate (the plant its
//! rod, the estimator its mean): time integration of the discrete rod (paper eq. (9), operators
//! in `crate::cosserat`) with a clamped base p(0) = p₀, R(0) = R₀ and a free tip.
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
//! At the end of each tick, after its sub-steps, a disturbed plant ([`Simulator::disturbed`])
//! takes the tick's random impulse on v and ω (`crate::disturbance`).
//!
//! The gyroscopic term -ω × ρJω is not applied as a force: for the axisymmetric section
//! (J₁ = J₂) its flow is an exact rotation of (ω₁, ω₂) about the axis at rate αω₃ that keeps the
//! rotational kinetic energy, so it is split symmetrically around the drift: an explicit
//! gyroscopic kick does not keep that energy, and on a bent, twisted rod gains it without bound.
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

use crate::config::{Config, ConfigError, RodConfig};
pub use crate::cosserat::AppliedLoads;
use crate::cosserat::{
    edge_loads, elastic_energy, internal_loads, zero_columns, EdgeLoads, Loads, RodModel, Section,
    M3, V3,
};
use crate::disturbance::Disturbance;
use crate::lanes::{diff_of_products, dot3, Lane};
use crate::rod_state::RodState;
use crate::so3;

/// Fraction of the leapfrog limit 2/ω_max a sub-step may use: 0.7 gives 2, 3 and 6 sub-steps
/// of dt = 2e-4 s at 21, 41 and 81 nodes (49–65 % of the limit), stable from a bent and twisted
/// start, where a step at 98 % of the limit diverges.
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

pub struct Simulator {
    model: RodModel,
    state: RodState,
    /// Edge loads of the current state (the nodal loads are assembled from them in the kick).
    edges: EdgeLoads,
    applied: AppliedLoads,
    /// Per node, the applied loads integrated over the node's length w: force w(ρσ g + f_c)
    /// (global, N) and moment w·l (global, N·m); refreshed whenever gravity or `applied` change.
    external: AppliedLoads,
    /// Whether any applied moment is non-zero (else the kick skips turning it into the body frame).
    has_moment: bool,
    /// Whether the applied loads change within the tick.
    has_rates: bool,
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
    /// The section the simulator was made with ([`Simulator::scale_material`] scales from it).
    nominal: Section,
    /// The plant's random loads ([`Simulator::disturbed`]); `None`: none, nothing drawn.
    disturbance: Option<Disturbance>,
}

impl Simulator {
    /// A simulator of the configured rod, undeformed and at rest along +z from the origin.
    pub fn new(config: &Config) -> Result<Simulator, ConfigError> {
        // the grid alone: `with_state` makes the model (with `continuum_inertia`, two
        // eigenvalue problems)
        let grid = crate::cosserat::Grid::new(config.rod.length, config.rod.nodes);
        let state = RodState::straight(&grid, &V3::zeros(), &M3::identity());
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
        let mut node_weight = vec![0.0; n];
        for (i, w) in node_weight.iter_mut().enumerate().skip(1) {
            *w = model.grid.weight(i);
        }
        let rj = model.section.rho_inertia;
        let mut sim = Simulator {
            edges: EdgeLoads::new(n),
            applied: AppliedLoads::zeros(n),
            external: AppliedLoads::zeros(n),
            has_moment: false,
            has_rates: false,
            gravity: V3::from(config.sim.gravity),
            inv_mass: vec![0.0; n],
            inv_inertia: zero_columns(n),
            node_weight,
            damping_half: (-config.rod.damping * 0.5 * bound.h).exp(),
            alpha: (rj.z - rj.x) / rj.x,
            dt: config.sim.dt,
            tick: 0,
            bound,
            nominal: model.section.clone(),
            model,
            state,
            disturbance: None,
        };
        sim.invert_masses();
        sim.refresh_external(0.0);
        sim.update_loads();
        Ok(sim)
    }

    /// This simulator with the disturbance `config.sim` asks for (`sim.disturbance_*`,
    /// `crate::disturbance`): a force and moment density on every free node, one value a tick,
    /// its impulse over the tick delivered at the tick's end. Only the plant's truth takes it:
    /// the same simulator is the estimator's and the controller's model, made from a
    /// configuration with the same `[sim]`, and a model draws no noise of its own. Both
    /// densities 0: unchanged, nothing is drawn.
    pub fn disturbed(mut self, config: &Config) -> Simulator {
        self.disturbance = Disturbance::new(config, self.model.grid.nodes);
        self
    }

    /// The disturbance densities of the current tick, if the simulator has one.
    pub fn disturbance(&self) -> Option<&Disturbance> {
        self.disturbance.as_ref()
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

    /// Copy `state` into the simulator's own buffers (no allocation); loads are recomputed.
    pub fn load_state(&mut self, state: &RodState) {
        self.state.load_from(state);
        self.update_loads();
    }

    /// The model with its bending stiffness E·J₁, E·J₂ and its density ρ (mass and rotational
    /// inertia per length, and so its weight) `bending` and `density` times those it was made
    /// with: a filter that estimates the arm's material (`rodloop-estimator`'s `material`).
    /// Axial, shear and torsional stiffness stay: they set the stiff modes, whose frequencies
    /// bound the step (density scales them by 1/√density, so `density` ≥ 0.8 keeps the step's
    /// safety factor). No allocation.
    pub fn scale_material(&mut self, bending: f64, density: f64) {
        self.rescale(bending, density);
        self.refresh_external(0.0);
        self.update_loads();
    }

    /// [`Simulator::scale_material`], [`Simulator::load_state`] and
    /// [`Simulator::set_applied`] at once, each load computed once (a model stepped from many
    /// states and materials, as the material's sensitivities are).
    pub fn load_scaled(
        &mut self,
        state: &RodState,
        applied: &AppliedLoads,
        bending: f64,
        density: f64,
    ) {
        self.rescale(bending, density);
        self.state.load_from(state);
        self.set_applied(applied);
        self.update_loads();
    }

    /// The section at these scales of the nominal one, and the nodes' inverse masses with it.
    fn rescale(&mut self, bending: f64, density: f64) {
        self.model.section = self.nominal.scaled(bending, density);
        self.invert_masses();
    }

    /// 1/m and J⁻¹ of every free node from the model's section.
    fn invert_masses(&mut self) {
        for i in 1..self.model.grid.nodes {
            self.inv_mass[i] = 1.0 / self.model.mass(i);
            let j = self.model.inertia(i);
            for k in 0..3 {
                self.inv_inertia[k][i] = 1.0 / j[k];
            }
        }
    }

    /// Set the tick counter (a model run alongside another one keeps its clock).
    pub fn set_tick(&mut self, tick: u64) {
        self.tick = tick;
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

    /// The applied load densities in force.
    pub fn applied(&self) -> &AppliedLoads {
        &self.applied
    }

    /// Set the applied densities (control input f_c, moments l_e + l_c) held over the next ticks.
    pub fn set_applied(&mut self, applied: &AppliedLoads) {
        for k in 0..3 {
            self.applied.force[k].copy_from_slice(&applied.force[k]);
            self.applied.moment[k].copy_from_slice(&applied.moment[k]);
            self.applied.force_rate[k].copy_from_slice(&applied.force_rate[k]);
            self.applied.moment_rate[k].copy_from_slice(&applied.moment_rate[k]);
        }
        self.has_rates = applied.has_rates();
        self.refresh_external(0.0);
    }

    /// Change gravity (e.g. release a statically loaded rod).
    pub fn set_gravity(&mut self, g: V3) {
        self.gravity = g;
        self.refresh_external(0.0);
    }

    /// The applied loads at time τ into the tick, integrated over each node's length.
    fn refresh_external(&mut self, tau: f64) {
        let rho_a = self.model.section.weight_area;
        let mut has_moment = false;
        let a = &self.applied;
        for i in 0..self.model.grid.nodes {
            let w = self.node_weight[i];
            for k in 0..3 {
                self.external.force[k][i] =
                    w * (rho_a * self.gravity[k] + a.force[k][i] + a.force_rate[k][i] * tau);
                self.external.moment[k][i] = w * (a.moment[k][i] + a.moment_rate[k][i] * tau);
                has_moment |= self.external.moment[k][i] != 0.0 || a.moment_rate[k][i] != 0.0;
            }
        }
        self.has_moment = has_moment;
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
            let weight = self.model.section.weight_area * self.model.grid.weight(i);
            gravity -= weight * self.gravity.dot(&st.position(i));
        }
        Energy {
            kinetic,
            elastic: elastic_energy(&self.model, st),
            gravity,
        }
    }

    /// Advance one control tick (dt) in `substeps` kick–drift–kick sub-steps. No allocation.
    ///
    /// Each sub-step's closing half kick and the next one's opening half kick share a node pass,
    /// and the force-free flight runs in the same pass right after the kick:
    /// `[K½ F] E [K½K½ F] E … [K½]`, E the edge pass at the new configuration; then the
    /// disturbance's impulse, if the simulator has one.
    pub fn step(&mut self) {
        let h = self.bound.h;
        // The edge loads of the current state were left by the previous tick (or by set-up).
        // Kicks happen at τ = s·h; loads that change over the tick (first-order hold) are taken
        // there.
        for s in 0..self.bound.substeps {
            if self.has_rates {
                self.refresh_external(s as f64 * h);
            }
            self.node_pass(0.5 * h, s > 0, Some(h));
            edge_loads(&self.model, &self.state, &mut self.edges);
        }
        if self.has_rates {
            self.refresh_external(self.bound.substeps as f64 * h);
        }
        self.node_pass(0.5 * h, false, None);
        if self.has_rates {
            self.refresh_external(0.0);
        }
        self.disturbance_impulse();
        self.tick += 1;
    }

    /// The tick's disturbance (crate::disturbance): the impulse of its densities over the tick,
    /// w·f·dt and w·l·dt on each free node, delivered at the tick's end — v += w f dt/m,
    /// ω += J⁻¹Rᵀ(w l dt) (the moment turned into the body frame). The edge loads stay: they
    /// depend on the configuration alone.
    fn disturbance_impulse(&mut self) {
        let Some(d) = self.disturbance.as_mut() else {
            return;
        };
        d.draw();
        let dt = self.dt;
        for i in 1..self.model.grid.nodes {
            let w = self.node_weight[i] * dt;
            let v = self.state.velocity(i) + d.force(i) * (w * self.inv_mass[i]);
            self.state.set_velocity(i, &v);
            if d.has_moment() {
                let l = self.state.rotation(i).tr_mul(&(d.moment(i) * w));
                let j = &self.inv_inertia;
                let dw = V3::new(l.x * j[0][i], l.y * j[1][i], l.z * j[2][i]);
                let om = self.state.angular_velocity(i) + dw;
                self.state.set_angular_velocity(i, &om);
            }
        }
    }

    /// Recompute the edge loads at the current state (after the state or the loads changed).
    fn update_loads(&mut self) {
        edge_loads(&self.model, &self.state, &mut self.edges);
    }

    /// One pass over the free nodes: the kick (twice if `twice`), then, with `flight = Some(h)`,
    /// the force-free part precess ½h — drift h — precess ½h (module docs).
    ///
    /// The kick: nodal loads — elastic (exact gradient, assembled from the edge pass), gravity
    /// ρσ w g and the applied densities times the node's length w (moment turned into the body
    /// frame) — give v ← d v + τ F/m, ω ← d ω + τ J⁻¹C, d the exact damping decay over τ.
    fn node_pass(&mut self, tau: f64, twice: bool, flight: Option<f64>) {
        let n = self.model.grid.nodes;
        let m = n - 1;
        let e = &self.edges;
        let h = flight.unwrap_or(0.0);
        let c = NodeConstants {
            tau,
            decay: self.damping_half,
            twice,
            has_moment: self.has_moment,
            flight: flight.is_some(),
            h,
            precession: self.alpha * 0.5 * h,
        };
        let inp = KickInputs {
            n_here: std::array::from_fn(|k| &e.n[k][1..n]),
            n_before: std::array::from_fn(|k| &e.n[k][..m]),
            ca: std::array::from_fn(|k| &e.ca[k][1..n]),
            cb: std::array::from_fn(|k| &e.cb[k][..m]),
            force: std::array::from_fn(|k| &self.external.force[k][1..n]),
            moment: std::array::from_fn(|k| &self.external.moment[k][1..n]),
            inv_mass: &self.inv_mass[1..n],
            inv_inertia: std::array::from_fn(|k| &self.inv_inertia[k][1..n]),
        };
        let mut io = NodeIo::free_nodes(&mut self.state);
        crate::over_lanes!(m, |i, T| node_kernel::<T>(&c, &inp, &mut io, i));
    }
}

struct NodeConstants {
    tau: f64,
    decay: f64,
    twice: bool,
    has_moment: bool,
    flight: bool,
    h: f64,
    /// α·½h: precession angle per unit ω₃.
    precession: f64,
}

struct KickInputs<'a> {
    n_here: [&'a [f64]; 3],
    n_before: [&'a [f64]; 3],
    ca: [&'a [f64]; 3],
    cb: [&'a [f64]; 3],
    force: [&'a [f64]; 3],
    moment: [&'a [f64]; 3],
    inv_mass: &'a [f64],
    inv_inertia: [&'a [f64]; 3],
}

/// The state of the free nodes 1..N, index 0 = node 1.
struct NodeIo<'a> {
    p: [&'a mut [f64]; 3],
    r: [&'a mut [f64]; 9],
    v: [&'a mut [f64]; 3],
    w: [&'a mut [f64]; 3],
}

impl<'a> NodeIo<'a> {
    fn free_nodes(st: &'a mut RodState) -> NodeIo<'a> {
        let n = st.nodes();
        let [p0, p1, p2] = &mut st.p;
        let [r0, r1, r2, r3, r4, r5, r6, r7, r8] = &mut st.r;
        let [v0, v1, v2] = &mut st.v;
        let [w0, w1, w2] = &mut st.w;
        NodeIo {
            p: [&mut p0[1..n], &mut p1[1..n], &mut p2[1..n]],
            r: [
                &mut r0[1..n],
                &mut r1[1..n],
                &mut r2[1..n],
                &mut r3[1..n],
                &mut r4[1..n],
                &mut r5[1..n],
                &mut r6[1..n],
                &mut r7[1..n],
                &mut r8[1..n],
            ],
            v: [&mut v0[1..n], &mut v1[1..n], &mut v2[1..n]],
            w: [&mut w0[1..n], &mut w1[1..n], &mut w2[1..n]],
        }
    }
}

#[inline(always)]
fn node_kernel<T: Lane>(c: &NodeConstants, inp: &KickInputs, io: &mut NodeIo, i: usize) {
    let s = T::splat;
    let r: [T; 9] = std::array::from_fn(|k| T::load(io.r[k], i));
    // Rᵀl: the applied moment in the body frame.
    let lb = if c.has_moment {
        let l: [T; 3] = std::array::from_fn(|k| T::load(inp.moment[k], i));
        [
            dot3(r[0], l[0], r[3], l[1], r[6], l[2]),
            dot3(r[1], l[0], r[4], l[1], r[7], l[2]),
            dot3(r[2], l[0], r[5], l[1], r[8], l[2]),
        ]
    } else {
        [s(0.0); 3]
    };
    let (tau, decay) = (s(c.tau), s(c.decay));
    let im = T::load(inp.inv_mass, i);
    let mut w = [s(0.0); 3];
    let mut v = [s(0.0); 3];
    for k in 0..3 {
        let f = T::load(inp.n_here[k], i) - T::load(inp.n_before[k], i) + T::load(inp.force[k], i);
        let a = tau * im * f;
        v[k] = decay.mul_add(T::load(io.v[k], i), a);
        if c.twice {
            v[k] = decay.mul_add(v[k], a);
        }
        v[k].store(io.v[k], i);
        let cp = T::load(inp.ca[k], i) + T::load(inp.cb[k], i) + lb[k];
        let b = tau * T::load(inp.inv_inertia[k], i) * cp;
        w[k] = decay.mul_add(T::load(io.w[k], i), b);
        if c.twice {
            w[k] = decay.mul_add(w[k], b);
        }
        w[k].store(io.w[k], i);
    }
    if !c.flight {
        return;
    }
    // Precession and drift keep |ω| and ω₃, so these two squared angles decide for the whole
    // flight whether the series coefficients are exact.
    let (h, a) = (s(c.h), s(c.precession));
    let phi = a * w[2];
    let theta_sq = h * h * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    let phi_sq = phi * phi;
    let big = theta_sq.max_element().max(phi_sq.max_element());
    if big < SERIES_LIMIT {
        flight::<T>(c, io, i, w, r, series::<T>);
    } else {
        flight_large(c, io, i, T::WIDTH);
    }
}

/// precess(½h) — drift h — precess(½h) for one lane group of nodes with kicked `w` and current
/// `r`; `coeffs` gives (sin θ/θ, (1 − cos θ)/θ²) of θ².
#[inline(always)]
fn flight<T: Lane>(
    c: &NodeConstants,
    io: &mut NodeIo,
    i: usize,
    mut w: [T; 3],
    r: [T; 9],
    coeffs: impl Fn(T) -> (T, T),
) {
    let s = T::splat;
    let (h, a) = (s(c.h), s(c.precession));
    // Precession: rotate (ω₁, ω₂) by φ = a ω₃, sin φ = φ·(sin φ/φ), cos φ = 1 − φ²(1 − cos φ)/φ².
    let phi = a * w[2];
    let (sa, cb) = coeffs(phi * phi);
    let (sn, cs) = (phi * sa, s(1.0) - phi * phi * cb);
    let rot = |w: &mut [T; 3]| {
        let (x, y) = (w[0], w[1]);
        w[0] = diff_of_products(cs, x, sn, y);
        w[1] = sn.mul_add(x, cs * y);
    };
    rot(&mut w);
    for k in 0..3 {
        h.mul_add(T::load(io.v[k], i), T::load(io.p[k], i))
            .store(io.p[k], i);
    }
    // R ← R exp(h ω^) = R (I + A W + B W²), W = (hω)^ (Rodrigues).
    let (x, y, z) = (h * w[0], h * w[1], h * w[2]);
    let (ca, cb) = coeffs(x * x + y * y + z * z);
    let one = s(1.0);
    let e = [
        one - cb * (y * y + z * z),
        -(ca * z) + cb * x * y,
        ca * y + cb * x * z,
        ca * z + cb * x * y,
        one - cb * (x * x + z * z),
        -(ca * x) + cb * y * z,
        -(ca * y) + cb * x * z,
        ca * x + cb * y * z,
        one - cb * (x * x + y * y),
    ];
    for row in 0..3 {
        let (r0, r1, r2) = (r[3 * row], r[3 * row + 1], r[3 * row + 2]);
        dot3(r0, e[0], r1, e[3], r2, e[6]).store(io.r[3 * row], i);
        dot3(r0, e[1], r1, e[4], r2, e[7]).store(io.r[3 * row + 1], i);
        dot3(r0, e[2], r1, e[5], r2, e[8]).store(io.r[3 * row + 2], i);
    }
    rot(&mut w);
    for k in 0..3 {
        w[k].store(io.w[k], i);
    }
}

/// [`flight`] with libm's sin/cos, one node at a time, for rotations beyond the series' range.
/// Out of line: LLVM treats sin/cos as speculatable and would otherwise evaluate them on the
/// fast path too.
#[cold]
#[inline(never)]
fn flight_large(c: &NodeConstants, io: &mut NodeIo, first: usize, count: usize) {
    for i in first..first + count {
        let w = [io.w[0][i], io.w[1][i], io.w[2][i]];
        let r: [f64; 9] = std::array::from_fn(|k| io.r[k][i]);
        flight::<f64>(c, io, i, w, r, so3::rodrigues_coefficients);
    }
}

/// Rodrigues coefficients by series (exact to rounding for t < [`SERIES_LIMIT`]).
#[inline(always)]
fn series<T: Lane>(t: T) -> (T, T) {
    so3::rodrigues_series_lanes(t)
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
    Ok(StepBound {
        omega_max,
        h_limit,
        substeps,
        h: dt / substeps as f64,
    })
}

/// Largest natural angular frequency of the discrete rod linearized at the straight, stress-free
/// configuration: √λ_max of M^{-½} K M^{-½}, K the Hessian of the elastic energy by central
/// differences of its exact gradient (6 DOF per free node: δp, and δθ of R exp(δθ^)).
pub fn max_frequency(model: &RodModel) -> f64 {
    squared_frequencies(model).max().max(0.0).sqrt()
}

/// Every natural angular frequency of the same linearization, ascending (an axisymmetric
/// section's bending modes come in equal pairs; the first is the first bending mode of the rod
/// clamped at its base).
pub fn natural_frequencies(model: &RodModel) -> Vec<f64> {
    let mut w: Vec<f64> = squared_frequencies(model)
        .iter()
        .map(|l| l.max(0.0).sqrt())
        .collect();
    w.sort_by(f64::total_cmp);
    w
}

/// The factor on a rod's lumped mass and rotational inertia per length (not its weight) that
/// gives its grid the continuous rod's lowest bending frequency: (ω_n/ω₀)², with ω_n the
/// grid's (the first of [`natural_frequencies`], as configured) and ω₀ the continuum's by Richardson's
/// extrapolation of the grids of 21 and 41 nodes. The discrete rod's lowest frequency converges
/// as ds² (its differences shrink 4× each halving of ds:
/// docs/decisions/0007-continuum-inertia.md), so ω₀ = ω₄₁ + (ω₄₁ − ω₂₁)/3 (Richardson;
/// Dahlquist & Björck, Numerical Methods, §7.2). The error is the lumped inertia's, not the
/// stiffness's: the grid of 21 nodes sags under gravity within 3e-5 of the continuum
/// (`services/plant/tests/physics.rs`) while its first frequency is 6.6e-4 low, so its first
/// mode's modal mass is (ω₀/ω_n)² too large; a frequency scales as 1/√(mass), and the factor
/// (0.9987 at 21 nodes) corrects it with the weight (so the statics) unchanged. A model of an
/// arm on a coarse grid (the estimator's, the controller's) is off by that much without it.
pub fn continuum_inertia_factor(rod: &RodConfig) -> f64 {
    let on = |nodes: usize| {
        let grid = RodConfig {
            nodes,
            continuum_inertia: false,
            ..rod.clone()
        };
        natural_frequencies(&RodModel::new(&grid))[0]
    };
    let (coarse, fine) = (on(21), on(41));
    let continuum = fine + (fine - coarse) / 3.0;
    let own = match rod.nodes {
        21 => coarse,
        41 => fine,
        n => on(n),
    };
    (own / continuum).powi(2)
}

/// The eigenvalues λ = ω² of M^{-½} K M^{-½} at the straight, stress-free configuration (see
/// [`max_frequency`]).
fn squared_frequencies(model: &RodModel) -> nalgebra::DVector<f64> {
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
                if rc < 3 {
                    loads.force[rc][rn]
                } else {
                    loads.couple[rc - 3][rn]
                }
            })
            .collect::<Vec<f64>>()
    };
    let scale: Vec<f64> = (0..dofs)
        .map(|d| {
            let node = d / 6 + 1;
            let m = if d % 6 < 3 {
                model.mass(node)
            } else {
                model.inertia(node)[d % 3]
            };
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
    sym.symmetric_eigenvalues()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spinning(max_rate: f64) -> Simulator {
        let mut c = Config::default();
        c.sim.gravity = [0.0; 3];
        let mut sim = Simulator::new(&c).expect("valid config");
        let mut st = sim.state().clone();
        for i in 1..c.rod.nodes {
            let x = i as f64 / (c.rod.nodes - 1) as f64;
            st.set_velocity(i, &V3::new(0.1 * x, -0.2 * x, 0.05));
            st.set_angular_velocity(i, &(V3::new(0.3 - x, 0.8 * x, x * x) * max_rate));
        }
        sim.set_state(st);
        sim
    }

    /// A scaled material is the rod of that material: density d (mass, inertia, weight) as a
    /// rod configured with ρ·d; bending b as a rod with E·b whose axial stiffness is put back
    /// (E·A the configured one's), under gravity from a bent start, 200 ticks.
    #[test]
    fn a_scaled_material_is_the_rod_of_that_material() {
        let (b, d) = (0.9, 1.05);
        let mut c = Config::default();
        c.rod.nodes = 11;
        let start = RodState::arc(
            &crate::cosserat::Grid::new(c.rod.length, c.rod.nodes),
            &V3::new(1.0, 0.5, 0.0),
            &V3::zeros(),
        );
        let mut scaled = Simulator::with_state(&c, start.clone()).expect("valid");
        scaled.scale_material(b, d);
        let mut other = c.clone();
        other.rod.density *= d;
        other.rod.youngs_modulus *= b;
        let mut reference = Simulator::with_state(&other, start).expect("valid");
        reference.model.section.k_l.z = scaled.model.section.k_l.z;
        reference.update_loads();
        assert_eq!(scaled.bound().substeps, reference.bound().substeps);
        for _ in 0..200 {
            scaled.step();
            reference.step();
        }
        let mut largest = 0.0f64;
        for i in 1..c.rod.nodes {
            largest =
                largest.max((scaled.state().position(i) - reference.state().position(i)).norm());
        }
        assert!(largest < 1e-12, "positions differ by {largest:.3e} m");
        // and the scale does something: the unscaled rod is elsewhere
        let mut plain = Simulator::with_state(&c, scaled.state().clone()).expect("valid");
        plain.step();
        reference.step();
        let moved = (plain.tip() - reference.tip()).norm();
        assert!(
            moved > 1e-9,
            "the scaled and the unscaled rod step alike ({moved:.3e} m)"
        );
    }

    #[test]
    fn vectorized_series_flight_equals_the_libm_flight() {
        let mut sim = spinning(400.0); // h|ω| ≤ 0.04: series path
        let mut reference = sim.state().clone();
        let (h, n) = (sim.bound.h, sim.model.grid.nodes);
        let c = NodeConstants {
            tau: 0.0,
            decay: 1.0,
            twice: false,
            has_moment: false,
            flight: true,
            h,
            precession: sim.alpha * 0.5 * h,
        };
        sim.node_pass(0.0, false, Some(h)); // a zero kick: the flight alone
        flight_large(&c, &mut NodeIo::free_nodes(&mut reference), 0, n - 1);
        for i in 0..n {
            let dr = (sim.state().rotation(i) - reference.rotation(i)).amax();
            let dw = (sim.state().angular_velocity(i) - reference.angular_velocity(i)).amax();
            assert!(dr < 1e-15 && dw < 1e-12, "node {i}: {dr:e} {dw:e}");
            assert_eq!(sim.state().position(i), reference.position(i));
        }
    }

    #[test]
    fn fast_rotations_take_the_exact_path_and_stay_on_so3() {
        let mut sim = spinning(3000.0); // h|ω| up to 0.3: beyond the series
        let before = sim.state().clone();
        let h = sim.bound.h;
        sim.node_pass(0.0, false, Some(h));
        for i in 1..sim.model.grid.nodes {
            let r = sim.state().rotation(i);
            assert!(so3::orthonormality_error(&r) < 1e-15, "node {i}");
            // The precession keeps |ω| and ω₃; the drift is a rotation by h|ω|.
            let (w0, w1) = (before.angular_velocity(i), sim.state().angular_velocity(i));
            assert!(
                (w0.norm() - w1.norm()).abs() < 1e-12 * w0.norm() && (w0.z - w1.z).abs() < 1e-12
            );
            let turned = so3::angle(&(before.rotation(i).transpose() * r));
            assert!(
                (turned - h * w0.norm()).abs() < 1e-12,
                "node {i}: {turned} vs {}",
                h * w0.norm()
            );
        }
    }
}
