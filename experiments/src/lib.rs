//! Experiments on the whole loop, single-process: the robustness envelope ([`envelope`]), what
//! a sensor can tell of the arm's material ([`identifiability`]), and the filter's diagnostics
//! ([`diag`]) — each a `rodloop` subcommand.
pub mod diag;
pub mod envelope;
pub mod identifiability;
