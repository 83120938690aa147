//! The estimator role over blocks: Measurement_k in, Estimate_k out (the update), then
//! Command_k in (the prediction to k + 1). The single-process run and the estimator process both
//! call exactly this.

use crate::covariance::CovarianceError;
use crate::ekf::{CovarianceSteps, Ekf, FilterSettings};
use rodloop_shared::blocks::{Command, Estimate, Layout, Measurement};
use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{AppliedLoads, V3};
use rodloop_shared::dynamics::Simulator;
use rodloop_shared::guard::{Guard, Verdict};

/// The filter settings a configuration asks for.
pub fn settings(config: &Config) -> FilterSettings {
    let e = &config.estimator;
    FilterSettings {
        measurement_variance: config.sensor.noise_cov,
        process_noise: (e.process_noise_v, e.process_noise_w),
        initial_std: [
            e.initial_std_p,
            e.initial_std_eta,
            e.initial_std_v,
            e.initial_std_w,
        ],
        shape_prior: e.initial_prior == "shape",
        gain_delay: e.gain_delay as usize,
        gain_every: e.gain_every as usize,
        covariance_steps: match e.covariance_substeps {
            0 => CovarianceSteps::FewestStable,
            s => CovarianceSteps::Exactly(s as u32),
        },
        covariance_core: Some(e.covariance_core as usize),
        covariance: crate::form::CovarianceKind::from_config(
            &e.covariance,
            e.covariance_nodes,
            config.rod.nodes,
        ),
    }
}

/// Checks what the estimator of `config` would refuse, without starting it (the launcher asks
/// before anything is written or spawned).
pub fn check(config: &Config) -> Result<(), ConfigError> {
    let bound = rodloop_shared::dynamics::step_bound(
        &rodloop_shared::cosserat::RodModel::new(&config.rod),
        config.sim.dt,
        config.sim.max_substeps,
    )?;
    crate::ekf::covariance_substeps(config.sim.dt, &bound, settings(config).covariance_steps)
        .map(|_| ())
}

pub struct EstimatorRole {
    ekf: Ekf,
    guard: Guard,
    y: Vec<V3>,
    u: AppliedLoads,
    q: Vec<V3>,
    curvature: Vec<V3>,
    dt: f64,
    layout: Layout,
}

impl EstimatorRole {
    /// The estimate starts at the configured arm's initial state (undeformed and at rest, known
    /// precisely: paper, section V) with the configured uncertainty.
    pub fn new(config: &Config) -> Result<EstimatorRole, ConfigError> {
        let initial = Simulator::new(config)?.state().clone();
        let n = config.rod.nodes;
        Ok(EstimatorRole {
            ekf: Ekf::new(config, initial, settings(config))?,
            guard: Guard::new("Measurement", config),
            y: vec![V3::zeros(); n],
            u: AppliedLoads::zeros(n),
            q: vec![V3::zeros(); n - 1],
            curvature: vec![V3::zeros(); n - 1],
            dt: config.sim.dt,
            layout: Layout::new(n),
        })
    }

    pub fn ekf(&self) -> &Ekf {
        &self.ekf
    }

    /// Measurements rejected so far ([`Guard`]).
    pub fn rejected(&self) -> u64 {
        self.guard.rejected()
    }

    /// x̂_k = x̂⁻_k ⊕ K_k(y_k − p̂⁻_k), written to `out` with its strains. A rejected
    /// measurement ([`Guard`]: not finite, or a jump no arm makes) is not used: the filter
    /// coasts on its prediction, x̂_k = x̂⁻_k (the update runs with y_k = p̂⁻_k, a zero
    /// innovation, so the covariance pipeline keeps its pace). `Err` when the covariance fails
    /// or `safety.max_rejections` measurements in a row were rejected.
    pub fn update(
        &mut self,
        measurement: &Measurement,
        out: &mut Estimate,
    ) -> Result<Verdict, String> {
        let verdict = self.guard.admit(measurement)?;
        match verdict {
            Verdict::Good => measurement.positions(&mut self.y),
            Verdict::Rejected(_) => {
                let prior = self.ekf.estimate();
                for (i, y) in self.y.iter_mut().enumerate() {
                    *y = prior.position(i);
                }
            }
        }
        self.ekf
            .update(&self.y)
            .map_err(|e: CovarianceError| e.to_string())?;
        self.ekf.strains(&mut self.q, &mut self.curvature);
        let header = self.layout.header(measurement.header.tick, self.dt);
        out.fill(header, self.ekf.estimate(), &self.q, &self.curvature);
        Ok(verdict)
    }

    /// x̂⁻_{k+1} = step(x̂_k, u_k); `None`: no controller, no loads.
    pub fn predict(&mut self, command: Option<&Command>) {
        match command {
            Some(c) => c.loads(&mut self.u),
            None => self.u.clear(),
        }
        self.ekf.predict(&self.u);
    }
}
