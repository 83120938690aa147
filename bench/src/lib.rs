//! rodloop's benchmarks: each measures on a pinned core, reports percentiles from HDR histograms
//! and compares against a baseline measured in the same run.
pub mod alloc_count;
pub mod hgrm;
pub mod pinning;
pub mod riccati;
pub mod sim;
