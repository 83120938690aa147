//! Pinning to a core. `CoreId { id }` is built directly: `core_affinity::get_core_ids()` returns
//! the current mask, so after one pin it would offer only that core (design notes).

/// Pin the calling thread to CPU `id`; false if the OS refused.
pub fn pin_to(id: usize) -> bool {
    core_affinity::set_for_current(core_affinity::CoreId { id })
}

/// Number of CPUs this machine has online.
pub fn cpus() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
