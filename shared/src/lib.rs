//! rodloop's contract crate: configuration, the grid and the discrete Cosserat operators that the
//! plant, controller and estimator share, and SO(3) math.
pub mod block_layout;
pub mod blocks;
pub mod config;
pub mod config_reference;
pub mod cosserat;
pub mod disturbance;
pub mod domain;
pub mod driver;
pub mod dual;
pub mod dynamics;
pub mod grids;
pub mod guard;
pub mod imu;
pub mod lanes;
pub mod lockfile;
pub mod rod_state;
pub mod role;
pub mod schedule;
pub mod sensor;
pub mod setpoint;
pub mod so3;
pub mod transport;
