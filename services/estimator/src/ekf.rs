//! The extended Kalman filter on SO(3) of paper section IV: the state estimate is propagated by
//! the plant's own discrete dynamics, the error state ξ = (δp, δη, δv, δω) by the linearization
//! 𝒜_ξ, and a measurement of every free node's position corrects it multiplicatively,
//! R̂ ← R̂ exp(δη^). Pure library: `update` and `predict`, no I/O, no allocation per tick.

use crate::covariance::{Covariance, CovarianceError, Gain};
use crate::form::{CovarianceForm, CovarianceKind};
use crate::linearization::{linearize, Linearization};
use crate::riccati::Riccati;
use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{AppliedLoads, RodModel, RodState, V3};
use rodloop_shared::dynamics::{Simulator, StepBound};
use rodloop_shared::so3;

/// x̂ ⊕ δx: positions and velocities add, rotations multiply, R̂ ← R̂ exp(δη^) (paper, appendix).
pub fn apply_correction(x: &mut RodState, dx: &[f64]) {
    let m = x.nodes() - 1;
    for a in 0..m {
        let i = a + 1;
        let part = |o: usize| V3::new(dx[o], dx[o + 1], dx[o + 2]);
        let (dp, deta) = (part(6 * a), part(6 * a + 3));
        let (dv, dw) = (part(6 * m + 6 * a), part(6 * m + 6 * a + 3));
        x.set_position(i, &(x.position(i) + dp));
        x.set_rotation(i, &(x.rotation(i) * so3::exp(&deta)));
        x.set_velocity(i, &(x.velocity(i) + dv));
        x.set_angular_velocity(i, &(x.angular_velocity(i) + dw));
    }
}

/// How many kick–drift–kick sub-steps the covariance's transition takes per tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CovarianceSteps {
    /// The plant's: the exact Jacobian of its tick.
    Plant,
    /// The fewest whose linearized step is stable, h < 2/ω_max (the plant keeps a safety
    /// factor below that): 1 at 21 nodes, where the plant takes 2.
    FewestStable,
    /// Exactly this many; refused if dt/N is at or above the stability limit.
    Exactly(u32),
}

/// The covariance's sub-steps per tick for the control tick `dt` and the plant's step bound,
/// or the error that names the stability limit (a linearized kick–drift–kick step is stable
/// for h < 2/ω_max: the same bound the plant integrates under).
pub fn covariance_substeps(
    dt: f64,
    bound: &StepBound,
    steps: CovarianceSteps,
) -> Result<u32, ConfigError> {
    // the smallest N with dt/N < h_limit
    let fewest = (dt / bound.h_limit).floor() as u32 + 1;
    let substeps = match steps {
        CovarianceSteps::Plant => bound.substeps,
        CovarianceSteps::FewestStable => fewest,
        CovarianceSteps::Exactly(s) => s,
    };
    if substeps < fewest {
        return Err(ConfigError::new(
            "estimator.covariance_substeps",
            format!(
                "= {substeps} is too few: a sub-step of dt/{substeps} = {:.4e} s is not below the \
                 stability limit 2/ω_max = {:.4e} s; accepted: 0 (the fewest stable, {fewest}) \
                 or at least {fewest}",
                dt / substeps.max(1) as f64,
                bound.h_limit
            ),
        ));
    }
    Ok(substeps)
}

