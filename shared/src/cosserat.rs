//! The discrete Cosserat rod: grid, cross-section, strains and the internal loads, shared by the
//! plant (simulation), the controller (feedforward, paper eq. (9)) and the estimator (model).
//!
//! ## Discretization
//! Nodes i = 0..N-1 at s_i = i·ds carry p_i, R_i (and the velocities); node 0 is the clamped base.
//! Edge j joins nodes j and j+1 and carries the strains:
//! - linear strain q_j = ½(R_j + R_{j+1})ᵀ (p_{j+1} - p_j)/ds, i.e. q = Rᵀp_s (paper eq. (1))
//!   read in the mean of the two end frames — second-order accurate, no spurious shear under pure
//!   bending (a one-sided frame would add a shear energy ≈ ds²/(3r²) ≈ 50 % of the bending energy
//!   at the paper's ds);
//! - angular strain κ_j = 2 (Q - Qᵀ)^∨ / ((1 + tr Q) ds) with Q = R_jᵀR_{j+1}: the Cayley
//!   curvature 2 tan(θ/2)·axis/ds of discrete elastic rods (Bergou et al., SIGGRAPH 2008), equal to
//!   u = (RᵀR_s)^∨ (paper eq. (2)) up to a relative O(θ²/12), θ = |u| ds; it needs no
//!   trigonometric function, so neither does its gradient.
//!
//! The elastic energy is V = Σ_j ds [½(q_j-q̄)ᵀK_l(q_j-q̄) + ½(κ_j-ū)ᵀK_a(κ_j-ū)] with the linear
//! constitutive laws of paper eqs. (7)–(8), K_l = diag(G,G,E)A, K_a = diag(E,E,G)J. The nodal loads
//! are its exact negative gradient — forces in the global frame for δp, body-frame couples for the
//! right perturbation R exp(δθ^) — derived below and checked against finite differences of V in the
//! tests (the lever-arm couples are where a gradient written by hand goes wrong).
//! Divided by the node's length weight w_i (ds; ds/2 at the free tip, trapezoidal rule) they are
//! the discrete n_s (force density) and Rᵀ(m_s + p_s × n) (couple density, body frame) of paper
//! eqs. (5)–(6). The free end n(L) = m(L) = 0 holds because no edge lies beyond the tip.

use crate::config::RodConfig;
use crate::lanes::{diff_of_products, dot3, Lane, Real};
pub use crate::rod_state::{zero_columns, RodState};
use nalgebra::{Matrix3, Vector3};

pub type V3 = Vector3<f64>;
pub type M3 = Matrix3<f64>;

/// The grid along the undeformed arc length.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    pub nodes: usize,
    pub length: f64,
    pub ds: f64,
}

impl Grid {
    pub fn new(length: f64, nodes: usize) -> Grid {
        Grid {
            nodes,
            length,
            ds: length / (nodes as f64 - 1.0),
        }
    }

    /// Arc length of node i.
    pub fn s(&self, i: usize) -> f64 {
        i as f64 * self.ds
    }

    /// Length a node stands for (trapezoidal rule): ds inside, ds/2 at the ends.
    pub fn weight(&self, i: usize) -> f64 {
        if i == 0 || i + 1 == self.nodes {
            0.5 * self.ds
        } else {
            self.ds
        }
    }
}

/// Cross-section and material: ρσ, ρJ, K_l, K_a (paper eqs. (5)–(8)) for a solid circular
/// section, J = diag(I, I, 2I), I = πr⁴/4.
#[derive(Clone, Debug, PartialEq)]
pub struct Section {
    pub area: f64,
    /// ρσ, mass per length, kg/m (the inertia's: see `weight_area`).
    pub rho_area: f64,
    /// ρσ of the weight, kg/m: the mass per length gravity pulls on — `rho_area` unless the
    /// grid's lumped inertia is corrected (`rod.continuum_inertia`), which leaves the weight.
    pub weight_area: f64,
    /// Diagonal of ρJ, rotational inertia per length, kg·m.
    pub rho_inertia: V3,
    /// Diagonal of K_l = diag(G, G, E)·A, N.
    pub k_l: V3,
    /// Diagonal of K_a = diag(E, E, G)·J, N·m².
    pub k_a: V3,
}

