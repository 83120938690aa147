//! The plant process: the simulator as the run's driver and clock. Each tick it publishes
//! Measurement_k and Truth_k, then waits for Command_k (when the run has a controller) and steps.
use clap::Parser;
use rodloop_launcher::process::{
    exit_with, orphaned, pin, ProcessArgs, PEER_TIMEOUT, STARTUP_TIMEOUT,
};
use rodloop_plant::driver::SimDriver;
use rodloop_shared::transport::{node, subscribers, TopicName, Topics};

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
    for k in 0..=ticks {
        measurements
            .send(|m| driver.measure(m))
            .map_err(|e| e.to_string())?;
        truths
            .send(|t| driver.truth(t))
            .map_err(|e| e.to_string())?;
        if k == ticks {
            break;
        }
        match &commands {
            Some(r) => {
                let c = r.next(k, PEER_TIMEOUT, &stop).map_err(|e| e.to_string())?;
                driver.apply(Some(&c)).map_err(|e| e.to_string())?;
            }
            None => driver.apply(None).map_err(|e| e.to_string())?,
        }
    }
    Ok(())
}
