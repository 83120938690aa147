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
use rodloop_shared::config::{Config, Overrun};
use rodloop_shared::driver::Driver;
use rodloop_shared::guard::{Applied, CommandGuard};
use rodloop_shared::schedule::{self, Tick};
use rodloop_shared::transport::{loop_ports, node, Receiver, Sender, TopicName, Topics};
use rodloop_telemetry::hgrm::{latency_histogram, nanos, percentiles_us};
use std::time::{Duration, Instant};

/// Sleep until this long before a tick is due, then spin: a sleep overshoots by tens of µs
/// (timer slack), and of the margins measured this one left the fewest late commands
/// (docs/decisions/0010-realtime-clock.md).
const SLEEP_MARGIN: Duration = Duration::from_micros(150);
/// The same under SCHED_FIFO, where a sleep has no timer slack: none, the driver sleeps until
/// the tick is due. A spin is the role's own real-time time, and the kernel throttles the
/// roles' core once real-time work fills 95 % of a second (`rt_throttle`): the loop then stands
/// still until the second is out, while the core idles. Every spin margin measured gave more
/// late commands than none (docs/decisions/0010-realtime-clock.md).
const SLEEP_MARGIN_FIFO: Duration = Duration::ZERO;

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
        let stop = || lifeline.check();
        let controller = config.control.enabled;
        let commands = match controller {
            true => Some(topics.command.subscriber()?),
            false => None,
        };
        let ports = loop_ports(TopicName::Measurement, config);
        let measurements = topics.measurement.publisher_for(
            ports.subscribers,
            ports.listeners,
            STARTUP_TIMEOUT,
            &stop,
        )?;
        // Truth only from a driver that has it (`services.truth`)
        let truths = match config.services.truth {
            true => {
                let ports = loop_ports(TopicName::Truth, config);
                Some(topics.truth.publisher_for(
                    ports.subscribers,
                    ports.listeners,
                    STARTUP_TIMEOUT,
                    &stop,
                )?)
            }
            false => None,
        };
        let go = lifeline.await_go()?;
        if let Some(c) = &commands {
            c.from_publisher(go.publisher(TopicName::Command));
        }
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
    margin: Duration,
    /// The run's ticks: which carry a frame, which command each step applies.
    ticks: schedule::Schedule,
    clock: Schedule,
    last_publish: Option<Instant>,
    /// Between successive Measurement publications.
    period: Histogram<u64>,
    /// From a tick's Measurement to its Command (estimator update + controller + two hops).
    critical: Histogram<u64>,
    /// The driver's own parts of a tick: the frame measured and published (with its truth
    /// when sent before the command), the guard and the step (`apply`), and — real time — the
    /// wake-up, how late the tick's publication is after its due time.
    frame: Histogram<u64>,
    step: Histogram<u64>,
    wake: Histogram<u64>,
    /// The periods that went without their command on time (`services.overrun`).
    misses: u64,
    /// The commands that came after their tick (with "catch_up", every miss is one).
    late_commands: u64,
    /// What the misses were: see [`Misses`].
    causes: Misses,
    guard: CommandGuard,
    /// What the driver writes in a tick without a frame (nothing, or a protocol error).
    no_frame: Box<Measurement>,
    /// The tick whose frame the driver has measured ahead ([`Driver::measures_ahead`]) and how.
    measured: Option<(u64, Result<(), String>)>,
}

