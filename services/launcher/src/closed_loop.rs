//! The paper scenario in one process (`--mode single`): the same role `step`s the three
//! processes run, called in the order of the design's tick — the driver publishes Measurement_k
//! and Truth_k, the estimator's update gives Estimate_k, the controller Command_k, the driver
//! steps to k + 1 and the estimator predicts. Either role can be switched off: without the
//! estimator the controller sees the true state; without the controller the arm gets no input.

use crate::record::Recorder;
use rodloop_controller::role::ControllerRole;
use rodloop_estimator::role::EstimatorRole;
use rodloop_plant::driver::SimDriver;
use rodloop_plant::scenario::{RunError, RunReport};
use rodloop_shared::blocks::{boxed, Block, Command, Estimate, Measurement, Truth};
use rodloop_shared::config::{Config, ConfigError};
use serde_json::json;
use std::io::IsTerminal;
use std::path::Path;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::thread::JoinHandle;
use std::time::Instant;

/// A progress bar on a terminal for runs longer than a second.
pub fn progress(config: &Config) -> Option<indicatif::ProgressBar> {
    (std::io::stderr().is_terminal() && config.sim.duration > 1.0).then(|| {
        let bar = indicatif::ProgressBar::new(config.ticks());
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} ticks, {eta} left")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar
    })
}

/// The three roles of a single-process run and the blocks they exchange, stepped in the order
/// of the design's tick.
pub struct SingleLoop {
    pub driver: SimDriver,
    pub estimator: Option<EstimatorRole>,
    pub controller: Option<ControllerRole>,
    pub m: Box<Measurement>,
    pub t: Box<Truth>,
    pub e: Box<Estimate>,
    pub c: Box<Command>,
    /// Whether `m` is a frame that arrived this tick (the sensor's rate and latency).
    pub framed: bool,
    ticks: u64,
}

impl SingleLoop {
    pub fn new(config: &Config) -> Result<SingleLoop, RunError> {
        if config.estimator.enabled {
            rodloop_estimator::role::check(config)?;
        }
        if config.services.driver != "sim" {
            return Err(RunError::Config(ConfigError::new(
                "services.driver",
                format!(
                    "= `{}` needs --mode multi (a driver is a process); accepted in --mode single: \"sim\"",
                    config.services.driver
                ),
            )));
        }
        Ok(SingleLoop {
            driver: SimDriver::new(config)?,
            estimator: match config.estimator.enabled {
                true => Some(EstimatorRole::new(config)?),
                false => None,
            },
            controller: match config.control.enabled {
                true => Some(ControllerRole::new(config)?),
                false => None,
            },
            m: boxed::<Measurement>(),
            t: boxed::<Truth>(),
            e: boxed::<Estimate>(),
            c: boxed::<Command>(),
            framed: false,
            ticks: config.ticks(),
        })
    }

    /// Whether tick `k` has a command (a controller, and not the last tick).
    pub fn commanding(&self, k: u64) -> bool {
        k < self.ticks && self.controller.is_some()
    }

    /// Tick k's blocks: the driver publishes Truth_k and the frame arriving at k (if one
    /// does), the estimator's update gives Estimate_k, the controller Command_k.
    pub fn blocks(&mut self, k: u64) -> Result<(), RunError> {
        self.framed = self.driver.measure(&mut self.m);
        self.driver.truth(&mut self.t);
        if let Some(est) = self.estimator.as_mut() {
            est.update(k, self.framed.then_some(&*self.m), &mut self.e)
                .map_err(|reason| RunError::Role {
                    role: "estimator",
                    tick: k,
                    reason,
                })?;
        }
        if let (Some(ctl), true) = (self.controller.as_mut(), k < self.ticks) {
            match self.estimator {
                Some(_) => ctl.command(&self.e, &mut self.c),
                None => ctl.command_from_truth(&self.t, &mut self.c),
            }
            .map_err(|reason| RunError::Role {
                role: "controller",
                tick: k,
                reason,
            })?;
        }
        Ok(())
    }

    /// From tick k to k + 1: the driver applies Command_k and steps, the estimator predicts.
    pub fn advance(&mut self) -> Result<(), RunError> {
        let command = self.controller.is_some().then_some(&*self.c);
        self.driver.apply(command)?;
        if let Some(est) = self.estimator.as_mut() {
            est.predict(command);
        }
        Ok(())
    }
}

