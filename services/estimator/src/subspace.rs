//! The reduced error subspace (docs/decisions/0001-reduced-error-subspace.md): the estimate is
//! propagated and corrected at the full resolution of the rod, but its *error* is modelled as
//! the linear (hat) interpolation of the errors at a coarser set of control nodes, δx ≈ Φ δz,
//! and only the covariance P_z of δz is carried. Between gain refreshes the covariance takes one
//! Crank–Nicolson step of the frozen linearization over the k ticks instead of a chain of
//! explicit sub-steps (which the stability limit 2/ω_max keeps short); the gain is prolonged
//! by the same interpolation, K = Φ K_z.
//!
//! - Φ = φ ⊗ I: fine free node a's error (δp, δη, δv, δω) is Σ_b φ_ab δz_b, with φ the hat
//!   weights of the two control nodes around it (the clamped base has no state, so its weight
//!   is dropped). With as many control nodes as nodes, φ = I and this is the full covariance
//!   with the implicit step alone.
//! - Galerkin projection with the lumped nodal weights W (the plant's mass and inertia are
//!   ρA·w_a and ρJ·w_a): (φᵀWφ ⊗ I) ż = (φᵀW ⊗ I) A (φ ⊗ I) z, written M_z ż = B_z z. The
//!   least-squares restriction Φ⁺ = (φᵀWφ)⁻¹φᵀW ⊗ I is the same projection (Φ⁺Φ = I).
//! - Crank–Nicolson over τ = k·dt (the trapezoidal rule, A-stable; Padé (1,1) of exp(τA)):
//!   (M_z − τ/2 B_z) z⁺ = (M_z + τ/2 B_z) z, so F_z = (M_z − τ/2 B_z)⁻¹ (M_z + τ/2 B_z) and
//!   P_z⁻ = F_z P_z F_zᵀ + Q_z τ.
//! - Q_z: the projected white acceleration noise Φ⁺ Q Φ⁺ᵀ, scaled so that the trace of its
//!   prolongation Φ Q_z Φᵀ equals the trace of Q (the projection drops the noise orthogonal
//!   to the subspace, which the fine mean still suffers; the trace-matched noise, ≈ ×2 at
//!   ratio 2, is the most accurate and the best calibrated scaling:
//!   docs/decisions/0001-reduced-error-subspace.md).
//! - The update is exact in the compressed space: markers y = (h ⊗ I₃) p + noise (h the
//!   sensor's interpolation weights, [`Observation`]; h = I for a marker at every free node) see
//!   the subspace through H_z = hφ, and with R = σ²I and H_z of full column rank the likelihood
//!   depends on y only through the least-squares fit ν_z = (H_zᵀH_z)⁻¹H_zᵀ ν of the control
//!   positions, whose noise is R_z = σ² (H_zᵀH_z)⁻¹ ⊗ I₃ (expand |ν − H_z δp_z|²/σ²): so
//!   S = P_z[p, p] + R_z is 3M_c × 3M_c, not 3M × 3M. With fewer markers than control nodes
//!   (or H_z rank-deficient) the update is the direct one, S = H_z P_z[p, p] H_zᵀ + σ²I.

use crate::covariance::{CovarianceError, FlushSubnormals, Gain, Posterior};
use crate::linearization::Linearization;
use crate::observation::Observation;
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place_scratch, LltParams};
use faer::linalg::lu::partial_pivoting::factor::{
    lu_in_place, lu_in_place_scratch, PartialPivLuParams,
};
use faer::linalg::lu::partial_pivoting::solve::{solve_in_place, solve_in_place_scratch};
use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::solvers::DenseSolveCore;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Mat, Par, Spec};
use rodloop_shared::so3::hat;

/// The hat weights of fine free node a: up to two (control free node b, φ_ab).
pub(crate) type Weights = [(usize, f64); 2];

/// The control nodes' fine indices: i_c = round(c·M/M_c), c = 0 … M_c (node 0 the base, M_c
/// the tip), strictly increasing for M_c ≤ M.
fn control_indices(m: usize, mc: usize) -> Vec<usize> {
    (0..=mc)
        .map(|c| ((c * m) as f64 / mc as f64).round() as usize)
        .collect()
}

/// φ: for each fine free node a (node a + 1) the linear interpolation between the control
/// nodes around it; a weight on the base (control node 0) is dropped (its error is zero).
pub(crate) fn hat_weights(m: usize, mc: usize) -> Vec<Weights> {
    let at = control_indices(m, mc);
    (0..m)
        .map(|a| {
            let i = a + 1;
            // the first control node at or beyond i
            let c = (1..=mc).find(|&c| at[c] >= i).unwrap_or(mc);
            let (lo, hi) = (at[c - 1], at[c]);
            let t = (i - lo) as f64 / (hi - lo) as f64;
            let upper = (c - 1, t);
            let lower = match c {
                1 => (0, 0.0), // the base: no state, weight 0
                _ => (c - 2, 1.0 - t),
            };
            [upper, lower]
        })
        .collect()
}

/// States of one control node in the reduced state: (δp, δη, δv, δω), contiguous, so that the
/// reduced dynamics are block tridiagonal in these blocks.
const BLOCK: usize = 12;

/// Reduced state index of control free node b's configuration entry k (δp 0–2, δη 3–5).
fn qz(b: usize, k: usize) -> usize {
    BLOCK * b + k
}

/// Reduced state index of control free node b's velocity entry k (δv 0–2, δω 3–5).
fn vz(b: usize, k: usize) -> usize {
    BLOCK * b + 6 + k
}

/// Column j of a column-major matrix as a slice.
fn column(x: faer::MatRef<'_, f64>, j: usize) -> &[f64] {
    x.col(j)
        .try_as_col_major()
        .expect("a column of a Mat is contiguous")
        .as_slice()
}

fn column_mut(x: faer::MatMut<'_, f64>, j: usize) -> &mut [f64] {
    x.col_mut(j)
        .try_as_col_major_mut()
        .expect("a column of a Mat is contiguous")
        .as_slice_mut()
}