pub fn drive(
    args: &ProcessArgs,
    config: &Config,
    name: &str,
    driver: &mut dyn Driver,
) -> Result<(), Ended> {
    Lifeline::start();
    let scheduling = args.settle(crate::process::DRIVER_PRIORITY);
    let domain = args.domain()?;
    let node = node(&domain, name)?;
    let lifeline = Lifeline::new(&node);
    let topics = Topics::open(&node, &domain, config)?;
    let ports = Ports::open(&topics, config, &lifeline)?;
    let margin = match scheduling.starts_with("SCHED_FIFO") {
        true => SLEEP_MARGIN_FIFO,
        false => SLEEP_MARGIN,
    };
    let mut run = Loop {
        args,
        config,
        margin,
        ticks: schedule::Schedule::new(config),
        clock: Schedule {
            start: Instant::now(),
            dt: Duration::from_secs_f64(config.sim.dt),
            skipped: 0,
            skip: match config.services.overrun {
                Overrun::Skip => true,
                Overrun::CatchUp => false,
            },
        },
        last_publish: None,
        period: latency_histogram()?,
        critical: latency_histogram()?,
        frame: latency_histogram()?,
        step: latency_histogram()?,
        wake: latency_histogram()?,
        misses: 0,
        late_commands: 0,
        causes: Misses::default(),
        guard: CommandGuard::new(config),
        no_frame: rodloop_shared::blocks::boxed::<Measurement>(),
        measured: None,
    };
    let host_before = rodloop_telemetry::host::now();
    let ticks = run.ticks;
    let broken = ticks.ticks().find_map(|t| {
        let ticked = run.tick(&t, &ports, &lifeline, driver);
        if ticked.is_ok() && !t.last && driver.measures_ahead() {
            let next = ticks.tick(t.k + 1);
            run.measured = Some((next.k, run.measure(&next, &ports, driver)));
        }
        ticked.err()
    });
    let host = rodloop_telemetry::host::between(&host_before, &rodloop_telemetry::host::now());
    let mut timing = serde_json::json!({
        "ticks": config.ticks(),
        "realtime": args.realtime,
        "deadline_misses": run.misses,
        "late_commands": run.late_commands,
        "overrun": config.services.overrun,
        "deadline_miss_causes": run.causes.json(),
        "host_cpus": host,
        "rt_throttle": rodloop_telemetry::host::rt_throttle(),
        "scheduling": scheduling,
        "tick_period": percentiles_us(&run.period),
        "critical_path": percentiles_us(&run.critical),
        "parts": {
            "frame": percentiles_us(&run.frame),
            "step": percentiles_us(&run.step),
            "wake": percentiles_us(&run.wake),
        },
        "rejected": { "command": run.guard.rejected() },
    });
    if let Some(b) = &broken {
        timing["safe"] = run.hold_safe(b, driver);
    }
    write_histogram(&args.out, "tick_period", &run.period)?;
    write_histogram(&args.out, "critical_path", &run.critical)?;
    write_histogram(&args.out, "driver_frame", &run.frame)?;
    write_histogram(&args.out, "driver_step", &run.step)?;
    write_histogram(&args.out, "driver_wake", &run.wake)?;
    write_report(&args.out, "plant_timing.json", &timing)?;
    match broken {
        Some(b) => Err(b.ended),
        None => {
            linger();
            Ok(())
        }
    }
}

/// Why the `--realtime` loop's commands were late. Command_k is late when it arrives after
/// tick k + 1 is due, i.e. (start delay of tick k) + (its critical path) > dt, so every late
/// command is one of two: an *overrun*, whose own critical path (Measurement_k published →
/// Command_k in) took longer than dt, or a tick that started *behind* the clock — after a
/// stall before it (the host's steal, a late gain), or with "catch_up" the loop still catching
/// up on one — with a critical path that fit. Catching up, a stall of S makes ≈ S/dt late
/// commands in a row however fast the loop is; runs of them and the largest start delay say
/// how they came.
#[derive(Default)]
struct Misses {
    overrun: u64,
    behind: u64,
    /// The current and the longest run of consecutive late commands, ticks.
    run: u64,
    longest_run: u64,
    /// Runs of consecutive late commands.
    runs: u64,
    /// The largest start delay of a tick (published − due).
    max_behind: Duration,
}

impl Misses {
    fn tick(&mut self, late: bool, behind: Duration, critical: Duration, dt: Duration) {
        self.max_behind = self.max_behind.max(behind);
        if !late {
            self.run = 0;
            return;
        }
        match critical > dt {
            true => self.overrun += 1,
            false => self.behind += 1,
        }
        if self.run == 0 {
            self.runs += 1;
        }
        self.run += 1;
        self.longest_run = self.longest_run.max(self.run);
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "overrun": self.overrun,
            "behind": self.behind,
            "runs": self.runs,
            "longest_run": self.longest_run,
            "max_start_delay_us": self.max_behind.as_secs_f64() * 1e6,
        })
    }
}

/// The `--realtime` clock: tick k is due in period k + `skipped` of the wall clock. "skip"
/// counts a stall of S as the ≈ S/dt periods it took; "catch_up" also counts every tick
/// that starts behind while the loop catches up at the core's spare rate. "skip" is the default:
/// fewer missed periods per period the host stole (docs/decisions/0010-realtime-clock.md).
struct Schedule {
    start: Instant,
    dt: Duration,
    /// The periods skipped so far ("skip", `services.overrun`).
    skipped: u64,
    skip: bool,
}

impl Schedule {
    /// When tick k is due: start + (k + skipped)·dt.
    fn due(&self, k: u64) -> Instant {
        self.start + self.dt * (k + self.skipped) as u32
    }

