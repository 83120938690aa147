//! The arm's material, estimated: the bending stiffness E·J₁,₂ and the density ρ of the filter's
//! model as scales b = e^θ_b, d = e^θ_d of `estimator.rod`'s, by the recursive prediction-error
//! method on the filter's own innovations (Ljung & Söderström, *Theory and Practice of Recursive
//! Identification*, 1983, §3.7 and §4.3: RPEM with an extended Kalman filter as the predictor).
//!
//! The predictor is the filter: x̂⁻_{k+1} = f(x̂_k, u_k; θ), x̂_k = x̂⁻_k ⊕ K_k ν_k with the
//! innovation ν_k = y_k − h(x̂⁻_k). Its sensitivities W_k = ∂x̂⁻_k/∂θ (error-state coordinates,
//! one column a parameter) follow it:
//!   ψ_k = H W_k                                    (= −∂ν_k/∂θ)
//!   M_k = W_k − K_k ψ_k                            (∂x̂_k/∂θ; ∂K/∂θ neglected, as in the RPEM)
//!   W_{k+1} = F_k M_k + ∂f/∂θ                      (F_k = ∂f/∂x at x̂_k)
//! and the last is one forward difference of the model's own step per parameter,
//! (f(x̂_k ⊕ εM_k; θ + εe_j) ⊖ f(x̂_k; θ))/ε, so it needs no Jacobian of its own. The
//! Gauss–Newton step on the innovations' sum of squares (R = σ²I) then is
//!   𝓡_k = λ𝓡_{k−1} + ψ_kᵀψ_k/σ²,  θ_k = θ_{k−1} + 𝓡_k⁻¹ ψ_kᵀ ν_k/σ²
//! with a forgetting factor λ (the sensitivities of the first frames are taken where θ is far
//! off) and a prior 𝓡₀ = I/σ_θ².
//!
//! The slow shape only: stiffness enters through bending alone (the axial, shear and torsional
//! stiffnesses set the stiff modes, whose sensitivities to E are large enough to shake the
//! filter apart), and the state is not corrected along M when θ moves (that correction
//! destabilizes the filter too): the filter's own gain takes it to the new model
//! (docs/decisions/0006-material-estimation.md). No allocation per tick.

use crate::covariance::Gain;
use crate::ekf::{apply_correction, difference};
use crate::observation::Observation;
use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{AppliedLoads, RodState};
use rodloop_shared::dynamics::Simulator;

/// The parameters: ln of the bending stiffness's scale and of the density's.
pub const PARAMETERS: usize = 2;

/// Prior standard deviation of θ (ln scale): wide enough that θ moves within a run's first
/// seconds (a narrow prior holds the scales near 1 for a whole run), with [`FORGETTING_S`] of
/// memory (docs/decisions/0006-material-estimation.md).
const PRIOR_STD: f64 = 1.0;
/// The forgetting's time constant, s: λ = exp(−T_frame/τ) per frame, so information older than
/// ≈ τ fades (the first frames' sensitivities are taken where θ is far off).
const FORGETTING_S: f64 = 2.0;
/// The fastest θ may move, per second (ln scale).
const MAX_RATE: f64 = 1.0;
/// The scales θ may reach: bending 1/2–2, density 0.8–1.25 (below 0.8 the stiff modes' step
/// would lose its safety factor, [`Simulator::scale_material`]).
const BOUNDS: [(f64, f64); PARAMETERS] = [
    (-std::f64::consts::LN_2, std::f64::consts::LN_2),
    (-0.223, 0.223),
];

pub struct Material {
    theta: [f64; PARAMETERS],
    /// 𝓡: the information about θ.
    info: [[f64; PARAMETERS]; PARAMETERS],
    /// W (before a frame's update), then M (after): ∂x̂/∂θ_j in error-state coordinates.
    sensitivity: [Vec<f64>; PARAMETERS],
    /// ψ_j = H W_j, one entry per marker coordinate.
    psi: [Vec<f64>; PARAMETERS],
    /// The model stepped from x̂ ⊕ εM_j with θ + εe_j.
    shadow: Simulator,
    probe: RodState,
    variance: f64,
    tuning: Tuning,
    frame_s: f64,
}

/// The method's constants (the defaults above).
#[derive(Clone, Copy, Debug)]
pub struct Tuning {
    /// σ_θ of the prior, ln scale.
    pub prior_std: f64,
    /// τ of the forgetting, s.
    pub forgetting: f64,
    /// The fastest θ may move, 1/s (0: θ frozen, the sensitivities still propagated).
    pub max_rate: f64,
}

impl Default for Tuning {
    fn default() -> Tuning {
        Tuning {
            prior_std: PRIOR_STD,
            forgetting: FORGETTING_S,
            max_rate: MAX_RATE,
        }
    }
}

impl Material {
    /// For the filter's model (`config`, its `rod` the estimator's) starting at `initial`,
    /// with `rows` measured coordinates per frame of variance `variance` each, a frame every
    /// `frame_s` seconds.
    pub fn new(
        config: &Config,
        initial: &RodState,
        rows: usize,
        variance: f64,
        frame_s: f64,
    ) -> Result<Material, ConfigError> {
        let dim = 12 * (initial.nodes() - 1);
        let tuning = Tuning::default();
        let p0 = 1.0 / tuning.prior_std.powi(2);
        Ok(Material {
            theta: [0.0; PARAMETERS],
            info: [[p0, 0.0], [0.0, p0]],
            sensitivity: [vec![0.0; dim], vec![0.0; dim]],
            psi: [vec![0.0; rows], vec![0.0; rows]],
            shadow: Simulator::with_state(config, initial.clone())?,
            probe: initial.clone(),
            variance,
            tuning,
            frame_s,
        })
    }

