//! The plant role: the discrete Cosserat rod simulator as the run's driver ([`driver`]) and the
//! arm it starts from ([`scenario`]). The dynamics it integrates live in the contract
//! (`rodloop_shared::dynamics`), because the estimator propagates its mean with the same step.
pub mod driver;
pub mod scenario;
