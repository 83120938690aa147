//! The run's setpoints as the launcher takes them: from the ROS 2 role (a line on its stdout
//! for each setpoint it accepted on `/rodloop/setpoint`) and from the record a replay plays.
//! Each is stamped with the tick it applies from — [`LEAD_TICKS`] after the tick the recorder
//! has just recorded, at least [`SPACING_TICKS`] after the one before — recorded in `run.mcap`
//! and handed to the controller (`rodloop_shared::setpoint`). A replayed one keeps its tick:
//! it is taken at the tick it was first taken at, so the replay asks what the run asked.

use rodloop_recorder::Recorder;
use rodloop_report::RunError;
use rodloop_shared::config::{Config, Role};
use rodloop_shared::setpoint::{Setpoint, SetpointSender, LEAD_TICKS, SPACING_TICKS};
use std::collections::VecDeque;
use std::sync::mpsc;

/// How many setpoints from the ROS 2 role wait for their stamp at most: the rest are lost
/// (counted), as a full inbox of the role loses them.
const WAITING: usize = 64;

pub(super) struct Intake {
    sender: SetpointSender,
    /// The ROS 2 role's accepted setpoints, in the order it heard them.
    live: Option<mpsc::Receiver<[f64; 3]>>,
    /// The replayed record's, by tick.
    replayed: VecDeque<Setpoint>,
    /// Whether the controller runs on this host (in a split run it may not: then none is
    /// stamped here).
    controller_here: bool,
    last_tick: Option<u64>,
    next_seq: u64,
    pub(super) counts: Counts,
}

/// What became of the setpoints, for the ROS 2 role's report and the launcher's line.
#[derive(Default, Debug, Clone, Copy)]
pub(super) struct Counts {
    /// Stamped, recorded and handed to the controller.
    pub applied: u64,
    /// Too late for the run: their tick would be after its last.
    pub after_the_end: u64,
    /// Taken while the controller runs on the other host.
    pub elsewhere: u64,
}

impl Intake {
    /// The service, made before any role starts; the setpoints of `services.record` in a
    /// replay; the ROS 2 role's stdout, when it runs.
    pub(super) fn new(
        config: &Config,
        node: &iceoryx2::node::Node<rodloop_shared::transport::Ipc>,
        ros_stdout: Option<std::process::ChildStdout>,
    ) -> Result<Intake, RunError> {
        let sender = SetpointSender::create(node).map_err(|e| RunError::Process(e.to_string()))?;
        let replayed = match config.services.driver {
            rodloop_shared::config::DriverProcess::Replay => {
                rodloop_replay::Recording::check(std::path::Path::new(&config.services.record))
                    .map_err(|e| RunError::Input(e.to_string()))?
                    .setpoints()
                    .iter()
                    .copied()
                    .collect()
            }
            _ => VecDeque::new(),
        };
        let live = ros_stdout.map(|out| {
            let (tx, rx) = mpsc::sync_channel(WAITING);
            std::thread::spawn(move || {
                let reader = std::io::BufReader::new(out);
                for line in std::io::BufRead::lines(reader).map_while(Result::ok) {
                    if let Some(values) = parse(&line) {
                        // a full queue loses the setpoint: the launcher takes one a few ticks
                        if let Err(mpsc::TrySendError::Disconnected(_)) = tx.try_send(values) {
                            return;
                        }
                    }
                }
            });
            rx
        });
        Ok(Intake {
            sender,
            live,
            replayed,
            controller_here: config.control.enabled && config.runs_here(Role::Controller),
            last_tick: None,
            next_seq: 0,
            counts: Counts::default(),
        })
    }

    /// After the recorder recorded tick `k` of a run whose last tick is `last`: the next
    /// setpoint due, if one is, stamped, recorded and sent.
    pub(super) fn tick(&mut self, k: u64, last: u64, rec: &mut Recorder) -> Result<(), RunError> {
        let spaced =
            |tick: u64, before: Option<u64>| before.is_none_or(|b| tick >= b + SPACING_TICKS);
        if let Some(s) = self.replayed.front().copied() {
            if k + LEAD_TICKS >= s.tick {
                self.replayed.pop_front();
                if spaced(s.tick, self.last_tick) {
                    return self.issue(
                        Setpoint {
                            seq: self.next_seq,
                            ..s
                        },
                        rec,
                    );
                }
            }
        }
        let tick = k + LEAD_TICKS;
        if !spaced(tick, self.last_tick) {
            return Ok(());
        }
        let Some(values) = self.live.as_ref().and_then(|r| r.try_recv().ok()) else {
            return Ok(());
        };
        if !self.controller_here {
            self.counts.elsewhere += 1;
            return Ok(());
        }
        if tick > last {
            self.counts.after_the_end += 1;
            return Ok(());
        }
        let s = Setpoint {
            tick,
            stamped: k,
            seq: self.next_seq,
            values,
        };
        self.issue(s, rec)
    }

    fn issue(&mut self, s: Setpoint, rec: &mut Recorder) -> Result<(), RunError> {
        rec.setpoint(&s)?;
        self.sender
            .send(&s)
            .map_err(|e| RunError::Process(format!("setpoint {}: {e}", s.seq)))?;
        self.last_tick = Some(s.tick);
        self.next_seq += 1;
        self.counts.applied += 1;
        Ok(())
    }
}

/// `setpoint <offset> <amplitude> <period>`, the ROS 2 role's line for an accepted setpoint.
fn parse(line: &str) -> Option<[f64; 3]> {
    let mut words = line.split_whitespace();
    if words.next()? != "setpoint" {
        return None;
    }
    let mut v = [0.0; 3];
    for x in &mut v {
        *x = words.next()?.parse().ok()?;
    }
    rodloop_shared::setpoint::check(&v).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The role writes each value as Rust's shortest decimal for it: it reads back to the bits.
    #[test]
    fn a_setpoint_line_reads_back_to_its_bits() {
        let v = [0.1 + 0.2, 1.0 / 3.0, 2.0_f64.sqrt()];
        let line = format!("setpoint {} {} {}", v[0], v[1], v[2]);
        assert_eq!(parse(&line), Some(v));
        assert_eq!(parse("setpoint 1 2"), None);
        assert_eq!(parse("linked a b"), None);
        // a value the configuration refuses is refused here too
        assert_eq!(parse("setpoint 0 1 0"), None);
    }
}
