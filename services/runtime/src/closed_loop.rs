//! The paper scenario in one process (`--mode single`): the same role `step`s the three
//! processes run, called in the order of the design's tick — the driver publishes Measurement_k
//! and Truth_k, the estimator's update gives Estimate_k, the controller Command_k, the driver
//! steps to k + 1 and the estimator predicts. Either role can be switched off: without the
//! estimator the controller sees the true state; without the controller the arm gets no input.

use rodloop_controller::role::{ControllerRole, FromTruth};
use rodloop_estimator::role::EstimatorRole;
use rodloop_plant::driver::SimDriver;
use rodloop_recorder::{hashers, Digests, Hasher, Recorder};
use rodloop_report::summary::Failure;
use rodloop_report::{RunError, RunReport};
use rodloop_shared::blocks::{boxed, Block, Command, Estimate, Header, Imu, Measurement, Truth};
use rodloop_shared::config::{Config, ConfigError, DriverProcess, Role as RoleName};
use rodloop_shared::cosserat::RodState;
use rodloop_shared::driver::Driver;
use rodloop_shared::guard::{Applied, CommandGuard};
use rodloop_shared::role::{Role, RoleError};
use rodloop_shared::schedule::{Schedule, Tick};
use std::io::IsTerminal;
use std::ops::ControlFlow;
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

/// The controller of a single-process run: fed the estimate, or the true state in a run without
/// estimator.
pub enum Controlling {
    Estimate(ControllerRole),
    Truth(FromTruth),
}

/// The three roles of a single-process run and the blocks they exchange, stepped through their
/// lifecycle ([`Role`]) in the order of the design's tick ([`Schedule`]).
pub struct SingleLoop {
    pub driver: SimDriver,
    pub estimator: Option<EstimatorRole>,
    pub controller: Option<Controlling>,
    pub m: Box<Measurement>,
    pub t: Box<Truth>,
    pub e: Box<Estimate>,
    pub c: Box<Command>,
    /// Whether `m` is a frame that arrived this tick (the sensor's rate and latency).
    pub framed: bool,
    /// The IMU frame, and whether one arrived this tick (`sensor.imus`).
    pub imu: Box<Imu>,
    pub imu_framed: bool,
    /// Whether [`SingleLoop::blocks`] fills `t` (true unless its caller says it reads the
    /// driver's state instead).
    pub fill_truth: bool,
    pub schedule: Schedule,
    /// Each part's time in the last tick, when set to `Some` (`rodloop bench budget`).
    pub laps: Option<Laps>,
    /// The driver's judgement of each command, as the driver process makes it.
    guard: CommandGuard,
    /// The last `link.delay_ticks` commands, by tick modulo their count (none without a delay or
    /// a controller), and the one taken out of them to apply.
    delayed: Vec<Box<Command>>,
    spare: Box<Command>,
}

/// The parts of a tick on the roles' core, in the order they run: the driver's bookkeeping (its
/// frame and truth), the estimator's update, the controller's command, the step (the guard and
/// the plant's step), the estimator's prediction, the controller's preparation.
pub const PARTS: [&str; 6] = [
    "driver: frame and truth",
    "estimator: update",
    "controller: command",
    "driver: guard and plant step",
    "estimator: prediction",
    "controller: preparation",
];

/// Each part's time in the last tick, ns ([`PARTS`]), when a caller asks for them
/// ([`SingleLoop::laps`]); a part a tick does not have reads 0.
#[derive(Clone, Copy, Debug, Default)]
pub struct Laps {
    pub ns: [u64; 6],
    last: Option<Instant>,
}

/// Ends part `i` of the tick (and starts the next) when laps are taken: one branch otherwise.
fn lap(laps: &mut Option<Laps>, i: usize) {
    if let Some(l) = laps.as_mut() {
        let now = Instant::now();
        l.ns[i] = l.last.map_or(0, |t| (now - t).as_nanos() as u64);
        l.last = Some(now);
    }
}