impl Section {
    /// This section with its bending stiffness (the E·J of K_a's first two entries) and its
    /// density (ρσ and ρJ) multiplied by `bending` and `density`: the two factors of the
    /// material an estimator can learn from the slow shape (`estimator.material`); axial,
    /// shear and torsional stiffness stay.
    pub fn scaled(&self, bending: f64, density: f64) -> Section {
        Section {
            k_a: V3::new(self.k_a.x * bending, self.k_a.y * bending, self.k_a.z),
            rho_area: self.rho_area * density,
            weight_area: self.weight_area * density,
            rho_inertia: self.rho_inertia * density,
            ..self.clone()
        }
    }
}

/// Everything the discrete rod equations need besides the state.
#[derive(Clone, Debug, PartialEq)]
pub struct RodModel {
    pub grid: Grid,
    pub section: Section,
    /// Undeformed linear strain q̄ (straight reference: [0, 0, 1]).
    pub q_bar: V3,
    /// Undeformed angular strain ū (straight reference: 0).
    pub u_bar: V3,
}

impl RodModel {
    pub fn new(rod: &RodConfig) -> RodModel {
        let area = std::f64::consts::PI * rod.radius.powi(2);
        let i = std::f64::consts::PI * rod.radius.powi(4) / 4.0;
        let j = V3::new(i, i, 2.0 * i);
        let (e, g) = (rod.youngs_modulus, rod.shear_modulus);
        let mut model = RodModel {
            grid: Grid::new(rod.length, rod.nodes),
            section: Section {
                area,
                rho_area: rod.density * area,
                weight_area: rod.density * area,
                rho_inertia: j * rod.density,
                k_l: V3::new(g, g, e) * area,
                k_a: V3::new(e * j.x, e * j.y, g * j.z),
            },
            q_bar: V3::new(0.0, 0.0, 1.0),
            u_bar: V3::zeros(),
        };
        if rod.continuum_inertia {
            let f = crate::dynamics::continuum_inertia_factor(rod);
            model.section.rho_area *= f;
            model.section.rho_inertia *= f;
        }
        model
    }

    /// Mass of node i (ρσ·w_i).
    pub fn mass(&self, i: usize) -> f64 {
        self.section.rho_area * self.grid.weight(i)
    }

    /// Diagonal rotational inertia of node i (ρJ·w_i).
    pub fn inertia(&self, i: usize) -> V3 {
        self.section.rho_inertia * self.grid.weight(i)
    }
}

/// Strains (q_j, κ_j) of the edge from node a to node b.
#[inline]
pub fn edge_strains(ds: f64, p_a: &V3, p_b: &V3, r_a: &M3, r_b: &M3) -> (V3, V3) {
    let e = (p_b - p_a) / ds;
    let q = (r_a + r_b).tr_mul(&e) * 0.5;
    let qm = r_a.tr_mul(r_b);
    let (a, b) = skew_and_trace(&qm);
    (q, a * (2.0 / (b * ds)))
}

/// `((Q - Qᵀ)^∨·2, 1 + tr Q)`, the two ingredients of the Cayley curvature.
#[inline]
fn skew_and_trace(q: &M3) -> (V3, f64) {
    (
        V3::new(
            q[(2, 1)] - q[(1, 2)],
            q[(0, 2)] - q[(2, 0)],
            q[(1, 0)] - q[(0, 1)],
        ),
        1.0 + q.trace(),
    )
}

/// Elastic energy V of the discrete rod (module docs).
pub fn elastic_energy(model: &RodModel, state: &RodState) -> f64 {
    let ds = model.grid.ds;
    let s = &model.section;
    (0..model.grid.nodes - 1)
        .map(|j| {
            let (q, k) = edge_strains(
                ds,
                &state.position(j),
                &state.position(j + 1),
                &state.rotation(j),
                &state.rotation(j + 1),
            );
            let dq = q - model.q_bar;
            let dk = k - model.u_bar;
            0.5 * ds * (dq.dot(&s.k_l.component_mul(&dq)) + dk.dot(&s.k_a.component_mul(&dk)))
        })
        .sum()
}

