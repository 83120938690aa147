//! The estimator process: Measurement_k in, the update, Estimate_k out; then Command_k in (when
//! the run has a controller) and the prediction to k + 1.
use super::serve::{serve, Parts, Ports};
use crate::process::{
    exit_with, linger, write_histogram, write_report, Ended, Lifeline, ProcessArgs, STARTUP_TIMEOUT,
};
use rodloop_estimator::role::EstimatorRole;
use rodloop_shared::transport::{loop_ports, node, TopicName, Topics};
use rodloop_telemetry::hgrm::percentiles_us;

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with("estimator", run(args));
}

/// The estimator process: its ports (their set-up order is part of the start-up barrier,
/// below), then each tick's update and prediction ([`serve`]), then its report.
fn run(args: &ProcessArgs) -> Result<(), Ended> {
    Lifeline::start();
    let config = args.load()?;
    // the policy it got is the driver's to report (summary.json); a refusal changes nothing
    let _ = args.settle(crate::process::ESTIMATOR_PRIORITY);
    let controller = config.control.enabled;
    let domain = args.domain()?;
    let node = node(&domain, "estimator")?;
    let lifeline = Lifeline::new(&node);
    let stop = || lifeline.check();
    // The filter is built before subscribing. A subscriber connects to the publisher only when
    // it first looks for a block, and without a controller nothing paces the driver: on a
    // loaded machine it can fill its 256-block buffer while a subscribed estimator still builds
    // its filter, and iceoryx2 drops a block for a receiver not yet connected whose buffer is
    // full (`NoConnectedReceiverAndBufferIsFull`): the estimator then sees tick 257 where 256 is
    // due.
    let mut role = EstimatorRole::new(&config).map_err(|e| e.to_string())?;
    // the recorder of a real-time run works on the covariance thread's core
    if rodloop_recorder::recorder_core(&config, args.realtime)
        == config.estimator.covariance_core as usize
    {
        role.share_covariance_core();
    }
    let topics = Topics::open(&node, &domain, &config)?;
    let measurements = topics.measurement.subscriber()?;
    let commands = match controller {
        true => Some(topics.command.subscriber()?),
        false => None,
    };
    let ports = loop_ports(TopicName::Estimate, &config);
    let estimates = topics.estimate.publisher_for(
        ports.subscribers,
        ports.listeners,
        STARTUP_TIMEOUT,
        &stop,
    )?;
    let go = lifeline.await_go()?;
    measurements.from_publisher(go.publisher(TopicName::Measurement));
    if let Some(c) = &commands {
        c.from_publisher(go.publisher(TopicName::Command));
    }
    // the estimator's work per tick: update (gain, Cholesky of S, P − WWᵀ, correction) plus
    // prediction (linearization, P ← F P Fᵀ + Q, the state's own step)
    let mut parts = Parts::new()?;
    let ports = Ports {
        input: &measurements,
        output: &estimates,
        commands: commands.as_ref(),
    };
    let result = serve(&mut role, &config, &lifeline, ports, &mut parts, |_| Ok(()));
    if let Err(e) = result {
        // what it rejected, for the run's summary
        let _ = write_report(
            &args.out,
            "estimator_timing.json",
            &serde_json::json!({ "rejected": { "measurement": role.rejected() } }),
        );
        return Err(e);
    }
    // with a covariance thread the Riccati step is timed there; inline it is the work above
    let riccati = role.ekf().riccati_steps().unwrap_or(parts.work.clone());
    write_histogram(&args.out, "riccati", &riccati)?;
    // the update and correction (process), the prediction (after), the wait for the frame
    let timed = parts.write(&args.out, "estimator")?;
    write_report(
        &args.out,
        "estimator_timing.json",
        &serde_json::json!({
            "riccati": percentiles_us(&riccati),
            "parts": timed,
            "rejected": { "measurement": role.rejected() },
        }),
    )?;
    linger();
    Ok(())
}
