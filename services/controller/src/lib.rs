//! The controller role: desired trajectories ([`trajectory`]) and the tracking law
//! ([`tracking`]), a pure `step` from a state estimate to distributed control loads, no I/O.
pub mod role;
pub mod tracking;
pub mod trajectory;
