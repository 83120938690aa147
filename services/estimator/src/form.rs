//! Which covariance the filter carries (`estimator.covariance`): the dense structured one
//! ([`Covariance`], exact every tick or refreshed every k ticks, each tick linearized along the
//! predicted mean: [`predict_dense_interval`]) or the
//! reduced error subspace with its implicit step ([`Subspace`]). The covariance thread
//! ([`crate::riccati`]) runs either through this one interface.

use crate::covariance::{Covariance, CovarianceError, Gain};
use crate::linearization::{linearize, Linearization};
use crate::subspace::Subspace;
use rodloop_shared::config::CovarianceStructure;
use rodloop_shared::cosserat::{AppliedLoads, RodModel, RodState};
use rodloop_shared::dynamics::Simulator;

/// A refresh tick's point: the model, the estimate x̂_r, the command u_r, and the material
/// scales the model is at (bending, density; 1, 1 when the filter does not estimate them): the
/// model linearizes, and the stepper rescales its own nominal section to the scales, so the two
/// must agree (the estimator's `use_material` and the thread's rescaling keep them so).
pub type RefreshPoint<'a> = (&'a RodModel, &'a RodState, &'a AppliedLoads, [f64; 2]);

/// The scratch of a refresh interval's prediction: the linearization, and a stepper of the
/// estimator's model that carries the mean predicted from the refresh tick across the interval
/// (made once, before the loop: nothing here allocates).
pub struct IntervalScratch {
    pub lin: Linearization,
    rod: Simulator,
}

impl IntervalScratch {
    /// `rod`: a stepper of the estimator's model (its state is overwritten at each use).
    pub fn new(rod: Simulator) -> IntervalScratch {
        IntervalScratch {
            lin: Linearization::new(rod.model().grid.nodes),
            rod,
        }
    }
}

/// The dense P⁻ of the next refresh over `ticks` ticks of `substeps` sub-steps of length h:
/// P⁻_{t+1} = F_t P⁻_t F_tᵀ + Q dt for t = r … r + k − 1 (from P_r), each tick's F linearized at the
/// mean predicted from the refresh tick, x̂_{r+t+1|r} = f(x̂_{r+t|r}, u_r) with the command held
/// (the EKF's prediction between measurements, e.g. Simon, *Optimal State Estimation*, §13.2,
/// applied tick by tick): one linearization at x̂_r for all k ticks grows in the stiff modes
/// under a large q_ω (docs/decisions/0008-every-k-linearized-per-tick.md). Everything it
/// needs is in the refresh tick's point, so the covariance thread's cycle starts at x̂_r.
/// With one tick it is the exact filter's prediction, to the bit.
pub fn predict_dense_interval(
    cov: &mut Covariance,
    (model, x, u, scales): RefreshPoint,
    scratch: &mut IntervalScratch,
    (h, substeps): (f64, u32),
    ticks: u32,
    q: (f64, f64),
) {
    linearize(model, x, u, &mut scratch.lin);
    cov.predict(&scratch.lin, h, substeps, q);
    if ticks <= 1 {
        return;
    }
    scratch.rod.load_scaled(x, u, scales[0], scales[1]);
    for _ in 1..ticks {
        scratch.rod.step();
        linearize(model, scratch.rod.state(), u, &mut scratch.lin);
        cov.predict(&scratch.lin, h, substeps, q);
    }
}

/// The configured form.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CovarianceKind {
    /// The full covariance, the k ticks between refreshes in explicit sub-steps.
    Dense,
    /// The reduced error subspace of this many control nodes (the base among them), one
    /// Crank–Nicolson step over the k ticks between refreshes.
    Subspace { control_nodes: usize },
}

impl CovarianceKind {
    /// `estimator.covariance` and `estimator.covariance_nodes` (0: [`auto_control_nodes`]).
    pub fn from_config(
        structure: CovarianceStructure,
        control_nodes: u64,
        nodes: usize,
    ) -> CovarianceKind {
        match structure {
            CovarianceStructure::Sparse => CovarianceKind::Subspace {
                control_nodes: match control_nodes {
                    0 => auto_control_nodes(nodes),
                    c => (c as usize).min(nodes),
                },
            },
            CovarianceStructure::Dense => CovarianceKind::Dense,
        }
    }
}

/// The control nodes `estimator.covariance_nodes = 0` picks for a rod of `nodes` nodes: 70 % of
/// the free nodes (the base added), at most 16: with fewer, the position error grows quickly
/// away from the exact filter's (`bench/tests/sparse_accuracy.rs`), and the cap keeps the
/// reduced dense algebra (≈ 5.7 n_z³ a refresh, n_z = 12(C − 1)) within the covariance
/// thread's core at 41 and 81 nodes, where it costs accuracy
/// (docs/decisions/0001-reduced-error-subspace.md).
pub fn auto_control_nodes(nodes: usize) -> usize {
    let free = nodes.saturating_sub(1);
    ((0.7 * free as f64).round() as usize + 1).clamp(2.min(nodes), 16.min(nodes))
}

