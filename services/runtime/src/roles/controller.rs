//! The controller process: Estimate_k in (Truth_k when the run has no estimator), the tracking
//! law, Command_k out.
use crate::process::{
    after_the_critical_path, deadline, exit_with, linger, write_report, Ended, Lifeline,
    ProcessArgs, STARTUP_TIMEOUT,
};
use rodloop_controller::role::ControllerRole;
use rodloop_shared::blocks::{Estimate, Truth};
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
    let ports = loop_ports(TopicName::Command, &config);
    let commands =
        topics
            .command
            .publisher_for(ports.subscribers, ports.listeners, STARTUP_TIMEOUT, &stop)?;
    let go = lifeline.await_go()?;
    match &source {
        Source::Estimate(r) => r.from_publisher(go.publisher(TopicName::Estimate)),
        Source::Truth(r) => r.from_publisher(go.publisher(TopicName::Truth)),
    }
    // the last tick gets no command: the run ends with its measurement
    let result = (|| {
        for k in 0..config.ticks() {
            if let Some(why) = lifeline.quick() {
                return Err(Ended::Stopped(why));
            }
            let wait = deadline(&config, k);
            match &source {
                Source::Estimate(r) => {
                    let e = r.next(k, wait, &stop)?;
                    commands
                        .try_send(|c| role.command(&e, c).map(|_| ()).map_err(Ended::Failed))?;
                }
                Source::Truth(r) => {
                    let t = r.next(k, wait, &stop)?;
                    commands.try_send(|c| {
                        role.command_from_truth(&t, c)
                            .map(|_| ())
                            .map_err(Ended::Failed)
                    })?;
                }
            }
            // the next command's work that needs no estimate, while the loop waits for it —
            // after the driver, which this command just woke, has taken it
            after_the_critical_path();
            role.prepare(k + 1);
        }
        Ok::<(), Ended>(())
    })();
    // what it rejected, for the run's summary (also when the run broke)
    let _ = write_report(
        &args.out,
        "controller_timing.json",
        &serde_json::json!({ "rejected": { "source": role.rejected() } }),
    );
    result?;
    linger();
    Ok(())
}