/// Noise and initial-uncertainty settings of the filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FilterSettings {
    /// Measurement noise variance per axis, m² (R = σ²I).
    pub measurement_variance: f64,
    /// White acceleration noise densities on v (m²/s³) and ω (rad²/s³); the paper uses 0.
    pub process_noise: (f64, f64),
    /// Initial standard deviations of (p, η, v, ω).
    pub initial_std: [f64; 4],
    /// P₀ of an uncertain shape ([`Covariance::shape_prior`]) instead of independent nodes.
    pub shape_prior: bool,
    /// 0: the covariance is updated on the calling thread, every tick, before the gain is used
    /// (the sequential exact filter). d ≥ 1: on a covariance thread; tick k's correction uses
    /// the gain that thread computed for tick k − d + 1 (d = 1: the same filter, off the
    /// critical path), fixed by configuration, never by timing.
    pub gain_delay: usize,
    /// k ≥ 1: the covariance takes the measurement update (and makes a gain) at ticks that are
    /// multiples of k only, and is propagated from one refresh to the next in one chain of the
    /// k ticks' sub-steps linearized at the refresh tick's estimate; the ticks between are
    /// corrected with that gain (1: the exact filter). Fixed by configuration, so a run stays
    /// deterministic.
    pub gain_every: usize,
    /// Sub-steps per tick of the covariance's transition.
    pub covariance_steps: CovarianceSteps,
    /// The core the covariance thread is pinned to (d ≥ 1).
    pub covariance_core: Option<usize>,
    /// The covariance's form: dense, or the reduced subspace (on the covariance thread only).
    pub covariance: CovarianceKind,
}

pub struct Ekf {
    model: RodModel,
    /// The plant's discrete dynamics, run on the estimate.
    rod: Simulator,
    x: RodState,
    lin: Linearization,
    cov: Covariance,
    settings: FilterSettings,
    innovation: Vec<f64>,
    /// The covariance's sub-step and sub-steps per tick.
    h: f64,
    substeps: u32,
    /// The tick the estimate is at.
    tick: u64,
    /// The covariance thread (gain_delay ≥ 1) and the gain in use.
    riccati: Option<Riccati>,
    gain: Gain,
    /// The refresh tick whose gain `gain` holds (covariance thread).
    gain_of: Option<u64>,
}

impl Ekf {
    /// A filter for the configured rod starting from the estimate `initial`.
    pub fn new(
        config: &Config,
        initial: RodState,
        settings: FilterSettings,
    ) -> Result<Ekf, ConfigError> {
        let rod = Simulator::with_state(config, initial.clone())?;
        let model = rod.model().clone();
        let n = model.grid.nodes;
        let substeps = covariance_substeps(config.sim.dt, rod.bound(), settings.covariance_steps)?;
        let h = config.sim.dt / substeps as f64;
        let prior = || match settings.shape_prior {
            true => Covariance::shape_prior(n - 1, model.grid.ds, settings.initial_std),
            false => Covariance::new(n - 1, settings.initial_std),
        };
        let cov = prior();
        let mut gain = Gain::new(n - 1);
        let riccati =
            match (settings.gain_delay, settings.covariance) {
                (0, CovarianceKind::Dense) => None,
                (0, _) => return Err(ConfigError::new(
                    "estimator.covariance",
                    "= \"sparse\" runs on the covariance thread only; accepted: \"sparse\" with \
                     estimator.gain_delay ≥ 1, or \"dense\"",
                )),
                (d, kind) => {
                    let form = CovarianceForm::new(kind, prior());
                    gain = form.new_gain();
                    Some(Riccati::start(
                        form,
                        model.clone(),
                        settings,
                        (h, substeps),
                        d,
                    ))
                }
            };
        Ok(Ekf {
            lin: Linearization::new(n),
            cov,
            tick: 0,
            riccati,
            gain,
            gain_of: None,
            innovation: vec![0.0; 3 * (n - 1)],
            x: initial,
            model,
            rod,
            settings,
            h,
            substeps,
        })
    }

    /// With a covariance thread: the durations of its Riccati steps so far (ns).
    pub fn riccati_steps(&self) -> Option<hdrhistogram::Histogram<u64>> {
        self.riccati.as_ref().and_then(|r| r.steps())
    }

    pub fn estimate(&self) -> &RodState {
        &self.x
    }

    pub fn covariance(&self) -> &Covariance {
        &self.cov
    }

    pub fn model(&self) -> &RodModel {
        &self.model
    }