/// out = (mass ⊗ I₁₂) x for the reduced mass (tridiagonal M_c × M_c, as its three diagonals
/// per row: (b, b − 1), (b, b), (b, b + 1)), column by column.
fn mass_times(mass: &[[f64; 3]], x: faer::MatRef<'_, f64>, mut out: faer::MatMut<'_, f64>) {
    let mc = mass.len();
    for j in 0..x.ncols() {
        let (src, dst) = (column(x, j), column_mut(out.rb_mut(), j));
        for (b, w) in mass.iter().enumerate() {
            let row = &mut dst[BLOCK * b..BLOCK * (b + 1)];
            let at = |d: usize| &src[BLOCK * d..BLOCK * (d + 1)];
            let mid = at(b);
            for (k, o) in row.iter_mut().enumerate() {
                *o = w[1] * mid[k];
            }
            if b > 0 {
                for (o, v) in row.iter_mut().zip(at(b - 1)) {
                    *o += w[0] * v;
                }
            }
            if b + 1 < mc {
                for (o, v) in row.iter_mut().zip(at(b + 1)) {
                    *o += w[2] * v;
                }
            }
        }
    }
}

/// P_z[p, p] and P_z[η, η] (M_c control free nodes) into `out`.
fn reduced_posterior(mc: usize, p: &Mat<f64>, out: &mut Posterior, tick: Option<u64>) {
    out.tick = tick;
    for j in 0..3 * mc {
        for i in 0..3 * mc {
            let (b, k, c, l) = (i / 3, i % 3, j / 3, j % 3);
            out.position[(i, j)] = p[(qz(b, k), qz(c, l))];
            out.rotation[(i, j)] = p[(qz(b, 3 + k), qz(c, 3 + l))];
        }
    }
}

/// The reduced-subspace covariance with its implicit step (module docs).
pub struct Subspace {
    /// Fine free nodes M, control free nodes M_c; n_z = 12 M_c.
    m: usize,
    mc: usize,
    phi: Vec<Weights>,
    /// Lumped nodal weights W_a (1 inside, ½ at the tip: the plant's mass and inertia ratios).
    weights: Vec<f64>,
    /// (φᵀWφ), M_c × M_c: the reduced mass (tridiagonal), and its three diagonals per row.
    mass: Mat<f64>,
    mass_bands: Vec<[f64; 3]>,
    /// σ⁻² R_z, r × r: (H_zᵀH_z)⁻¹ compressed, I direct (the update's noise shape).
    r_shape: Mat<f64>,
    /// The update's measurement over the control positions, r × M_c: `None` for the identity
    /// (compressed: r = M_c), H_z direct (r = markers).
    meas: Option<Mat<f64>>,
    /// Rows r of the update (3 entries each).
    rows: usize,
    /// The trace-matched projected white-noise shape, M_c × M_c.
    q_shape: Mat<f64>,
    /// P_z.
    pub p: Mat<f64>,
    /// M_z ∓ τ/2 B_z of the dense reference step ([`Subspace::predict_dense`]); `rhs` becomes
    /// F_z there, and is the block step's second n_z × n_z buffer.
    lhs: Mat<f64>,
    rhs: Mat<f64>,
    /// The block-tridiagonal step: per control node b the blocks (b, b − 1), (b, b), (b, b + 1)
    /// of A = M_z − τ/2 B_z; the block LU's L_b, D_b⁻¹ and its back-substitution row
    /// [D_b⁻¹ | −D_b⁻¹A_{b,b+1}] (one product per block of the back substitution, not two:
    /// faer's small products cost by the call as much as by the FLOP); 12 × 12 and 12 × n_z
    /// work space.
    a: Vec<[Mat<f64>; 3]>,
    l_blocks: Vec<Mat<f64>>,
    d_inv: Vec<Mat<f64>>,
    back_rows: Vec<Mat<f64>>,
    blk: Mat<f64>,
    strip: Mat<f64>,
    blk_perm: Vec<usize>,
    blk_perm_inv: Vec<usize>,
    /// B_z (assembled per refresh).
    b: Mat<f64>,
    tmp: Mat<f64>,
    perm: Vec<usize>,
    perm_inv: Vec<usize>,
    gain: Gain,
    /// The downdate's own copy of W_z = P_z⁻[:, p] and L (see `Covariance::factor`).
    wt: Mat<f64>,
    lt: Mat<f64>,
    scratch: MemBuffer,
}

