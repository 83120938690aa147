//! What the three role processes share: their command line, pinning, the "is my launcher still
//! there" check, and the one-line error and exit code a failing process leaves.

use rodloop_bench::hgrm::{latency_histogram, nanos, percentiles_us};
use rodloop_shared::blocks::{Command, Measurement, Truth};
use rodloop_shared::config::Config;
use rodloop_shared::transport::{node, subscribers, TopicName, Topics};
use std::path::PathBuf;
use std::time::Duration;
use std::time::Instant;

/// How long a role waits for the block it needs before it calls its peer gone. Generous: in
/// lockstep the slowest role (the filter at 81 nodes: ~15 ms a tick) sets the pace.
pub const PEER_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a publisher waits at start-up for its subscribers.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);

#[derive(clap::Parser, Debug)]
pub struct ProcessArgs {
    /// The run's configuration (the launcher writes it to DIR/config.toml).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The run's iceoryx2 prefix (every peer of one run uses the same).
    #[arg(long)]
    pub prefix: String,
    /// Pin this process to this CPU.
    #[arg(long)]
    pub core: Option<usize>,
    /// The run's output folder (latency histograms go there).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The driver ticks on the wall clock at 1/dt (late commands are counted deadline misses).
    #[arg(long)]
    pub realtime: bool,
}

impl ProcessArgs {
    pub fn load(&self) -> Result<Config, String> {
        Config::load(Some(&self.config), &[]).map_err(|e| e.to_string())
    }

    /// A role's start: pinned to its core and, in a `--realtime` run, first-in-first-out
    /// scheduled ([`realtime_scheduling`]); returns the policy it runs under.
    pub fn settle(&self) -> String {
        pin(self.core);
        match self.realtime {
            true => realtime_scheduling(),
            false => "SCHED_OTHER".to_string(),
        }
    }
}

/// Pins the calling thread to CPU `core` (built directly: `get_core_ids()` would only list the
/// cores of the current mask, API-NOTES.md).
pub fn pin(core: Option<usize>) {
    if let Some(id) = core {
        let _ = core_affinity::set_for_current(core_affinity::CoreId { id });
    }
}

/// The SCHED_FIFO priority of the roles of a `--realtime` run: above every ordinary process
/// (the recorder among them), below the threaded interrupt handlers of a PREEMPT_RT kernel (50).
pub const REALTIME_PRIORITY: i32 = 40;

/// Asks the kernel to schedule this process first-in-first-out at [`REALTIME_PRIORITY`] (a
/// woken role preempts ordinary work on its core at once, as a control loop runs on a robot).
/// Returns what it got, for the run summary: "SCHED_FIFO 40", or the refusal (without the
/// privilege, CAP_SYS_NICE, the role stays under the ordinary scheduler and the run goes on).
/// The kernel's real-time throttling (95 % of each second by default) keeps a spinning role
/// from locking the core up.
pub fn realtime_scheduling() -> String {
    let param = libc::sched_param {
        sched_priority: REALTIME_PRIORITY,
    };
    // SAFETY: sched_setscheduler reads `param` and changes only this process's policy.
    let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if r == 0 {
        format!("SCHED_FIFO {REALTIME_PRIORITY}")
    } else {
        format!(
            "SCHED_OTHER (SCHED_FIFO refused: {})",
            std::io::Error::last_os_error()
        )
    }
}

/// `Some(why)` once the process that started this one is gone (re-parented), so that a role
/// never outlives its launcher by more than a wait slice.
pub fn orphaned(parent: u32) -> Option<String> {
    (std::os::unix::process::parent_id() != parent).then(|| "the launcher is gone".to_string())
}

/// The `stop` check a role passes to every wait: [`orphaned`] from the launcher it has now.
pub fn watch_launcher() -> impl Fn() -> Option<String> {
    let parent = std::os::unix::process::parent_id();
    move || orphaned(parent)
}