    /// x̂_k = x̂⁻_k ⊕ K_k (y_k − p̂⁻_k) with `y[i]` the measured position of node i (node 0, the
    /// clamped base, is not used).
    pub fn update(&mut self, y: &[V3]) -> Result<(), CovarianceError> {
        self.set_innovation(y);
        let every = self.settings.gain_every.max(1) as u64;
        match &self.riccati {
            None if every == 1 => {
                let dx = self
                    .cov
                    .update(&self.innovation, self.settings.measurement_variance)?;
                apply_correction(&mut self.x, dx);
            }
            None => {
                // a refresh tick: the gain of P⁻_k, kept for the ticks up to the next refresh
                if self.tick.is_multiple_of(every) {
                    self.cov.factor(self.settings.measurement_variance)?;
                    self.cov.swap_gain(&mut self.gain);
                    self.cov.downdate();
                }
                let dx = self.gain.correction(&self.innovation);
                apply_correction(&mut self.x, dx);
            }
            Some(pipe) => {
                self.gain_of = Some(pipe.wait_for_gain(self.tick, self.gain_of, &mut self.gain)?);
                let dx = self.gain.correction(&self.innovation);
                apply_correction(&mut self.x, dx);
            }
        }
        Ok(())
    }

    fn set_innovation(&mut self, y: &[V3]) {
        for i in 1..self.model.grid.nodes {
            let r = y[i] - self.x.position(i);
            for k in 0..3 {
                self.innovation[3 * (i - 1) + k] = r[k];
            }
        }
    }

    /// x̂⁻_{k+1} = step(x̂_k, u_k) with the plant's dynamics, and the covariance (on this
    /// thread, or handed with (x̂_k, u_k) to the covariance thread): with a gain every tick,
    /// P⁻_{k+1} = F_k P_k F_kᵀ + Q dt; with a gain every k ticks, at each refresh tick r
    /// P⁻_{r+k} = F P_r Fᵀ + Q k dt in one chain of the k ticks' sub-steps linearized at
    /// (x̂_r, u_r) — the ticks between change nothing the covariance needs (see
    /// [`Covariance::predict`]).
    pub fn predict(&mut self, u: &AppliedLoads) {
        match &self.riccati {
            None => {
                let every = self.settings.gain_every.max(1) as u64;
                if self.tick.is_multiple_of(every) {
                    linearize(&self.model, &self.x, u, &mut self.lin);
                    self.cov.predict(
                        &self.lin,
                        self.h,
                        self.substeps * every as u32,
                        self.settings.process_noise,
                    );
                }
                self.step_state(u);
            }
            Some(pipe) => {
                pipe.hand_over(self.tick, &self.x, u);
                self.step_state(u);
            }
        }
        self.tick += 1;
    }

    /// Diagnostic: as `predict`, but the covariance is propagated along the linearization at
    /// `about` (e.g. the true state) instead of the estimate (sequential filters with a gain
    /// every tick only).
    pub fn predict_about(&mut self, u: &AppliedLoads, about: &RodState) {
        linearize(&self.model, about, u, &mut self.lin);
        self.propagate(u);
        self.tick += 1;
    }

    /// P along the current linearization, x̂ along the plant's dynamics.
    fn propagate(&mut self, u: &AppliedLoads) {
        self.cov.predict(
            &self.lin,
            self.h,
            self.substeps,
            self.settings.process_noise,
        );
        self.step_state(u);
    }

    fn step_state(&mut self, u: &AppliedLoads) {
        self.rod.load_state(&self.x);
        self.rod.set_applied(u);
        self.rod.step();
        self.x.load_from(self.rod.state());
    }

    /// q̂ = R̂ᵀp̂_s and û = (R̂ᵀR̂_s)^∨ per edge (the discrete strains of the estimate).
    pub fn strains(&self, q: &mut [V3], u: &mut [V3]) {
        let ds = self.model.grid.ds;
        for j in 0..self.model.grid.nodes - 1 {
            let (qj, uj) = rodloop_shared::cosserat::edge_strains(
                ds,
                &self.x.position(j),
                &self.x.position(j + 1),
                &self.x.rotation(j),
                &self.x.rotation(j + 1),
            );
            q[j] = qj;
            u[j] = uj;
        }
    }
}