impl Subspace {
    /// A subspace of `control_nodes` nodes (the base among them) for a rod of M = `free_nodes`
    /// free nodes, its P_z the trace-matched projection of the fine `p0` (n × n), measured by
    /// the markers of `obs` (`None`: one at every free node).
    ///
    /// One body on purpose: the interpolation Φ, its least-squares inverse, the projected P_z and
    /// the markers' H_z are built together from the same node maps; split, each part would need
    /// all of them as arguments.
    pub fn new(
        free_nodes: usize,
        control_nodes: usize,
        p0: &Mat<f64>,
        obs: Option<&Observation>,
    ) -> Subspace {
        let m = free_nodes;
        let mc = control_nodes.saturating_sub(1).clamp(1, m);
        let nz = 12 * mc;
        let phi = hat_weights(m, mc);
        let mut weights = vec![1.0; m];
        weights[m - 1] = 0.5;
        // φ as a dense M × M_c matrix for the one-off set-up products
        let phi_d = Mat::<f64>::from_fn(m, mc, |a, b| {
            phi[a].iter().filter(|(c, _)| *c == b).map(|(_, w)| w).sum()
        });
        let wphi = Mat::<f64>::from_fn(m, mc, |a, b| weights[a] * phi_d[(a, b)]);
        let mass = phi_d.transpose() * &wphi;
        // H_z = hφ, markers × M_c (module docs)
        let hz = match obs {
            None => phi_d.clone(),
            Some(o) => Mat::<f64>::from_fn(o.markers_count(), mc, |j, b| {
                o.entries(j).iter().map(|&(a, w)| w * phi_d[(a, b)]).sum()
            }),
        };
        let gram = hz.transpose() * &hz;
        let inverse = |x: &Mat<f64>| x.partial_piv_lu().inverse();
        let mass_inv = inverse(&mass);
        // compressed when H_z has full column rank, well conditioned (λ_min of H_zᵀH_z above
        // 1e-8 λ_max); else the direct update
        let compressed = hz.nrows() >= mc
            && gram
                .self_adjoint_eigenvalues(faer::Side::Lower)
                .ok()
                .is_some_and(|l| {
                    let (lo, hi) = (l[0], l[l.len() - 1]);
                    lo > 1e-8 * hi && lo > 0.0
                });
        let (r_shape, meas, restrict) = match compressed {
            true => {
                let r_shape = inverse(&gram);
                // ν_z = (H_zᵀH_z)⁻¹H_zᵀ ν, M_c × markers
                let restrict = &r_shape * hz.transpose();
                (r_shape, None, Some(restrict))
            }
            false => (Mat::<f64>::identity(hz.nrows(), hz.nrows()), Some(hz), None),
        };
        let rows = r_shape.nrows();
        // the restriction Φ⁺ = (φᵀWφ)⁻¹φᵀW, M_c × M
        let restrict_w = &mass_inv * wphi.transpose();
        // projected white noise (φᵀWφ)⁻¹φᵀW²φ(φᵀWφ)⁻¹, scaled so tr(φ Q_z φᵀ) = tr(I_M) = M
        let q0 = &restrict_w * restrict_w.transpose();
        let prolonged = &phi_d * &q0 * phi_d.transpose();
        let trace = (0..m).map(|a| prolonged[(a, a)]).sum::<f64>();
        let q_shape = q0 * (m as f64 / trace);
        // P_z = Φ⁺ P₀ Φ⁺ᵀ, each of the four kinds (p, η, v, ω) scaled to its fine trace
        let (n, nzs) = (12 * m, nz);
        // fine index xi: (config | velocity) half, node a, entry kx; reduced zi: node b, half, kz
        let big_r = Mat::<f64>::from_fn(nzs, n, |zi, xi| {
            let (half_z, half_x) = ((zi % BLOCK) / 6, xi / (6 * m));
            let (b, kz) = (zi / BLOCK, zi % 6);
            let (a, kx) = ((xi % (6 * m)) / 6, xi % 6);
            if half_z == half_x && kz == kx {
                restrict_w[(b, a)]
            } else {
                0.0
            }
        });
        let mut p = &big_r * p0 * big_r.transpose();
        let big_phi = Mat::<f64>::from_fn(n, nzs, |xi, zi| {
            let (half_z, half_x) = ((zi % BLOCK) / 6, xi / (6 * m));
            let (b, kz) = (zi / BLOCK, zi % 6);
            let (a, kx) = ((xi % (6 * m)) / 6, xi % 6);
            if half_z == half_x && kz == kx {
                phi_d[(a, b)]
            } else {
                0.0
            }
        });
        let back = &big_phi * &p * big_phi.transpose();
        // p, η, v, ω: 0–3, of a fine and of a reduced index
        let kind = |i: usize| 2 * (i / (6 * m)) + (i % 6) / 3;
        let kind_z = |i: usize| 2 * ((i % BLOCK) / 6) + (i % 6) / 3;
        let mut scale = [1.0f64; 4];
        for (kd, s) in scale.iter_mut().enumerate() {
            let fine: f64 = (0..n).filter(|&i| kind(i) == kd).map(|i| p0[(i, i)]).sum();
            let coarse: f64 = (0..n)
                .filter(|&i| kind(i) == kd)
                .map(|i| back[(i, i)])
                .sum();
            if coarse > 0.0 && fine > 0.0 {
                *s = (fine / coarse).sqrt();
            }
        }
        for j in 0..nzs {
            for i in 0..nzs {
                p[(i, j)] *= scale[kind_z(i)] * scale[kind_z(j)];
            }
        }
        let m3 = 3 * rows;
        let req = StackReq::any_of(&[
            cholesky_in_place_scratch::<f64>(m3, Par::Seq, Spec::<LltParams, f64>::default()),
            lu_in_place_scratch::<usize, f64>(
                nz,
                nz,
                Par::Seq,
                Spec::<PartialPivLuParams, f64>::default(),
            ),
            solve_in_place_scratch::<usize, f64>(nz, nz, Par::Seq),
        ]);
        Subspace {
            m,
            mc,
            phi,
            weights,
            mass_bands: (0..mc)
                .map(|b| {
                    let at = |d: usize| if d < mc { mass[(b, d)] } else { 0.0 };
                    [at(b.wrapping_sub(1)), at(b), at(b + 1)]
                })
                .collect(),
            mass,
            r_shape,
            meas,
            rows,
            q_shape,
            p,
            lhs: Mat::zeros(nz, nz),
            rhs: Mat::zeros(nz, nz),
            a: (0..mc)
                .map(|_| [(); 3].map(|_| Mat::zeros(BLOCK, BLOCK)))
                .collect(),
            l_blocks: (0..mc).map(|_| Mat::zeros(BLOCK, BLOCK)).collect(),
            d_inv: (0..mc).map(|_| Mat::zeros(BLOCK, BLOCK)).collect(),
            back_rows: (0..mc)
                .map(|b| Mat::zeros(BLOCK, if b + 1 < mc { 2 * BLOCK } else { BLOCK }))
                .collect(),
            blk: Mat::zeros(BLOCK, BLOCK),
            strip: Mat::zeros(BLOCK, nz),
            blk_perm: vec![0; BLOCK],
            blk_perm_inv: vec![0; BLOCK],
            b: Mat::zeros(nz, nz),
            tmp: Mat::zeros(nz, nz),
            perm: vec![0; nz],
            perm_inv: vec![0; nz],
            gain: match restrict {
                Some(t) => Gain::compressed(m, t),
                None => {
                    let mut g = Gain::with_rows(m, m3);
                    g.posterior = Posterior::reduced(mc);
                    g
                }
            },
            wt: Mat::zeros(nz, m3),
            lt: Mat::zeros(m3, m3),
            scratch: MemBuffer::new(req),
        }
    }

    /// A gain buffer of this form's shape (fine W rows, compressed measurements).
    pub fn new_gain(&self) -> Gain {
        self.gain.clone()
    }

    /// Reduced error states n_z = 12 M_c.
    pub fn states(&self) -> usize {
        12 * self.mc
    }

