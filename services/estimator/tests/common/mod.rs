//! The open-loop scenario the estimator tests share: the arm moving (a tip-heavy velocity and a
//! bending rate), pushed by a distributed force swinging at 1.5 Hz, while the filter starts at
//! the arm at rest — it has to recover the velocities.
use rodloop_estimator::ekf::{CovarianceSteps, FilterSettings};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{RodModel, RodState, V3};
use rodloop_shared::dynamics::{AppliedLoads, Simulator};

/// The plant, already moving, and the at-rest state the filter starts from.
pub fn moving_arm(config: &Config) -> (Simulator, RodState) {
    let n = config.rod.nodes;
    let mut plant = Simulator::new(config).expect("valid config");
    let at_rest = plant.state().clone();
    let mut moving = at_rest.clone();
    for i in 1..n {
        let x = plant.model().grid.s(i) / config.rod.length;
        moving.set_velocity(i, &V3::new(0.0, 0.3 * x * x, 0.0));
        moving.set_angular_velocity(i, &V3::new(-0.6 * x / config.rod.length, 0.0, 0.0));
    }
    plant.set_state(moving);
    (plant, at_rest)
}

/// The swinging force density f = 2 sin(2π·1.5 t)·s ŷ at time t.
pub fn swing(model: &RodModel, t: f64, u: &mut AppliedLoads) {
    let amp = 2.0 * (2.0 * std::f64::consts::PI * 1.5 * t).sin();
    for i in 1..model.grid.nodes {
        let s = model.grid.s(i);
        u.set(i, &V3::new(0.0, amp * s, 0.0), &V3::zeros());
    }
}

/// The filter these tests run against `moving_arm`: the sensor's variance 0.02 m², no process
/// noise (the paper's), and a prior that covers the filter's start — independent velocity
/// uncertainty per node; the configuration is known (an independent per-node position prior
/// would claim the strains are uncertain by σ_p/ds and let the first updates kick the stiff
/// axial and shear modes). Inline or on a thread (`gain_delay`), gain every `gain_every` ticks.
pub fn filter(gain_delay: usize, gain_every: usize, steps: CovarianceSteps) -> FilterSettings {
    FilterSettings {
        measurement_variance: 0.02,
        process_noise: (0.0, 0.0),
        initial_std: [1e-6, 1e-6, 0.3, 1.0],
        shape_prior: None,
        gain_delay,
        gain_every,
        covariance_steps: steps,
        covariance_core: None,
        covariance: rodloop_estimator::form::CovarianceKind::Dense,
        estimate_material: false,
        catch_up_ticks: 0,
    }
}
