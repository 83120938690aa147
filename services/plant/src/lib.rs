//! The plant role: the discrete Cosserat rod simulator as the run's driver ([`driver`]) and the
//! arm it starts from ([`scenario`]). The dynamics it integrates live in the contract
//! (`rodloop_shared::dynamics`), because the estimator propagates its mean with the same step.
pub mod driver;
pub mod scenario;

// The dynamics and the sensor under the plant's name, for the benches and tests that reach them
// through it (their home is rodloop-shared)
pub use rodloop_shared::dynamics as simulator;
pub use rodloop_shared::sensor;
