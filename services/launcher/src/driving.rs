//! The driver process's loop around any [`Driver`] (the simulator, a replay, a fault drill):
//! the start-up barrier, the clock (lockstep, or the wall clock with `--realtime`),
//! publication, the wait for each command, the deadline misses and the latency histograms —
//! and, when the loop breaks (a peer lost, a command rejected too often, the launcher stopping
//! the run), the safe command from that tick on.

use crate::process::{
    deadline, linger, monotonic_ns, write_histogram, write_report, Ended, Lifeline, ProcessArgs,
    STARTUP_TIMEOUT,
};
use hdrhistogram::Histogram;
use rodloop_shared::blocks::{Command, Measurement, Truth};
use rodloop_shared::config::Config;
use rodloop_shared::guard::{Guard, Verdict};
use rodloop_shared::transport::{
    listeners, node, subscribers, Receiver, Sender, TopicName, Topics,
};
use rodloop_telemetry::hgrm::{latency_histogram, nanos, percentiles_us};
use std::time::{Duration, Instant};

/// Sleep until this long before a tick is due, then spin: sleep overshoots by tens of µs (timer
/// slack). Measured truth-fed at 5 kHz, 2 s: 80 µs gave ≈ 10 % late commands, 150 µs ≈ 4.7 %,
/// spinning the whole tick ≈ 5–10 %.
const SLEEP_MARGIN: Duration = Duration::from_micros(150);
/// The same under SCHED_FIFO, where a sleep has no timer slack — and where spinning 150 µs of
/// every 200 µs tick, with the roles' own work, keeps the core busy past the kernel's real-time
/// throttle (95 % of each second), which then freezes the loop for the rest of the second.
/// Measured truth-fed, 10 s at 5 kHz: 150 µs gave a critical path p99.99 of 43 ms and a max of
/// 50 ms (throttled); 40 µs, p99.99 1.2 ms and max 5.8 ms (4671 late commands against 3486).
const SLEEP_MARGIN_FIFO: Duration = Duration::from_micros(40);

/// The driver contract (README, "Writing a hardware driver"): each tick k, publish the sensor's
/// frame if one arrives at k (and, if there is one, the true state), then take Command_k.
pub trait Driver {
    /// Called every tick: writes the frame that arrives at tick k, if one does (`true`). The
    /// frames must arrive as the configuration says (`sensor.rate_hz`, `sensor.latency_ms`):
    /// the estimator waits for them in those ticks.
    fn measure(&mut self, k: u64, out: &mut Measurement) -> Result<bool, String>;
    /// Tick k's actual state (called only with `services.truth = true`).
    fn truth(&mut self, k: u64, out: &mut Truth) -> Result<(), String>;
    /// Applies u_k; `None`: no control input (a run without controller, or the safe command).
    fn apply(&mut self, command: Option<&Command>) -> Result<(), String>;
    /// What the driver can say of its state once it has held the safe command (for the run's
    /// summary: a simulator gives its tick and tip), if anything.
    fn state_report(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
}

/// The safe command of the run (`safety.safe_command`): none (zero input), or the last good
/// command held — its values kept, its rates zeroed, so that it does not ramp on.
fn safe_command(config: &Config, last_good: Option<&Command>, out: &mut Command) -> bool {
    match (config.safety.safe_command.as_str(), last_good) {
        ("hold", Some(c)) => {
            *out = *c;
            out.zero_rates();
            true
        }
        _ => false,
    }
}

/// How the loop of [`drive`] broke, when it did.
struct Broken {
    /// The tick whose command did not come (the safe command is applied from it on).
    tick: u64,
    ended: Ended,
}

/// The driver's ports: the commands it takes (if the run has a controller), the measurements
/// and the truth (if it has one) it publishes.
struct Ports {
    commands: Option<Receiver<Command>>,
    measurements: Sender<Measurement>,
    truths: Option<Sender<Truth>>,
}

impl Ports {
    /// Every peer subscribes first and creates its publishers once their subscribers are there.
    fn open(topics: &Topics, config: &Config, lifeline: &Lifeline) -> Result<Ports, Ended> {
        let (estimator, controller) = (config.estimator.enabled, config.control.enabled);
        let stop = || lifeline.check();
        let commands = match controller {
            true => Some(topics.command.subscriber()?),
            false => None,
        };
        let measurements = topics.measurement.publisher_for(
            subscribers(TopicName::Measurement, estimator, controller),
            listeners(TopicName::Measurement, estimator, controller),
            STARTUP_TIMEOUT,
            &stop,
        )?;
        // Truth only from a driver that has it (`services.truth`)
        let truths = match config.services.truth {
            true => Some(topics.truth.publisher_for(
                subscribers(TopicName::Truth, estimator, controller),
                listeners(TopicName::Truth, estimator, controller),
                STARTUP_TIMEOUT,
                &stop,
            )?),
            false => None,
        };
        Ok(Ports {
            commands,
            measurements,
            truths,
        })
    }
}

/// The loop's clock, its latency histograms and its guard over the commands.
struct Loop<'a> {
    args: &'a ProcessArgs,
    config: &'a Config,
    dt: Duration,
    margin: Duration,
    start: Instant,
    last_publish: Option<Instant>,
    /// Between successive Measurement publications.
    period: Histogram<u64>,
    /// From a tick's Measurement to its Command (estimator update + controller + two hops).
    critical: Histogram<u64>,
    misses: u64,
    guard: Guard,
    last_good: Box<Command>,
    has_good: bool,
    safe: Box<Command>,
    /// What the driver writes in a tick without a frame (nothing, or a protocol error).
    no_frame: Box<Measurement>,
}

