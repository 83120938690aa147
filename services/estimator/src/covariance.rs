//! The exact dense covariance step — the reference every faster form is compared against.
//!
//! Error state ordering: first the configuration block (δp_a, δη_a) of every free node a, then
//! the velocity block (δv_a, δω_a): n = 12(N−1). The prediction applies the linearized tick map
//! as the plant integrates it — kick ½h, [drift h, kick h]…, drift h, kick ½h with the stiffness
//! 𝒜_ξ frozen at the posterior — factor by factor, P ← G P Gᵀ, each G the identity plus a
//! block-sparse part (a kick couples a node's velocities to its neighbours' configuration; a
//! drift is local to the node). The update uses the structure of the measurement: C only
//! selects positions, R = σ²I, P symmetric: gather W = P Cᵀ, S = C W + R, Cholesky S = LLᵀ,
//! W ← W L⁻ᵀ, P ← P − W Wᵀ. Everything is preallocated; a tick allocates nothing.

use crate::linearization::Linearization;
use crate::observation::Observation;
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::{
    cholesky_in_place, cholesky_in_place_scratch, LltParams, LltRegularization,
};
use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Mat, Par, Spec};
use rodloop_shared::cosserat::M3;
use rodloop_shared::so3::hat;

/// Why a covariance step could not be taken.
#[derive(Debug, Clone, PartialEq)]
pub enum CovarianceError {
    /// The innovation covariance lost positive definiteness (a diverged filter).
    NotPositiveDefinite { pivot: usize },
    /// The covariance thread could not be started.
    Stopped,
}

impl std::fmt::Display for CovarianceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CovarianceError::NotPositiveDefinite { pivot } => {
                write!(f, "innovation covariance not positive definite (pivot {pivot}): the filter diverged")
            }
            CovarianceError::Stopped => write!(f, "the covariance thread could not be started"),
        }
    }
}

impl std::error::Error for CovarianceError {}

/// Every column of a `Mat` (and of its column ranges) is one contiguous slice.
const CONTIGUOUS: &str = "a Mat's columns are contiguous";

/// The free nodes a kick of node a reads: (first, count) of a − 1, a, a + 1 within 0..m.
fn neighbours(a: usize, m: usize) -> (usize, usize) {
    let lo = a.saturating_sub(1);
    let hi = (a + 2).min(m);
    (lo, hi - lo)
}

/// X ← X Kᵀ, K = I + (velocity rows ← neighbours' configuration columns): columns V_a of X
/// += X[:, Q columns of a's neighbours] · K_aᵀ.
fn kick_right(mut x: faer::MatMut<'_, f64>, kick: &[Mat<f64>], m: usize) {
    for a in 0..m {
        kick_right_node(x.rb_mut(), kick, m, a);
    }
}

/// [`kick_right`] for node a alone: columns V_a of X += X[:, Q columns of a's neighbours] · K_aᵀ.
#[inline(always)]
fn kick_right_node(mut x: faer::MatMut<'_, f64>, kick: &[Mat<f64>], m: usize, a: usize) {
    let n = x.nrows();
    let (q_cols, v_cols) = x.rb_mut().split_at_col_mut(6 * m);
    let (lo, cnt) = neighbours(a, m);
    let dst = v_cols.submatrix_mut(0, 6 * a, n, 6);
    let lhs = q_cols.rb().submatrix(0, 6 * lo, n, 6 * cnt);
    let rhs = kick[a].as_ref().submatrix(0, 0, 6, 6 * cnt).transpose();
    matmul(dst, Accum::Add, lhs, rhs, 1.0, Par::Seq);
}

/// X ← X Dᵀ for the drift D of node a over h (see [`Covariance::set_drift`]): column
/// operations on a's own columns only, each an axpy over a contiguous column. With D's rows
/// δp' = δp + h δv, δη' = A δη + h δω, δv' = δv, δω' = G δω, column j of X Dᵀ is
/// Σ_k D[j,k] X[:, k]; the new η and p columns read the old ω and v columns, so ω goes last.
#[inline(always)]
fn drift_right_node(
    mut x: faer::MatMut<'_, f64>,
    h: f64,
    (a_eta, g_omega): (&M3, &M3),
    m: usize,
    a: usize,
) {
    let (p0, e0, v0, w0) = (6 * a, 6 * a + 3, 6 * m + 6 * a, 6 * m + 6 * a + 3);
    // p and η columns: X[:, q] ← X[:, q] + h X[:, v] after η ← A η (column mix)
    mix3(x.rb_mut(), e0, a_eta);
    for k in 0..6 {
        let (dst, src) = (p0 + k, v0 + k);
        let (left, right) = x.rb_mut().split_at_col_mut(src);
        let d = left.col_mut(dst).try_as_col_major_mut().expect(CONTIGUOUS);
        let s = right.col(0).try_as_col_major().expect(CONTIGUOUS);
        for (di, si) in d.as_slice_mut().iter_mut().zip(s.as_slice()) {
            *di += h * si;
        }
    }
    mix3(x.rb_mut(), w0, g_omega);
}