/// One form or the other (boxed: both are a few hundred bytes of buffer headers, made once).
pub enum CovarianceForm {
    Dense(Box<Covariance>),
    Subspace(Box<Subspace>),
}

impl CovarianceForm {
    /// The form of `kind` starting from the fine P₀ of `prior`.
    pub fn new(kind: CovarianceKind, prior: Covariance) -> CovarianceForm {
        match kind {
            CovarianceKind::Dense => CovarianceForm::Dense(Box::new(prior)),
            CovarianceKind::Subspace { control_nodes } => {
                let m = prior.states() / 12;
                CovarianceForm::Subspace(Box::new(Subspace::new(
                    m,
                    control_nodes,
                    &prior.p,
                    prior.observation(),
                )))
            }
        }
    }

    /// A gain buffer of this form's shape.
    pub fn new_gain(&self) -> Gain {
        match self {
            CovarianceForm::Dense(c) => {
                let mut g = Gain::with_rows(c.states() / 12, c.measurement_rows());
                c.posterior_into(&mut g.posterior, None);
                g
            }
            CovarianceForm::Subspace(s) => s.new_gain(),
        }
    }

    /// P⁻ of the next refresh, `ticks` ticks of `substeps` sub-steps of length h each from the
    /// refresh tick's point; `q` the white acceleration noise densities. Dense: linearized tick
    /// by tick along the predicted mean ([`predict_dense_interval`]); the subspace: one
    /// Crank–Nicolson step over the interval, linearized at x̂_r.
    pub fn predict_interval(
        &mut self,
        point: RefreshPoint,
        scratch: &mut IntervalScratch,
        (h, substeps): (f64, u32),
        ticks: u32,
        q: (f64, f64),
    ) {
        match self {
            CovarianceForm::Dense(c) => {
                predict_dense_interval(c, point, scratch, (h, substeps), ticks, q)
            }
            CovarianceForm::Subspace(s) => {
                let (model, x, u, _) = point;
                linearize(model, x, u, &mut scratch.lin);
                s.predict(&scratch.lin, h * (substeps * ticks) as f64, q);
            }
        }
    }

    pub fn factor(&mut self, r: f64) -> Result<(), CovarianceError> {
        match self {
            CovarianceForm::Dense(c) => c.factor(r).map(drop),
            CovarianceForm::Subspace(s) => s.factor(r),
        }
    }

    /// The gain of the k = `every` ticks after a refresh (the sparse form accounts for the k
    /// measurements it is applied to: [`Subspace::factor_interval`]; the dense multi-rate form
    /// takes one update per refresh).
    pub fn factor_interval(&mut self, r: f64, every: usize) -> Result<(), CovarianceError> {
        match self {
            CovarianceForm::Dense(c) => c.factor(r).map(drop),
            CovarianceForm::Subspace(s) => s.factor_interval(r, every),
        }
    }

    /// The covariance after the interval's measurements ([`Subspace::downdate_interval`]).
    pub fn downdate_interval(&mut self, r: f64, every: usize) -> Result<(), CovarianceError> {
        match self {
            CovarianceForm::Dense(c) => {
                c.downdate();
                Ok(())
            }
            CovarianceForm::Subspace(s) => s.downdate_interval(r, every),
        }
    }

    /// Keeps the covariance as it is now as tick `tick`'s posterior (`None`: the prior) in the
    /// gain buffer the next factorization fills: the gain handed over carries it.
    pub fn keep_posterior(&mut self, tick: Option<u64>) {
        match self {
            CovarianceForm::Dense(c) => c.keep_posterior(tick),
            CovarianceForm::Subspace(s) => s.keep_posterior(tick),
        }
    }

    /// The hat weights φ of the reduced subspace; `None` for the dense form.
    pub(crate) fn hat_weights(&self) -> Option<Vec<crate::subspace::Weights>> {
        match self {
            CovarianceForm::Dense(_) => None,
            CovarianceForm::Subspace(s) => Some(s.weights_phi().to_vec()),
        }
    }

    pub fn swap_gain(&mut self, other: &mut Gain) {
        match self {
            CovarianceForm::Dense(c) => c.swap_gain(other),
            CovarianceForm::Subspace(s) => s.swap_gain(other),
        }
    }

    pub fn downdate(&mut self) {
        match self {
            CovarianceForm::Dense(c) => c.downdate(),
            CovarianceForm::Subspace(s) => s.downdate(),
        }
    }
}