/// Internal (elastic) nodal loads: `loads.force[i] = -∂V/∂p_i` (global frame) and
/// `loads.couple[i] = -∂V/∂θ_i` for R_i exp(θ_i^) (body frame), for every node including the base.
///
/// Derivation, edge from a to b, e = (p_b - p_a)/ds, S = R_a + R_b, Q = R_aᵀR_b:
/// - linear part, n = K_l(q - q̄): ∂V/∂p_b = ½S n = -∂V/∂p_a; perturbing R_a changes q by
///   ½(R_aᵀe)^δθ, so couple_a = ½ ds (R_aᵀe) × n, and likewise couple_b with R_b — the lever arm
///   p_s × n of paper eq. (6), split between the two ends.
/// - angular part, m = K_a(κ - ū), κ = 2a/(b ds), a = (Q-Qᵀ)^∨, b = 1 + tr Q: with the identity
///   x^A + Aᵀx^ = ((tr A·I - A)x)^ (paper, proof of Theorem 1), δa = (tr Q·I - Qᵀ)δθ_b and
///   δb = -aᵀδθ_b, δa = -(tr Q·I - Q)δθ_a and δb = aᵀδθ_a, so
///   couple_a =  (2/b)(tr Q·m - Qᵀm + a(a·m)/b),
///   couple_b = -(2/b)(tr Q·m - Q m  + a(a·m)/b).
///
/// Structure-of-arrays: an edge pass ([`edge_loads`], four edges per SIMD lane group) and a node
/// pass; no allocation.
pub fn internal_loads(model: &RodModel, state: &RodState, loads: &mut Loads) {
    let n = model.grid.nodes;
    edge_loads(model, state, &mut loads.edges);
    let e = &loads.edges;
    for k in 0..3 {
        let (f, c) = (&mut loads.force[k][..n], &mut loads.couple[k][..n]);
        let (en, ca, cb) = (&e.n[k][..n], &e.ca[k][..n], &e.cb[k][..n]);
        f[0] = en[0];
        c[0] = ca[0];
        for i in 1..n {
            // Entries at index n-1 are zero: no edge beyond the free tip, n(L) = m(L) = 0.
            f[i] = en[i] - en[i - 1];
            c[i] = ca[i] + cb[i - 1];
        }
    }
}

/// Per-edge internal loads: the edge's internal force n (global) and its couples on the two end
/// nodes (body frames of those nodes), so that node i receives
/// `force = n[i] - n[i-1]` and `couple = ca[i] + cb[i-1]`. Arrays have one entry per node; the
/// last is zero (the free tip).
#[derive(Clone, Debug)]
pub struct EdgeLoads {
    pub n: [Vec<f64>; 3],
    pub ca: [Vec<f64>; 3],
    pub cb: [Vec<f64>; 3],
}

impl EdgeLoads {
    pub fn new(nodes: usize) -> EdgeLoads {
        EdgeLoads {
            n: zero_columns(nodes),
            ca: zero_columns(nodes),
            cb: zero_columns(nodes),
        }
    }
}

/// The edge pass of [`internal_loads`] (its docs give the derivation).
pub fn edge_loads(model: &RodModel, state: &RodState, out: &mut EdgeLoads) {
    let n = model.grid.nodes;
    let ne = n - 1;
    let c = EdgeConstants {
        inv_ds: 1.0 / model.grid.ds,
        half_ds: 0.5 * model.grid.ds,
        kl: model.section.k_l,
        ka: model.section.k_a,
        qb: model.q_bar,
        ub: model.u_bar,
    };
    let inp = EdgeInputs {
        pa: std::array::from_fn(|k| &state.p[k][..ne]),
        pb: std::array::from_fn(|k| &state.p[k][1..n]),
        ra: std::array::from_fn(|k| &state.r[k][..ne]),
        rb: std::array::from_fn(|k| &state.r[k][1..n]),
    };
    crate::over_lanes!(ne, |j, T| edge_kernel::<T>(&c, &inp, out, j));
    for k in 0..3 {
        out.n[k][ne] = 0.0;
        out.ca[k][ne] = 0.0;
        out.cb[k][ne] = 0.0;
    }
}

struct EdgeConstants {
    inv_ds: f64,
    half_ds: f64,
    kl: V3,
    ka: V3,
    qb: V3,
    ub: V3,
}