/// Columns c0..c0+3 of X ← X[:, c0..c0+3] · Bᵀ (each new column j = Σ_k B[j,k] old column k).
#[inline(always)]
fn mix3(x: faer::MatMut<'_, f64>, c0: usize, b: &M3) {
    let cols = x.subcols_mut(c0, 3);
    let (c0m, rest) = cols.split_at_col_mut(1);
    let (c1m, c2m) = rest.split_at_col_mut(1);
    let (x0, x1, x2) = (
        col_slice(c0m.col_mut(0)),
        col_slice(c1m.col_mut(0)),
        col_slice(c2m.col_mut(0)),
    );
    for ((a0, a1), a2) in x0.iter_mut().zip(x1.iter_mut()).zip(x2.iter_mut()) {
        let v = [*a0, *a1, *a2];
        *a0 = b[(0, 0)] * v[0] + b[(0, 1)] * v[1] + b[(0, 2)] * v[2];
        *a1 = b[(1, 0)] * v[0] + b[(1, 1)] * v[1] + b[(1, 2)] * v[2];
        *a2 = b[(2, 0)] * v[0] + b[(2, 1)] * v[1] + b[(2, 2)] * v[2];
    }
}

fn col_slice<'a>(c: faer::ColMut<'a, f64>) -> &'a mut [f64] {
    c.try_as_col_major_mut().expect(CONTIGUOUS).as_slice_mut()
}

/// Runs `f` compiled for AVX-512 when the CPU has it (the portable build targets SSE2 only;
/// faer picks its kernels at run time the same way), else as it is. Rust never fuses or
/// reorders floating-point operations on its own, so both give the same bits; the wider
/// vectors only make the column loops of the drifts and the mirror faster.
#[inline(always)]
fn with_avx512<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        #[inline]
        unsafe fn wide<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F (checked just above)
            return unsafe { wide(f) };
        }
    }
    f()
}

/// The factors of F for [`Covariance::right_chain`].
struct RightChain<'a> {
    kick_half: &'a [Mat<f64>],
    kick_full: &'a [Mat<f64>],
    drift_eta: &'a [M3],
    drift_omega: &'a [M3],
    h: f64,
    m: usize,
    substeps: u32,
}

impl RightChain<'_> {
    /// X ← X Fᵀ. Each drift is fused with the kick after it in one sweep over the nodes:
    /// X Dᵀ Kᵀ as drift(a), then kick(a − 1), whose columns V_{a−1} read only the configuration
    /// columns of a − 2 … a, all drifted by then (and V_{a−1} was read by drift(a − 1) before).
    /// The same operations on every column in the same order as drift-all-then-kick-all, so the
    /// same bits, but each node's columns are still in L1 when the kick reads them (one pass
    /// over X instead of two per sub-step).
    #[inline(always)]
    fn apply(&self, mut x: faer::MatMut<'_, f64>) {
        let m = self.m;
        kick_right(x.rb_mut(), self.kick_half, m);
        for s in 0..self.substeps {
            let kick = if s + 1 == self.substeps {
                self.kick_half
            } else {
                self.kick_full
            };
            for a in 0..m {
                let d = (&self.drift_eta[a], &self.drift_omega[a]);
                drift_right_node(x.rb_mut(), self.h, d, m, a);
                if a >= 1 {
                    kick_right_node(x.rb_mut(), kick, m, a - 1);
                }
            }
            kick_right_node(x.rb_mut(), kick, m, m - 1);
        }
    }
}

/// The strict upper triangle of the square `p` from its strict lower one, in cache blocks.
pub(crate) fn mirror_lower(p: &mut Mat<f64>) {
    with_avx512(|| mirror_lower_body(p))
}

#[inline(always)]
fn mirror_lower_body(p: &mut Mat<f64>) {
    const B: usize = 16;
    let n = p.nrows();
    assert_eq!(n, p.ncols(), "mirror_lower: square matrices only");
    let cs = usize::try_from(p.col_stride()).expect("a Mat's column stride is positive");
    let ptr = p.as_ptr_mut();
    for jb in (0..n).step_by(B) {
        for ib in (jb..n).step_by(B) {
            for i in ib..(ib + B).min(n) {
                for j in jb..(jb + B).min(n).min(i) {
                    // SAFETY: i, j < n and the storage holds n columns of stride cs ≥ n:
                    // (j, i) at j + i·cs and (i, j) at i + j·cs are in bounds and distinct.
                    unsafe { *ptr.add(j + i * cs) = *ptr.add(i + j * cs) };
                }
            }
        }
    }
}

/// Flushes subnormal floats to zero (x86 MXCSR FTZ | DAZ) on this thread while it lives, and
/// restores the previous mode when dropped. The far off-diagonal correlations of P decay to
/// the subnormal range inside the products (never in P itself: its smallest entries stay near
/// 1e-15), and a subnormal operand costs ~100 cycles, enough to make a kick's P Kᵀ many times
/// slower. Values below 2.2e-308 carry nothing for a covariance; the result is deterministic
/// either way (the same mode on every thread and in every run mode).
pub(crate) struct FlushSubnormals {
    #[cfg(target_arch = "x86_64")]
    saved: u32,
}

impl FlushSubnormals {
    #[allow(deprecated)] // _mm_getcsr/_mm_setcsr: the stable way to reach MXCSR
    pub(crate) fn new() -> FlushSubnormals {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: reading and writing MXCSR only changes this thread's float modes; FTZ
            // (bit 15) and DAZ (bit 6) are supported by every x86-64 CPU with SSE2/SSE3.
            let saved = unsafe { std::arch::x86_64::_mm_getcsr() };
            unsafe { std::arch::x86_64::_mm_setcsr(saved | 0x8040) };
            FlushSubnormals { saved }
        }
        #[cfg(not(target_arch = "x86_64"))]
        FlushSubnormals {}
    }
}

