//! The plant's disturbance: a random force and moment per unit length on every free node of the
//! plant's rod (`sim.disturbance_force` σ_f, `sim.disturbance_moment` σ_l,
//! `sim.disturbance_time_constant` τ) — air, cable drag, actuator noise: the noise a filter's
//! process noise stands for, so that the filter's consistency can be measured against a truth
//! that has it. Off (σ_f = σ_l = 0, the default) nothing is drawn and the plant is the paper's.
//!
//! ## What is drawn
//! At every free node i and for each global component, a density f_i(t) (N/m; the moment's
//! l_i(t), N·m/m) independent of every other node's and component's. White (τ = 0): zero mean,
//! E[f_i(t) f_i(t')] = σ_f² δ(t − t'), σ_f² the intensity (the two-sided power spectral density,
//! (N/m)²/Hz — the "q" of a Kalman filter's P⁻ = F P Fᵀ + q·dt; a one-sided PSD is 2σ_f²). The
//! node's force is its length share w_i (ds inside, ds/2 at the tip) times the density,
//! F_i = w_i f_i, of intensity σ_f² w_i² (N²/Hz) — w_i², not w_i, because the density is one
//! value over the node's whole length, not a field white in s. Its acceleration is
//! F_i/m_i = f_i/ρA (m_i = ρA w_i), intensity σ_f²/(ρA)² m²/s³ at every node, the tip as well.
//!
//! ## Over a tick
//! One value of the density is drawn for each control tick dt, and its impulse over the tick,
//! w_i f_i dt, is delivered to the node at the tick's end (`Simulator::step`): v += w f dt/m,
//! ω += J⁻¹Rᵀ(w l dt). White, the drawn value has variance σ_f²/dt, so the impulse has variance
//! σ_f² w² dt — the integral of white noise of intensity σ_f² w² over dt — and a node's velocity
//! gains σ_f² dt/(ρA)² a tick: exactly the filter's P⁻ = F P Fᵀ + q_v·dt, whose noise also
//! enters the velocities at the tick's end. An impulse puts into every mode of the rod, slow or
//! stiff, the energy ½σ²w²dt/m a tick that continuous white forcing puts in (the energy a white
//! force adds grows at ½σ²/m whatever the stiffness), where the same value held as a force over
//! the tick gives a mode of frequency ω only sinc²(ωdt/2) of it (the zero-order hold's
//! spectrum): 0.71 at the rod's axial mode, ω·dt ≈ 2 at the paper's grid. One draw a tick
//! rather than one a sub-step: the stream's values do not depend on how many sub-steps the
//! grid's stiffness asks for, and the filter's noise is a tick's.
//!
//! ## Ornstein–Uhlenbeck (τ > 0)
//! x_{k+1} = a x_k + √(1 − a²) s w_k, w_k ~ N(0, 1), a = exp(−dt/τ): the exact discretization of
//! the OU process dx = −x/τ dt + … sampled every dt (Gillespie, "Exact numerical simulation of
//! the Ornstein–Uhlenbeck process and its integral", Phys. Rev. E 54, 2084 (1996)), started in its stationary distribution x_0 ~ N(0, s²). What is kept is the
//! low-frequency intensity: a sequence, a value a tick, of stationary variance s² and lag-one
//! correlation a has the long-run variance of its integral per unit time
//! s² dt (1 + a)/(1 − a) = s² dt coth(dt/2τ), so s² = σ² tanh(dt/2τ)/dt makes it σ² exactly, the white case's: a filter's
//! q is the same for either. That s² is σ²/2τ (the continuous OU process of intensity σ² and
//! time constant τ) to a relative (dt/τ)²/12, and σ²/dt (white) as τ → 0.
//!
//! ## The stream
//! ChaCha20 seeded with `sim.seed` on its own stream [`DISTURBANCE_STREAM`] (the sensor's is
//! `crate::sensor::MEASUREMENT_STREAM`): each tick, the force's components node by node (x, y, z
//! of node 1, then node 2, …), then the moment's; a density of 0 draws nothing.
//!
//! ## The filter's process noise ([`process_noise_for_disturbance`])
//! The densities of neighbouring plant nodes are independent, so the disturbance is, on scales
//! above the plant's spacing ds, a field white in s of intensity σ_f² ds ((N/m)²·m/Hz). A node
//! of the estimator's grid (spacing ds_e) moves with the plant's ds_e/ds nodes around it, whose
//! mean density has intensity σ_f² ds/ds_e: the filter's q_v = (σ_f/ρA)² · ds/ds_e, ρA the
//! estimator's mass per length (the filter's model is all it knows of the arm's mass), and
//! q_ω = (σ_l/ρJ₁)² · ds/ds_e, ρJ₁ its bending inertia per length. The body-frame angular
//! accelerations of an isotropic moment have intensities σ_l²/(ρJ_k)² per body axis; the
//! filter's one q_ω is the bending axes', which overstates the torsion axis's (ρJ₃ = 2ρJ₁) 4×,
//! on the safe side.

