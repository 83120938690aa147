//! The plant role: the discrete Cosserat rod simulator ([`simulator`]) and the standalone
//! simulation scenario that `rodloop run` executes ([`scenario`]).
pub mod simulator;
