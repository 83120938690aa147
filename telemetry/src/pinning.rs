//! Pinning to a core. `CoreId { id }` is built directly: `core_affinity::get_core_ids()` returns
//! the current mask, so after one pin it would offer only that core.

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

/// Puts the calling thread under the ordinary scheduler (SCHED_OTHER), whatever it inherited:
/// a real-time role's threads inherit its SCHED_FIFO priority. A refusal is ignored.
pub fn ordinary_scheduling() {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: on Linux sched_setscheduler(0, ..) changes only the calling thread's policy
        // and reads `param`; it cannot fail for SCHED_OTHER with priority 0 on oneself.
        let _ = unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
    }
}

/// Puts the calling thread under SCHED_IDLE (it runs only when nothing else on its core can);
/// false if refused.
pub fn idle_scheduling() -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: on Linux sched_setscheduler(0, ..) changes only the calling thread's policy
        // and reads `param`, which lives for the call.
        unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) == 0 }
    }
    #[cfg(not(target_os = "linux"))]
    false
}

/// Lets the calling thread run on every core, whatever pinning it inherited. A refusal is
/// ignored.
pub fn any_core() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: with pid 0 sched_setaffinity changes only the calling thread's affinity; it
        // reads `set`, which lives for the call.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for cpu in 0..(libc::CPU_SETSIZE as usize) {
                libc::CPU_SET(cpu, &mut set);
            }
            let _ = libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
        }
    }
}

/// Sets the calling thread's nice value (the ordinary scheduler's weight; below 0 needs
/// CAP_SYS_NICE). A refusal is ignored.
pub fn nice(value: i32) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid has no preconditions; setpriority(PRIO_PROCESS, tid, ..) changes only
        // that thread's nice value on Linux and fails harmlessly without the privilege.
        unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            let _ = libc::setpriority(libc::PRIO_PROCESS, tid, value);
        }
    }
}