use crate::config::Config;
use crate::cosserat::{RodModel, V3};
use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, StandardNormal};

/// The ChaCha stream of the plant's disturbance (streams of one seed are independent).
pub const DISTURBANCE_STREAM: u64 = 2;

/// The disturbance densities of one rod, drawn a tick at a time (module docs). Everything is
/// allocated when it is made; [`Disturbance::draw`] allocates nothing.
pub struct Disturbance {
    /// Per global component, per node: the force density over the current tick, N/m (node 0,
    /// the clamped base, stays 0).
    force: [Vec<f64>; 3],
    /// The same for the moment density, N·m/m.
    moment: [Vec<f64>; 3],
    /// Stationary standard deviation s of each drawn force component, N/m.
    force_std: f64,
    /// The same for the moment, N·m/m.
    moment_std: f64,
    /// a = exp(−dt/τ); 0: white.
    a: f64,
    /// √(1 − a²).
    b: f64,
    /// Whether a tick has been drawn (the first is drawn from the stationary distribution).
    started: bool,
    rng: Box<ChaCha20Rng>,
}

impl Disturbance {
    /// The disturbance `config.sim` asks for on a rod of `nodes` nodes, or `None` when both its
    /// densities are 0. `config` is a validated one (the densities finite and ≥ 0).
    pub fn new(config: &Config, nodes: usize) -> Option<Disturbance> {
        let s = &config.sim;
        if s.disturbance_force == 0.0 && s.disturbance_moment == 0.0 {
            return None;
        }
        let (dt, tau) = (s.dt, s.disturbance_time_constant);
        // s²/σ²: 1/dt white, tanh(dt/2τ)/dt for the OU process (module docs)
        let (per_intensity, a) = match tau {
            t if t > 0.0 => ((0.5 * dt / t).tanh() / dt, (-dt / t).exp()),
            _ => (1.0 / dt, 0.0),
        };
        let mut rng = ChaCha20Rng::seed_from_u64(s.seed);
        rng.set_stream(DISTURBANCE_STREAM);
        Some(Disturbance {
            force: std::array::from_fn(|_| vec![0.0; nodes]),
            moment: std::array::from_fn(|_| vec![0.0; nodes]),
            force_std: s.disturbance_force * per_intensity.sqrt(),
            moment_std: s.disturbance_moment * per_intensity.sqrt(),
            a,
            b: (1.0 - a * a).sqrt(),
            started: false,
            rng: Box::new(rng),
        })
    }

    /// The densities of the next tick (the first from the stationary distribution). No
    /// allocation.
    pub fn draw(&mut self) {
        let (a, b, started) = (self.a, self.b, self.started);
        let rng = &mut *self.rng;
        let mut next = |x: &mut [Vec<f64>; 3], std: f64| {
            if std == 0.0 {
                return;
            }
            for i in 1..x[0].len() {
                for c in x.iter_mut() {
                    let w: f64 = StandardNormal.sample(rng);
                    c[i] = match started {
                        true => a * c[i] + b * (std * w),
                        false => std * w,
                    };
                }
            }
        };
        next(&mut self.force, self.force_std);
        next(&mut self.moment, self.moment_std);
        self.started = true;
    }

