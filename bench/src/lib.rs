//! rodloop's benchmarks: each measures on a pinned core, reports percentiles from HDR histograms
//! and compares against a baseline measured in the same run.
pub mod accuracy;
pub mod bookkeeping;
pub mod budget;
pub mod controller;
pub mod link;
pub mod riccati;
pub mod ring;
pub mod sim;

/// Run-time telemetry the benchmarks share with the loop (`rodloop-telemetry`).
pub use rodloop_telemetry::{alloc_count, hgrm, pinning};

/// Pins the calling thread to `core`, or says which cores this machine has. The CPUs are
/// counted before pinning: a pinned thread sees one.
pub fn pin_to_core(core: usize) -> anyhow::Result<()> {
    let cpus = pinning::cpus();
    if core >= cpus || !pinning::pin_to(core) {
        anyhow::bail!(
            "--core {core} is not a CPU of this machine; accepted: 0 to {}",
            cpus.saturating_sub(1)
        );
    }
    Ok(())
}