impl Drop for FlushSubnormals {
    #[allow(deprecated)]
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: restores the mode read in `new`.
        unsafe {
            std::arch::x86_64::_mm_setcsr(self.saved)
        };
    }
}

/// Which of the covariance's two n × n buffers a chain of right multiplications works on.
#[derive(Clone, Copy)]
enum Buffer {
    P,
    Other,
}

pub struct Covariance {
    /// Free nodes M; n = 12M.
    m: usize,
    pub p: Mat<f64>,
    /// Per node: the kick block of (δv, δω) rows against the neighbours' (δp, δη), 6 × 18,
    /// over h/2 (the tick's first and last kicks) and over h (the ones between).
    kick_half: Vec<Mat<f64>>,
    kick_full: Vec<Mat<f64>>,
    /// Per node: the drift's blocks I − hω^ (on δη) and I + hG (on δω).
    drift_eta: Vec<M3>,
    drift_omega: Vec<M3>,
    /// P Fᵀ, transposed (= F P), during a prediction.
    other: Mat<f64>,
    /// The sub-step the factors were set for.
    h: f64,
    gain: Gain,
    /// The sensor's markers (H, [`Covariance::observe`]); `None`: one at every free node, C
    /// selecting the position rows.
    obs: Option<Observation>,
    /// The downdate's own copy of the gain factors (W, overwritten by W L⁻ᵀ, and L), made by
    /// [`Covariance::factor`], so that the gain itself can be handed away at once
    /// ([`Covariance::swap_gain`]) while the downdate still runs.
    wt: Mat<f64>,
    lt: Mat<f64>,
    scratch: MemBuffer,
}

/// What a Kalman correction needs of the covariance at one tick: W = P⁻Cᵀ and the Cholesky
/// factor L of S = C P⁻ Cᵀ + R, so that δx = K ν = W S⁻¹ ν = W L⁻ᵀ L⁻¹ ν. Owned by the
/// covariance (which factors into it) and, handed over by [`Covariance::swap_gain`], by
/// whoever applies a gain computed elsewhere (the state thread of a pipelined filter).
#[derive(Clone)]
pub struct Gain {
    pub w: Mat<f64>,
    pub l: Mat<f64>,
    /// A reduced-subspace gain ([`crate::subspace`]): the innovation is first compressed to
    /// the least-squares fit of the control positions, ν_z[3b + k] = Σ_a T[b, a] ν[3a + k];
    /// W then has the fine rows and the compressed columns.
    restrict: Option<Mat<f64>>,
    z: Mat<f64>,
    dx: Mat<f64>,
    /// The posterior covariance the gain's covariance had (see [`Posterior`]): handed over
    /// with the gain, so that whoever applies it can tell how uncertain the estimate is.
    pub posterior: Posterior,
}

/// The positions' and rotations' part of a posterior covariance P_j, as a gain carries it from
/// the covariance that made it to the state it corrects ([`crate::ekf::Ekf::position_covariance`]
/// reconstructs the fine blocks).
///
/// - Dense ([`Posterior::dense`]): `position` is P's position block, 3M × 3M over the M free
///   nodes (the layout of [`Covariance::position_block`]); `rotation` the rotation errors' 3 × 3
///   diagonal blocks side by side, 3 × 3M (node a's in columns 3a … 3a + 2).
/// - Reduced ([`Posterior::reduced`]): P_z's position and rotation blocks over the M_c control
///   free nodes, 3M_c × 3M_c each; the fine blocks are their prolongation Φ P_z Φᵀ
///   ([`crate::subspace`]: δx ≈ Φ δz).
#[derive(Clone)]
pub struct Posterior {
    /// The tick j whose posterior P_j this is; `None`: the prior P₀ (before any frame).
    pub tick: Option<u64>,
    pub position: Mat<f64>,
    pub rotation: Mat<f64>,
}

impl Posterior {
    /// The dense form's, for M free nodes.
    pub fn dense(free_nodes: usize) -> Posterior {
        let m3 = 3 * free_nodes;
        Posterior {
            tick: None,
            position: Mat::zeros(m3, m3),
            rotation: Mat::zeros(3, m3),
        }
    }

    /// The reduced subspace's, for M_c control free nodes.
    pub fn reduced(control_free_nodes: usize) -> Posterior {
        let m3 = 3 * control_free_nodes;
        Posterior {
            tick: None,
            position: Mat::zeros(m3, m3),
            rotation: Mat::zeros(m3, m3),
        }
    }
}

impl Gain {
    /// The gain of a sensor at every free node.
    pub fn new(free_nodes: usize) -> Gain {
        Gain::with_rows(free_nodes, 3 * free_nodes)
    }

    /// The gain of a measurement of `rows` entries (3 per marker).
    pub fn with_rows(free_nodes: usize, rows: usize) -> Gain {
        let (n, m3) = (12 * free_nodes, rows);
        Gain {
            w: Mat::zeros(n, m3),
            l: Mat::zeros(m3, m3),
            restrict: None,
            z: Mat::zeros(m3, 1),
            dx: Mat::zeros(n, 1),
            posterior: Posterior::dense(free_nodes),
        }
    }

