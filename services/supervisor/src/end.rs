//! Phase 3 of a multi-process run: its end. A complete run's roles are told to end (their
//! stdin closed) and joined; a broken run's are stopped. Then the report: the roles' timing in
//! the summary, and for a broken run who broke it, after which tick, and what the arm got.

use super::follow::Followed;
use super::peers::{Culprit, Peers};
use rodloop_recorder::Recorder;
use rodloop_report::summary::{self, Failure, MultiProcess, SafeCommand};
use rodloop_report::{RunError, RunReport};
use rodloop_shared::config::Config;
use rodloop_shared::transport::{TopicName, TransportError};
use std::path::Path;
use std::time::Duration;

/// What the end of a run is reported with.
pub(super) struct Ending<'a> {
    pub(super) config: &'a Config,
    pub(super) out: &'a Path,
    pub(super) prefix: &'a str,
    pub(super) realtime: bool,
    pub(super) stale: &'a [String],
    /// The role that failed first, as the record loop's watch found it.
    pub(super) culprit: Option<Culprit>,
    /// When the launcher first knew the run was broken (monotonic ns).
    pub(super) noticed: Option<u64>,
    /// `services.idle_poll`'s report (`None`, null, when the run did not poll).
    pub(super) idle_poll: Option<summary::IdlePoll>,
}

/// The role that publishes `topic`'s blocks.
fn publisher_role(topic: TopicName) -> &'static str {
    match topic {
        TopicName::Measurement | TopicName::Truth => "driver",
        TopicName::Estimate => "estimator",
        TopicName::Command => "controller",
    }
}

/// A JSON file a role leaves in DIR (its timing, what it rejected), read and removed.
fn take_json(out: &Path, name: &str) -> serde_json::Value {
    let path = out.join(name);
    let value = std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    let _ = std::fs::remove_file(path);
    value
}

/// A value of a role's report as the summary's type: `None` (null) when the report lacks it or
/// says it otherwise.
fn typed<T: serde::de::DeserializeOwned>(value: &serde_json::Value) -> Option<T> {
    serde_json::from_value(value.clone()).ok()
}