    /// Control free nodes M_c.
    pub fn control_free_nodes(&self) -> usize {
        self.mc
    }

    /// B_z = (φᵀW ⊗ I) A (φ ⊗ I) of the linearization (module docs), A's rows per fine node:
    /// δṗ = δv, δη̇ = −ω^δη + δω, (δv̇, δω̇) = Σ coupling·(δp, δη)_nbr + (0, G δω).
    fn assemble(&mut self, lin: &Linearization) {
        self.b.fill(0.0);
        let m = self.m;
        for a in 0..m {
            let wa = self.weights[a];
            let minus_w_hat = -hat(&lin.omega[a]);
            let gyro = &lin.gyro[a];
            for &(bi, fb) in &self.phi[a] {
                if fb == 0.0 {
                    continue;
                }
                for &(di, fd) in &self.phi[a] {
                    if fd == 0.0 {
                        continue;
                    }
                    let w = fb * wa * fd;
                    for r in 0..3 {
                        let (qr, vr) = (qz(bi, r), vz(bi, r));
                        self.b[(qr, vz(di, r))] += w;
                        self.b[(qr + 3, vz(di, r + 3))] += w;
                        for c in 0..3 {
                            self.b[(qr + 3, qz(di, 3 + c))] += w * minus_w_hat[(r, c)];
                            self.b[(vr + 3, vz(di, 3 + c))] += w * gyro[(r, c)];
                        }
                    }
                }
                for jj in 0..3 {
                    let Some(j) = (a + jj).checked_sub(1).filter(|&j| j < m) else {
                        continue;
                    };
                    let block = &lin.coupling[a][jj];
                    for &(di, fd) in &self.phi[j] {
                        if fd == 0.0 {
                            continue;
                        }
                        let w = fb * wa * fd;
                        for r in 0..6 {
                            let row = vz(bi, r);
                            for c in 0..6 {
                                self.b[(row, qz(di, c))] += w * block[(r, c)];
                            }
                        }
                    }
                }
            }
        }
    }

    /// P_z⁻ = F_z P_z F_zᵀ + Q_z τ over τ (the k ticks between refreshes), F_z = A⁻¹A⁺ the
    /// Crank–Nicolson step of the linearization `lin` (module docs), A = M_z − τ/2 B_z,
    /// A⁺ = M_z + τ/2 B_z; `q` = (q_v, q_ω).
    ///
    /// F_z is never formed. A⁺ = 2M_z − A, so F_z = 2A⁻¹M_z − I and (M_z, P_z symmetric)
    /// F_z P_z F_zᵀ = 4 A⁻¹M_zP_zM_zA⁻ᵀ − 2A⁻¹M_zP_z − 2P_zM_zA⁻ᵀ + P_z = 4Hᵀ − 2G − 2Gᵀ + P_z
    /// with G = A⁻¹(M_zP_z) and H = A⁻¹(M_zGᵀ): two solves with A and products with the
    /// scalar-tridiagonal M_z = (φᵀWφ) ⊗ I₁₂. A is block tridiagonal in the control nodes'
    /// 12-state blocks (the hat weights of a fine node touch two neighbouring control nodes, and
    /// the rod couples only neighbouring fine nodes, which lie in the same or the neighbouring
    /// span); its solves are the block LU without pivoting between blocks (Golub & Van Loan,
    /// *Matrix Computations*, §4.5.1), with partial pivoting inside each 12 × 12 diagonal block:
    /// ≈ 2 · 3M_c · 2·12²·n_z FLOPs against the dense 5.7 n_z³ (`tests`: the same P_z⁻ as
    /// [`Subspace::predict_dense`]).
    pub fn predict(&mut self, lin: &Linearization, tau: f64, q: (f64, f64)) {
        let _ftz = FlushSubnormals::new();
        self.assemble(lin);
        let (mc, nz) = (self.mc, self.states());
        let c = 0.5 * tau;
        // the blocks of A (slot 0: (b, b − 1), 1: (b, b), 2: (b, b + 1))
        for b in 0..mc {
            for (slot, d) in [(0, b.wrapping_sub(1)), (1, b), (2, b + 1)] {
                if d >= mc {
                    self.a[b][slot].fill(0.0);
                    continue;
                }
                let mbd = self.mass[(b, d)];
                for j in 0..BLOCK {
                    for i in 0..BLOCK {
                        let cb = c * self.b[(BLOCK * b + i, BLOCK * d + j)];
                        let m = if i == j { mbd } else { 0.0 };
                        self.a[b][slot][(i, j)] = m - cb;
                    }
                }
            }
        }
        self.factor_blocks();
        // tmp = G = A⁻¹ (M P)
        mass_times(&self.mass_bands, self.p.as_ref(), self.tmp.as_mut());
        Self::solve_blocks(
            &self.l_blocks,
            &self.back_rows,
            &mut self.strip,
            self.tmp.as_mut(),
        );
        // lhs = Gᵀ, rhs = H = A⁻¹ (M Gᵀ), b = Hᵀ (B_z is in A's blocks now)
        self.lhs.as_mut().copy_from(self.tmp.as_ref().transpose());
        mass_times(&self.mass_bands, self.lhs.as_ref(), self.rhs.as_mut());
        Self::solve_blocks(
            &self.l_blocks,
            &self.back_rows,
            &mut self.strip,
            self.rhs.as_mut(),
        );
        self.b.as_mut().copy_from(self.rhs.as_ref().transpose());
        // P⁻ = 4Hᵀ − 2G − 2Gᵀ + P, column by column
        for j in 0..nz {
            let p = column_mut(self.p.as_mut(), j);
            let (ht, g, gt) = (
                column(self.b.as_ref(), j),
                column(self.tmp.as_ref(), j),
                column(self.lhs.as_ref(), j),
            );
            for (((p, ht), g), gt) in p.iter_mut().zip(ht).zip(g).zip(gt) {
                *p += 4.0 * ht - 2.0 * (g + gt);
            }
        }
        self.add_noise(tau, q);
    }