pub fn drive(
    args: &ProcessArgs,
    config: &Config,
    name: &str,
    driver: &mut dyn Driver,
) -> Result<(), Ended> {
    Lifeline::start();
    let scheduling = args.settle(crate::process::DRIVER_PRIORITY);
    let node = node(&args.prefix, name)?;
    let lifeline = Lifeline::new(&node);
    let topics = Topics::open(&node, config)?;
    let ports = Ports::open(&topics, config, &lifeline)?;
    let margin = match scheduling.starts_with("SCHED_FIFO") {
        true => SLEEP_MARGIN_FIFO,
        false => SLEEP_MARGIN,
    };
    let mut run = Loop {
        args,
        config,
        dt: Duration::from_secs_f64(config.sim.dt),
        margin,
        start: Instant::now(),
        last_publish: None,
        period: latency_histogram()?,
        critical: latency_histogram()?,
        misses: 0,
        guard: Guard::new("Command", config),
        last_good: rodloop_shared::blocks::boxed::<Command>(),
        no_frame: rodloop_shared::blocks::boxed::<Measurement>(),
        has_good: false,
        safe: rodloop_shared::blocks::boxed::<Command>(),
    };
    let broken = (0..=config.ticks()).find_map(|k| run.tick(k, &ports, &lifeline, driver).err());
    let mut timing = serde_json::json!({
        "ticks": config.ticks(),
        "realtime": args.realtime,
        "deadline_misses": run.misses,
        "scheduling": scheduling,
        "tick_period": percentiles_us(&run.period),
        "critical_path": percentiles_us(&run.critical),
        "rejected": { "command": run.guard.rejected() },
    });
    if let Some(b) = &broken {
        timing["safe"] = run.hold_safe(b, driver);
    }
    write_histogram(&args.out, "tick_period", &run.period)?;
    write_histogram(&args.out, "critical_path", &run.critical)?;
    write_report(&args.out, "plant_timing.json", &timing)?;
    match broken {
        Some(b) => Err(b.ended),
        None => {
            linger();
            Ok(())
        }
    }
}