    /// The gain of a reduced subspace: `restrict` (M_c × M) maps the fine position
    /// innovations of the M free nodes onto the M_c control nodes.
    pub fn compressed(free_nodes: usize, restrict: Mat<f64>) -> Gain {
        let (n, m3) = (12 * free_nodes, 3 * restrict.nrows());
        Gain {
            w: Mat::zeros(n, m3),
            l: Mat::zeros(m3, m3),
            posterior: Posterior::reduced(restrict.nrows()),
            restrict: Some(restrict),
            z: Mat::zeros(m3, 1),
            dx: Mat::zeros(n, 1),
        }
    }

    /// δx = W L⁻ᵀ L⁻¹ ν for the innovations `innovation[3m + k]` = y_m − h_m(x̂) of marker m.
    pub fn correction(&mut self, innovation: &[f64]) -> &[f64] {
        match &self.restrict {
            None => {
                for (j, v) in innovation.iter().enumerate() {
                    self.z[(j, 0)] = *v;
                }
            }
            Some(t) => {
                for b in 0..t.nrows() {
                    let mut acc = [0.0; 3];
                    for a in 0..t.ncols() {
                        let w = t[(b, a)];
                        for (k, s) in acc.iter_mut().enumerate() {
                            *s += w * innovation[3 * a + k];
                        }
                    }
                    for (k, s) in acc.iter().enumerate() {
                        self.z[(3 * b + k, 0)] = *s;
                    }
                }
            }
        }
        // z = S⁻¹ ν: L u = ν by forward, Lᵀ z = u by back substitution, down L's columns
        // (Golub & Van Loan, Matrix Computations, 3.1.1–3.1.2). For one right-hand side of
        // 45–60 rows these loops take a fraction of the time of faer's blocked solves, and the
        // estimator's update is on the critical path.
        let m = self.l.nrows();
        let z = self.z.col_as_slice_mut(0);
        for j in 0..m {
            let col = self.l.col_as_slice(j);
            let zj = z[j] / col[j];
            z[j] = zj;
            for (zi, lij) in z[j + 1..].iter_mut().zip(&col[j + 1..]) {
                *zi -= lij * zj;
            }
        }
        for j in (0..m).rev() {
            let col = self.l.col_as_slice(j);
            let dot: f64 = z[j + 1..]
                .iter()
                .zip(&col[j + 1..])
                .map(|(zi, lij)| lij * zi)
                .sum();
            z[j] = (z[j] - dot) / col[j];
        }
        // δx = W z
        matmul(
            self.dx.as_mut(),
            Accum::Replace,
            self.w.as_ref(),
            self.z.as_ref(),
            1.0,
            Par::Seq,
        );
        self.dx.col_as_slice(0)
    }
}

/// What the shape prior's random walk along s is in ([`Covariance::shape_prior`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Walk {
    /// The node rotations (and rates): i.i.d. increments per edge, `"shape"`.
    Rotations,
    /// The edge curvatures (and curvature rates), the rotations their sums: `"smooth"`.
    Curvatures,
}

impl Covariance {
    /// P₀ = diag(σ_p², σ_η², σ_v², σ_ω²) per node.
    pub fn new(free_nodes: usize, std: [f64; 4]) -> Covariance {
        let m = free_nodes;
        let n = 12 * m;
        let p = Mat::from_fn(n, n, |i, j| {
            if i != j {
                return 0.0;
            }
            let (block, k) = (i / (6 * m), i % 6);
            let s = std[2 * block + k / 3];
            s * s
        });
        let req =
            cholesky_in_place_scratch::<f64>(3 * m, Par::Seq, Spec::<LltParams, f64>::default());
        Covariance {
            m,
            p,
            kick_half: (0..m).map(|_| Mat::zeros(6, 18)).collect(),
            kick_full: (0..m).map(|_| Mat::zeros(6, 18)).collect(),
            drift_eta: vec![M3::identity(); m],
            drift_omega: vec![M3::identity(); m],
            other: Mat::zeros(n, n),
            h: 0.0,
            gain: Gain::new(m),
            obs: None,
            wt: Mat::zeros(n, 3 * m),
            lt: Mat::zeros(3 * m, 3 * m),
            scratch: MemBuffer::new(StackReq::all_of(&[req])),
        }
    }

