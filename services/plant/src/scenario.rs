//! The arm the plant starts from: the configured rod, released along +z under `sim.gravity`
//! from the start `sim.initial_curvature` and `sim.initial_spin` give ([`initial_state`];
//! straight and at rest by default).

use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{Grid, RodState, V3};
use rodloop_shared::dynamics::Simulator;

/// The arm the plant starts from — the truth, not what the estimator believes (that is the
/// straight arm at rest, `estimator.initial_std_*` about it): the arc of body curvature
/// `sim.initial_curvature` turning rigidly about its base at `sim.initial_spin`
/// ([`RodState::arc`]).
pub fn initial_state(config: &Config) -> RodState {
    let grid = Grid::new(config.rod.length, config.rod.nodes);
    RodState::arc(
        &grid,
        &V3::from(config.sim.initial_curvature),
        &V3::from(config.sim.initial_spin),
    )
}

/// The configured plant at its [`initial_state`], under the disturbance `sim.disturbance_*`
/// asks for (none by default: [`Simulator::disturbed`]).
pub fn plant(config: &Config) -> Result<Simulator, ConfigError> {
    // validated first: a non-finite start is named by its key, not as a bad state
    config.validate()?;
    Ok(Simulator::with_state(config, initial_state(config))?.disturbed(config))
}
