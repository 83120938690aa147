//! The plant process: the simulator as the run's driver and clock. Each tick it publishes
//! Measurement_k and Truth_k, then waits for Command_k (when the run has a controller) and steps.
use clap::Parser;
use rodloop_bench::hgrm::{latency_histogram, percentiles_us};
use rodloop_launcher::process::{
    exit_with, orphaned, pin, write_histogram, ProcessArgs, PEER_TIMEOUT, STARTUP_TIMEOUT,
};
use rodloop_plant::driver::SimDriver;
use rodloop_shared::transport::{node, subscribers, TopicName, Topics};

use std::time::{Duration, Instant};

/// Sleep until this long before a tick is due, then spin.
const SLEEP_MARGIN: Duration = Duration::from_micros(80);

fn main() {
    let args = ProcessArgs::parse();
    exit_with("plant", run(&args));
}

fn run(args: &ProcessArgs) -> Result<(), String> {
    let config = args.load()?;
    pin(args.core);
    let parent = std::os::unix::process::parent_id();
    let stop = || orphaned(parent);
    let (estimator, controller) = (config.estimator.enabled, config.control.enabled);
    let node = node(&args.prefix, "plant").map_err(|e| e.to_string())?;
    let topics = Topics::open(&node, config.rod.nodes).map_err(|e| e.to_string())?;
    let measurements = topics.measurement.publisher().map_err(|e| e.to_string())?;
    let truths = topics.truth.publisher().map_err(|e| e.to_string())?;
    let commands = match controller {
        true => Some(topics.command.subscriber().map_err(|e| e.to_string())?),
        false => None,
    };
    let mut driver = SimDriver::new(&config).map_err(|e| e.to_string())?;
    measurements
        .wait_for_subscribers(
            subscribers(TopicName::Measurement, estimator, controller),
            STARTUP_TIMEOUT,
            &stop,
        )
        .map_err(|e| e.to_string())?;
    truths
        .wait_for_subscribers(
            subscribers(TopicName::Truth, estimator, controller),
            STARTUP_TIMEOUT,
            &stop,
        )
        .map_err(|e| e.to_string())?;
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
        measurements.send(|m| driver.measure(m))?;
        truths.send(|t| driver.truth(t))?;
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
                driver.apply(Some(&c)).map_err(|e| e.to_string())?;
            }
            None => driver.apply(None).map_err(|e| e.to_string())?,
        }
    }
    write_histogram(&args.out, "tick_period", &period)?;
    write_histogram(&args.out, "critical_path", &critical)?;
    let timing = serde_json::json!({
        "ticks": ticks,
        "realtime": args.realtime,
        "deadline_misses": misses,
        "tick_period": percentiles_us(&period),
        "critical_path": percentiles_us(&critical),
    });
    std::fs::write(args.out.join("plant_timing.json"), timing.to_string())
        .map_err(|e| format!("plant_timing.json: {e}"))?;
    Ok(())
}

fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}