/// Starts the laps of a tick's half (its blocks, or its step).
fn start_laps(laps: &mut Option<Laps>) {
    if let Some(l) = laps.as_mut() {
        l.last = Some(Instant::now());
    }
}

/// Where [`SingleLoop::run`] stopped on an error: the tick, and whether in its blocks or in the
/// step after them (the tick itself then complete).
#[derive(Debug)]
pub struct Broke {
    pub tick: u64,
    pub stepping: bool,
    pub error: RunError,
}

impl Broke {
    /// The last tick whose blocks are all there and whose step was taken or not yet due.
    pub fn last_complete(&self) -> Option<u64> {
        match self.stepping {
            true => Some(self.tick),
            false => self.tick.checked_sub(1),
        }
    }
}

/// A role's error at tick `k`, for the run's error.
fn at<R: Role>(k: u64) -> impl FnOnce(RoleError) -> RunError {
    move |reason| RunError::Role {
        role: R::NAME,
        tick: k,
        reason,
    }
}

impl SingleLoop {
    pub fn new(config: &Config) -> Result<SingleLoop, RunError> {
        if config.estimator.enabled {
            rodloop_estimator::role::check(config)?;
        }
        if !matches!(config.services.driver, DriverProcess::Sim) {
            return Err(RunError::Config(ConfigError::new(
                "services.driver",
                format!(
                    "= `{}` needs --mode multi (a driver is a process); accepted in --mode single: \"sim\"",
                    config.services.driver
                ),
            )));
        }
        let mut estimator = match config.estimator.enabled {
            true => Some(EstimatorRole::new(config)?),
            false => None,
        };
        let mut controller = match (config.control.enabled, config.estimator.enabled) {
            (false, _) => None,
            (true, true) => Some(Controlling::Estimate(ControllerRole::new(config)?)),
            (true, false) => Some(Controlling::Truth(FromTruth(ControllerRole::new(config)?))),
        };
        let started = |role, e: RoleError| RunError::Role {
            role,
            tick: 0,
            reason: e,
        };
        if let Some(est) = estimator.as_mut() {
            est.start().map_err(|e| started(EstimatorRole::NAME, e))?;
        }
        match controller.as_mut() {
            Some(Controlling::Estimate(c)) => c.start(),
            Some(Controlling::Truth(c)) => c.start(),
            None => Ok(()),
        }
        .map_err(|e| started(ControllerRole::NAME, e))?;
        Ok(SingleLoop {
            driver: SimDriver::new(config)?,
            estimator,
            delayed: match controller.is_some() {
                true => (0..config.link.delay_ticks)
                    .map(|_| boxed::<Command>())
                    .collect(),
                false => Vec::new(),
            },
            controller,
            m: boxed::<Measurement>(),
            t: boxed::<Truth>(),
            e: boxed::<Estimate>(),
            c: boxed::<Command>(),
            framed: false,
            imu: boxed::<Imu>(),
            imu_framed: false,
            fill_truth: true,
            schedule: Schedule::new(config),
            laps: None,
            guard: CommandGuard::new(config),
            spare: boxed::<Command>(),
        })
    }

    /// Tick k's blocks: the driver publishes Truth_k and the frame arriving at k (if one
    /// does), the estimator's update gives Estimate_k, the controller Command_k.
    pub fn blocks(&mut self, t: &Tick) -> Result<(), RunError> {
        let k = t.k;
        start_laps(&mut self.laps);
        self.framed = self.driver.measure(k, &mut self.m)?;
        self.imu_framed = self.driver.imu(k, &mut self.imu)?;
        // the controller fed the truth reads the block (and `fill_truth`'s callers)
        if self.fill_truth || matches!(self.controller, Some(Controlling::Truth(_))) {
            self.driver.truth(k, &mut self.t)?;
        }
        lap(&mut self.laps, 0);
        if let Some(est) = self.estimator.as_mut() {
            if self.imu_framed {
                est.take_imu(k, &self.imu).map_err(at::<EstimatorRole>(k))?;
            }
            est.process(t, self.framed.then_some(&*self.m), &mut self.e)
                .map_err(at::<EstimatorRole>(k))?;
        }
        lap(&mut self.laps, 1);
        match self.controller.as_mut() {
            Some(Controlling::Estimate(ctl)) if ctl.answers(t) => {
                ctl.process(t, Some(&*self.e), &mut self.c)
            }
            Some(Controlling::Truth(ctl)) if ctl.answers(t) => {
                ctl.process(t, Some(&*self.t), &mut self.c)
            }
            _ => Ok(()),
        }
        .map_err(at::<ControllerRole>(k))?;
        lap(&mut self.laps, 2);
        Ok(())
    }

