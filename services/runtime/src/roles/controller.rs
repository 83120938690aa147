//! The controller process: Estimate_k in (Truth_k when the run has no estimator), the tracking
//! law, Command_k out.
use super::serve::{serve, Parts, Ports};
use crate::process::{
    exit_with, linger, write_report, Ended, Lifeline, ProcessArgs, STARTUP_TIMEOUT,
};
use rodloop_controller::role::{ControllerRole, FromTruth};
use rodloop_shared::blocks::{Estimate, Truth};
use rodloop_shared::setpoint::SetpointReceiver;
use rodloop_shared::transport::{loop_ports, node, Receiver, TopicName, Topics};

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with("controller", run(args));
}

fn run(args: &ProcessArgs) -> Result<(), Ended> {
    Lifeline::start();
    let config = args.load()?;
    // the policy it got is the driver's to report (summary.json); a refusal changes nothing
    let _ = args.settle(crate::process::CONTROLLER_PRIORITY);
    let estimator = config.estimator.enabled;
    let domain = args.domain()?;
    let node = node(&domain, "controller")?;
    let lifeline = Lifeline::new(&node);
    let stop = || lifeline.check();
    let topics = Topics::open(&node, &domain, &config)?;
    // driven by the estimate, or by the true state in a run without estimator: subscribed
    // before its own publisher is made (the start-up barrier, `drive`'s ports)
    enum Source {
        Estimate(Receiver<Estimate>),
        Truth(Receiver<Truth>),
    }
    let source = match estimator {
        true => Source::Estimate(topics.estimate.subscriber()?),
        false => Source::Truth(topics.truth.subscriber()?),
    };
    let mut role = ControllerRole::new(&config).map_err(|e| e.to_string())?;
    let ports = loop_ports(TopicName::Command, &config);
    let commands =
        topics
            .command
            .publisher_for(ports.subscribers, ports.listeners, STARTUP_TIMEOUT, &stop)?;
    // the setpoints of the motion the launcher stamps (docs/ros2.md): taken each tick
    let setpoints = SetpointReceiver::open(&node)?;
    let go = lifeline.await_go()?;
    // the controller's step (process) and its preparation of the next (after), per tick
    let mut parts = Parts::new()?;
    let (rejected, result) = match source {
        Source::Estimate(estimates) => {
            estimates.from_publisher(go.publisher(TopicName::Estimate));
            let ports = Ports {
                input: &estimates,
                output: &commands,
                commands: None,
            };
            let result = serve(&mut role, &config, &lifeline, ports, &mut parts, |r| {
                take_setpoints(&setpoints, r)
            });
            (role.rejected(), result)
        }
        Source::Truth(truths) => {
            truths.from_publisher(go.publisher(TopicName::Truth));
            let mut role = FromTruth(role);
            let ports = Ports {
                input: &truths,
                output: &commands,
                commands: None,
            };
            let result = serve(&mut role, &config, &lifeline, ports, &mut parts, |r| {
                take_setpoints(&setpoints, &mut r.0)
            });
            (role.0.rejected(), result)
        }
    };
    // what it rejected, for the run's summary (also when the run broke)
    let timed = match result {
        Ok(()) => Some(parts.write(&args.out, "controller")?),
        Err(_) => None,
    };
    let _ = write_report(
        &args.out,
        "controller_timing.json",
        &serde_json::json!({ "rejected": { "source": rejected }, "parts": timed }),
    );
    result?;
    linger();
    Ok(())
}

/// The setpoints that came since the last tick, handed to the role in the order sent.
fn take_setpoints(from: &SetpointReceiver, role: &mut ControllerRole) -> Result<(), Ended> {
    while let Some(s) = from.try_next()? {
        role.setpoint(&s)
            .map_err(|e| Ended::Failed(e.to_string()))?;
    }
    Ok(())
}
