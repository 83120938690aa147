//! The run's tick schedule, written once: which ticks a run has, which carry a frame and from
//! which capture tick, which have a command, which command the step after a tick applies, and
//! when Truth follows the command. The driver loop, the estimator's and controller's processes,
//! the single-process loop, the recorder's follower and the experiments all read their ticks
//! from here, so that every runner of the loop agrees on one tick's content.

use crate::config::Config;

/// One tick of the run, as every role sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tick {
    /// The tick's number: its time is k·dt.
    pub k: u64,
    /// The capture tick of the frame that arrives at k, if one does (`sensor.rate_hz`,
    /// `sensor.latency_ms`).
    pub frame: Option<u64>,
    /// Whether the controller computes Command_k: a run with a controller, and not its last
    /// tick (the run ends with its measurement).
    pub commands: bool,
    /// The command the step from k to k + 1 applies: Command_{k−d} with `link.delay_ticks` = d,
    /// none before tick d, on the last tick, or in a run without a controller.
    pub applies: Option<u64>,
    /// Whether Truth_k is sent once Command_k is in: with the estimator on, only the recorder
    /// reads Truth, and the driver sends it once its command is in, off the loop's critical
    /// path; the recorder then takes it last (a block that does not come names the role that
    /// did not send it).
    pub truth_after_command: bool,
    /// The run's last tick: its blocks, and no step after it.
    pub last: bool,
}

/// The ticks 0 ..= ticks of a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Schedule {
    ticks: u64,
    frame_every: u64,
    latency: u64,
    delay: u64,
    control: bool,
    estimator: bool,
    /// Ticks between IMU samples; 0: no IMUs.
    imu_every: u64,
}

impl Schedule {
    pub fn new(config: &Config) -> Schedule {
        Schedule {
            ticks: config.ticks(),
            frame_every: config.frame_every(),
            latency: config.latency_ticks(),
            delay: config.link.delay_ticks,
            control: config.control.enabled,
            estimator: config.estimator.enabled,
            imu_every: match config.sensor.imus.is_empty() {
                true => 0,
                false => config.imu_every(),
            },
        }
    }

    /// The run's last tick (its number of steps).
    pub fn last(&self) -> u64 {
        self.ticks
    }

    /// Whether a frame arrives at tick k, and the tick it was captured at: frames are taken at
    /// the ticks that are multiples of [`Config::frame_every`] and arrive
    /// [`Config::latency_ticks`] later.
    pub fn frame_arriving(&self, k: u64) -> Option<u64> {
        let capture = k.checked_sub(self.latency)?;
        capture.is_multiple_of(self.frame_every).then_some(capture)
    }

    /// Whether an IMU frame arrives at tick k, and the tick it was captured at: samples are
    /// taken at the multiples of [`Config::imu_every`] and arrive as late as the frames.
    pub fn imu_arriving(&self, k: u64) -> Option<u64> {
        if self.imu_every == 0 {
            return None;
        }
        let capture = k.checked_sub(self.latency)?;
        capture.is_multiple_of(self.imu_every).then_some(capture)
    }

    /// Tick `k`'s content.
    pub fn tick(&self, k: u64) -> Tick {
        let last = k >= self.ticks;
        Tick {
            k,
            frame: self.frame_arriving(k),
            commands: self.control && !last,
            applies: match self.control && !last {
                true => k.checked_sub(self.delay),
                false => None,
            },
            truth_after_command: self.estimator && self.control && !last,
            last,
        }
    }

    /// Every tick of the run, in order.
    pub fn ticks(&self) -> impl Iterator<Item = Tick> + '_ {
        (0..=self.ticks).map(|k| self.tick(k))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(sets: &[&str]) -> Schedule {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Schedule::new(&Config::load(None, &sets).expect("valid"))
    }

    /// 100 Hz frames, 10 ms late, at dt = 2e-4: a frame every 50 ticks from tick 50 on, each
    /// captured 50 ticks before it arrives; over 1 s that is ⌊(5000 − 50)/50⌋ + 1 = 100 frames.
    #[test]
    fn frames_arrive_at_their_rate_and_latency() {
        let s = schedule(&[
            "sim.duration=1",
            "sensor.rate_hz=100",
            "sensor.latency_ms=10",
        ]);
        let frames: Vec<(u64, u64)> = s
            .ticks()
            .filter_map(|t| t.frame.map(|c| (t.k, c)))
            .collect();
        assert_eq!(frames.len(), 100);
        assert_eq!(frames[0], (50, 0));
        assert!(frames.windows(2).all(|w| w[1].0 - w[0].0 == 50));
        assert!(frames.iter().all(|(k, c)| k - c == 50));
        // every tick of the paper's sensor has a frame of its own tick
        let paper = schedule(&["sim.duration=0.01"]);
        assert!(paper.ticks().all(|t| t.frame == Some(t.k)));
    }

    /// With a delay of d, the steps apply the commands 0, 1, … in order, each once, starting
    /// at tick d; the last command applied is that of tick ticks − 1 − d; the last tick has no
    /// command and no step.
    #[test]
    fn each_command_is_applied_once_after_its_delay() {
        for d in [0u64, 1, 3] {
            let s = schedule(&["sim.duration=0.01", &format!("link.delay_ticks={d}")]);
            let applied: Vec<(u64, u64)> = s
                .ticks()
                .filter_map(|t| t.applies.map(|c| (t.k, c)))
                .collect();
            let n = s.last();
            assert_eq!(applied.len() as u64, n - d, "d = {d}");
            assert!(applied.iter().all(|(k, c)| k - c == d));
            assert!(applied.iter().enumerate().all(|(i, (_, c))| *c == i as u64));
            let last = s.tick(n);
            assert!(last.last && !last.commands && last.applies.is_none());
            assert_eq!(s.ticks().filter(|t| t.commands).count() as u64, n);
        }
        let open = schedule(&["sim.duration=0.01", "control.enabled=false"]);
        assert!(open.ticks().all(|t| !t.commands && t.applies.is_none()));
        assert!(open.ticks().all(|t| !t.truth_after_command));
    }
}