    /// Node i's force density over the current tick, global frame, N/m.
    pub fn force(&self, i: usize) -> V3 {
        V3::new(self.force[0][i], self.force[1][i], self.force[2][i])
    }

    /// Node i's moment density over the current tick, global frame, N·m/m.
    pub fn moment(&self, i: usize) -> V3 {
        V3::new(self.moment[0][i], self.moment[1][i], self.moment[2][i])
    }

    /// Whether a moment is drawn at all.
    pub fn has_moment(&self) -> bool {
        self.moment_std != 0.0
    }

    /// The stationary standard deviations (s_f, s_l) of each drawn component (module docs).
    pub fn stationary_std(&self) -> (f64, f64) {
        (self.force_std, self.moment_std)
    }
}

/// The process noise (q_v m²/s³, q_ω rad²/s³) of the filter of `config` that its plant's
/// disturbance implies, on the estimator's grid and model: (σ_f/ρA)² ds/ds_e and
/// (σ_l/ρJ₁)² ds/ds_e (module docs) — what `estimator.process_noise_v` and `_w` are set to for
/// a filter whose Q describes the truth. Both 0 without a disturbance.
pub fn process_noise_for_disturbance(config: &Config) -> (f64, f64) {
    let s = &config.sim;
    if s.disturbance_force == 0.0 && s.disturbance_moment == 0.0 {
        return (0.0, 0.0);
    }
    let model = RodModel::new(&config.model_rod());
    let ds = config.rod.length / (config.rod.nodes as f64 - 1.0);
    let ratio = ds / model.grid.ds;
    let section = &model.section;
    (
        (s.disturbance_force / section.rho_area).powi(2) * ratio,
        (s.disturbance_moment / section.rho_inertia.x).powi(2) * ratio,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(force: f64, moment: f64, tau: f64) -> Config {
        let mut c = Config::default();
        c.sim.disturbance_force = force;
        c.sim.disturbance_moment = moment;
        c.sim.disturbance_time_constant = tau;
        c
    }

    #[test]
    fn no_density_is_no_disturbance() {
        assert!(Disturbance::new(&config(0.0, 0.0, 0.3), 21).is_none());
        assert_eq!(
            process_noise_for_disturbance(&config(0.0, 0.0, 0.0)),
            (0.0, 0.0)
        );
    }

    /// The white density's variance is σ²/dt, independent across ticks, nodes and
    /// components (sample moments of 400 ticks × 20 nodes × 3 components).
    #[test]
    fn a_white_density_has_variance_intensity_over_dt() {
        let c = config(0.3, 0.0, 0.0);
        let mut d = Disturbance::new(&c, 21).expect("on");
        let (mut sum_sq, mut lag, mut n) = (0.0, 0.0, 0usize);
        let mut before = [0.0; 21];
        for tick in 0..400 {
            d.draw();
            for i in 1..21 {
                let f = d.force(i);
                sum_sq += f.norm_squared();
                n += 3;
                if tick > 0 {
                    lag += f.x * before[i];
                }
                before[i] = f.x;
                assert_eq!(d.moment(i), V3::zeros());
            }
        }
        let expected = 0.3f64.powi(2) / c.sim.dt;
        let var = sum_sq / n as f64;
        // 24 000 samples: the variance's relative standard error is √(2/24000) ≈ 0.9 %
        assert!((var / expected - 1.0).abs() < 0.04, "{var} vs {expected}");
        let corr = lag / (399.0 * 20.0) / expected;
        assert!(corr.abs() < 0.05, "lag-one correlation {corr}");
    }

    /// The OU density: stationary variance σ²/2τ (the continuous process's, within
    /// (dt/τ)²/12) from the first tick, lag-one correlation exp(−dt/τ).
    #[test]
    fn an_ou_density_has_the_stationary_variance_and_correlation() {
        let tau = 10.0 * 2e-4;
        let c = config(0.0, 0.02, tau);
        let nodes = 41;
        let (mut first, mut sum_sq, mut lag, mut n) = (0.0, 0.0, 0.0, 0usize);
        let mut before = vec![0.0; nodes];
        for seed in 0..20 {
            let mut c = c.clone();
            c.sim.seed = seed;
            let mut d = Disturbance::new(&c, nodes).expect("on");
            for tick in 0..200 {
                d.draw();
                for i in 1..nodes {
                    let l = d.moment(i);
                    if tick == 0 {
                        first += l.norm_squared();
                    }
                    sum_sq += l.x * l.x;
                    n += 1;
                    if tick > 0 {
                        lag += l.x * before[i];
                    }
                    before[i] = l.x;
                }
            }
        }
        let s2 = 0.02f64.powi(2) / (2.0 * tau);
        let first = first / (20.0 * 40.0 * 3.0);
        assert!((first / s2 - 1.0).abs() < 0.1, "first tick {first} vs {s2}");
        // ≈ 160 000 samples, but correlated over ≈ 2τ/dt = 20 ticks: ≈ 8000 independent ones
        let var = sum_sq / n as f64;
        assert!((var / s2 - 1.0).abs() < 0.06, "{var} vs {s2}");
        let corr = lag / (20.0 * 199.0 * 40.0) / var;
        let a = (-2e-4 / tau).exp();
        assert!((corr - a).abs() < 0.02, "lag-one correlation {corr} vs {a}");
    }

    /// Same seed, same draws; another seed or the sensor's stream, others.
    #[test]
    fn the_stream_is_the_seeds_own() {
        let draw = |seed: u64| {
            let mut c = config(1.0, 1.0, 0.0);
            c.sim.seed = seed;
            let mut d = Disturbance::new(&c, 5).expect("on");
            d.draw();
            (d.force(3), d.moment(4))
        };
        assert_eq!(draw(7), draw(7));
        assert_ne!(draw(7), draw(8));
        // not the sensor's stream: its first normals of the same seed are other numbers
        let mut sensor = ChaCha20Rng::seed_from_u64(7);
        sensor.set_stream(crate::sensor::MEASUREMENT_STREAM);
        let first: f64 = StandardNormal.sample(&mut sensor);
        let mut c = config(1.0, 0.0, 0.0);
        c.sim.seed = 7;
        let mut d = Disturbance::new(&c, 3).expect("on");
        d.draw();
        let s = d.stationary_std().0;
        assert_ne!(d.force(1).x, s * first);
    }

    /// The mapping: (σ_f/ρA)², (σ_l/ρJ₁)² on the plant's own grid (the paper's rod: ρA =
    /// 2000·π·0.02² kg/m, ρJ₁ = 2000·π·0.02⁴/4 kg·m), times ds/ds_e on a coarser one.
    #[test]
    fn the_process_noise_is_the_densitys_acceleration() {
        let c = config(0.05, 1e-5, 0.0);
        let rho_a = 2000.0 * std::f64::consts::PI * 0.02f64.powi(2);
        let rho_j = 2000.0 * std::f64::consts::PI * 0.02f64.powi(4) / 4.0;
        let (q_v, q_w) = process_noise_for_disturbance(&c);
        assert!(
            (q_v / (0.05f64 / rho_a).powi(2) - 1.0).abs() < 1e-12,
            "{q_v}"
        );
        assert!(
            (q_w / (1e-5f64 / rho_j).powi(2) - 1.0).abs() < 1e-12,
            "{q_w}"
        );
        let mut fine = c.clone();
        fine.rod.nodes = 81;
        let (q_v81, _) = process_noise_for_disturbance(&fine);
        assert!((q_v81 / q_v - 0.25).abs() < 1e-12, "{q_v81}");
    }
}
