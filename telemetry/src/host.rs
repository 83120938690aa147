//! What the host did with each core while a run ran: the kernel's per-CPU time accounting
//! (`/proc/stat`, proc(5): the `cpuN` lines' user, nice, system, idle, iowait, irq, softirq,
//! steal … columns, in clock ticks of `sysconf(_SC_CLK_TCK)`), read at the start and the end of
//! a run. On a virtual machine *steal* is the time the hypervisor ran someone else on a core
//! this guest wanted: a real-time loop cannot meet a deadline in it, and its deadline misses
//! are read beside it.

use serde_json::{json, Value};

/// One `cpuN` line's columns.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CpuTimes {
    pub cpu: usize,
    /// user, nice, system, idle, iowait, irq, softirq, steal (missing columns: 0).
    pub ticks: [u64; 8],
}

const IDLE: usize = 3;
const IOWAIT: usize = 4;
const STEAL: usize = 7;

/// The `cpuN` lines of a `/proc/stat` text (the aggregate `cpu` line is left out); lines that
/// do not parse are skipped.
pub fn parse(stat: &str) -> Vec<CpuTimes> {
    stat.lines()
        .filter_map(|line| {
            let mut fields = line.split_whitespace();
            let cpu = fields.next()?.strip_prefix("cpu")?.parse().ok()?;
            let mut ticks = [0u64; 8];
            for (t, f) in ticks.iter_mut().zip(fields) {
                *t = f.parse().ok()?;
            }
            Some(CpuTimes { cpu, ticks })
        })
        .collect()
}

/// The per-CPU times now; empty where `/proc/stat` cannot be read.
pub fn now() -> Vec<CpuTimes> {
    std::fs::read_to_string("/proc/stat")
        .map(|s| parse(&s))
        .unwrap_or_default()
}

/// The kernel's real-time throttle (sched(7), "Real-time throttling"): SCHED_FIFO and
/// SCHED_RR threads may run `sched_rt_runtime_us` of every `sched_rt_period_us` (−1: no
/// limit); past it they are held until the period ends, up to 50 ms in the default
/// 950 000 of 1 000 000, which a real-time loop sees as a stall. `null` where unreadable.
pub fn rt_throttle() -> Value {
    let read = |name: &str| {
        std::fs::read_to_string(format!("/proc/sys/kernel/{name}"))
            .ok()
            .and_then(|s| s.trim().parse::<i64>().ok())
    };
    match (read("sched_rt_runtime_us"), read("sched_rt_period_us")) {
        (Some(runtime), Some(period)) => {
            json!({ "sched_rt_runtime_us": runtime, "sched_rt_period_us": period })
        }
        _ => Value::Null,
    }
}

/// Clock ticks per second of `/proc/stat` (USER_HZ).
fn ticks_per_second() -> f64 {
    // SAFETY: sysconf has no preconditions; it returns −1 for an unknown name
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if hz > 0 {
        hz as f64
    } else {
        100.0
    }
}

/// Per core between `before` and `after`: the seconds stolen by the hypervisor and the share
/// of the core's time it was idle (idle + iowait over all columns), as
/// `[{"cpu": 0, "steal_s": …, "idle": …}, …]`; `null` when either reading is missing.
pub fn between(before: &[CpuTimes], after: &[CpuTimes]) -> Value {
    between_at(before, after, ticks_per_second())
}

fn between_at(before: &[CpuTimes], after: &[CpuTimes], hz: f64) -> Value {
    let cores: Vec<Value> = after
        .iter()
        .filter_map(|a| {
            let b = before.iter().find(|b| b.cpu == a.cpu)?;
            let d: Vec<u64> = (0..8)
                .map(|i| a.ticks[i].saturating_sub(b.ticks[i]))
                .collect();
            let total: u64 = d.iter().sum();
            let idle = match total {
                0 => 0.0,
                t => (d[IDLE] + d[IOWAIT]) as f64 / t as f64,
            };
            Some(json!({ "cpu": a.cpu, "steal_s": d[STEAL] as f64 / hz, "idle": idle }))
        })
        .collect();
    match cores.is_empty() {
        true => Value::Null,
        false => Value::Array(cores),
    }
}

/// Monotonic clock, ns (CLOCK_MONOTONIC: the same clock in every process of the machine, so
/// the moment a fault was noticed can be compared with the moment it was injected).
pub fn monotonic_ns() -> u64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    // the layout of proc(5), Linux ≥ 2.6.33 (guest columns after steal)
    const BEFORE: &str = "cpu  300 0 100 900 0 0 0 20 0 0\n\
        cpu0 100 0 50 400 0 0 0 10 0 0\n\
        cpu1 200 0 50 500 0 0 0 10 0 0\n\
        intr 12345 0 0\nctxt 999\n";
    const AFTER: &str = "cpu  ...\n\
        cpu0 160 0 70 420 0 0 0 60 0 0\n\
        cpu1 290 0 60 540 10 0 0 10 0 0\n";

    #[test]
    fn the_cpu_lines_are_read_and_the_others_skipped() {
        let cpus = parse(BEFORE);
        assert_eq!(cpus.len(), 2);
        assert_eq!(cpus[1].cpu, 1);
        assert_eq!(cpus[1].ticks, [200, 0, 50, 500, 0, 0, 0, 10]);
        // an old kernel's line without steal: the missing columns are 0
        let old = parse("cpu3 1 2 3 4\n");
        assert_eq!(old[0].ticks, [1, 2, 3, 4, 0, 0, 0, 0]);
    }

    #[test]
    fn steal_and_idle_are_the_differences() {
        let v = between_at(&parse(BEFORE), &parse(AFTER), 100.0);
        // cpu0: Δ = 60 user, 20 system, 20 idle, 50 steal of 150 ticks
        assert_eq!(v[0]["cpu"], 0);
        assert!((v[0]["steal_s"].as_f64().unwrap_or(-1.0) - 0.5).abs() < 1e-12);
        assert!((v[0]["idle"].as_f64().unwrap_or(-1.0) - 20.0 / 150.0).abs() < 1e-12);
        // cpu1: Δ = 90 user, 10 system, 40 idle, 10 iowait, no steal, of 150 ticks
        assert_eq!(v[1]["steal_s"].as_f64(), Some(0.0));
        assert!((v[1]["idle"].as_f64().unwrap_or(-1.0) - 50.0 / 150.0).abs() < 1e-12);
        assert_eq!(between_at(&[], &parse(AFTER), 100.0), Value::Null);
    }

    #[test]
    fn the_throttle_is_read_where_linux_has_it() {
        if std::path::Path::new("/proc/sys/kernel/sched_rt_period_us").exists() {
            let t = rt_throttle();
            assert!(t["sched_rt_period_us"].as_i64() > Some(0), "{t}");
            assert!(t["sched_rt_runtime_us"].as_i64() >= Some(-1), "{t}");
        }
    }

    #[test]
    fn this_machine_has_its_cores_in_proc_stat() {
        let cpus = now();
        assert!(!cpus.is_empty(), "no cpuN line in /proc/stat");
        assert!(
            std::thread::available_parallelism().map_or(0, |n| n.get()) <= cpus.len(),
            "fewer cpuN lines than cores"
        );
    }
}
