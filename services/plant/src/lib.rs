//! The plant role: the discrete Cosserat rod simulator ([`simulator`]) and the standalone
//! simulation run that `rodloop run` executes ([`scenario`], [`cli`]).
pub mod cli;
pub mod driver;
pub mod scenario;
pub mod sensor;
pub mod simulator;