    /// P₀ of an arm whose *shape* is uncertain. With [`Walk::Rotations`]
    /// (`estimator.initial_prior = "shape"`): per edge e of the M free edges an i.i.d. rotation
    /// increment κ_e ds ~ N(0, (σ_η²/M) I) and a rate increment ~ N(0, (σ_ω²/M) I), so that node
    /// a's rotation error δη_a = Σ_{e<a} κ_e ds is a random walk along s whose std reaches σ_η at
    /// the tip (σ_ω for δω). With [`Walk::Curvatures`] (`"smooth"`, the default) the increments
    /// are themselves the random walk: κ_e ds = Σ_{f≤e} w_f with w_f i.i.d., so δη_a =
    /// Σ_{f<a} (a − f) w_f, and Var w_f = σ_η² / Σ_{f<M} (M − f)² = 6σ_η² / (M(M + 1)(2M + 1))
    /// keeps σ_η at the tip (the same for the rates). Its draws are curved arcs, not kinked
    /// chains: the variance of the k-th spatial harmonic falls as k⁻⁴ instead of k⁻², so the
    /// node-to-node modes the markers cannot see get little of it. The positions follow
    /// from the rotations as for an inextensible, unsheared straight rod along e₃ (the estimate
    /// starts straight): δp_a = Σ_{f<a} ψ_f × e₃ ds with ψ_f the rotation of edge f (its mid-point:
    /// half of κ_f ds), and δv from the rates alike. P₀ = J Σ Jᵀ + diag(σ_p′², 0, σ_v′², 0) with
    /// the stretch-and-shear floor σ′ = 10⁻³σ_p, 10⁻³σ_v per node (an arm barely stretches).
    ///
    /// Why: independent node positions of σ_p = 1 cm at ds = 2.5 cm are 40 % stretches; the
    /// filter's gain then corrects each node on its own, which rings the rod's stiff axial and
    /// shear modes until the covariance loses definiteness, with or without a controller; a
    /// walk of the rotations keeps the stretches out. Why the curvatures' walk: the rotations'
    /// walk gives the rates' node-to-node modes an uncertainty that sparse frames (five markers
    /// at 100 Hz, the envelope's row 14) cannot correct, and the estimate's ω drifts off; the
    /// curvatures' walk gives those modes little of it
    /// (docs/decisions/0004-smooth-initial-prior.md).
    pub fn shape_prior(free_nodes: usize, ds: f64, std: [f64; 4], walk: Walk) -> Covariance {
        let mut cov = Covariance::new(free_nodes, [0.0; 4]);
        let m = free_nodes;
        let n = 12 * m;
        let (s_eta, s_w) = (std[1] / (m as f64).sqrt(), std[3] / (m as f64).sqrt());
        // J Σ^½: columns 3e + k (rotation increments), 3M + 3e + k (rate increments)
        let mut j = Mat::<f64>::zeros(n, 6 * m);
        for e in 0..m {
            for k in 0..3 {
                let (rot, rate) = (3 * e + k, 3 * m + 3 * e + k);
                for a in (e + 1)..=m {
                    let ia = a - 1;
                    j[(6 * ia + 3 + k, rot)] = s_eta;
                    j[(6 * m + 6 * ia + 3 + k, rate)] = s_w;
                    // the edges e..a − 1 between the increment and node a tilt by it: edge e
                    // by half (its mid-point), the others fully
                    let lever = ((a - e) as f64 - 0.5) * ds;
                    // (δθ e_x) × e₃ = −δθ e_y, (δθ e_y) × e₃ = δθ e_x; twist moves no node
                    let (row, sign) = match k {
                        0 => (1, -1.0),
                        1 => (0, 1.0),
                        _ => continue,
                    };
                    j[(6 * ia + row, rot)] = sign * lever * s_eta;
                    j[(6 * m + 6 * ia + row, rate)] = sign * lever * s_w;
                }
            }
        }
        if walk == Walk::Curvatures {
            // column f ← Σ_{e≥f} column e: w_f enters every increment from edge f on
            let norm = ((m + 1) as f64 * (2 * m + 1) as f64 / 6.0).sqrt();
            for off in [0, 3 * m] {
                for f in (0..m - 1).rev() {
                    for k in 0..3 {
                        for r in 0..n {
                            let later = j[(r, off + 3 * (f + 1) + k)];
                            j[(r, off + 3 * f + k)] += later;
                        }
                    }
                }
                // the columns carried σ/√M; Σ_f (M − f)² / M = (M + 1)(2M + 1)/6
                for c in off..off + 3 * m {
                    for r in 0..n {
                        j[(r, c)] /= norm;
                    }
                }
            }
        }
        matmul(
            cov.p.as_mut(),
            Accum::Replace,
            j.as_ref(),
            j.as_ref().transpose(),
            1.0,
            Par::Seq,
        );
        for a in 0..m {
            for k in 0..3 {
                cov.p[(6 * a + k, 6 * a + k)] += (1e-3 * std[0]).powi(2);
                cov.p[(6 * m + 6 * a + k, 6 * m + 6 * a + k)] += (1e-3 * std[2]).powi(2);
            }
        }
        cov
    }

    /// Measures the markers of `obs` from now on: H has the two blocks of each marker
    /// ([`Observation`]). Allocates the gain's factors for its size (at start-up).
    pub fn observe(&mut self, obs: Observation) {
        let (n, rows) = (12 * self.m, 3 * obs.markers_count());
        self.gain = Gain::with_rows(self.m, rows);
        self.wt = Mat::zeros(n, rows);
        self.lt = Mat::zeros(rows, rows);
        let req =
            cholesky_in_place_scratch::<f64>(rows, Par::Seq, Spec::<LltParams, f64>::default());
        self.scratch = MemBuffer::new(StackReq::all_of(&[req]));
        self.obs = Some(obs);
    }

    /// The markers it measures (`None`: every free node).
    pub fn observation(&self) -> Option<&Observation> {
        self.obs.as_ref()
    }

    /// Entries of a measurement: 3 per marker.
    pub fn measurement_rows(&self) -> usize {
        self.gain.l.nrows()
    }

    pub fn states(&self) -> usize {
        12 * self.m
    }

