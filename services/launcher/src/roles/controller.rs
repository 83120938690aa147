//! The controller process: Estimate_k in (Truth_k when the run has no estimator), the tracking
//! law, Command_k out.
use crate::process::{
    exit_with, linger, watch_launcher, ProcessArgs, PEER_TIMEOUT, STARTUP_TIMEOUT,
};
use rodloop_controller::role::ControllerRole;
use rodloop_shared::blocks::{Estimate, Truth};
use rodloop_shared::transport::{node, subscribers, Receiver, TopicName, Topics};

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with("controller", run(args));
}

fn run(args: &ProcessArgs) -> Result<(), String> {
    let config = args.load()?;
    // the policy it got is the driver's to report (summary.json); a refusal changes nothing
    let _ = args.settle();
    let stop = watch_launcher();
    let estimator = config.estimator.enabled;
    let node = node(&args.prefix, "controller")?;
    let topics = Topics::open(&node, config.rod.nodes)?;
    // driven by the estimate, or by the true state in a run without estimator
    enum Source {
        Estimate(Receiver<Estimate>),
        Truth(Receiver<Truth>),
    }
    let source = match estimator {
        true => Source::Estimate(topics.estimate.subscriber()?),
        false => Source::Truth(topics.truth.subscriber()?),
    };
    let mut role = ControllerRole::new(&config).map_err(|e| e.to_string())?;
    let commands = topics.command.publisher_for(
        subscribers(TopicName::Command, estimator, true),
        STARTUP_TIMEOUT,
        &stop,
    )?;
    // the last tick gets no command: the run ends with its measurement
    for k in 0..config.ticks() {
        match &source {
            Source::Estimate(r) => {
                let e = r.next(k, PEER_TIMEOUT, &stop)?;
                commands.send(|c| role.command(&e, c))?;
            }
            Source::Truth(r) => {
                let t = r.next(k, PEER_TIMEOUT, &stop)?;
                commands.send(|c| role.command_from_truth(&t, c))?;
            }
        }
    }
    linger();
    Ok(())
}