/// Writes a latency histogram (nanoseconds) to `DIR/<name>.hgrm` in microseconds.
pub fn write_histogram(
    dir: &std::path::Path,
    name: &str,
    h: &hdrhistogram::Histogram<u64>,
) -> Result<(), String> {
    let path = dir.join(format!("{name}.hgrm"));
    let mut w = std::io::BufWriter::new(
        std::fs::File::create(&path).map_err(|e| format!("{}: {e}", path.display()))?,
    );
    rodloop_bench::hgrm::write_hgrm(h, &mut w)
        .and_then(|()| std::io::Write::flush(&mut w))
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// The end of a role's run, called while its publishers are still open: waits until the
/// launcher closes our stdin, which it does once it has every block (or when it is gone).
/// Samples a subscriber has not yet taken are lost when their publisher goes (iceoryx2 #337),
/// and a fast driver without a controller can be done before a peer's first `receive`.
pub fn linger() {
    let _ = std::io::copy(&mut std::io::stdin().lock(), &mut std::io::sink());
}

/// Runs a role's `main`: an error is one line on stderr (`<role>: error: ...`) and exit code 1.
pub fn exit_with(role: &str, result: Result<(), String>) -> ! {
    match result {
        Ok(()) => std::process::exit(0),
        Err(e) => {
            eprintln!("{role}: error: {e}");
            std::process::exit(1)
        }
    }
}

/// Sleep until this long before a tick is due, then spin: sleep overshoots by tens of µs (timer
/// slack). Measured truth-fed at 5 kHz, 2 s: 80 µs gave ≈ 10 % late commands, 150 µs ≈ 4.7 %,
/// spinning the whole tick ≈ 5–10 %.
const SLEEP_MARGIN: Duration = Duration::from_micros(150);

/// The driver contract (README, "Writing a hardware driver"): each tick k, publish what the
/// sensors saw (and, if there is one, the true state), then take Command_k.
pub trait Driver {
    fn measure(&mut self, k: u64, out: &mut Measurement) -> Result<(), String>;
    fn truth(&mut self, k: u64, out: &mut Truth) -> Result<(), String>;
    /// Applies u_k; `None` in a run without controller.
    fn apply(&mut self, command: Option<&Command>) -> Result<(), String>;
}

/// The driver process's loop around any [`Driver`]: the startup barrier, the clock (lockstep,
/// or the wall clock with `--realtime`), publication, the wait for each command, the deadline
/// misses and the latency histograms.
pub fn drive(
    args: &ProcessArgs,
    config: &Config,
    name: &str,
    driver: &mut dyn Driver,
) -> Result<(), String> {
    let scheduling = args.settle();
    let stop = watch_launcher();
    let (estimator, controller) = (config.estimator.enabled, config.control.enabled);
    let node = node(&args.prefix, name)?;
    let topics = Topics::open(&node, config.rod.nodes)?;
    // every peer subscribes first and creates its publishers once their subscribers are there
    let commands = match controller {
        true => Some(topics.command.subscriber()?),
        false => None,
    };
    let measurements = topics.measurement.publisher_for(
        subscribers(TopicName::Measurement, estimator, controller),
        STARTUP_TIMEOUT,
        &stop,
    )?;
    let truths = topics.truth.publisher_for(
        subscribers(TopicName::Truth, estimator, controller),
        STARTUP_TIMEOUT,
        &stop,
    )?;
    let ticks = config.ticks();
    let dt = Duration::from_secs_f64(config.sim.dt);
    // tick period: between successive Measurement publications; critical path: from this
    // tick's Measurement to its Command (estimator update + controller + two hops)
    let (mut period, mut critical) = (latency_histogram()?, latency_histogram()?);
    let mut misses = 0u64;
    let start = Instant::now();
    let mut last_publish: Option<Instant> = None;
    for k in 0..=ticks {
        if args.realtime {
            // tick k is due at start + k·dt: sleep to just before it, then spin (sleep alone
            // overshoots by tens of µs); a late tick starts at once and the clock does not slip
            let due = start + dt * k as u32;
            let now = Instant::now();
            if due > now + SLEEP_MARGIN {
                std::thread::sleep(due - now - SLEEP_MARGIN);
            }
            while Instant::now() < due {
                std::hint::spin_loop();
            }
        }
        let published = Instant::now();
        if let Some(last) = last_publish {
            period.saturating_record(nanos(published - last));
        }
        last_publish = Some(published);
        measurements.try_send(|m| driver.measure(k, m))?;
        truths.try_send(|t| driver.truth(k, t))?;
        if k == ticks {
            break;
        }
        match &commands {
            Some(r) => {
                let c = r.next(k, PEER_TIMEOUT, &stop)?;
                let arrived = Instant::now();
                critical.saturating_record(nanos(arrived - published));
                // the command for tick k must be in before tick k + 1 is due
                if args.realtime && arrived > start + dt * (k as u32 + 1) {
                    misses += 1;
                }
                driver.apply(Some(&c))?;
            }
            None => driver.apply(None)?,
        }
    }
    write_histogram(&args.out, "tick_period", &period)?;
    write_histogram(&args.out, "critical_path", &critical)?;
    let timing = serde_json::json!({
        "ticks": ticks,
        "realtime": args.realtime,
        "deadline_misses": misses,
        "scheduling": scheduling,
        "tick_period": percentiles_us(&period),
        "critical_path": percentiles_us(&critical),
    });
    std::fs::write(args.out.join("plant_timing.json"), timing.to_string())
        .map_err(|e| format!("plant_timing.json: {e}"))?;
    linger();
    Ok(())
}