    /// P⁻ = F P Fᵀ + Q·dt for one tick of `substeps` kick–drift–kick steps of length h.
    /// `q` = (q_v, q_ω): white acceleration noise densities on the velocity states.
    ///
    /// F = K_½ D K … D K_½ (the plant's sub-steps, right to left). Only right multiplications
    /// are used, which in column-major storage are contiguous column operations: X = P Fᵀ
    /// (the factors' transposes in turn), then P⁻ = F P Fᵀ = (Xᵀ) Fᵀ = F X.
    pub fn predict(&mut self, lin: &Linearization, h: f64, substeps: u32, q: (f64, f64)) {
        let _ftz = FlushSubnormals::new();
        self.set_factors(lin, h);
        self.right_chain(Buffer::P, substeps);
        self.other.copy_from(self.p.transpose());
        self.right_chain(Buffer::Other, substeps);
        std::mem::swap(&mut self.p, &mut self.other);
        let dt = h * substeps as f64;
        let m = self.m;
        for a in 0..m {
            for k in 0..3 {
                let (iv, iw) = (6 * m + 6 * a + k, 6 * m + 6 * a + 3 + k);
                self.p[(iv, iv)] += q.0 * dt;
                self.p[(iw, iw)] += q.1 * dt;
            }
        }
        // (Xᵀ)Fᵀ is symmetric up to rounding, and it is left so: the update that follows every
        // prediction reads S from the lower triangle and W = P⁻Cᵀ from whole columns (either
        // triangle's value is F P Fᵀ rounded), and its downdate writes the lower triangle and
        // mirrors it, so each P after an update is exactly symmetric. Mirroring here as well
        // would be a pass over P for nothing.
    }

    /// X ← X Fᵀ on P or on the transposed buffer, F as in [`Covariance::predict`], with the
    /// factors of [`Covariance::set_factors`].
    fn right_chain(&mut self, on: Buffer, substeps: u32) {
        let x = match on {
            Buffer::P => &mut self.p,
            Buffer::Other => &mut self.other,
        };
        let chain = RightChain {
            kick_half: &self.kick_half,
            kick_full: &self.kick_full,
            drift_eta: &self.drift_eta,
            drift_omega: &self.drift_omega,
            h: self.h,
            m: self.m,
            substeps,
        };
        with_avx512(|| chain.apply(x.as_mut()));
    }

    /// The kicks over h/2 and h and the drifts over h of the linearization `lin`.
    fn set_factors(&mut self, lin: &Linearization, h: f64) {
        self.h = h;
        for a in 0..self.m {
            let (lo, cnt) = neighbours(a, self.m);
            for jn in 0..cnt {
                let jj = lo + jn + 1 - a; // 0, 1, 2
                let block = &lin.coupling[a][jj];
                for r in 0..6 {
                    for c in 0..6 {
                        self.kick_half[a][(r, 6 * jn + c)] = 0.5 * h * block[(r, c)];
                        self.kick_full[a][(r, 6 * jn + c)] = h * block[(r, c)];
                    }
                }
            }
        }
        self.set_drift(lin, h);
    }

    /// The drift of each node over h, on (δp, δη, δv, δω), to first order in h:
    /// δp += h δv; δη ← (I − h ω^) δη + h δω; δω ← (I + h G) δω (gyroscopic block).
    fn set_drift(&mut self, lin: &Linearization, h: f64) {
        for a in 0..self.m {
            self.drift_eta[a] = M3::identity() - hat(&lin.omega[a]) * h;
            self.drift_omega[a] = M3::identity() + lin.gyro[a] * h;
        }
    }

    /// The tick's transition matrix F itself, for tests and for the forms that need it
    /// explicitly: Fᵀ = I Fᵀ by the same right multiplications, transposed. Allocates `out`
    /// only when it is not n × n already.
    pub fn transition(&mut self, lin: &Linearization, h: f64, substeps: u32, out: &mut Mat<f64>) {
        let _ftz = FlushSubnormals::new();
        let n = self.states();
        self.set_factors(lin, h);
        self.other.fill(0.0);
        for i in 0..n {
            self.other[(i, i)] = 1.0;
        }
        self.right_chain(Buffer::Other, substeps);
        if out.nrows() != n || out.ncols() != n {
            *out = Mat::zeros(n, n);
        }
        out.copy_from(self.other.transpose());
    }

    /// The positions' block of P: `out[(3a + k, 3b + l)]` = cov(δp_a,k, δp_b,l) over the free
    /// nodes a, b (for consistency tests: the normalized estimation error squared).
    pub fn position_block(&self, out: &mut [f64]) {
        let m3 = 3 * self.m;
        for j in 0..m3 {
            let pj = Self::position_index(j / 3, j % 3);
            for i in 0..m3 {
                out[i + m3 * j] = self.p[(Self::position_index(i / 3, i % 3), pj)];
            }
        }
    }

    /// Position rows of the error state, per free node a and axis k.
    fn position_index(a: usize, k: usize) -> usize {
        6 * a + k
    }

    /// P's positions and rotations, as P is now, into `out` ([`Posterior::dense`]), labelled
    /// as tick `tick`'s.
    pub fn posterior_into(&self, out: &mut Posterior, tick: Option<u64>) {
        dense_posterior(self.m, &self.p, out, tick);
    }

    /// Keeps P as tick `tick`'s posterior in the gain buffer the next [`Covariance::factor`]
    /// fills, so that the gain handed over carries it ([`Covariance::swap_gain`]).
    pub fn keep_posterior(&mut self, tick: Option<u64>) {
        dense_posterior(self.m, &self.p, &mut self.gain.posterior, tick);
    }

    /// Kalman update with the position innovations `innovation[3a + k]` = y − p̂ and noise
    /// variance `r`; returns the error-state correction δx (length n, same ordering).
    pub fn update(&mut self, innovation: &[f64], r: f64) -> Result<&[f64], CovarianceError> {
        self.factor(r)?;
        self.gain.correction(innovation);
        self.downdate();
        Ok(self.gain.dx.col_as_slice(0))
    }