    /// The block LU of A: D_0 = A_00, L_b = A_{b,b−1} D_{b−1}⁻¹, D_b = A_bb − L_b A_{b−1,b}; the
    /// D_b inverted (partial pivoting inside the block).
    fn factor_blocks(&mut self) {
        let mc = self.mc;
        for b in 0..mc {
            self.blk.as_mut().copy_from(self.a[b][1].as_ref());
            if b > 0 {
                matmul(
                    self.l_blocks[b].as_mut(),
                    Accum::Replace,
                    self.a[b][0].as_ref(),
                    self.d_inv[b - 1].as_ref(),
                    1.0,
                    Par::Seq,
                );
                matmul(
                    self.blk.as_mut(),
                    Accum::Add,
                    self.l_blocks[b].as_ref(),
                    self.a[b - 1][2].as_ref(),
                    -1.0,
                    Par::Seq,
                );
            }
            let stack = MemStack::new(&mut self.scratch);
            let (_, perm) = lu_in_place(
                self.blk.as_mut(),
                &mut self.blk_perm,
                &mut self.blk_perm_inv,
                Par::Seq,
                stack,
                Default::default(),
            );
            let inv = &mut self.d_inv[b];
            inv.fill(0.0);
            for i in 0..BLOCK {
                inv[(i, i)] = 1.0;
            }
            solve_in_place(
                self.blk.as_ref(),
                self.blk.as_ref(),
                perm,
                inv.as_mut(),
                Par::Seq,
                stack,
            );
            // the back-substitution row [D_b⁻¹ | −D_b⁻¹ A_{b,b+1}]
            let row = &mut self.back_rows[b];
            row.as_mut().subcols_mut(0, BLOCK).copy_from(inv.as_ref());
            if b + 1 < mc {
                matmul(
                    row.as_mut().subcols_mut(BLOCK, BLOCK),
                    Accum::Replace,
                    inv.as_ref(),
                    self.a[b][2].as_ref(),
                    -1.0,
                    Par::Seq,
                );
            }
        }
    }

    /// x ← A⁻¹ x for the block LU of [`Subspace::factor_blocks`]: forward, x_b −= L_b x_{b−1};
    /// back, x_b = D_b⁻¹ x_b − D_b⁻¹A_{b,b+1} x_{b+1} (one product of the back row with the
    /// rows of x_b and x_{b+1}).
    fn solve_blocks(
        l_blocks: &[Mat<f64>],
        back_rows: &[Mat<f64>],
        strip: &mut Mat<f64>,
        mut x: faer::MatMut<'_, f64>,
    ) {
        let mc = l_blocks.len();
        for b in 1..mc {
            let (top, bottom) = x.rb_mut().split_at_row_mut(BLOCK * b);
            matmul(
                bottom.subrows_mut(0, BLOCK),
                Accum::Add,
                l_blocks[b].as_ref(),
                top.rb().subrows(BLOCK * (b - 1), BLOCK),
                -1.0,
                Par::Seq,
            );
        }
        for b in (0..mc).rev() {
            let width = back_rows[b].ncols();
            matmul(
                strip.as_mut(),
                Accum::Replace,
                back_rows[b].as_ref(),
                x.rb().subrows(BLOCK * b, width),
                1.0,
                Par::Seq,
            );
            x.rb_mut()
                .subrows_mut(BLOCK * b, BLOCK)
                .copy_from(strip.as_ref());
        }
    }

    /// P_z += Q_z τ on the velocity blocks (the lower triangle), then mirrored.
    fn add_noise(&mut self, tau: f64, q: (f64, f64)) {
        let mc = self.mc;
        for b in 0..mc {
            for d in 0..=b {
                let s = self.q_shape[(b, d)] * tau;
                for k in 0..3 {
                    let (vb, vd) = (vz(b, k), vz(d, k));
                    self.p[(vb, vd)] += q.0 * s;
                    self.p[(vb + 3, vd + 3)] += q.1 * s;
                }
            }
        }
        crate::covariance::mirror_lower(&mut self.p);
    }

    /// [`Subspace::predict`] with dense algebra: the LU of the n_z × n_z A = M_z − τ/2 B_z,
    /// F_z = A⁻¹A⁺ for n_z right sides, then F_z P_z F_zᵀ (≈ 5.7 n_z³ FLOPs). The reference the
    /// block-tridiagonal step is tested against.
    pub fn predict_dense(&mut self, lin: &Linearization, tau: f64, q: (f64, f64)) {
        let _ftz = FlushSubnormals::new();
        self.assemble(lin);
        let (mc, nz) = (self.mc, self.states());
        let c = 0.5 * tau;
        // M_z ∓ c B_z, M_z = (φᵀWφ) ⊗ I₁₂
        for j in 0..nz {
            for i in 0..nz {
                let bij = c * self.b[(i, j)];
                self.lhs[(i, j)] = -bij;
                self.rhs[(i, j)] = bij;
            }
        }
        for b in 0..mc {
            for d in 0..mc {
                let mbd = self.mass[(b, d)];
                if mbd == 0.0 {
                    continue;
                }
                for k in 0..6 {
                    for (i, j) in [(qz(b, k), qz(d, k)), (vz(b, k), vz(d, k))] {
                        self.lhs[(i, j)] += mbd;
                        self.rhs[(i, j)] += mbd;
                    }
                }
            }
        }
        let stack = MemStack::new(&mut self.scratch);
        let (_, perm) = lu_in_place(
            self.lhs.as_mut(),
            &mut self.perm,
            &mut self.perm_inv,
            Par::Seq,
            stack,
            Default::default(),
        );
        solve_in_place(
            self.lhs.as_ref(),
            self.lhs.as_ref(),
            perm,
            self.rhs.as_mut(),
            Par::Seq,
            stack,
        );
        // rhs = F_z; P_z ← F_z P_z F_zᵀ (the lower triangle, then mirrored)
        matmul(
            self.tmp.as_mut(),
            Accum::Replace,
            self.rhs.as_ref(),
            self.p.as_ref(),
            1.0,
            Par::Seq,
        );
        triangular::matmul(
            self.p.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Replace,
            self.tmp.as_ref(),
            BlockStructure::Rectangular,
            self.rhs.as_ref().transpose(),
            BlockStructure::Rectangular,
            1.0,
            Par::Seq,
        );
        self.add_noise(tau, q);
    }

