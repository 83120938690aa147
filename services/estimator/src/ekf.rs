//! The extended Kalman filter on SO(3) of paper section IV: the state estimate is propagated by
//! the plant's own discrete dynamics, the error state ξ = (δp, δη, δv, δω) by the linearization
//! 𝒜_ξ, and a measurement of every free node's position corrects it multiplicatively,
//! R̂ ← R̂ exp(δη^). Pure library: `update` and `predict`, no I/O, no allocation per tick.

use crate::covariance::{Covariance, CovarianceError};
use crate::linearization::{linearize, Linearization};
use rodloop_plant::simulator::Simulator;
use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{AppliedLoads, RodModel, RodState, V3};
use rodloop_shared::so3;

/// Noise and initial-uncertainty settings of the filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FilterSettings {
    /// Measurement noise variance per axis, m² (R = σ²I).
    pub measurement_variance: f64,
    /// White acceleration noise densities on v (m²/s³) and ω (rad²/s³); the paper uses 0.
    pub process_noise: (f64, f64),
    /// Initial standard deviations of (p, η, v, ω).
    pub initial_std: [f64; 4],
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
    h: f64,
    substeps: u32,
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
        let (h, substeps) = (rod.bound().h, rod.bound().substeps);
        Ok(Ekf {
            lin: Linearization::new(n),
            cov: Covariance::new(n - 1, settings.initial_std),
            innovation: vec![0.0; 3 * (n - 1)],
            x: initial,
            model,
            rod,
            settings,
            h,
            substeps,
        })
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
        let n = self.model.grid.nodes;
        for i in 1..n {
            let r = y[i] - self.x.position(i);
            for k in 0..3 {
                self.innovation[3 * (i - 1) + k] = r[k];
            }
        }
        let dx = self
            .cov
            .update(&self.innovation, self.settings.measurement_variance)?;
        let m = n - 1;
        for a in 0..m {
            let i = a + 1;
            let part = |o: usize| V3::new(dx[o], dx[o + 1], dx[o + 2]);
            let (dp, deta) = (part(6 * a), part(6 * a + 3));
            let (dv, dw) = (part(6 * m + 6 * a), part(6 * m + 6 * a + 3));
            self.x.set_position(i, &(self.x.position(i) + dp));
            self.x
                .set_rotation(i, &(self.x.rotation(i) * so3::exp(&deta)));
            self.x.set_velocity(i, &(self.x.velocity(i) + dv));
            self.x
                .set_angular_velocity(i, &(self.x.angular_velocity(i) + dw));
        }
        Ok(())
    }

    /// x̂⁻_{k+1} = step(x̂_k, u_k) with the plant's dynamics; P⁻_{k+1} = F P Fᵀ + Q dt.
    pub fn predict(&mut self, u: &AppliedLoads) {
        linearize(&self.model, &self.x, u, &mut self.lin);
        self.propagate(u);
    }

    /// Diagnostic: as `predict`, but the covariance is propagated along the linearization at
    /// `about` (e.g. the true state) instead of the estimate.
    pub fn predict_about(&mut self, u: &AppliedLoads, about: &RodState) {
        linearize(&self.model, about, u, &mut self.lin);
        self.propagate(u);
    }

    /// P along the current linearization, x̂ along the plant's dynamics.
    fn propagate(&mut self, u: &AppliedLoads) {
        self.cov.predict(
            &self.lin,
            self.h,
            self.substeps,
            self.settings.process_noise,
        );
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