    /// The gain factors of the current P⁻ (see [`Gain`]): W = P⁻Cᵀ, L Lᵀ = C P⁻Cᵀ + rI.
    pub fn factor(&mut self, r: f64) -> Result<&Gain, CovarianceError> {
        let _ftz = FlushSubnormals::new();
        if let Some(obs) = &self.obs {
            // W = P Hᵀ: column 3m + k is Σ_e w_e P[:, δp_{a_e},k]; S = H W + R alike
            let g = &mut self.gain;
            let rows = 3 * obs.markers_count();
            for j in 0..rows {
                let (m, k) = (j / 3, j % 3);
                let mut col = g.w.as_mut().col_mut(j);
                col.fill(0.0);
                for &(a, w) in obs.entries(m) {
                    if w != 0.0 {
                        let pc = self.p.as_ref().col(Self::position_index(a, k));
                        for (x, y) in col.rb_mut().iter_mut().zip(pc.iter()) {
                            *x += w * y;
                        }
                    }
                }
            }
            for j in 0..rows {
                for i in 0..rows {
                    let (m, k) = (i / 3, i % 3);
                    g.l[(i, j)] = obs
                        .entries(m)
                        .iter()
                        .map(|&(a, w)| w * g.w[(Self::position_index(a, k), j)])
                        .sum::<f64>();
                }
                g.l[(j, j)] += r;
            }
            return self.cholesky();
        }
        let m3 = 3 * self.m;
        let g = &mut self.gain;
        // gather W = P Cᵀ (C selects the position rows), S = C P Cᵀ + R
        for j in 0..m3 {
            let pj = Self::position_index(j / 3, j % 3);
            g.w.as_mut().col_mut(j).copy_from(self.p.as_ref().col(pj));
        }
        for j in 0..m3 {
            for i in 0..m3 {
                g.l[(i, j)] = g.w[(Self::position_index(i / 3, i % 3), j)];
            }
            g.l[(j, j)] += r;
        }
        self.cholesky()
    }

    /// L Lᵀ = S in place of the gain's S, and the downdate's copies of W and L.
    fn cholesky(&mut self) -> Result<&Gain, CovarianceError> {
        let g = &mut self.gain;
        cholesky(&mut g.l, &mut self.scratch)?;
        self.wt.copy_from(&g.w);
        self.lt.copy_from(&g.l);
        Ok(&self.gain)
    }

    /// Exchanges the gain factors of the last [`Covariance::factor`] with `other`'s buffers —
    /// a handover without copying them (the covariance thread gives its gain to the state
    /// thread this way: a copy of the 144 kB of W and L, written on one core and read on the
    /// other, would cost both sides a pass over it per refresh:
    /// docs/decisions/0002-covariance-off-the-critical-path.md). The downdate uses its own copy.
    pub fn swap_gain(&mut self, other: &mut Gain) {
        std::mem::swap(&mut self.gain, other);
    }

    /// P ← P − K S Kᵀ = P − (W L⁻ᵀ)(W L⁻ᵀ)ᵀ with the factors of the last
    /// [`Covariance::factor`] (its own copy of them: the gain may have been handed away).
    pub fn downdate(&mut self) {
        downdate(&mut self.p, &mut self.wt, &self.lt);
    }
}

/// The positions' and rotations' blocks of the dense P (M free nodes) into `out`.
fn dense_posterior(m: usize, p: &Mat<f64>, out: &mut Posterior, tick: Option<u64>) {
    out.tick = tick;
    let m3 = 3 * m;
    for j in 0..m3 {
        let pj = Covariance::position_index(j / 3, j % 3);
        for i in 0..m3 {
            out.position[(i, j)] = p[(Covariance::position_index(i / 3, i % 3), pj)];
        }
    }
    for a in 0..m {
        for l in 0..3 {
            for k in 0..3 {
                out.rotation[(k, 3 * a + l)] = p[(6 * a + 3 + k, 6 * a + 3 + l)];
            }
        }
    }
}

/// L Lᵀ = S in place of `s` (a covariance's innovation covariance), `scratch` sized for it.
pub(crate) fn cholesky(s: &mut Mat<f64>, scratch: &mut MemBuffer) -> Result<(), CovarianceError> {
    cholesky_in_place(
        s.as_mut(),
        LltRegularization::default(),
        Par::Seq,
        MemStack::new(scratch),
        Default::default(),
    )
    .map(drop)
    .map_err(|e| match e {
        faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index } => {
            CovarianceError::NotPositiveDefinite { pivot: index }
        }
    })
}