struct EdgeInputs<'a> {
    pa: [&'a [f64]; 3],
    pb: [&'a [f64]; 3],
    ra: [&'a [f64]; 9],
    rb: [&'a [f64]; 9],
}

#[inline(always)]
fn edge_kernel<T: Lane>(c: &EdgeConstants, inp: &EdgeInputs, out: &mut EdgeLoads, j: usize) {
    let inv_ds = T::splat(c.inv_ds);
    let e: [T; 3] =
        std::array::from_fn(|k| (T::load(inp.pb[k], j) - T::load(inp.pa[k], j)) * inv_ds);
    let ra: [T; 9] = std::array::from_fn(|k| T::load(inp.ra[k], j));
    let rb: [T; 9] = std::array::from_fn(|k| T::load(inp.rb[k], j));
    let (n, ca, cb) = edge_math(c, &e, &ra, &rb);
    for k in 0..3 {
        n[k].store(&mut out.n[k], j);
        ca[k].store(&mut out.ca[k], j);
        cb[k].store(&mut out.cb[k], j);
    }
}

/// The loads of one edge from its chord e = (p_b − p_a)/ds and end rotations (row-major):
/// internal force n (global) and the couples on its two end nodes (their body frames).
#[inline(always)]
fn edge_math<T: Real>(
    c: &EdgeConstants,
    e: &[T; 3],
    ra: &[T; 9],
    rb: &[T; 9],
) -> ([T; 3], [T; 3], [T; 3]) {
    let s = T::splat;
    let inv_ds = s(c.inv_ds);
    // la = R_aᵀe, lb = R_bᵀe; q = ½(la + lb) = ½ Sᵀe.
    let la = tr_mul(ra, e);
    let lb = tr_mul(rb, e);
    let half = s(0.5);
    let nl: [T; 3] = std::array::from_fn(|k| s(c.kl[k]) * (half * (la[k] + lb[k]) - s(c.qb[k])));
    // Global internal force of the edge: ½ S n.
    let sum: [T; 9] = std::array::from_fn(|k| ra[k] + rb[k]);
    let n_sum = mul(&sum, &nl);
    let n_edge: [T; 3] = std::array::from_fn(|k| half * n_sum[k]);
    // Q = R_aᵀ R_b
    let qm: [T; 9] = std::array::from_fn(|ik| {
        let (i, k) = (ik / 3, ik % 3);
        dot3(ra[i], rb[k], ra[3 + i], rb[3 + k], ra[6 + i], rb[6 + k])
    });
    let av = [qm[7] - qm[5], qm[2] - qm[6], qm[3] - qm[1]];
    let tr = qm[0] + qm[4] + qm[8];
    let inv_b = s(1.0) / (s(1.0) + tr);
    let kf = s(2.0) * inv_b * inv_ds;
    let m: [T; 3] = std::array::from_fn(|k| s(c.ka[k]) * (av[k] * kf - s(c.ub[k])));
    let am = dot3(av[0], m[0], av[1], m[1], av[2], m[2]) * inv_b;
    let common: [T; 3] = std::array::from_fn(|k| m[k].mul_add(tr, av[k] * am));
    let qtm = tr_mul(&qm, &m);
    let qmm = mul(&qm, &m);
    let scale = s(2.0) * inv_b;
    let lca = cross(&la, &nl);
    let lcb = cross(&lb, &nl);
    let half_ds = s(c.half_ds);
    let ca: [T; 3] = std::array::from_fn(|k| half_ds.mul_add(lca[k], scale * (common[k] - qtm[k])));
    let cb: [T; 3] =
        std::array::from_fn(|k| half_ds.mul_add(lcb[k], -(scale * (common[k] - qmm[k]))));
    (n_edge, ca, cb)
}

/// Exact derivatives of one edge's loads (the outputs of [`edge_loads`] for edge j) with respect
/// to the perturbations of its two end nodes: δp_a, δθ_a, δp_b, δθ_b (columns 0–2, 3–5, 6–8,
/// 9–11), R ← R exp(δθ^). Rows: n (0–2), couple on a (3–5), couple on b (6–8). Computed by
/// forward-mode dual numbers through the very kernel the plant integrates, so it is the exact
/// Jacobian of the discrete operator (to rounding), not a separately derived formula.
pub fn edge_jacobian(model: &RodModel, state: &RodState, j: usize) -> [[f64; 12]; 9] {
    use crate::dual::Dual;
    type D = Dual<12>;
    let c = EdgeConstants {
        inv_ds: 1.0 / model.grid.ds,
        half_ds: 0.5 * model.grid.ds,
        kl: model.section.k_l,
        ka: model.section.k_a,
        qb: model.q_bar,
        ub: model.u_bar,
    };
    let (a, b) = (j, j + 1);
    let pa: [D; 3] = std::array::from_fn(|k| D::variable(state.p[k][a], k));
    let pb: [D; 3] = std::array::from_fn(|k| D::variable(state.p[k][b], 6 + k));
    let e: [D; 3] = std::array::from_fn(|k| (pb[k] - pa[k]) * D::constant(c.inv_ds));
    // R exp(δθ^) = R + R δθ^ + O(δθ²): d R/dθ_k = R hat(e_k).
    let seeded = |node: usize, first: usize| -> [D; 9] {
        let r = state.rotation(node);
        let mut out: [D; 9] = std::array::from_fn(|k| D::constant(r[(k / 3, k % 3)]));
        for axis in 0..3 {
            let mut unit = V3::zeros();
            unit[axis] = 1.0;
            let dr = r * crate::so3::hat(&unit);
            for k in 0..9 {
                out[k].d[first + axis] = dr[(k / 3, k % 3)];
            }
        }
        out
    };
    let ra = seeded(a, 3);
    let rb = seeded(b, 9);
    let (n, ca, cb) = edge_math(&c, &e, &ra, &rb);
    let mut jac = [[0.0; 12]; 9];
    for k in 0..3 {
        jac[k] = n[k].d;
        jac[3 + k] = ca[k].d;
        jac[6 + k] = cb[k].d;
    }
    jac
}

/// `Aᵀx` for a row-major 3×3 `A`.
#[inline(always)]
fn tr_mul<T: Real>(a: &[T; 9], x: &[T; 3]) -> [T; 3] {
    [
        dot3(a[0], x[0], a[3], x[1], a[6], x[2]),
        dot3(a[1], x[0], a[4], x[1], a[7], x[2]),
        dot3(a[2], x[0], a[5], x[1], a[8], x[2]),
    ]
}

/// `Ax` for a row-major 3×3 `A`.
#[inline(always)]
fn mul<T: Real>(a: &[T; 9], x: &[T; 3]) -> [T; 3] {
    [
        dot3(a[0], x[0], a[1], x[1], a[2], x[2]),
        dot3(a[3], x[0], a[4], x[1], a[5], x[2]),
        dot3(a[6], x[0], a[7], x[1], a[8], x[2]),
    ]
}

#[inline(always)]
fn cross<T: Real>(a: &[T; 3], b: &[T; 3]) -> [T; 3] {
    [
        diff_of_products(a[1], b[2], a[2], b[1]),
        diff_of_products(a[2], b[0], a[0], b[2]),
        diff_of_products(a[0], b[1], a[1], b[0]),
    ]
}

/// Distributed loads applied to the rod besides the elastic ones, per node, as densities (per
/// unit undeformed length, like f and l of paper eqs. (5)–(6)), global frame: what the controller
/// commands (f_c, l_c) and the environment adds (l_e); held constant over a control tick.
#[derive(Clone, Debug, PartialEq)]
pub struct AppliedLoads {
    /// f_c, N/m, at the start of the tick.
    pub force: [Vec<f64>; 3],
    /// l_e + l_c, N·m/m, at the start of the tick.
    pub moment: [Vec<f64>; 3],
    /// Their rates over the tick (first-order hold: f(τ) = f + ḟτ), N/(m·s) and N·m/(m·s).
    pub force_rate: [Vec<f64>; 3],
    pub moment_rate: [Vec<f64>; 3],
}

impl AppliedLoads {
    pub fn zeros(nodes: usize) -> AppliedLoads {
        AppliedLoads {
            force: zero_columns(nodes),
            moment: zero_columns(nodes),
            force_rate: zero_columns(nodes),
            moment_rate: zero_columns(nodes),
        }
    }

    fn columns_mut(&mut self) -> impl Iterator<Item = &mut Vec<f64>> {
        self.force
            .iter_mut()
            .chain(self.moment.iter_mut())
            .chain(self.force_rate.iter_mut())
            .chain(self.moment_rate.iter_mut())
    }

    /// No load, no rate.
    pub fn clear(&mut self) {
        for c in self.columns_mut() {
            c.fill(0.0);
        }
    }

    /// Takes `other`'s loads and rates (same grid; no allocation, unlike `clone_from`).
    pub fn copy_from(&mut self, other: &AppliedLoads) {
        let theirs = other
            .force
            .iter()
            .chain(&other.moment)
            .chain(&other.force_rate)
            .chain(&other.moment_rate);
        for (mine, theirs) in self.columns_mut().zip(theirs) {
            mine.copy_from_slice(theirs);
        }
    }

    pub fn force(&self, i: usize) -> V3 {
        V3::new(self.force[0][i], self.force[1][i], self.force[2][i])
    }

    pub fn moment(&self, i: usize) -> V3 {
        V3::new(self.moment[0][i], self.moment[1][i], self.moment[2][i])
    }

    pub fn set(&mut self, i: usize, force: &V3, moment: &V3) {
        for k in 0..3 {
            self.force[k][i] = force[k];
            self.moment[k][i] = moment[k];
        }
    }

    pub fn set_rates(&mut self, i: usize, force_rate: &V3, moment_rate: &V3) {
        for k in 0..3 {
            self.force_rate[k][i] = force_rate[k];
            self.moment_rate[k][i] = moment_rate[k];
        }
    }

    /// True if any rate is non-zero (the loads change within the tick).
    pub fn has_rates(&self) -> bool {
        self.force_rate
            .iter()
            .chain(self.moment_rate.iter())
            .any(|c| c.iter().any(|&x| x != 0.0))
    }
}

/// Nodal loads of [`internal_loads`] with the edge scratch it fills, preallocated for one grid.
#[derive(Clone, Debug)]
pub struct Loads {
    /// Generalized nodal force, global frame, N (SoA: x, y, z).
    pub force: [Vec<f64>; 3],
    /// Generalized nodal couple, body frame, N·m.
    pub couple: [Vec<f64>; 3],
    /// The per-edge loads they were assembled from.
    pub edges: EdgeLoads,
}

impl Loads {
    pub fn new(nodes: usize) -> Loads {
        let v = || zero_columns(nodes);
        Loads {
            force: v(),
            couple: v(),
            edges: EdgeLoads::new(nodes),
        }
    }

    pub fn force(&self, i: usize) -> V3 {
        V3::new(self.force[0][i], self.force[1][i], self.force[2][i])
    }

    pub fn couple(&self, i: usize) -> V3 {
        V3::new(self.couple[0][i], self.couple[1][i], self.couple[2][i])
    }

    /// The discrete divergence n_s at node i (force per unit length, global frame): the nodal
    /// force over the node's length weight.
    pub fn force_density(&self, grid: &Grid, i: usize) -> V3 {
        self.force(i) / grid.weight(i)
    }

    /// The discrete Rᵀ(m_s + p_s × n) at node i (couple per unit length, body frame).
    pub fn couple_density(&self, grid: &Grid, i: usize) -> V3 {
        self.couple(i) / grid.weight(i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::so3;

    /// A bent, twisted, stretched and sheared configuration with no symmetry to hide errors.
    fn messy_state(model: &RodModel) -> RodState {
        let mut st = RodState::straight(&model.grid, &V3::zeros(), &M3::identity());
        for i in 0..model.grid.nodes {
            let s = model.grid.s(i);
            st.set_position(
                i,
                &V3::new(
                    0.03 * (7.0 * s).sin(),
                    0.05 * s * s,
                    1.02 * s + 0.01 * (5.0 * s).cos(),
                ),
            );
            st.set_rotation(
                i,
                &so3::exp(&V3::new(
                    0.4 * s + 0.1 * (9.0 * s).sin(),
                    -0.3 * s,
                    0.8 * s * s,
                )),
            );
        }
        st
    }

    #[test]
    fn loads_are_the_exact_gradient_of_the_energy() {
        let mut cfg = Config::default();
        cfg.rod.nodes = 11; // 10 edges: two 4-wide lane groups and two scalar ones
        let model = RodModel::new(&cfg.rod);
        let st = messy_state(&model);
        let n = model.grid.nodes;
        let mut loads = Loads::new(n);
        internal_loads(&model, &st, &mut loads);
        let h = 1e-6;
        let scale = (0..n)
            .map(|i| loads.force(i).amax().max(loads.couple(i).amax()))
            .fold(0.0, f64::max);
        for i in 0..n {
            for k in 0..3 {
                let mut d = V3::zeros();
                d[k] = h;
                let (mut sp, mut sm) = (st.clone(), st.clone());
                sp.set_position(i, &(st.position(i) + d));
                sm.set_position(i, &(st.position(i) - d));
                let g = (elastic_energy(&model, &sp) - elastic_energy(&model, &sm)) / (2.0 * h);
                assert!(
                    (loads.force(i)[k] + g).abs() < 1e-7 * scale,
                    "force node {i} axis {k}"
                );
                let (mut sp, mut sm) = (st.clone(), st.clone());
                sp.set_rotation(i, &(st.rotation(i) * so3::exp(&d)));
                sm.set_rotation(i, &(st.rotation(i) * so3::exp(&(-d))));
                let g = (elastic_energy(&model, &sp) - elastic_energy(&model, &sm)) / (2.0 * h);
                let c = loads.couple(i)[k];
                assert!(
                    (c + g).abs() < 1e-7 * scale,
                    "couple node {i} axis {k}: {c} vs {}",
                    -g
                );
            }
        }
    }

    #[test]
    fn the_edge_jacobian_matches_finite_differences() {
        let mut cfg = Config::default();
        cfg.rod.nodes = 11;
        let model = RodModel::new(&cfg.rod);
        let st = messy_state(&model);
        let h = 1e-6;
        for j in [0usize, 4, 9] {
            let jac = edge_jacobian(&model, &st, j);
            let scale = jac.iter().flatten().fold(0.0f64, |m, x| m.max(x.abs()));
            for col in 0..12 {
                let node = if col < 6 { j } else { j + 1 };
                let mut d = V3::zeros();
                d[col % 3] = h;
                let perturbed = |sign: f64| {
                    let mut s2 = st.clone();
                    if col % 6 < 3 {
                        s2.set_position(node, &(st.position(node) + d * sign));
                    } else {
                        s2.set_rotation(node, &(st.rotation(node) * so3::exp(&(d * sign))));
                    }
                    let mut e = EdgeLoads::new(model.grid.nodes);
                    edge_loads(&model, &s2, &mut e);
                    let mut out = [0.0; 9];
                    for k in 0..3 {
                        out[k] = e.n[k][j];
                        out[3 + k] = e.ca[k][j];
                        out[6 + k] = e.cb[k][j];
                    }
                    out
                };
                let (plus, minus) = (perturbed(1.0), perturbed(-1.0));
                for row in 0..9 {
                    let fd = (plus[row] - minus[row]) / (2.0 * h);
                    let err = (jac[row][col] - fd).abs();
                    assert!(
                        err < 1e-6 * scale,
                        "edge {j} row {row} col {col}: {} vs {fd}",
                        jac[row][col]
                    );
                }
            }
        }
    }

    #[test]
    fn rigid_motions_cost_no_energy_and_load_nothing() {
        let model = RodModel::new(&Config::default().rod);
        let n = model.grid.nodes;
        let rot = so3::exp(&V3::new(0.7, -0.4, 1.9));
        let shift = V3::new(0.3, -2.0, 0.5);
        let st = RodState::straight(&model.grid, &shift, &rot);
        assert!(elastic_energy(&model, &st).abs() < 1e-18);
        let mut loads = Loads::new(n);
        internal_loads(&model, &st, &mut loads);
        for i in 0..n {
            assert!(
                loads.force(i).amax() < 1e-6 && loads.couple(i).amax() < 1e-9,
                "node {i}"
            );
        }
    }

    #[test]
    fn pure_bending_on_an_arc_has_the_continuum_curvature_and_no_shear() {
        // An arc of curvature k about x: p(s) = (0, (1-cos ks)/k, sin(ks)/k)... bent toward +y,
        // R(s) = exp(-k s e_x). Strains must be q = [0,0,1] to O(θ²) and κ = -k e_x to O(θ²/12).
        let model = RodModel::new(&Config::default().rod);
        let k = 2.0;
        let ds = model.grid.ds;
        let pos = |s: f64| V3::new(0.0, (1.0 - (k * s).cos()) / k, (k * s).sin() / k);
        let rot = |s: f64| so3::exp(&V3::new(-k * s, 0.0, 0.0));
        let (q, kappa) = edge_strains(ds, &pos(0.1), &pos(0.1 + ds), &rot(0.1), &rot(0.1 + ds));
        let theta: f64 = k * ds;
        // Mean-frame chord: |chord|/ds·cos(θ/2) = (2 sin(θ/2)/θ)·cos(θ/2) = sin θ/θ.
        assert!(
            (q - V3::new(0.0, 0.0, theta.sin() / theta)).amax() < 1e-14,
            "{q:?}"
        );
        let cayley = 2.0 * (theta / 2.0).tan() / ds;
        assert!(
            (kappa - V3::new(-cayley, 0.0, 0.0)).amax() < 1e-12,
            "{kappa:?}"
        );
        assert!((cayley / k - 1.0).abs() < theta * theta / 10.0);
    }
}