/// The recorder of a single-process run, on a thread of its own: the loop's thread only
/// encodes each tick's blocks into a batch (what the multi-process run's recorder receives
/// over shared memory, here 64 kB of ticks at a time), and the recorder — tracking and
/// estimation errors, the CSVs, the figures' series, `run.mcap` and the digests — works
/// through the batches in tick order on the other core, calling the same
/// [`Recorder::record`]. A plant-only run's recorder was over half its time (`perf record`).
/// A fixed set of buffers goes round: nothing is allocated once the run starts.
struct Behind {
    pending: Vec<u8>,
    full: Option<SyncSender<Vec<u8>>>,
    empty: Receiver<Vec<u8>>,
    thread: JoinHandle<Result<Recorder, RunError>>,
}

/// The bytes of ticks gathered before they are handed to the recorder: ≈ 145 ticks of a
/// plant-only run at 21 nodes. A hand-over wakes the recorder (a futex wake on the loop's
/// thread); 64 kB with the sensor's 4096-draw batches made the wakes 13 % of a plant-only run's
/// samples. `bench bookkeeping`, 3 alternating pairs: record off 44.8–54.3 ms per simulated
/// second against 67.1–72.9 ms, record on 80.3–87.9 against 106.7–110.5 ms.
const BATCH: usize = 512 * 1024;
/// Batches in flight besides the one being gathered: how far the recorder may lag.
const SPARE_BATCHES: usize = 4;
/// A tick's entry: its number, which blocks follow, and each block as its length (u32) and
/// encoding ([`Block::encode`]).
const HAS: [u8; 4] = [1, 2, 4, 8];

impl Behind {
    fn start(mut rec: Recorder) -> Result<Behind, RunError> {
        let (full, batches) = sync_channel::<Vec<u8>>(SPARE_BATCHES);
        let (emptied, empty) = sync_channel::<Vec<u8>>(SPARE_BATCHES + 1);
        // the largest tick: four blocks of 161 nodes
        let capacity = BATCH + 4 * (4 + size_of::<Estimate>());
        for _ in 0..SPARE_BATCHES {
            // the channel has room for every spare: this neither blocks nor fails
            let _ = emptied.send(Vec::with_capacity(capacity));
        }
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                let (mut m, mut t) = (boxed::<Measurement>(), boxed::<Truth>());
                let (mut e, mut c) = (boxed::<Estimate>(), boxed::<Command>());
                for mut batch in batches {
                    let replayed = replay(&batch, &mut rec, &mut m, &mut t, &mut e, &mut c);
                    if let Err(err) = replayed {
                        rec.discard();
                        return Err(err);
                    }
                    batch.clear();
                    // the loop's end is gone once it has handed its last batch: no matter
                    let _ = emptied.send(batch);
                }
                Ok(rec)
            })
            .map_err(|err| RunError::Output {
                path: std::path::PathBuf::from("run.mcap"),
                reason: format!("cannot start the recorder's thread: {err}"),
            })?;
        Ok(Behind {
            pending: Vec::with_capacity(capacity),
            full: Some(full),
            empty,
            thread,
        })
    }

    /// Tick k's blocks; `false` once the recorder has stopped (its error comes from
    /// [`Behind::finish`]).
    fn tick(
        &mut self,
        k: u64,
        m: Option<&Measurement>,
        t: Option<&Truth>,
        e: Option<&Estimate>,
        c: Option<&Command>,
    ) -> bool {
        let p = &mut self.pending;
        p.extend_from_slice(&k.to_le_bytes());
        let present = [m.is_some(), t.is_some(), e.is_some(), c.is_some()];
        p.push((0..4).filter(|&i| present[i]).map(|i| HAS[i]).sum());
        fn put<B: Block>(p: &mut Vec<u8>, b: Option<&B>) {
            if let Some(b) = b {
                let at = p.len();
                p.extend_from_slice(&[0; 4]);
                b.encode(p);
                let len = (p.len() - at - 4) as u32;
                p[at..at + 4].copy_from_slice(&len.to_le_bytes());
            }
        }
        put(p, m);
        put(p, t);
        put(p, e);
        put(p, c);
        self.pending.len() < BATCH || self.hand_over()
    }

    fn hand_over(&mut self) -> bool {
        // waits only when the recorder is SPARE_BATCHES batches behind
        match (&self.full, self.empty.recv()) {
            (Some(full), Ok(mut spare)) => {
                std::mem::swap(&mut spare, &mut self.pending);
                full.send(spare).is_ok()
            }
            _ => false,
        }
    }

    /// Hands over the ticks not yet handed and waits until the recorder has recorded them.
    fn finish(mut self) -> Result<Recorder, RunError> {
        if !self.pending.is_empty() {
            self.hand_over();
        }
        self.full = None;
        self.thread.join().unwrap_or_else(|_| {
            Err(RunError::Output {
                path: std::path::PathBuf::from("run.mcap"),
                reason: "the recorder's thread stopped".to_string(),
            })
        })
    }
}