    /// The gain factors of P_z⁻: W_z = P_z⁻[:, p] Gᵀ, L Lᵀ = G P_z⁻[p, p] Gᵀ + σ² N ⊗ I₃ (G = I,
    /// N = (H_zᵀH_z)⁻¹ compressed; G = H_z, N = I direct), and the gain's fine W = Φ W_z.
    pub fn factor(&mut self, r: f64) -> Result<(), CovarianceError> {
        let _ftz = FlushSubnormals::new();
        let (m, mc) = (self.m, self.mc);
        let m3 = 3 * self.rows;
        for j in 0..m3 {
            let (i, k) = (j / 3, j % 3);
            let mut col = self.wt.as_mut().col_mut(j);
            match &self.meas {
                None => col.copy_from(self.p.as_ref().col(qz(i, k))),
                Some(g) => {
                    col.fill(0.0);
                    for b in 0..mc {
                        let w = g[(i, b)];
                        if w != 0.0 {
                            let pc = self.p.as_ref().col(qz(b, k));
                            for (x, y) in col.rb_mut().iter_mut().zip(pc.iter()) {
                                *x += w * y;
                            }
                        }
                    }
                }
            }
        }
        for j in 0..m3 {
            for i in 0..m3 {
                let (a, k) = (i / 3, i % 3);
                self.lt[(i, j)] = match &self.meas {
                    None => self.wt[(qz(a, k), j)],
                    Some(g) => (0..mc).map(|b| g[(a, b)] * self.wt[(qz(b, k), j)]).sum(),
                };
            }
        }
        for b in 0..self.rows {
            for d in 0..self.rows {
                let s = r * self.r_shape[(b, d)];
                if s != 0.0 {
                    for k in 0..3 {
                        self.lt[(3 * b + k, 3 * d + k)] += s;
                    }
                }
            }
        }
        crate::covariance::cholesky(&mut self.lt, &mut self.scratch)?;
        let g = &mut self.gain;
        g.l.copy_from(&self.lt);
        // fine W = Φ W_z: row (a, kind k) = Σ_b φ_ab W_z row (b, k)
        for j in 0..m3 {
            let src = self.wt.col(j);
            let mut dst = g.w.as_mut().col_mut(j);
            for a in 0..m {
                for k in 0..6 {
                    let (mut q, mut v) = (0.0, 0.0);
                    for &(b, f) in &self.phi[a] {
                        q += f * src[qz(b, k)];
                        v += f * src[vz(b, k)];
                    }
                    dst[6 * a + k] = q;
                    dst[6 * m + 6 * a + k] = v;
                }
            }
        }
        Ok(())
    }

    /// The gain for the k ticks between refreshes, from P_z⁻: each of those ticks corrects the
    /// estimate with it, so the covariance must see k measurements, not one. k updates with the
    /// same H and R on a frozen P⁻ are one update with R/k (information adds: P⁻¹ + k HᵀR⁻¹H);
    /// the gain handed over is the one of the interval's middle tick, after j = ⌊k/2⌋ of them:
    /// K_j = P_{j+1} HᵀR⁻¹ = (P⁻¹ + (j+1) HᵀR⁻¹H)⁻¹ HᵀR⁻¹ = K'/(j + 1), K' the gain of P⁻
    /// itself with R/(j + 1) — one factorization, no downdate. P_z is left at P_z⁻ (see
    /// [`Subspace::downdate_interval`]).
    pub fn factor_interval(&mut self, r: f64, every: usize) -> Result<(), CovarianceError> {
        let j = (every / 2) as f64;
        self.factor(r / (j + 1.0))?;
        if j > 0.0 {
            let scale = 1.0 / (j + 1.0);
            for c in 0..self.gain.w.ncols() {
                for x in self.gain.w.as_mut().col_mut(c).iter_mut() {
                    *x *= scale;
                }
            }
        }
        Ok(())
    }

    /// P_z after the k measurements of the interval: one update with R/k (see
    /// [`Subspace::factor_interval`]; the gain buffers are reused, the gain was handed over).
    pub fn downdate_interval(&mut self, r: f64, every: usize) -> Result<(), CovarianceError> {
        if every > 1 {
            self.factor(r / every as f64)?;
        }
        self.downdate();
        Ok(())
    }

    /// P_z's position and rotation blocks, as P_z is now, into `out` ([`Posterior::reduced`]),
    /// labelled as tick `tick`'s.
    pub fn posterior_into(&self, out: &mut Posterior, tick: Option<u64>) {
        reduced_posterior(self.mc, &self.p, out, tick);
    }

    /// Keeps P_z as tick `tick`'s posterior in the gain buffer the next factorization fills
    /// (see `Covariance::keep_posterior`).
    pub fn keep_posterior(&mut self, tick: Option<u64>) {
        reduced_posterior(self.mc, &self.p, &mut self.gain.posterior, tick);
    }

    /// The hat weights φ of the fine free nodes (module docs).
    pub(crate) fn weights_phi(&self) -> &[Weights] {
        &self.phi
    }

    /// See `Covariance::swap_gain`.
    pub fn swap_gain(&mut self, other: &mut Gain) {
        std::mem::swap(&mut self.gain, other);
    }

    /// P_z ← P_z − (W_z L⁻ᵀ)(W_z L⁻ᵀ)ᵀ with the factors of the last [`Subspace::factor`].
    pub fn downdate(&mut self) {
        crate::covariance::downdate(&mut self.p, &mut self.wt, &self.lt);
    }