    /// From tick k to k + 1: the driver applies the command the schedule names (Command_k, or
    /// Command_{k−d} with `link.delay_ticks` = d), the estimator predicts with it and the
    /// controller prepares the next command.
    ///
    /// A command the guard rejects is not applied, and not predicted with: the safe command is,
    /// as in the driver process ([`CommandGuard`]).
    pub fn advance(&mut self, t: &Tick) -> Result<(), RunError> {
        start_laps(&mut self.laps);
        // with link.delay_ticks = d the arm gets Command_{k−d}: the commands wait in a ring of d
        let applied: Option<&Command> = match (self.controller.is_some(), self.delayed.len()) {
            (false, _) => None,
            (true, 0) => t.applies.map(|_| &*self.c),
            (true, d) => {
                let slot = (t.k % d as u64) as usize;
                std::mem::swap(&mut self.delayed[slot], &mut self.spare);
                *self.delayed[slot] = *self.c;
                t.applies.map(|_| &*self.spare)
            }
        };
        let command = match applied {
            None => None,
            Some(c) => match self.guard.admit(c) {
                Ok(Applied::Command) => Some(c),
                Ok(Applied::Safe(safe, _)) => safe,
                Err(reason) => {
                    return Err(RunError::Role {
                        role: RoleName::Driver,
                        tick: c.header.tick,
                        reason,
                    })
                }
            },
        };
        self.driver.apply(command)?;
        lap(&mut self.laps, 3);
        if let Some(est) = self.estimator.as_mut() {
            est.after(t, command);
        }
        lap(&mut self.laps, 4);
        match self.controller.as_mut() {
            Some(Controlling::Estimate(ctl)) => ctl.after(t, command),
            Some(Controlling::Truth(ctl)) => ctl.after(t, command),
            None => {}
        }
        lap(&mut self.laps, 5);
        Ok(())
    }

    /// The run, tick by tick as the [`Schedule`] has it: each tick's blocks, then `each` (which
    /// reads them, and may end the run with `Break`), then the step to the next tick — none
    /// after the last. The roles' `stop` comes at the end, however the run ended.
    pub fn run(
        &mut self,
        mut each: impl FnMut(&mut SingleLoop, &Tick) -> ControlFlow<()>,
    ) -> Result<(), Broke> {
        let schedule = self.schedule;
        let result = (|| {
            for t in schedule.ticks() {
                let broke = |stepping| {
                    move |error| Broke {
                        tick: t.k,
                        stepping,
                        error,
                    }
                };
                self.blocks(&t).map_err(broke(false))?;
                if each(self, &t).is_break() || t.last {
                    break;
                }
                self.advance(&t).map_err(broke(true))?;
            }
            Ok(())
        })();
        if let Some(est) = self.estimator.as_mut() {
            est.stop();
        }
        match self.controller.as_mut() {
            Some(Controlling::Estimate(ctl)) => ctl.stop(),
            Some(Controlling::Truth(ctl)) => ctl.stop(),
            None => {}
        }
        result
    }
}