impl Ending<'_> {
    /// Ends the roles and writes the record's summary: the report of a complete run, or the
    /// error that says who broke it.
    pub(super) fn finish(
        self,
        mut peers: Peers,
        mut followed: Followed,
        rec: Recorder,
    ) -> Result<RunReport, RunError> {
        let config = self.config;
        let failure = followed.failure.take();
        let broken = match failure {
            None => {
                for p in &mut peers.0 {
                    // `end`: the run is complete (a stdin that closes without it is a
                    // launcher that is gone), then the close, each role's cue to end
                    if let Some(mut stdin) = p.child.stdin.take() {
                        use std::io::Write;
                        let _ = stdin.write_all(b"end\n").and_then(|()| stdin.flush());
                    }
                }
                peers.join(Duration::from_secs(10)).err()
            }
            // the loop broke: stop the rest first (the driver holds the safe command for
            // safety.hold_ms, in simulated time, or on the wall clock in a real-time run),
            // then read what each wrote of its end
            Some(_) => {
                peers.stop(Duration::from_secs_f64(2.0 + config.safety.hold_ms * 1e-3));
                None
            }
        };
        let timing = take_json(self.out, "plant_timing.json");
        let extra = self.extra(&timing, &followed);
        let (k, error) = match (failure, broken) {
            (None, None) => {
                let mut report = rec.finish(self.out, followed.wall, Some(extra), None)?;
                report
                    .files
                    .extend(["config.toml", "tick_period.hgrm", "critical_path.hgrm"]);
                // each role's parts of a tick (`driving::Loop`, `roles::serve::Parts`)
                report
                    .files
                    .extend(["driver_frame.hgrm", "driver_step.hgrm", "driver_wake.hgrm"]);
                if config.estimator.enabled {
                    report.files.extend([
                        "riccati.hgrm",
                        "estimator_process.hgrm",
                        "estimator_after.hgrm",
                        "estimator_wait.hgrm",
                    ]);
                }
                if config.control.enabled {
                    report.files.extend([
                        "controller_process.hgrm",
                        "controller_after.hgrm",
                        "controller_wait.hgrm",
                    ]);
                }
                return Ok(report);
            }
            (Some((k, error)), _) => (k, error),
            (None, Some(line)) => (config.ticks(), TransportError::Protocol(line)),
        };
        let culprit = self.culprit(k, error);
        let safe = typed(&timing["safe"]);
        let driver_killed = peers.killed("driver");
        self.failed(culprit, safe, driver_killed, followed, extra, rec)
    }

    /// The summary's keys of a multi-process run: the roles' timing and rejections, memory.
    fn extra(&self, timing: &serde_json::Value, followed: &Followed) -> MultiProcess {
        let estimator_timing = take_json(self.out, "estimator_timing.json");
        let controller_timing = take_json(self.out, "controller_timing.json");
        let rejected = summary::Rejected {
            measurement: typed(&estimator_timing["rejected"]["measurement"]),
            estimate_or_truth: typed(&controller_timing["rejected"]["source"]),
            command: typed(&timing["rejected"]["command"]),
        };
        MultiProcess {
            realtime: self.realtime,
            deadline_misses: typed(&timing["deadline_misses"]),
            late_commands: typed(&timing["late_commands"]),
            overrun: typed(&timing["overrun"]),
            deadline_miss_causes: typed(&timing["deadline_miss_causes"]),
            host_cpus: typed(&timing["host_cpus"]),
            rt_throttle: typed(&timing["rt_throttle"]),
            scheduling: typed(&timing["scheduling"]),
            idle_poll: self.idle_poll.clone(),
            latency_us: summary::Latency {
                tick_period: typed(&timing["tick_period"]),
                critical_path: typed(&timing["critical_path"]),
                riccati: typed(&estimator_timing["riccati"]),
            },
            rejected,
            memory: followed.memory.report(),
            prefix: self.prefix.to_string(),
            // the runs (rl<launcher pid>) whose launcher is gone and whose leftover iceoryx2
            // files this run removed
            stale_runs_removed: self.stale.to_vec(),
        }
    }

    /// Who broke the loop at tick `k` with `error`: the failed role the watch found, the
    /// publisher of a block that did not come, or the launcher.
    fn culprit(&self, k: u64, error: TransportError) -> Culprit {
        match error {
            TransportError::Stopped(why) => self.culprit.clone().unwrap_or(Culprit {
                role: "launcher",
                line: why,
            }),
            TransportError::Silent { topic, .. } => Culprit {
                role: publisher_role(topic),
                line: format!(
                    "the {} published no {} of tick {k} within {} ms (safety.peer_deadline_ms): it is hung, stopped or gone",
                    publisher_role(topic),
                    topic.block(),
                    self.config.safety.peer_deadline_ms
                ),
            },
            // a block that broke the contract is its publisher's
            TransportError::BadBlock { topic, reason } => Culprit {
                role: publisher_role(topic),
                line: format!(
                    "the {} sent a bad {} block: {reason}",
                    publisher_role(topic),
                    topic.block()
                ),
            },
            other => Culprit {
                role: "launcher",
                line: other.to_string(),
            },
        }
    }

    /// A broken run's record ends with who broke it, the last tick the loop closed and the
    /// safe command the driver applied; the error says the same in one line.
    fn failed(
        self,
        culprit: Culprit,
        safe: Option<SafeCommand>,
        driver_killed: bool,
        followed: Followed,
        extra: MultiProcess,
        rec: Recorder,
    ) -> Result<RunReport, RunError> {
        let noticed = self
            .noticed
            .unwrap_or_else(rodloop_runtime::process::monotonic_ns);
        // the last complete tick is the last the loop closed: recorded whole and its command
        // applied (the driver may have given up on a command its controller was still about
        // to send, when it saw another peer die: that tick is recorded, but the arm got the
        // safe command instead; and a publisher killed between its deliveries may have handed
        // its last block to its peer but not to the recorder: that tick the arm got, and the
        // record lacks, so it is not complete either)
        let from_tick = safe.as_ref().map(|s| s.from_tick);
        let last_complete = match (followed.last_complete, from_tick) {
            (Some(k), Some(from)) => from.checked_sub(1).map(|applied| k.min(applied)),
            (k, _) => k,
        };
        let after = match last_complete {
            Some(k) => format!("after tick {k}"),
            None => "before tick 0 was complete".to_string(),
        };
        let safe_line = match &safe {
            Some(s) => format!(
                "the driver applied the safe command ({}) from tick {}",
                if s.command == "hold" {
                    "the last good command held"
                } else {
                    "zero input"
                },
                s.from_tick
            ),
            // the driver hung: alive, but it did not end when the launcher stopped the run
            None if driver_killed => {
                "the driver did not end when told to and was killed; it reported no safe command"
                    .into()
            }
            None if !self.config.runs_here(rodloop_shared::config::Role::Driver) => {
                "the driver runs on the other host, whose launcher says what it applied".into()
            }
            None if culprit.role == "driver" => {
                "no driver is left to apply the safe command".into()
            }
            None => "the driver did not report the safe command".into(),
        };
        let ended = Failure {
            role: culprit.role.to_string(),
            reason: culprit.line.clone(),
            last_complete_tick: last_complete,
            noticed_monotonic_ns: noticed,
            safe_command: safe,
        };
        rec.finish(self.out, followed.wall, Some(extra), Some(&ended))?;
        Err(RunError::Process(match last_complete {
            // it never ran: the failure is all there is to say
            None => culprit.line,
            Some(_) => format!(
                "{} ({after}); {safe_line}; the record in {} ends there",
                culprit.line,
                self.out.display()
            ),
        }))
    }
}
