//! The run's processes' resident memory, sampled while it runs.

use super::peers::Peers;
use rodloop_report::summary;

/// The resident memory of the run's processes (VmRSS), sampled every simulated second: the
/// first sample after the warm-up (a tenth of the run, at least a second) and the last. A loop
/// that allocates nothing after start-up does not grow between them.
pub(super) struct Memory {
    pids: Vec<(&'static str, u32)>,
    warm_from: u64,
    warm: Vec<Option<u64>>,
    last: Vec<Option<u64>>,
}

fn rss_kb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

impl Memory {
    pub(super) fn new(peers: &Peers, ticks: u64, dt: f64) -> Memory {
        let mut pids = vec![("launcher", std::process::id())];
        pids.extend(peers.0.iter().map(|p| (p.role, p.child.id())));
        let second = (1.0 / dt).round() as u64;
        Memory {
            warm: vec![None; pids.len()],
            last: vec![None; pids.len()],
            pids,
            warm_from: (ticks / 10).max(second),
        }
    }

    pub(super) fn sample(&mut self, k: u64) {
        for (i, (_, pid)) in self.pids.iter().enumerate() {
            let now = rss_kb(*pid);
            if k >= self.warm_from && self.warm[i].is_none() {
                self.warm[i] = now;
            }
            if now.is_some() {
                self.last[i] = now;
            }
        }
    }

    pub(super) fn report(&self) -> summary::Memory {
        let mut kb = std::collections::BTreeMap::new();
        for (i, (role, _)) in self.pids.iter().enumerate() {
            kb.insert(
                role.to_string(),
                summary::ProcessMemory {
                    after_warmup: self.warm[i],
                    end: self.last[i],
                    growth: self.warm[i]
                        .zip(self.last[i])
                        .map(|(w, l)| l as i64 - w as i64),
                },
            );
        }
        summary::Memory {
            warmup_ticks: self.warm_from,
            kb,
        }
    }
}
