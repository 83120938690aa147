//! The estimator process: Measurement_k in, the update, Estimate_k out; then Command_k in (when
//! the run has a controller) and the prediction to k + 1.
use clap::Parser;
use rodloop_estimator::role::EstimatorRole;
use rodloop_launcher::process::{
    exit_with, orphaned, pin, ProcessArgs, PEER_TIMEOUT, STARTUP_TIMEOUT,
};
use rodloop_shared::transport::{node, subscribers, TopicName, Topics};

fn main() {
    let args = ProcessArgs::parse();
    exit_with("estimator", run(&args));
}

fn run(args: &ProcessArgs) -> Result<(), String> {
    let config = args.load()?;
    pin(args.core);
    let parent = std::os::unix::process::parent_id();
    let stop = || orphaned(parent);
    let controller = config.control.enabled;
    let node = node(&args.prefix, "estimator").map_err(|e| e.to_string())?;
    let topics = Topics::open(&node, config.rod.nodes).map_err(|e| e.to_string())?;
    let measurements = topics.measurement.subscriber().map_err(|e| e.to_string())?;
    let commands = match controller {
        true => Some(topics.command.subscriber().map_err(|e| e.to_string())?),
        false => None,
    };
    let estimates = topics.estimate.publisher().map_err(|e| e.to_string())?;
    let mut role = EstimatorRole::new(&config).map_err(|e| e.to_string())?;
    estimates
        .wait_for_subscribers(
            subscribers(TopicName::Estimate, true, controller),
            STARTUP_TIMEOUT,
            &stop,
        )
        .map_err(|e| e.to_string())?;
    let ticks = config.ticks();
    for k in 0..=ticks {
        let m = measurements
            .next(k, PEER_TIMEOUT, &stop)
            .map_err(|e| e.to_string())?;
        estimates.try_send(|e| role.update(&m, e).map_err(|err| format!("tick {k}: {err}")))?;
        drop(m);
        if k == ticks {
            break;
        }
        match &commands {
            Some(r) => {
                let c = r.next(k, PEER_TIMEOUT, &stop).map_err(|e| e.to_string())?;
                role.predict(Some(&c));
            }
            None => role.predict(None),
        }
    }
    Ok(())
}