    /// FLOPs of one refresh cycle (by the structure above; a multiply-add is 2): B_z assembly;
    /// the block-tridiagonal step ([`Subspace::predict`]: A⁺P_zA⁺ᵀ and the two solves, each
    /// ≈ (3M_c − 2) blocks of 2·12²·n_z, and the block LU, ≈ 6.7·12³ per block); the Cholesky of
    /// S (m³/3, m = 3(M_c)), W_z L⁻ᵀ (n_z m²), the downdate's lower triangle (n_z² m), the
    /// prolongation Φ W_z (8 · n_fine · m). With k = `every` > 1 the interval takes two
    /// factorizations and one downdate ([`Subspace::factor_interval`],
    /// [`Subspace::downdate_interval`]). For the sensor at every free node (compressed, m = 3M_c).
    pub fn refresh_flops(free_nodes: usize, control_nodes: usize, every: usize) -> f64 {
        let mc = control_nodes.saturating_sub(1).clamp(1, free_nodes) as f64;
        let (n, m3, fine) = (12.0 * mc, 3.0 * mc, 12.0 * free_nodes as f64);
        let assemble = free_nodes as f64 * 4.0 * (2.0 * 36.0 + 3.0 * 2.0 * 36.0 * 2.0);
        let blocks = (3.0 * mc - 2.0).max(1.0);
        let step = 4.0 * blocks * 2.0 * 144.0 * n + mc * 6.7 * 1728.0;
        let factors = if every > 1 { 2.0 } else { 1.0 };
        assemble
            + step
            + factors * (m3 * m3 * m3 / 3.0 + 8.0 * fine * m3)
            + (n * m3 * m3 + n * n * m3)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hat_weights_interpolate_and_keep_the_control_nodes() {
        for (m, mc) in [(20usize, 10usize), (20, 7), (80, 10), (5, 5)] {
            let phi = hat_weights(m, mc);
            let at = control_indices(m, mc);
            // a linear function of the node index is reproduced exactly (the base at 0)
            for (a, w) in phi.iter().enumerate() {
                let value: f64 = w.iter().map(|(b, f)| f * at[b + 1] as f64).sum();
                assert!(
                    (value - (a + 1) as f64).abs() < 1e-12,
                    "m {m} mc {mc} a {a}"
                );
            }
            // a control node's own fine node is that control node alone
            for c in 1..=mc {
                let w = &phi[at[c] - 1];
                assert!(w.contains(&(c - 1, 1.0)), "m {m} mc {mc} c {c}: {w:?}");
            }
        }
    }
}

#[cfg(test)]
mod marker_tests {
    use super::*;
    use crate::covariance::{Covariance, Walk};
    use crate::linearization::linearize;
    use rodloop_shared::config::Config;
    use rodloop_shared::cosserat::{AppliedLoads, Grid, RodModel, RodState, V3};

    /// With φ = I: the dense covariance's index of reduced index `zi` (the dense filter orders
    /// all configurations before all velocities, the subspace node by node).
    fn fine(zi: usize, m: usize) -> usize {
        let (b, half, k) = (zi / BLOCK, (zi % BLOCK) / 6, zi % 6);
        half * 6 * m + 6 * b + k
    }

    /// The block-tridiagonal Crank–Nicolson step gives the P_z⁻ of the dense LU of the whole
    /// n_z × n_z system, on a bent, spinning rod (couplings, gyroscopic and −ω^ terms all
    /// present), for a subspace of every node and a coarser one, at τ = 1 and 10 ticks.
    #[test]
    fn the_block_tridiagonal_step_is_the_dense_one() {
        let config = Config::default();
        let mut rod = config.rod.clone();
        rod.nodes = 21;
        let model = RodModel::new(&rod);
        let n = rod.nodes;
        let mut x = RodState::straight(&model.grid, &V3::zeros(), &nalgebra::Matrix3::identity());
        for i in 1..n {
            let s = model.grid.s(i);
            x.set_position(i, &V3::new(0.01 * s, 0.2 * s * s, 1.01 * s));
            x.set_rotation(
                i,
                &rodloop_shared::so3::exp(&V3::new(-0.3 * s, 0.1 * s, 0.2 * s)),
            );
            x.set_angular_velocity(i, &V3::new(0.5, -0.2, 1.0 * s));
        }
        let mut lin = Linearization::new(n);
        linearize(&model, &x, &AppliedLoads::zeros(n), &mut lin);
        let m = n - 1;
        let p0 =
            Covariance::shape_prior(m, model.grid.ds, [0.02, 0.05, 0.1, 0.3], Walk::Rotations).p;
        for control in [21usize, 15, 8] {
            for ticks in [1.0, 10.0] {
                let tau = ticks * config.sim.dt;
                let mut block = Subspace::new(m, control, &p0, None);
                // a correlated P_z: mix the projected prior
                let nz = block.states();
                let mix = Mat::<f64>::from_fn(nz, nz, |i, j| match i == j {
                    true => 1.0,
                    false => 0.05 * (((i * 7 + j * 13) % 17) as f64 / 17.0 - 0.5),
                });
                block.p = &mix * &block.p * mix.transpose();
                let mut dense = Subspace::new(m, control, &p0, None);
                dense.p = block.p.clone();
                block.predict(&lin, tau, (1e-3, 1e-2));
                dense.predict_dense(&lin, tau, (1e-3, 1e-2));
                let scale = (0..nz).fold(0.0f64, |a, i| a.max(dense.p[(i, i)]));
                let worst = (0..nz)
                    .flat_map(|j| (0..nz).map(move |i| (i, j)))
                    .map(|(i, j)| (block.p[(i, j)] - dense.p[(i, j)]).abs())
                    .fold(0.0f64, f64::max);
                assert!(
                    worst <= 1e-9 * scale,
                    "{control} control nodes, {ticks} ticks: |block − dense| {worst:e}, scale {scale:e}"
                );
                // and the step did something: P_z⁻ is not P_z
                let moved = (0..nz)
                    .map(|i| (dense.p[(i, i)] - mix_diag(&mix, &p0, control, m, i)).abs())
                    .fold(0.0f64, f64::max);
                assert!(
                    moved > 1e-6 * scale,
                    "{control}, {ticks}: the step moved nothing"
                );
            }
        }
    }

    /// The diagonal of the mixed projected prior (what P_z was before the step).
    fn mix_diag(mix: &Mat<f64>, p0: &Mat<f64>, control: usize, m: usize, i: usize) -> f64 {
        let s = Subspace::new(m, control, p0, None);
        let p = mix * &s.p * mix.transpose();
        p[(i, i)]
    }