/// A batch read from its start (see [`HAS`] for an entry's layout).
struct Entries<'a> {
    batch: &'a [u8],
    at: usize,
}

impl<'a> Entries<'a> {
    fn take(&mut self, len: usize) -> Result<&'a [u8], RunError> {
        let bytes = self.batch.get(self.at..self.at + len).ok_or_else(|| {
            broken(format!(
                "is cut short at byte {} of {}",
                self.at,
                self.batch.len()
            ))
        })?;
        self.at += len;
        Ok(bytes)
    }

    fn word<const N: usize>(&mut self) -> Result<[u8; N], RunError> {
        let mut w = [0u8; N];
        w.copy_from_slice(self.take(N)?);
        Ok(w)
    }

    /// The next block into `b`, if `present`, and its encoding.
    fn block<'b, B: Block>(
        &mut self,
        present: bool,
        b: &'b mut B,
    ) -> Result<(Option<&'b B>, Option<&'a [u8]>), RunError> {
        if !present {
            return Ok((None, None));
        }
        let len = u32::from_le_bytes(self.word()?) as usize;
        let bytes = self.take(len)?;
        b.decode(bytes).map_err(broken)?;
        Ok((Some(b), Some(bytes)))
    }
}

fn broken(what: String) -> RunError {
    RunError::Output {
        path: std::path::PathBuf::from("run.mcap"),
        reason: format!("a tick handed to the recorder {what}"),
    }
}

/// Records a batch of ticks.
fn replay(
    batch: &[u8],
    rec: &mut Recorder,
    m: &mut Measurement,
    t: &mut Truth,
    e: &mut Estimate,
    c: &mut Command,
) -> Result<(), RunError> {
    let mut entries = Entries { batch, at: 0 };
    while entries.at < batch.len() {
        let k = u64::from_le_bytes(entries.word()?);
        let [has] = entries.word()?;
        let (m, m_bytes) = entries.block(has & HAS[0] != 0, &mut *m)?;
        let (t, t_bytes) = entries.block(has & HAS[1] != 0, &mut *t)?;
        let (e, e_bytes) = entries.block(has & HAS[2] != 0, &mut *e)?;
        let (c, c_bytes) = entries.block(has & HAS[3] != 0, &mut *c)?;
        // the loop's encodings go to the digests and the record as they are (what `encode`
        // of the decoded blocks would give again)
        rec.record_encoded(k, (m, t, e, c), [m_bytes, t_bytes, e_bytes, c_bytes])?;
    }
    Ok(())
}

/// Run the configured closed loop in this process and write its outputs to `out`.
pub fn run(config: &Config, out: &Path) -> Result<RunReport, RunError> {
    let mut l = SingleLoop::new(config)?;
    let mut rec = Behind::start(Recorder::create(config, out)?)?;
    let ticks = config.ticks();
    let bar = progress(config);
    let start = Instant::now();
    let mut recording = true;
    let result = (|| {
        for k in 0..=ticks {
            l.blocks(k)?;
            recording = rec.tick(
                k,
                l.framed.then_some(&*l.m),
                config.services.truth.then_some(&*l.t),
                l.estimator.is_some().then_some(&*l.e),
                l.commanding(k).then_some(&*l.c),
            );
            if k == ticks || !recording {
                break;
            }
            l.advance()?;
            if let (Some(bar), true) = (&bar, k % 500 == 0) {
                bar.set_position(k);
            }
        }
        Ok(())
    })();
    if let Some(bar) = bar {
        bar.finish_and_clear();
    }
    // the recorder's error, if it stopped, comes first: the loop stopped for it
    let rec = rec.finish()?;
    let wall = start.elapsed().as_secs_f64();
    if let Err(err) = result {
        rec.discard();
        return Err(err);
    }
    rec.finish(out, wall, json!({ "mode": "single" }), None)
}
