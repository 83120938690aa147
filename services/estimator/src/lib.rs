//! The estimator role: an extended Kalman filter on SO(3) that recovers position, rotation,
//! velocities (and strains) of every node from noisy positions alone (paper section IV).
pub mod covariance;
pub mod ekf;
pub mod form;
pub mod imu;
pub mod linearization;
pub mod material;
pub mod observation;
pub mod riccati;
pub mod role;
pub mod subspace;