    /// With a control node at every node (φ = I) the subspace is the full covariance, and its
    /// update through H_z must be the dense filter's update with the sensor's H: the same
    /// correction and the same posterior, for the compressed form (as many markers as nodes,
    /// between them) and the direct one (fewer markers than nodes).
    #[test]
    fn with_every_node_a_control_node_the_marker_update_is_the_dense_one() {
        let (nodes, length) = (11usize, 0.5);
        let grid = Grid::new(length, nodes);
        let m = nodes - 1;
        // markers between the nodes (compressed: 10 markers, H_z 10 × 10 of full rank), and
        // 4 markers (direct), one at the tip
        let between: Vec<f64> = (0..m).map(|i| grid.ds * (i as f64 + 0.3)).collect();
        let few = vec![0.11, 0.23, 0.37, length];
        for (markers, compressed) in [(between, true), (few, false)] {
            let obs = Observation::markers(&grid, &markers);
            let mut dense =
                Covariance::shape_prior(m, grid.ds, [0.02, 0.05, 0.1, 0.3], Walk::Rotations);
            // correlations between all kinds, so that W and S have every entry: P ← F P Fᵀ with
            // a fixed, well-conditioned mixing F
            let n = 12 * m;
            let f = Mat::<f64>::from_fn(n, n, |i, j| match i == j {
                true => 1.0,
                false => 0.05 * (((i * 7 + j * 13) % 17) as f64 / 17.0 - 0.5),
            });
            dense.p = &f * &dense.p * f.transpose();
            dense.observe(obs.clone());
            let mut sub = Subspace::new(m, nodes, &dense.p, dense.observation());
            assert_eq!(sub.meas.is_none(), compressed, "{} markers", markers.len());
            let r = 1e-4;
            let innovation: Vec<f64> = (0..3 * markers.len())
                .map(|j| 0.01 * ((j * 31 % 11) as f64 - 5.0))
                .collect();
            let mut g_dense = dense.factor(r).expect("positive definite").clone();
            let expect = g_dense.correction(&innovation).to_vec();
            sub.factor(r).expect("positive definite");
            let mut g_sub = sub.new_gain();
            sub.swap_gain(&mut g_sub);
            let got = g_sub.correction(&innovation);
            let scale = expect.iter().fold(0.0f64, |a, x| a.max(x.abs()));
            for (i, (a, b)) in expect.iter().zip(got).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-9 * scale,
                    "{} markers, state {i}: dense {a}, subspace {b}",
                    markers.len()
                );
            }
            dense.downdate();
            sub.downdate();
            let scale = (0..n).fold(0.0f64, |a, i| a.max(dense.p[(i, i)]));
            for j in 0..n {
                for i in 0..n {
                    let (fi, fj) = (fine(i, m), fine(j, m));
                    assert!(
                        (dense.p[(fi, fj)] - sub.p[(i, j)]).abs() <= 1e-9 * scale,
                        "{} markers, P[{i}, {j}]",
                        markers.len()
                    );
                }
            }
        }
    }
}

/// Not a test: a timing probe of one refresh's parts, run by hand
/// with `cargo test --release -p rodloop-estimator --lib timing_probe -- --ignored --nocapture`.
/// It asserts nothing; `rodloop bench riccati` is where the speed is measured.
#[cfg(test)]
mod timing_probe {
    use super::*;
    use crate::covariance::{Covariance, Walk};
    use crate::linearization::linearize;
    use rodloop_shared::config::Config;
    use rodloop_shared::cosserat::{AppliedLoads, RodModel, RodState, V3};

    #[test]
    #[ignore]
    fn probe() {
        let config = Config::default();
        let model = RodModel::new(&config.rod);
        let n = config.rod.nodes;
        let x = RodState::straight(&model.grid, &V3::zeros(), &nalgebra::Matrix3::identity());
        let mut lin = Linearization::new(n);
        let m = n - 1;
        let p0 =
            Covariance::shape_prior(m, model.grid.ds, [0.02, 0.05, 0.1, 0.3], Walk::Rotations).p;
        let mut s = Subspace::new(m, 15, &p0, None);
        let reps = 200;
        let t = std::time::Instant::now();
        for _ in 0..reps {
            linearize(&model, &x, &AppliedLoads::zeros(n), &mut lin);
        }
        eprintln!("linearize {:?}", t.elapsed() / reps);
        let t = std::time::Instant::now();
        for _ in 0..reps {
            s.assemble(&lin);
        }
        eprintln!("assemble {:?}", t.elapsed() / reps);
        let t = std::time::Instant::now();
        for _ in 0..reps {
            s.predict(&lin, 2e-3, (1e-4, 1e-4));
        }
        eprintln!("predict {:?}", t.elapsed() / reps);
        let t = std::time::Instant::now();
        for _ in 0..reps {
            s.factor_blocks();
        }
        eprintln!("factor_blocks {:?}", t.elapsed() / reps);
        let t = std::time::Instant::now();
        for _ in 0..reps {
            mass_times(&s.mass_bands, s.p.as_ref(), s.tmp.as_mut());
        }
        eprintln!("mass_times {:?}", t.elapsed() / reps);
        let t = std::time::Instant::now();
        for _ in 0..reps {
            Subspace::solve_blocks(&s.l_blocks, &s.back_rows, &mut s.strip, s.lhs.as_mut());
        }
        eprintln!("solve_blocks {:?}", t.elapsed() / reps);
        let t = std::time::Instant::now();
        for _ in 0..reps {
            s.lhs.as_mut().copy_from(s.tmp.as_ref().transpose());
        }
        eprintln!("transpose {:?}", t.elapsed() / reps);

        let t = std::time::Instant::now();
        for _ in 0..reps {
            s.predict_dense(&lin, 2e-3, (1e-4, 1e-4));
        }
        eprintln!("predict_dense {:?}", t.elapsed() / reps);
        let t = std::time::Instant::now();
        for _ in 0..reps {
            s.factor_interval(1e-2, 10).unwrap();
            s.downdate_interval(1e-2, 10).unwrap();
        }
        eprintln!("factor+downdate interval {:?}", t.elapsed() / reps);
        let t = std::time::Instant::now();
        for _ in 0..reps {
            s.factor(1e-2).unwrap();
        }
        eprintln!("factor {:?}", t.elapsed() / reps);
        let t = std::time::Instant::now();
        for _ in 0..reps {
            crate::covariance::mirror_lower(&mut s.p);
        }
        eprintln!("mirror {:?}", t.elapsed() / reps);
    }
}