/// P ← P − (W L⁻ᵀ)(W L⁻ᵀ)ᵀ (the Kalman downdate P − K S Kᵀ with S = L Lᵀ, W = P Hᵀ); `wt` is
/// overwritten with W L⁻ᵀ. The lower triangle only (half the FLOPs of the full product), then
/// mirrored.
pub(crate) fn downdate(p: &mut Mat<f64>, wt: &mut Mat<f64>, lt: &Mat<f64>) {
    let _ftz = FlushSubnormals::new();
    solve_lower_triangular_in_place(lt.as_ref(), wt.as_mut().transpose_mut(), Par::Seq);
    triangular::matmul(
        p.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Add,
        wt.as_ref(),
        BlockStructure::Rectangular,
        wt.as_ref().transpose(),
        BlockStructure::Rectangular,
        -1.0,
        Par::Seq,
    );
    mirror_lower(p);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linearization::{linearize, Linearization};
    use nalgebra::DMatrix;
    use rodloop_shared::config::Config;
    use rodloop_shared::cosserat::{AppliedLoads, RodModel, RodState, V3};

    fn to_dense(p: &Mat<f64>) -> DMatrix<f64> {
        DMatrix::from_fn(p.nrows(), p.ncols(), |i, j| p[(i, j)])
    }

    /// The gain's correction δx = W S⁻¹ ν with S = L Lᵀ, against nalgebra's own solve of the
    /// same system (an implementation we did not write), for a sensor at every free node.
    #[test]
    fn the_correction_is_w_times_s_inverse_times_the_innovation() {
        let free = 20;
        let mut g = Gain::new(free);
        let (n, m) = (g.w.nrows(), g.l.nrows());
        // a fixed pseudo-random fill (no seed dependence): W dense, S well conditioned
        let f = |i: usize, j: usize| ((i * 7919 + j * 104_729) % 1000) as f64 / 1000.0 - 0.5;
        for j in 0..m {
            for i in 0..n {
                g.w[(i, j)] = f(i, j);
            }
        }
        let a = DMatrix::from_fn(m, m, |i, j| f(i + 3, j + 11));
        let s_dense = &a * a.transpose() + DMatrix::identity(m, m) * (m as f64);
        let chol = s_dense.clone().cholesky().expect("S is positive definite");
        let l = chol.l();
        for j in 0..m {
            for i in 0..m {
                // the upper triangle is not read: garbage there must not matter
                g.l[(i, j)] = if i >= j { l[(i, j)] } else { 1e300 };
            }
        }
        let nu: Vec<f64> = (0..m).map(|i| f(i, 5) * 0.3).collect();
        let dx = g.correction(&nu).to_vec();
        let w = to_dense(&g.w);
        let reference = &w
            * s_dense
                .lu()
                .solve(&nalgebra::DVector::from_vec(nu))
                .expect("solve");
        let scale = reference.amax();
        for (a, b) in dx.iter().zip(reference.iter()) {
            assert!((a - b).abs() <= 1e-12 * scale, "{a} against {b}");
        }
    }

    fn setup() -> (Covariance, Linearization) {
        let mut config = Config::default();
        config.rod.nodes = 5;
        let model = RodModel::new(&config.rod);
        let mut x = RodState::straight(&model.grid, &V3::zeros(), &nalgebra::Matrix3::identity());
        for i in 1..5 {
            let s = model.grid.s(i);
            x.set_position(i, &V3::new(0.01 * s, 0.2 * s * s, 1.01 * s));
            x.set_rotation(
                i,
                &rodloop_shared::so3::exp(&V3::new(-0.3 * s, 0.1 * s, 0.2 * s)),
            );
            x.set_angular_velocity(i, &V3::new(0.5, -0.2, 1.0 * s));
        }
        let mut lin = Linearization::new(5);
        linearize(&model, &x, &AppliedLoads::zeros(5), &mut lin);
        let mut cov = Covariance::new(4, [0.01, 0.02, 0.1, 0.3]);
        // a dense, correlated SPD prior: P = A Aᵀ + 0.01 I
        let n = cov.states();
        let a = DMatrix::<f64>::from_fn(n, n, |i, j| (((i * 7 + j * 13) % 11) as f64 - 5.0) * 0.01);
        let p = &a * a.transpose() + DMatrix::identity(n, n) * 0.01;
        for i in 0..n {
            for j in 0..n {
                cov.p[(i, j)] = p[(i, j)];
            }
        }
        (cov, lin)
    }

    #[test]
    fn the_prediction_is_f_p_f_transpose() {
        let (mut cov, lin) = setup();
        let p0 = to_dense(&cov.p);
        let mut f = Mat::zeros(1, 1);
        cov.transition(&lin, 1e-4, 2, &mut f);
        let f = to_dense(&f);
        cov.predict(&lin, 1e-4, 2, (0.0, 0.0));
        let reference = &f * p0 * f.transpose();
        let err = (to_dense(&cov.p) - &reference).amax();
        assert!(err < 1e-10 * reference.amax(), "{err}");
    }

    #[test]
    fn the_update_is_the_kalman_update() {
        let (mut cov, _) = setup();
        let n = cov.states();
        let m3 = 3 * 4;
        let p = to_dense(&cov.p);
        let c = DMatrix::<f64>::from_fn(
            m3,
            n,
            |i, j| if j == 6 * (i / 3) + i % 3 { 1.0 } else { 0.0 },
        );
        let r = 0.02;
        let nu: Vec<f64> = (0..m3).map(|k| 0.1 * (k as f64 - 5.5)).collect();
        let s = &c * &p * c.transpose() + DMatrix::identity(m3, m3) * r;
        let k = &p * c.transpose() * s.try_inverse().expect("S is SPD");
        let dx_ref = &k * nalgebra::DVector::from_column_slice(&nu);
        let p_ref = &p - &k * &c * &p;
        let dx = cov.update(&nu, r).expect("SPD").to_vec();
        for i in 0..n {
            assert!((dx[i] - dx_ref[i]).abs() < 1e-12, "δx[{i}]");
        }
        assert!((to_dense(&cov.p) - p_ref).amax() < 1e-12);
    }
}
