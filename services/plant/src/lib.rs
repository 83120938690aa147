//! The plant role: the discrete Cosserat rod simulator ([`simulator`]) and the standalone
//! simulation run that `rodloop run` executes ([`scenario`], [`cli`]).
pub mod cli;
pub mod driver;
pub mod scenario;
pub mod sensor;

/// The discrete Cosserat dynamics the plant integrates live in the contract
/// (`rodloop_shared::dynamics`), because the estimator propagates its mean with the same step;
/// the plant owns the simulator as a driver ([`driver`]) and the sensor ([`sensor`]).
pub use rodloop_shared::dynamics as simulator;