/// The recorder of a single-process run, on a thread of its own: the loop's thread only
/// encodes each tick's blocks into a batch (what the multi-process run's recorder receives
/// over shared memory, here 512 kB of ticks at a time), and the recorder — tracking and
/// estimation errors, the CSVs, the figures' series, `run.mcap` — works through the batches
/// in tick order on the other core, calling the same [`Recorder::record_encoded`]; then a
/// third thread hashes the batch's streams for the digests and hands the batch back to the
/// loop. On the loop's thread the recorder would be over half a plant-only run's time
/// (docs/decisions/0009-record-off-the-loop.md). A fixed set of buffers goes round: nothing is
/// allocated once the run starts.
struct Behind {
    pending: Batch,
    full: Option<SyncSender<Batch>>,
    empty: Receiver<Batch>,
    thread: JoinHandle<Result<Recorder, RunError>>,
    hashing: JoinHandle<[Hasher; 4]>,
}

/// Ticks as the loop encoded them: each topic's encodings end to end in tick order — the
/// stream its digest hashes, hashed where it lies (a batch of the digests' own would cost a
/// memmove a block on the recorder's thread) — and an index: per tick its number, which blocks
/// it has ([`HAS`]) and each one's length (u32).
struct Batch {
    ticks: Vec<u8>,
    topics: [Vec<u8>; 4],
}

/// The bytes of ticks gathered before they are handed to the recorder: ≈ 145 ticks of a
/// plant-only run at 21 nodes. A hand-over wakes the recorder (a futex wake on the loop's
/// thread), so batches are as large as the memory allows: smaller ones make the wakes a
/// large part of the run (docs/decisions/0009-record-off-the-loop.md).
const BATCH: usize = 512 * 1024;
/// A batch's index is handed over at this length at the latest (a tick's entry is at most 25
/// bytes; at least 480 bytes of blocks come with it, so BATCH fills first).
const INDEX: usize = 64 * 1024;
/// Batches in flight besides the one being gathered: how far the recorder may lag.
const SPARE_BATCHES: usize = 4;
/// Which of Measurement, Truth, Estimate and Command a tick has: the bits of its index entry.
const HAS: [u8; 4] = [1, 2, 4, 8];

impl Batch {
    fn new() -> Batch {
        // the largest tick: a block of 161 nodes in each topic
        let topic = BATCH + size_of::<Estimate>();
        Batch {
            ticks: Vec::with_capacity(INDEX + 32),
            topics: std::array::from_fn(|_| Vec::with_capacity(topic)),
        }
    }

    fn is_full(&self) -> bool {
        self.ticks.len() >= INDEX || self.topics.iter().map(Vec::len).sum::<usize>() >= BATCH
    }

    fn is_empty(&self) -> bool {
        self.ticks.is_empty()
    }

    fn clear(&mut self) {
        self.ticks.clear();
        self.topics.iter_mut().for_each(Vec::clear);
    }
}