    /// Command_k came at `arrived`, after tick k + 1 was due: the periods missed. With "skip",
    /// every period that began before it came, ⌈(arrived − due(k + 1))/dt⌉ ≥ 1, is skipped and
    /// tick k + 1 is due in the first period still ahead; with "catch_up", one, and tick k + 1
    /// starts at once.
    fn missed(&mut self, k: u64, arrived: Instant) -> u64 {
        if !self.skip {
            return 1;
        }
        let over = arrived
            .saturating_duration_since(self.due(k + 1))
            .as_nanos();
        let periods = over.div_ceil(self.dt.as_nanos().max(1)).max(1) as u64;
        self.skipped += periods;
        periods
    }
}

impl Loop<'_> {
    /// Tick k is due at start + (k + skipped)·dt: sleep to `margin` before it, then spin (sleep
    /// alone overshoots by tens of µs; under SCHED_FIFO the margin is zero); a late tick starts
    /// at once.
    fn clock(&self, k: u64) {
        let due = self.clock.due(k);
        let now = Instant::now();
        if due > now + self.margin {
            std::thread::sleep(due - now - self.margin);
        }
        while Instant::now() < due {
            std::hint::spin_loop();
        }
    }

    /// Tick k's frame from the driver: written into the next Measurement when one arrives at k
    /// (sent by the tick), checked to be absent otherwise.
    fn measure(&mut self, t: &Tick, ports: &Ports, driver: &mut dyn Driver) -> Result<(), String> {
        let k = t.k;
        match t.frame {
            Some(_) => ports.measurements.fill_next(|m| match driver.measure(k, m).map_err(|e| e.to_string())? {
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
                Err(e) => Err(e.to_string()),
            },
        }
    }

    /// Tick k: publish what the driver measured (and its truth), take Command_k and apply it —
    /// or the safe command, for a command the guard rejects. `Err` breaks the loop.
    ///
    /// Long because one tick's order is the contract (frame, clock, publish, truth, command,
    /// guard, apply), and each failure on the way breaks the loop with its own cause.
    fn tick(
        &mut self,
        t: &Tick,
        ports: &Ports,
        lifeline: &Lifeline,
        driver: &mut dyn Driver,
    ) -> Result<(), Broken> {
        let k = t.k;
        let broken = |ended: Ended| Broken { tick: k, ended };
        if let Some(why) = lifeline.quick() {
            return Err(broken(Ended::Stopped(why)));
        }
        let measured = match self.measured.take() {
            Some((j, framed)) if j == k => Some(framed),
            _ => driver
                .measures_ahead()
                .then(|| self.measure(t, ports, driver)),
        };
        if self.args.realtime {
            self.clock(k);
        }
        let published = Instant::now();
        if self.args.realtime {
            let late = published.saturating_duration_since(self.clock.due(k));
            self.wake.saturating_record(nanos(late).max(1));
        }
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
        let framed = measured.unwrap_or_else(|| self.measure(t, ports, driver));
        let framed = framed.and_then(|()| match t.frame {
            Some(_) => ports.measurements.send_filled().map_err(|e| e.to_string()),
            None => Ok(()),
        });
        framed.map_err(failed)?;
        let sent = Instant::now();
        // Truth once the command is in, when only the recorder reads it
        // (`Tick::truth_after_command`): sent first, it is driver time the estimator waits
        // for on their shared core (docs/decisions/0010-realtime-clock.md). The same blocks are
        // sent either way, in every tick, broken or not.
        let publish_truth = |driver: &mut dyn Driver| match &ports.truths {
            Some(truths) => truths.try_send(|t| driver.truth(k, t).map_err(|e| e.to_string())),
            None => Ok(()),
        };
        let truth_later = t.truth_after_command;
        if !truth_later {
            publish_truth(driver).map_err(failed)?;
        }
        self.frame.saturating_record(nanos(sent - published).max(1));
        if t.last {
            return Ok(());
        }
        // the step applies the command the schedule names (Command_{k − link.delay_ticks}):
        // none in the ticks before the delay
        let (Some(r), Some(applies)) = (ports.commands.as_ref(), t.applies) else {
            if truth_later {
                publish_truth(driver).map_err(failed)?;
            }
            return driver.apply(None).map_err(|e| failed(e.to_string()));
        };
        let stop = || lifeline.check();
        let c = match r.next(applies, deadline(self.config, applies), &stop) {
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
        if self.args.realtime {
            let due = self.clock.due(k);
            let late = arrived > due + self.clock.dt;
            if late {
                self.late_commands += 1;
                self.misses += self.clock.missed(k, arrived);
            }
            self.causes.tick(
                late,
                published.saturating_duration_since(due),
                arrived - published,
                self.clock.dt,
            );
        }
        let stepping = Instant::now();
        let applied = match self.guard.admit(&c) {
            Ok(Applied::Command) => driver.apply(Some(&c)),
            // a rejected command is not applied: the safe command is, for this tick
            Ok(Applied::Safe(safe, _)) => driver.apply(safe),
            Err(too_many) => return Err(broken(Ended::Failed(too_many.to_string()))),
        };
        self.step
            .saturating_record(nanos(stepping.elapsed()).max(1));
        applied.map_err(|e| failed(e.to_string()))
    }

    /// The loop is broken: the safe command from tick `b.tick` on, for safety.hold_ms; what
    /// was applied, for the summary.
    fn hold_safe(&mut self, b: &Broken, driver: &mut dyn Driver) -> serde_json::Value {
        let noticed = monotonic_ns();
        let held = self.guard.safe().is_some();
        let hold = ((self.config.safety.hold_ms * 1e-3 / self.config.sim.dt).round() as u64).max(1);
        let mut applied = 0;
        let mut refused = None;
        for j in 0..hold {
            if self.args.realtime {
                self.clock(b.tick + j);
            }
            // a driver that cannot apply it (its simulation diverged, its arm is gone) says so
            if let Err(e) = driver.apply(self.guard.safe()) {
                refused = Some(e.to_string());
                break;
            }
            applied += 1;
        }
        let why = match &b.ended {
            Ended::Failed(e) | Ended::Stopped(e) => e.clone(),
            Ended::BadBlock(peer, e) => format!("a bad block from {peer}: {e}"),
        };
        serde_json::json!({
            "from_tick": b.tick,
            "ticks": applied,
            "refused": refused,
            "command": if held { "hold" } else { "zero" },
            "noticed_monotonic_ns": noticed,
            "reason": why,
            "state": driver.state(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 200 µs tick: on time, then a 1 ms stall that makes the next ticks start behind while
    /// their critical paths (80 µs) fit, then one tick whose own path took 250 µs.
    #[test]
    fn misses_are_told_apart_by_their_cause() {
        let dt = Duration::from_micros(200);
        let us = Duration::from_micros;
        let mut m = Misses::default();
        // (start delay, critical path) per tick; late = delay + path > dt
        let ticks = [
            (0, 80),
            (1000, 80), // the stall: 1 ms behind
            (880, 80),  // catching up, 120 µs a tick
            (760, 80),
            (640, 80),
            (520, 80),
            (400, 80),
            (280, 80),
            (160, 80), // 240 > 200: still late
            (40, 80),  // caught up
            (0, 250),  // an overrun of its own
            (50, 80),
        ];
        let mut late_count = 0;
        for (delay, path) in ticks {
            let late = us(delay) + us(path) > dt;
            late_count += late as u64;
            m.tick(late, us(delay), us(path), dt);
        }
        assert_eq!(late_count, 9);
        assert_eq!((m.behind, m.overrun), (8, 1));
        assert_eq!((m.runs, m.longest_run), (2, 8));
        assert_eq!(m.max_behind, us(1000));
        let j = m.json();
        assert_eq!(j["overrun"], 1);
        assert_eq!(j["behind"], 8);
        assert!((j["max_start_delay_us"].as_f64().unwrap_or(0.0) - 1000.0).abs() < 1e-9);
    }

    /// "skip" moves the next tick into the first period after the late command and counts the
    /// periods it passed over; "catch_up" counts one and keeps the clock.
    #[test]
    fn a_late_command_skips_the_periods_it_ran_into() {
        let us = Duration::from_micros;
        let start = Instant::now();
        let mut s = Schedule {
            start,
            dt: us(200),
            skipped: 0,
            skip: true,
        };
        // Command_0 1 µs after tick 1 was due: one period, tick 1 at 400 µs
        assert_eq!(s.missed(0, start + us(201)), 1);
        assert_eq!(s.due(1), start + us(400));
        // a 1 ms stall: Command_5 at due(6) + 1000 µs passes over 5 periods, and tick 6 is due
        // the moment it came; 1 µs more is a sixth
        let arrived = s.due(6) + us(1000);
        assert_eq!(s.missed(5, arrived), 5);
        assert_eq!(s.due(6), arrived);
        let arrived = s.due(9) + us(1001);
        assert_eq!(s.missed(8, arrived), 6);
        assert!(s.due(9) >= arrived && s.due(9) < arrived + us(200));
        assert_eq!(s.skipped, 12);
        let mut c = Schedule {
            start,
            dt: us(200),
            skipped: 0,
            skip: false,
        };
        assert_eq!(c.missed(5, c.due(6) + us(1000)), 1);
        assert_eq!(c.due(6), start + us(1200));
    }
}