impl Loop<'_> {
    /// Tick k is due at start + k·dt: sleep to just before it, then spin (sleep alone
    /// overshoots by tens of µs); a late tick starts at once and the clock does not slip.
    fn clock(&self, k: u64) {
        let due = self.start + self.dt * k as u32;
        let now = Instant::now();
        if due > now + self.margin {
            std::thread::sleep(due - now - self.margin);
        }
        while Instant::now() < due {
            std::hint::spin_loop();
        }
    }

    /// The safe command of the run, in `self.safe`: whether there is one to apply.
    fn safe(&mut self) -> bool {
        let last_good = self.has_good.then_some(&*self.last_good);
        safe_command(self.config, last_good, &mut self.safe)
    }

    /// Tick k: publish what the driver measured (and its truth), take Command_k and apply it —
    /// or the safe command, for a command the guard rejects. `Err` breaks the loop.
    fn tick(
        &mut self,
        k: u64,
        ports: &Ports,
        lifeline: &Lifeline,
        driver: &mut dyn Driver,
    ) -> Result<(), Broken> {
        let broken = |ended: Ended| Broken { tick: k, ended };
        if let Some(why) = lifeline.quick() {
            return Err(broken(Ended::Stopped(why)));
        }
        if self.args.realtime {
            self.clock(k);
        }
        let published = Instant::now();
        if let Some(last) = self.last_publish {
            self.period.saturating_record(nanos(published - last));
        }
        self.last_publish = Some(published);
        // a failure to publish or to apply breaks the loop like a lost peer (the safe command
        // follows); it is the driver's own unless a peer or the launcher is gone
        let failed = |e: String| {
            broken(match lifeline.check() {
                Some(lost) => Ended::Stopped(format!("{lost} ({e})")),
                None => Ended::Failed(e),
            })
        };
        let framed = match self.config.frame_arriving(k) {
            Some(_) => ports.measurements.try_send(|m| match driver.measure(k, m)? {
                true => Ok(()),
                false => Err(format!(
                    "the driver has no frame at tick {k}, where the sensor's is due (sensor.rate_hz, sensor.latency_ms)"
                )),
            }),
            None => match driver.measure(k, &mut self.no_frame) {
                Ok(false) => Ok(()),
                Ok(true) => Err(format!(
                    "the driver has a frame at tick {k}, where none is due (sensor.rate_hz, sensor.latency_ms)"
                )),
                Err(e) => Err(e),
            },
        };
        framed.map_err(failed)?;
        // Truth once the command is in, when only the recorder reads it
        // (`Config::truth_after_command`): ≈ 10 µs of the driver's, measured with `perf sched`,
        // that the estimator waited for on their shared core. The same blocks are sent either
        // way, in every tick, broken or not.
        let publish_truth = |driver: &mut dyn Driver| match &ports.truths {
            Some(truths) => truths.try_send(|t| driver.truth(k, t)),
            None => Ok(()),
        };
        let truth_later = self.config.truth_after_command(k);
        if !truth_later {
            publish_truth(driver).map_err(failed)?;
        }
        if k == self.config.ticks() {
            return Ok(());
        }
        let Some(r) = &ports.commands else {
            return driver.apply(None).map_err(failed);
        };
        let stop = || lifeline.check();
        let c = match r.next(k, deadline(self.config, k), &stop) {
            Ok(c) => c,
            Err(e) => {
                if truth_later {
                    // the tick's truth is the record's even when its command never came
                    let _ = publish_truth(driver);
                }
                return Err(broken(e.into()));
            }
        };
        let arrived = Instant::now();
        if truth_later {
            publish_truth(driver).map_err(failed)?;
        }
        self.critical.saturating_record(nanos(arrived - published));
        // the command for tick k must be in before tick k + 1 is due
        if self.args.realtime && arrived > self.start + self.dt * (k as u32 + 1) {
            self.misses += 1;
        }
        let applied = match self.guard.admit(&*c) {
            Ok(Verdict::Good) => {
                *self.last_good = *c;
                self.has_good = true;
                driver.apply(Some(&c))
            }
            // a rejected command is not applied: the safe command is, for this tick
            Ok(Verdict::Rejected(_)) => {
                let held = self.safe();
                driver.apply(held.then_some(&*self.safe))
            }
            Err(too_many) => return Err(broken(Ended::Failed(too_many))),
        };
        applied.map_err(failed)
    }

    /// The loop is broken: the safe command from tick `b.tick` on, for safety.hold_ms; what
    /// was applied, for the summary.
    fn hold_safe(&mut self, b: &Broken, driver: &mut dyn Driver) -> serde_json::Value {
        let noticed = monotonic_ns();
        let held = self.safe();
        let hold = ((self.config.safety.hold_ms * 1e-3 / self.config.sim.dt).round() as u64).max(1);
        let mut applied = 0;
        let mut refused = None;
        for j in 0..hold {
            if self.args.realtime {
                self.clock(b.tick + j);
            }
            // a driver that cannot apply it (its simulation diverged, its arm is gone) says so
            if let Err(e) = driver.apply(held.then_some(&*self.safe)) {
                refused = Some(e);
                break;
            }
            applied += 1;
        }
        let why = match &b.ended {
            Ended::Failed(e) | Ended::Stopped(e) => e.clone(),
        };
        serde_json::json!({
            "from_tick": b.tick,
            "ticks": applied,
            "refused": refused,
            "command": if held { "hold" } else { "zero" },
            "noticed_monotonic_ns": noticed,
            "reason": why,
            "state": driver.state_report(),
        })
    }
}
