//! `services.idle_poll`: while a `--realtime` run goes, one thread per core spins under
//! SCHED_IDLE, so that no core of the machine halts between the loop's ticks.
//!
//! On a virtual machine a halted vCPU is given back to the hypervisor, and every wake-up — the
//! driver's timer each period, a role woken by its peer, the covariance thread woken for a
//! refresh — must wait until the host runs it again; the guest counts that wait as stolen time.
//! Polling cuts the missed periods on a busy host and adds to them on a quiet one, so it is off
//! by default (docs/decisions/0010-realtime-clock.md). It is the guest-side form of the kernel's
//! `idle=poll` and of cpuidle-haltpoll, for a guest whose kernel cannot load that driver. A
//! SCHED_IDLE thread runs only when nothing else on its core can, so every other thread preempts
//! it at once; the price is power — the machine's cores read as busy for the run's length.
use rodloop_report::summary;
use rodloop_telemetry::pinning;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

pub(super) struct IdlePoll {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<bool>>,
}

impl IdlePoll {
    /// A spinning thread on each of `cores` cores. A thread that cannot be pinned or put under
    /// SCHED_IDLE ends at once: spinning at the ordinary priority would take time from the
    /// covariance thread and the recorder.
    pub(super) fn start(cores: usize) -> IdlePoll {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = (0..cores)
            .filter_map(|core| {
                let stop = Arc::clone(&stop);
                std::thread::Builder::new()
                    .name(format!("idle-poll-{core}"))
                    .spawn(move || {
                        if !(pinning::pin_to(core) && pinning::idle_scheduling()) {
                            return false;
                        }
                        while !stop.load(Ordering::Relaxed) {
                            std::hint::spin_loop();
                        }
                        true
                    })
                    .ok()
            })
            .collect();
        IdlePoll { stop, threads }
    }

    /// Stops the threads; the summary's `idle_poll`: the cores that were polled.
    pub(super) fn stop(self) -> Option<summary::IdlePoll> {
        self.stop.store(true, Ordering::Relaxed);
        let polled = self
            .threads
            .into_iter()
            .filter_map(|t| t.join().ok())
            .filter(|&ok| ok)
            .count();
        Some(summary::IdlePoll {
            cores_polled: polled,
        })
    }
}
