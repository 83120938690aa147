//! rodloop's benchmarks: each measures on a pinned core, reports percentiles from HDR histograms
//! and compares against a baseline measured in the same run.
pub mod accuracy;
pub mod controller;
pub mod riccati;
pub mod sim;

/// Run-time telemetry the benchmarks share with the loop (`rodloop-telemetry`).
pub use rodloop_telemetry::{alloc_count, hgrm, pinning};