impl Behind {
    fn start(mut rec: Recorder) -> Result<Behind, RunError> {
        // the loop → the recorder → the hashing → the loop: every batch is in one channel's
        // room at most, so no send waits on a thread further along
        let (full, batches) = sync_channel::<Batch>(SPARE_BATCHES);
        let (recorded, to_hash) = sync_channel::<Batch>(SPARE_BATCHES);
        let (emptied, empty) = sync_channel::<Batch>(SPARE_BATCHES + 1);
        for _ in 0..SPARE_BATCHES {
            // the channel has room for every spare: this neither blocks nor fails
            let _ = emptied.send(Batch::new());
        }
        let cannot = |what: &str, err: std::io::Error| RunError::Output {
            path: std::path::PathBuf::from("run.mcap"),
            reason: format!("cannot start the {what}'s thread: {err}"),
        };
        let hashing = std::thread::Builder::new()
            .name("digests".into())
            .spawn(move || {
                let mut h = hashers();
                for mut batch in to_hash {
                    for (h, stream) in h.iter_mut().zip(&batch.topics) {
                        h.update(stream);
                    }
                    batch.clear();
                    // the loop's end is gone once it has handed its last batch: no matter
                    let _ = emptied.send(batch);
                }
                h
            })
            .map_err(|err| cannot("digests", err))?;
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                let (mut m, mut t) = (boxed::<Measurement>(), boxed::<Truth>());
                let (mut e, mut c) = (boxed::<Estimate>(), boxed::<Command>());
                for batch in batches {
                    let replayed = replay(&batch, &mut rec, &mut m, &mut t, &mut e, &mut c);
                    if let Err(err) = replayed {
                        rec.discard();
                        return Err(err);
                    }
                    if recorded.send(batch).is_err() {
                        rec.discard();
                        return Err(RunError::Output {
                            path: std::path::PathBuf::from("run.mcap"),
                            reason: "the digests' thread stopped".to_string(),
                        });
                    }
                }
                Ok(rec)
            })
            .map_err(|err| cannot("recorder", err))?;
        Ok(Behind {
            pending: Batch::new(),
            full: Some(full),
            empty,
            thread,
            hashing,
        })
    }

    /// Tick k's blocks; `false` once the recorder has stopped (its error comes from
    /// [`Behind::finish`]).
    fn tick(
        &mut self,
        k: u64,
        m: Option<&Measurement>,
        t: Option<(&Header, &RodState)>,
        e: Option<&Estimate>,
        c: Option<&Command>,
    ) -> bool {
        let Batch { ticks, topics } = &mut self.pending;
        ticks.extend_from_slice(&k.to_le_bytes());
        let present = [m.is_some(), t.is_some(), e.is_some(), c.is_some()];
        ticks.push((0..4).filter(|&i| present[i]).map(|i| HAS[i]).sum());
        fn put<B: Block>(ticks: &mut Vec<u8>, out: &mut Vec<u8>, b: Option<&B>) {
            if let Some(b) = b {
                let at = out.len();
                b.encode(out);
                ticks.extend_from_slice(&((out.len() - at) as u32).to_le_bytes());
            }
        }
        let [tm, tt, te, tc] = topics;
        put(ticks, tm, m);
        // Truth encoded from the driver's state: the bytes of the block it would fill
        if let Some((header, x)) = t {
            let at = tt.len();
            Truth::encode_state(header, x, tt);
            ticks.extend_from_slice(&((tt.len() - at) as u32).to_le_bytes());
        }
        put(ticks, te, e);
        put(ticks, tc, c);
        !self.pending.is_full() || self.hand_over()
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
        let stopped = |what: &str| RunError::Output {
            path: std::path::PathBuf::from("run.mcap"),
            reason: format!("the {what}'s thread stopped"),
        };
        // the recorder's end of the hashing's channel goes with it: the hashing ends next
        let mut rec = self
            .thread
            .join()
            .unwrap_or_else(|_| Err(stopped("recorder")))?;
        match self.hashing.join() {
            Ok(h) => rec.digested(h),
            Err(_) => {
                rec.discard();
                return Err(stopped("digests"));
            }
        }
        Ok(rec)
    }
}

/// A batch read from its start (see [`Batch`] for its layout).
struct Entries<'a> {
    batch: &'a Batch,
    /// Where the index, and each topic's stream, is read next.
    at: usize,
    topic_at: [usize; 4],
}