    /// Set the scales (a filter that starts from a material it believes, or a test's).
    pub fn set_scales(&mut self, scales: [f64; PARAMETERS]) {
        self.theta = scales.map(f64::ln);
    }

    pub fn set_tuning(&mut self, tuning: Tuning) {
        self.tuning = tuning;
    }

    /// ∂x̂/∂θ_j (W before a frame's update, M after), error-state coordinates.
    pub fn sensitivity(&self, j: usize) -> &[f64] {
        &self.sensitivity[j]
    }

    /// The scales (bending, density) of `estimator.rod`'s.
    pub fn scales(&self) -> [f64; PARAMETERS] {
        self.theta.map(f64::exp)
    }

    /// W_{k+1} = F_k M_k + ∂f/∂θ, by one forward difference of the model's step per parameter
    /// from `from` (x̂_k) to `to` (x̂⁻_{k+1} = f(x̂_k, u)).
    pub fn step(&mut self, from: &RodState, to: &RodState, u: &AppliedLoads) {
        let scales = self.scales();
        for j in 0..PARAMETERS {
            let w = &mut self.sensitivity[j];
            // a perturbation small against the state's scales, and well above its rounding
            let largest = w.iter().fold(0.0f64, |a, v| a.max(v.abs()));
            let eps = 1e-6 / largest.max(1.0);
            self.probe.load_from(from);
            for v in w.iter_mut() {
                *v *= eps;
            }
            apply_correction(&mut self.probe, w);
            let mut s = scales;
            s[j] *= eps.exp();
            self.shadow.load_scaled(&self.probe, u, s[0], s[1]);
            self.shadow.step();
            difference(self.shadow.state(), to, w);
            for v in w.iter_mut() {
                *v /= eps;
            }
        }
    }

    /// A frame's innovation ν (before the state's correction): ψ = H W, the Gauss–Newton step
    /// of θ. Returns the new scales.
    pub fn observe(&mut self, obs: Option<&Observation>, innovation: &[f64]) -> [f64; PARAMETERS] {
        for j in 0..PARAMETERS {
            measured(obs, &self.sensitivity[j], &mut self.psi[j]);
        }
        let lambda = (-self.frame_s / self.tuning.forgetting).exp();
        let max_step = self.tuning.max_rate * self.frame_s;
        let mut g = [0.0; PARAMETERS];
        for a in 0..PARAMETERS {
            g[a] = dot(&self.psi[a], innovation) / self.variance;
            for b in 0..PARAMETERS {
                self.info[a][b] =
                    lambda * self.info[a][b] + dot(&self.psi[a], &self.psi[b]) / self.variance;
            }
        }
        // the prior's information fades with the rest; keep it as a floor (θ stays regular)
        let floor = 1.0 / self.tuning.prior_std.powi(2);
        for a in 0..PARAMETERS {
            self.info[a][a] = self.info[a][a].max(floor);
        }
        let [[a, b], [c, d]] = self.info;
        let det = a * d - b * c;
        if det.is_finite() && det > 0.0 {
            let step = [(d * g[0] - b * g[1]) / det, (a * g[1] - c * g[0]) / det];
            for j in 0..PARAMETERS {
                let s = step[j].clamp(-max_step, max_step);
                if s.is_finite() {
                    self.theta[j] = (self.theta[j] + s).clamp(BOUNDS[j].0, BOUNDS[j].1);
                }
            }
        }
        self.scales()
    }

    /// M = W − K ψ: the correction's own sensitivity, through the gain `correction` applies.
    pub fn correct(&mut self, gain: &mut Gain) {
        for j in 0..PARAMETERS {
            let dx = gain.correction(&self.psi[j]);
            for (w, d) in self.sensitivity[j].iter_mut().zip(dx) {
                *w -= d;
            }
        }
    }

    /// The sensitivities, to keep with a tick's prior (late frames go back to them).
    pub fn save(&self, into: &mut [Vec<f64>; PARAMETERS]) {
        for j in 0..PARAMETERS {
            into[j].copy_from_slice(&self.sensitivity[j]);
        }
    }

    pub fn restore(&mut self, from: &[Vec<f64>; PARAMETERS]) {
        for j in 0..PARAMETERS {
            self.sensitivity[j].copy_from_slice(&from[j]);
        }
    }

    /// Zero sensitivities of the filter's state size, for a history of ticks.
    pub fn blank(&self) -> [Vec<f64>; PARAMETERS] {
        self.sensitivity.clone().map(|mut v| {
            v.fill(0.0);
            v
        })
    }
}

/// H w: the markers' (or the free nodes') position coordinates of the error-state vector w.
fn measured(obs: Option<&Observation>, w: &[f64], out: &mut [f64]) {
    for m in 0..out.len() / 3 {
        for k in 0..3 {
            out[3 * m + k] = match obs {
                Some(o) => o
                    .entries(m)
                    .iter()
                    .map(|&(node, weight)| weight * w[6 * node + k])
                    .sum(),
                None => w[6 * m + k],
            };
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
