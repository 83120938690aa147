//! What the running loop measures of itself, below the roles: latency histograms in the standard
//! `.hgrm` form ([`hgrm`]), an allocation counter that proves a hot loop allocates nothing
//! ([`alloc_count`]) and pinning to a core ([`pinning`]). The roles and the launcher use it at
//! run time; the benchmarks (`rodloop-bench`) use it too.
pub mod alloc_count;
pub mod hgrm;
pub mod host;
pub mod pinning;