impl<'a> Entries<'a> {
    fn take(bytes: &'a [u8], at: &mut usize, len: usize) -> Result<&'a [u8], RunError> {
        let got = bytes
            .get(*at..*at + len)
            .ok_or_else(|| broken(format!("is cut short at byte {at} of {}", bytes.len())))?;
        *at += len;
        Ok(got)
    }

    fn word<const N: usize>(&mut self) -> Result<[u8; N], RunError> {
        let mut w = [0u8; N];
        w.copy_from_slice(Entries::take(&self.batch.ticks, &mut self.at, N)?);
        Ok(w)
    }

    /// Topic `topic`'s next block into `b`, if `present`, and its encoding.
    fn block<'b, B: Block>(
        &mut self,
        topic: usize,
        present: bool,
        b: &'b mut B,
    ) -> Result<(Option<&'b B>, Option<&'a [u8]>), RunError> {
        if !present {
            return Ok((None, None));
        }
        let len = u32::from_le_bytes(self.word()?) as usize;
        let bytes = Entries::take(&self.batch.topics[topic], &mut self.topic_at[topic], len)?;
        b.decode(bytes).map_err(|e| broken(e.to_string()))?;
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
    batch: &Batch,
    rec: &mut Recorder,
    m: &mut Measurement,
    t: &mut Truth,
    e: &mut Estimate,
    c: &mut Command,
) -> Result<(), RunError> {
    let mut entries = Entries {
        batch,
        at: 0,
        topic_at: [0; 4],
    };
    while entries.at < batch.ticks.len() {
        let k = u64::from_le_bytes(entries.word()?);
        let [has] = entries.word()?;
        let (m, m_bytes) = entries.block(0, has & HAS[0] != 0, &mut *m)?;
        let (t, t_bytes) = entries.block(1, has & HAS[1] != 0, &mut *t)?;
        let (e, e_bytes) = entries.block(2, has & HAS[2] != 0, &mut *e)?;
        let (c, c_bytes) = entries.block(3, has & HAS[3] != 0, &mut *c)?;
        // the loop's encodings go to the record as they are (what `encode` of the decoded
        // blocks would give again); their streams are hashed next, whole
        rec.record_encoded(k, (m, t, e, c), [m_bytes, t_bytes, e_bytes, c_bytes])?;
    }
    if entries.topic_at != batch.topics.each_ref().map(Vec::len) {
        return Err(broken("has blocks its index does not name".to_string()));
    }
    Ok(())
}

/// Run the configured closed loop in this process and write its outputs to `out`.
pub fn run(config: &Config, out: &Path) -> Result<RunReport, RunError> {
    let mut l = SingleLoop::new(config)?;
    // the recorder's Truth is encoded from the driver's state (`Behind::tick`)
    l.fill_truth = false;
    let mut rec = Behind::start(Recorder::with_digests(config, out, Digests::elsewhere())?)?;
    let bar = progress(config);
    let start = Instant::now();
    let result = l.run(|l, t| {
        let header = l.driver.truth_header();
        let recording = rec.tick(
            t.k,
            l.framed.then_some(&*l.m),
            config
                .services
                .truth
                .then(|| (&header, l.driver.simulator().state())),
            l.estimator.is_some().then_some(&*l.e),
            t.commands.then_some(&*l.c),
        );
        if let (Some(bar), true) = (&bar, t.k % 500 == 0) {
            bar.set_position(t.k);
        }
        // a tick not recorded ends the run (the recorder's error follows); one recorded whole
        // and then failing to step on (the plant diverging) ends it after it, as a
        // three-process run's record says it
        match recording {
            true => ControlFlow::Continue(()),
            false => ControlFlow::Break(()),
        }
    });
    if let Some(bar) = bar {
        bar.finish_and_clear();
    }
    // the recorder's error, if it stopped, comes first: the loop stopped for it
    let rec = rec.finish()?;
    let wall = start.elapsed().as_secs_f64();
    if let Err(broke) = result {
        // the outputs up to the last complete tick, as a three-process run writes them: the
        // summary's `ended` names the role and the reason, the figures carry it
        let last_complete_tick = broke.last_complete();
        let err = broke.error;
        let role = match &err {
            RunError::Driver(_) => "driver",
            RunError::Role { role, .. } => role.name(),
            _ => "launcher",
        };
        let failure = Failure {
            role: role.to_string(),
            reason: err.to_string(),
            last_complete_tick,
            noticed_monotonic_ns: crate::process::monotonic_ns(),
            safe_command: None,
        };
        // the run's own error is the one to report, whatever writing its outputs met
        let _ = rec.finish(out, wall, None, Some(&failure));
        return Err(err);
    }
    rec.finish(out, wall, None, None)
}
