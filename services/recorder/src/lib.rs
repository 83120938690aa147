//! The run record, fed block by block in tick order — by the single-process loop directly and, in
//! a multi-process run, by the launcher's read-only subscriptions — so both modes produce the same
//! files from the same blocks: `errors.csv`, `tip.csv`, the figures, and the digest of every
//! block of every topic that proves two runs identical.

pub mod figures;
mod live;
mod mcap_record;
pub mod view;

use figures::Snapshot;
pub use mcap_record::{hashers, Digests, Hasher, RunRecord, BLOCK_ENCODING};
use rodloop_controller::role::{controller, trajectory};
use rodloop_controller::tracking::{Controller, SupErrors};
use rodloop_controller::trajectory::{ArcTrajectory, Retargets};
use rodloop_report::summary::{self, Ended, Failure, Material, Mode, MultiProcess, Summary};
use rodloop_report::{RunError, RunReport, Staged};
use rodloop_shared::blocks::{Block, Command, Estimate, Measurement, Truth};
use rodloop_shared::config::{Config, CovarianceStructure};
use rodloop_shared::cosserat::RodState;
use rodloop_shared::dynamics::{Energy, Simulator};
use rodloop_shared::grids::Interpolation;
use rodloop_shared::setpoint::Setpoint;
use rodloop_shared::so3;
use rodloop_telemetry::host::monotonic_ns;
use std::io::Write;
use std::path::Path;

/// The core of the recorder (and of the live view's server): off the critical path's core
/// unless the dense covariance thread has the other one (it fills it); then it shares the
/// roles' core, which mostly waits in lockstep. In a `--realtime` run (`realtime`) the
/// "sparse" covariance leaves room on its core and the recorder goes there: on the roles' core,
/// under their real-time priority, it falls 256 blocks behind within 0.1 s and the run stops.
/// Not in lockstep: there, behind the roles by the other core's load, it would lose the last
/// blocks of a killed role (a dead publisher's samples are reclaimed) and the record would end
/// a tick early.
pub fn recorder_core(config: &Config, realtime: bool) -> usize {
    let critical = config.services.critical_core as usize;
    let covariance_core = (config.estimator.enabled && config.estimator.gain_delay >= 1)
        .then_some(config.estimator.covariance_core as usize);
    match covariance_core {
        Some(c)
            if c != critical
                && realtime
                && matches!(config.estimator.covariance, CovarianceStructure::Sparse) =>
        {
            c
        }
        Some(c) if c != critical => critical,
        _ => usize::from(critical == 0),
    }
}

/// Estimation errors are summarized from this time on (the filter's transient is excluded).
pub const SETTLED_AFTER_S: f64 = 0.5;

/// The topics in digest order.
pub const TOPICS: [&str; 4] = ["measurement", "truth", "estimate", "command"];

fn sup_errors(e: &SupErrors) -> summary::Errors {
    summary::Errors {
        p: e.p,
        r: e.r,
        v: e.v,
        w: e.w,
    }
}

/// Sup-norms over the nodes of the estimation errors of `x̂` against the truth `x`.
pub fn estimation_errors(estimate: &RodState, truth: &RodState) -> SupErrors {
    let mut e = SupErrors::default();
    for i in 0..truth.nodes() {
        e.p = e.p.max((estimate.position(i) - truth.position(i)).norm());
        e.r = e.r.max(so3::angle(
            &(estimate.rotation(i).transpose() * truth.rotation(i)),
        ));
        e.v = e.v.max((estimate.velocity(i) - truth.velocity(i)).norm());
        e.w =
            e.w.max((estimate.angular_velocity(i) - truth.angular_velocity(i)).norm());
    }
    e
}

pub fn max_errors(a: &mut SupErrors, b: &SupErrors) {
    a.p = a.p.max(b.p);
    a.r = a.r.max(b.r);
    a.v = a.v.max(b.v);
    a.w = a.w.max(b.w);
}

pub struct Recorder {
    config: Config,
    tr: ArcTrajectory,
    /// The run's setpoints not yet in the motion the recorder measures and draws against:
    /// the tracker's, `tr`'s and the view's ([`Recorder::setpoint`]).
    setpoints: [Retargets; 3],
    tracker: Option<Controller>,
    /// The model for energies and the tip (its state is loaded from the reference).
    model: Simulator,
    /// The state the tracking, the tip, the energies and the figures are taken of: the truth,
    /// or, from a driver without it (`services.truth = false`), the estimate.
    truth: RodState,
    estimate: RodState,
    /// The last estimate's material factors ([`Estimate::material`]), if the run has one.
    material: Option<[f64; 2]>,
    /// The estimate's position covariance per node at the last view frame ([`Estimate::p_cov`]).
    uncertainty: Vec<nalgebra::Matrix3<f64>>,
    /// The reference on the estimator's grid, where tracking and estimation are measured: the
    /// truth interpolated there (or the estimate itself).
    reference: RodState,
    to_model: Interpolation,
    /// `None` once the run's files could not be written ([`Recorder::failed`]).
    tip: Option<Staged>,
    errors: Option<Staged>,
    series: figures::Series,
    snapshots: Vec<Snapshot>,
    next_snapshot: u64,
    initial: SupErrors,
    last: SupErrors,
    max_estimation: SupErrors,
    /// Whether a tick after [`SETTLED_AFTER_S`] was measured into `max_estimation` (a shorter
    /// run has no maximum to report).
    settled_seen: bool,
    energy0: Option<Energy>,
    digests: Digests,
    /// `None` with `output.record = false` (long soaks).
    record: Option<RunRecord>,
    /// The live view (`output.live`; `None` when off).
    live: Option<live::Live>,
    /// The view channels of the record and the live view (`None` with neither).
    view: Option<view::View>,
    /// The markers' positions in the last frame that arrived, and whether one has.
    markers: Vec<rodloop_shared::cosserat::V3>,
    markers_seen: bool,
    ticks_seen: u64,
    /// The record is flushed every this many ticks (`output.flush_ms` of simulated time).
    flush_every: u64,
    /// Truth, Estimate and Command go to the record every this many ticks
    /// (`output.record_every`).
    record_every: u64,
    /// A view frame every this many ticks (`output.view_hz`).
    view_every: u64,
    /// The disk held back for the end of a run whose disk fills ([`Reserve`]).
    reserve: Option<Reserve>,
    /// The first write of the run's files that failed (a full disk; its line names the tick)
    /// and when (CLOCK_MONOTONIC ns): from then on the recorder writes no file until the run
    /// ends, which then fails with it.
    failed: Option<(RunError, u64)>,
}

/// The disk a run holds back while it records (`.reserve` in the output folder, removed at the
/// end): when a write fails for want of space, this is freed, so that the record's end, the
/// summary and the figures still fit. A default run's summary.json and figures take ≈ 0.3 MB.
struct Reserve(std::path::PathBuf);

/// The bytes [`Reserve`] holds.
const RESERVE_BYTES: usize = 1 << 20;

impl Reserve {
    /// The reserve, written out (not a sparse file: its blocks are the disk's). A disk without
    /// room for it is an output folder the run cannot write: bad input, before anything else
    /// is written.
    fn hold(out: &Path) -> Result<Reserve, RunError> {
        let path = out.join(".reserve");
        let written = std::fs::File::create(&path).and_then(|mut f| {
            let block = [0x5au8; 64 * 1024];
            for _ in 0..RESERVE_BYTES / block.len() {
                f.write_all(&block)?;
            }
            f.sync_data()
        });
        match written {
            Ok(()) => Ok(Reserve(path)),
            Err(e) => {
                let _ = std::fs::remove_file(&path);
                Err(RunError::Output {
                    path: out.to_path_buf(),
                    reason: format!(
                        "cannot hold the {} MiB a run keeps free for its end (.reserve): {}",
                        RESERVE_BYTES >> 20,
                        rodloop_report::io_reason(&e)
                    ),
                })
            }
        }
    }
}

impl Drop for Reserve {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

impl Recorder {
    pub fn create(config: &Config, out: &Path) -> Result<Recorder, RunError> {
        Recorder::with_digests(config, out, Digests::default())
    }

    /// [`Recorder::create`] with the given digests (the single-process run's are hashed
    /// elsewhere: [`Digests::elsewhere`]).
    ///
    /// Long because everything the recorder holds is made before the run starts (the model, the
    /// tracker, the files, the record, the live view), so that nothing is allocated per tick.
    pub fn with_digests(
        config: &Config,
        out: &Path,
        digests: Digests,
    ) -> Result<Recorder, RunError> {
        // the actual arm as the driver has it: the plant's, or without Truth the estimate on
        // the estimator's model
        let model_config = config.model_config();
        let model = match config.services.truth {
            true => Simulator::new(config)?,
            false => Simulator::new(&model_config)?,
        };
        let est_model = rodloop_shared::cosserat::RodModel::new(&model_config.rod);
        let to_model = Interpolation::nodes_of(&model.model().grid, &est_model.grid);
        let on_model = RodState::straight(
            &est_model.grid,
            &rodloop_shared::cosserat::V3::zeros(),
            &nalgebra::Matrix3::identity(),
        );
        let tracker = if config.control.enabled {
            Some(controller(config)?)
        } else {
            None
        };
        std::fs::create_dir_all(out).map_err(|err| RunError::Output {
            path: out.to_path_buf(),
            reason: format!("cannot create it: {err}"),
        })?;
        let reserve = Reserve::hold(out)?;
        let mut tip = Staged::create(out, "tip.csv")?;
        let mut errors = match Staged::create(out, "errors.csv") {
            Ok(e) => e,
            Err(err) => {
                tip.discard();
                return Err(err);
            }
        };
        if let Err(err) = writeln!(tip.writer, "t,x,y,z").map_err(|err| tip.io_error(err)) {
            tip.discard();
            errors.discard();
            return Err(err);
        }
        if let Err(err) = writeln!(errors.writer, "t,e_p,e_R,e_v,e_w,eps_p,eps_R,eps_v,eps_w")
            .map_err(|err| errors.io_error(err))
        {
            tip.discard();
            errors.discard();
            return Err(err);
        }
        let record = match config
            .output
            .record
            .then(|| RunRecord::create(out, config))
            .transpose()
        {
            Ok(r) => r,
            Err(err) => {
                tip.discard();
                errors.discard();
                return Err(err);
            }
        };
        let live = match config.output.live.as_str() {
            "" => None,
            // the live server on the recorder's lockstep core (in a `--realtime` run with the
            // sparse covariance the recorder itself moves to the covariance's core)
            address => match live::Live::start(address, recorder_core(config, false)) {
                Ok(l) => Some(l),
                Err(err) => {
                    tip.discard();
                    errors.discard();
                    if let Some(r) = record {
                        let _ = r.end_early();
                    }
                    return Err(err);
                }
            },
        };
        if let Some(l) = &live {
            println!(
                "rodloop: live view on ws://{} (port {}): Foxglove, Open connection, Foxglove WebSocket",
                config.output.live,
                l.port()
            );
        }
        let state = model.state().clone();
        let markers = config.marker_arclengths().len();
        let view = (record.is_some() || live.is_some()).then(|| {
            view::View::new(
                &state,
                model.model().grid.length,
                (est_model.grid.nodes, est_model.grid.length),
                trajectory(config),
                (config.services.truth, config.estimator.enabled),
                markers,
            )
        });
        Ok(Recorder {
            config: config.clone(),
            tr: trajectory(config),
            setpoints: Default::default(),
            tracker,
            truth: state,
            uncertainty: vec![nalgebra::Matrix3::zeros(); on_model.nodes()],
            estimate: on_model.clone(),
            material: None,
            reference: on_model,
            to_model,
            model,
            tip: Some(tip),
            errors: Some(errors),
            series: figures::Series::with_capacity(config.ticks() as usize + 1),
            snapshots: Vec::new(),
            next_snapshot: 0,
            initial: SupErrors::default(),
            last: SupErrors::default(),
            max_estimation: SupErrors::default(),
            settled_seen: false,
            energy0: None,
            digests,
            record,
            live,
            view,
            markers: vec![rodloop_shared::cosserat::V3::zeros(); markers],
            markers_seen: false,
            ticks_seen: 0,
            flush_every: ((config.output.flush_ms * 1e-3 / config.sim.dt).floor() as u64).max(1),
            record_every: config.output.record_every,
            view_every: config.view_every(),
            reserve: Some(reserve),
            failed: None,
        })
    }

    /// A setpoint of the motion, as the launcher took it: into the record (its channel
    /// `/rodloop/setpoint`, which a replay plays back) and, from its tick on, into the motion
    /// the tracking error, the snapshots and the view are taken against.
    pub fn setpoint(&mut self, s: &Setpoint) -> Result<(), RunError> {
        let at = rodloop_controller::trajectory::switch_time(s.tick, self.config.sim.dt);
        for q in &mut self.setpoints {
            q.push(at, s.values)
                .map_err(|e| RunError::Input(format!("setpoint {}: {e}", s.seq)))?;
        }
        if let Some(record) = self.record.as_mut() {
            let written = record.setpoint(s, self.config.sim.dt);
            self.written(s.stamped, written);
        }
        Ok(())
    }

    /// The motions measured and drawn against, at time `t` (the setpoints whose time came).
    fn follow_setpoints(&mut self, t: f64) -> Result<(), RunError> {
        let late = |e: rodloop_controller::trajectory::RetargetError| {
            RunError::Input(format!("the recorder's motion: {e}"))
        };
        let [tracker, tr, view] = &mut self.setpoints;
        if let Some(ctl) = self.tracker.as_mut() {
            ctl.advance_motion(tracker, t).map_err(late)?;
        }
        tr.advance(&mut self.tr, t).map_err(late)?;
        if let Some(v) = self.view.as_mut() {
            view.advance(v.trajectory_mut(), t).map_err(late)?;
        }
        Ok(())
    }

    /// Tick k's blocks: the frame arriving at k (if one does), Truth_k (if the driver has it),
    /// Estimate_k (if the run has an estimator) and Command_k (if it has a controller and k is
    /// not the last tick). Without Truth the estimate is the reference (the configuration
    /// guarantees one). Tracking and estimation are measured on the estimator's grid, against
    /// the truth interpolated there.
    pub fn record(
        &mut self,
        k: u64,
        measurement: Option<&Measurement>,
        truth: Option<&Truth>,
        estimate: Option<&Estimate>,
        command: Option<&Command>,
    ) -> Result<(), RunError> {
        self.record_encoded(k, (measurement, truth, estimate, command), [None; 4])
    }

    /// [`Recorder::record`], with the blocks' encodings ([`Block::encode`]) where the caller
    /// has them already (the single-process run's loop made them): they are recorded as they
    /// are, and counted but not hashed — the caller hashes each topic's encodings end to end and
    /// hands the hashers over ([`Recorder::digested`]; for a whole run, every block of a topic
    /// with its encoding or every one without).
    ///
    /// Long because one tick's record is one pass: the errors against the truth, the CSV rows,
    /// the figures' series, the view channels and the blocks' channels, each for the blocks it has.
    pub fn record_encoded(
        &mut self,
        k: u64,
        (measurement, truth, estimate, command): (
            Option<&Measurement>,
            Option<&Truth>,
            Option<&Estimate>,
            Option<&Command>,
        ),
        encoded: [Option<&[u8]>; 4],
    ) -> Result<(), RunError> {
        let whole = k.is_multiple_of(self.record_every);
        if let Some(m) = measurement {
            let written = self.block(0, m, encoded[0], true);
            self.written(k, written);
            let seen = (m.header.nodes as usize).min(self.markers.len());
            for (j, p) in self.markers[..seen].iter_mut().enumerate() {
                *p = rodloop_shared::cosserat::V3::new(m.y[0][j], m.y[1][j], m.y[2][j]);
            }
            self.markers_seen = true;
        }
        if let Some(t) = truth {
            let written = self.block(1, t, encoded[1], whole);
            self.written(k, written);
        }
        if let Some(e) = estimate {
            let written = self.block(2, e, encoded[2], whole);
            self.written(k, written);
        }
        if let Some(c) = command {
            let written = self.block(3, c, encoded[3], whole);
            self.written(k, written);
        }
        let t = k as f64 * self.config.sim.dt;
        self.follow_setpoints(t)?;
        match (truth, estimate) {
            (Some(truth), _) => {
                truth.state(&mut self.truth);
                // the reference is only measured against (tracking, estimation): a plant-only
                // run has neither
                if self.tracker.is_some() || estimate.is_some() {
                    self.to_model.state(&self.truth, &mut self.reference);
                }
            }
            (None, Some(e)) => {
                e.state(&mut self.truth);
                e.state(&mut self.reference);
            }
            (None, None) => {
                return Err(RunError::Output {
                    path: std::path::PathBuf::from("run.mcap"),
                    reason: format!("tick {k} has neither Truth nor Estimate to record by"),
                })
            }
        }
        if self.energy0.is_none() {
            self.model.load_state(&self.truth);
            self.energy0 = Some(self.model.energy());
        }
        let tracking = self
            .tracker
            .as_mut()
            .map_or(SupErrors::default(), |ctl| ctl.errors(&self.reference, t));
        if let Some(e) = estimate {
            e.state(&mut self.estimate);
            self.material = Some(e.material());
        }
        // without Truth there is nothing to measure the estimate against: NaN in errors.csv
        let estimation = match (estimate, truth) {
            (Some(_), Some(_)) => estimation_errors(&self.estimate, &self.reference),
            (_, None) => SupErrors {
                p: f64::NAN,
                r: f64::NAN,
                v: f64::NAN,
                w: f64::NAN,
            },
            _ => SupErrors::default(),
        };
        if k == 0 {
            self.initial = tracking;
        }
        self.last = tracking;
        if t >= SETTLED_AFTER_S && self.config.services.truth {
            max_errors(&mut self.max_estimation, &estimation);
            self.settled_seen = true;
        }
        let row = self.errors.as_mut().map(|f| {
            f.row(&[
                t,
                tracking.p,
                tracking.r,
                tracking.v,
                tracking.w,
                estimation.p,
                estimation.r,
                estimation.v,
                estimation.w,
            ])
        });
        self.written(k, row.unwrap_or(Ok(())));
        self.series.push(t, &tracking, &estimation);
        if k.is_multiple_of(self.config.output.tip_every) {
            let p = self.truth.position(self.truth.nodes() - 1);
            let row = self.tip.as_mut().map(|f| f.row(&[t, p.x, p.y, p.z]));
            self.written(k, row.unwrap_or(Ok(())));
        }
        // seven snapshots, the run's start, end and five between (a sixth of the run apart: not
        // a multiple of a typical swing period)
        let ticks = self.config.ticks();
        let snapshot_at = |j: u64| (j * ticks) / 6;
        if k == snapshot_at(self.next_snapshot) {
            self.snapshots
                .push(Snapshot::take(t, &self.truth, &self.tr, self.model.model()));
            // a run shorter than six ticks has coinciding snapshot times: take each once
            while self.next_snapshot <= 6 && snapshot_at(self.next_snapshot) <= k {
                self.next_snapshot += 1;
            }
        }
        if let (Some(view), true) = (&mut self.view, k.is_multiple_of(self.view_every)) {
            if let Some(e) = estimate {
                for (i, c) in self.uncertainty.iter_mut().enumerate() {
                    *c = e.covariance(i).0;
                }
            }
            let frame = view::Frame {
                t,
                actual: truth.map(|_| &self.truth),
                estimate: estimate.map(|_| &self.estimate),
                tracking: &tracking,
                estimation: &estimation,
                markers: self.markers_seen.then_some(&self.markers[..]),
                uncertainty: estimate.map(|_| &self.uncertainty[..]),
            };
            let messages = view.encode(&frame);
            if let Some(live) = &self.live {
                live.send(t, messages);
            }
            if let Some(record) = &mut self.record {
                let written = record.view(t, messages);
                self.written(k, written);
            }
        }
        self.ticks_seen = k;
        if let (Some(record), true) = (&mut self.record, (k + 1).is_multiple_of(self.flush_every)) {
            let written = record.flush();
            self.written(k, written);
        }
        Ok(())
    }

    /// A write of tick `k` to the run's files, done or failed. The first that fails (a full
    /// disk) ends the files: the CSVs are removed (their space freed), the record is ended at
    /// its last complete chunk ([`RunRecord::end_early`]), the reserve is freed; the loop is
    /// not stopped — the arm keeps its controller, the digests and figures their blocks — and
    /// the run fails at its end ([`Recorder::finish`]).
    fn written(&mut self, k: u64, result: Result<(), RunError>) {
        let Err(error) = result else { return };
        if self.failed.is_some() {
            return;
        }
        let noticed = monotonic_ns();
        self.reserve = None;
        let mut lost = Vec::new();
        if let Some(f) = self.tip.take() {
            f.discard();
            lost.push("tip.csv");
        }
        if let Some(f) = self.errors.take() {
            f.discard();
            lost.push("errors.csv");
        }
        let mut after = Vec::new();
        if let Some(record) = self.record.take() {
            after.push(record.end_early());
        }
        if !lost.is_empty() {
            after.push(format!("{} not written", lost.join(" and ")));
        }
        let (path, reason) = match error {
            RunError::Write { path, reason } => (path, reason),
            other => (std::path::PathBuf::from("run.mcap"), other.to_string()),
        };
        let reason = match after.is_empty() {
            true => format!("{reason} (at tick {k})"),
            false => format!(
                "{reason} (at tick {k}); the run's files stopped there ({}), the loop ran on to its end",
                after.join(", ")
            ),
        };
        self.failed = Some((RunError::Write { path, reason }, noticed));
    }

    /// A figure drawn to `path`, or not (its partial file removed): a figure that cannot be
    /// written is a failure of the files.
    fn figure_written(&mut self, k: u64, path: &Path, drawn: Result<(), String>) {
        if let Err(reason) = drawn {
            let _ = std::fs::remove_file(path);
            let path = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
            self.written(k, Err(RunError::Write { path, reason }));
        }
    }

    /// The hashers of [`Digests::elsewhere`], each fed the encodings end to end of its topic's
    /// blocks given to [`Recorder::record_encoded`].
    pub fn digested(&mut self, h: [Hasher; 4]) {
        self.digests.hashed(h);
    }

    /// Digests one block (encodes it, or counts it when the caller digests its encoding
    /// `encoded`), and records it if `recorded`.
    fn block<B: Block>(
        &mut self,
        topic: usize,
        b: &B,
        encoded: Option<&[u8]>,
        recorded: bool,
    ) -> Result<(), RunError> {
        let time = b.header().time;
        let bytes = match encoded {
            Some(e) => {
                self.digests.count(topic);
                e
            }
            None => self.digests.gather(topic, |out| b.encode(out)),
        };
        let written = match &mut self.record {
            Some(record) if recorded => record.write(topic, time, bytes),
            _ => Ok(()),
        };
        self.digests.hand_over(topic);
        written
    }

    /// Nothing half-written stays behind but the run record (what survives a failed run).
    pub fn discard(self) {
        if let Some(live) = self.live {
            live.stop();
        }
        for file in [self.tip, self.errors].into_iter().flatten() {
            file.discard();
        }
        if let Some(record) = self.record {
            let _ = record.end_early();
        }
    }

    /// Commits the files and writes the figures and `summary.json`, with a three-process run's
    /// keys `multi` (`None`: a one-process run). `ended`: `None` for a run that completed, else
    /// what stopped it (summary.json `ended` says either; the figures say when and why a run
    /// stopped).
    ///
    /// Long because the summary's every field is filled here, in one place, from what the
    /// recorder gathered: the errors, the digests, the energies and, for three processes, the watch.
    pub fn finish(
        mut self,
        out: &Path,
        wall: f64,
        multi: Option<MultiProcess>,
        ended: Option<&Failure>,
    ) -> Result<RunReport, RunError> {
        if let Some(live) = self.live.take() {
            live.stop();
        }
        // the last writes: a failure of these is a failure of the files as any other
        let k = self.ticks_seen;
        let committed = self.tip.take().map_or(Ok(()), Staged::commit);
        self.written(k, committed);
        let committed = self.errors.take().map_or(Ok(()), Staged::commit);
        self.written(k, committed);
        if let Some(mut record) = self.record.take() {
            let closed = record.close();
            if closed.is_err() {
                self.record = Some(record);
            }
            self.written(k, closed);
        }
        // what the disk held back is the figures' and the summary's now
        self.reserve = None;
        let (controller, estimator) = (self.config.control.enabled, self.config.estimator.enabled);
        let final_time = self.ticks_seen as f64 * self.config.sim.dt;
        if ended.is_some() && self.snapshots.last().is_none_or(|s| s.t < final_time) {
            // the arm when the run stopped
            self.snapshots.push(Snapshot::take(
                final_time,
                &self.truth,
                &self.tr,
                self.model.model(),
            ));
        }
        let stopped = ended.map(|e| format!("stopped at t = {final_time:.4} s: {}", e.reason));
        let figure = out.join("errors.svg");
        let drawn = figures::errors_svg(
            &figure,
            &self.series,
            controller,
            estimator && self.config.services.truth,
            stopped.as_deref(),
        );
        self.figure_written(k, &figure, drawn);
        let figure = out.join("tracking.svg");
        let drawn = figures::tracking_svg(&figure, &self.snapshots, stopped.as_deref());
        self.figure_written(k, &figure, drawn);
        self.model.load_state(&self.truth);
        let final_tip = self.model.tip();
        let (digest, digests) = self.digests.report();
        let energy0 = self.energy0.unwrap_or_else(|| self.model.energy());
        let summary = Summary {
            config: self.config.clone(),
            mode: match multi {
                Some(_) => Mode::Multi,
                None => Mode::Single,
            },
            ticks: self.ticks_seen,
            dt: self.config.sim.dt,
            final_time,
            wall_time_s: wall,
            realtime_factor: final_time / wall,
            final_tip_position: [final_tip.x, final_tip.y, final_tip.z],
            tip_csv: summary::TipCsv {
                every_ticks: self.config.output.tip_every,
            },
            measurement_noise: summary::MeasurementNoise {
                reading: "the paper's N(0, 0.02 I) read as a covariance: per-axis variance sensor.noise_cov".into(),
                variance_m2: self.config.sensor.noise_cov,
                std_m: self.config.sensor.noise_cov.sqrt(),
            },
            roles: summary::Roles {
                controller,
                estimator,
            },
            initial_tracking_error: sup_errors(&self.initial),
            final_tracking_error: sup_errors(&self.last),
            // none without Truth, and none for a run that ended before the filter's
            // transient did (SETTLED_AFTER_S)
            max_estimation_error: (self.config.services.truth && self.settled_seen)
                .then(|| sup_errors(&self.max_estimation)),
            reference: match self.config.services.truth {
                true => "truth",
                false => "estimate: the driver has no Truth (services.truth = false), so tracking, tip and energies are the estimate's",
            }
            .into(),
            max_estimation_error_after_s: SETTLED_AFTER_S,
            // the material of the filter's model at the end: what it learned with
            // estimator.material = "estimated", [1, 1] otherwise
            final_estimate_material: self.material.map(Material::new),
            integrator: self.model.bound().into(),
            energy_initial: (&energy0).into(),
            energy_final: (&self.model.energy()).into(),
            digest,
            digests,
            // a run whose files failed failed by the recorder, unless a role broke it first
            ended: match (ended, &self.failed) {
                (Some(failure), _) => Ended::Failed(Box::new(failure.clone())),
                (None, Some((error, noticed))) => Ended::Failed(Box::new(Failure {
                    role: "recorder".into(),
                    reason: error.to_string(),
                    last_complete_tick: Some(k),
                    noticed_monotonic_ns: *noticed,
                    safe_command: None,
                })),
                (None, None) => Ended::Completed,
            },
            multi,
        };
        let summarized = summary.write(out);
        if let Some((error, _)) = self.failed.take() {
            return Err(match summarized {
                Ok(()) => error,
                Err(e) => match error {
                    RunError::Write { path, reason } => RunError::Write {
                        path,
                        reason: format!("{reason}; no summary.json either: {e}"),
                    },
                    other => other,
                },
            });
        }
        summarized?;
        let mut files = vec![
            "summary.json",
            "tip.csv",
            "errors.csv",
            "errors.svg",
            "tracking.svg",
        ];
        if self.config.output.record {
            files.push("run.mcap");
        }
        Ok(RunReport {
            out_dir: out.to_path_buf(),
            files,
            ticks: self.ticks_seen,
            wall_time_s: wall,
            final_tip: [final_tip.x, final_tip.y, final_tip.z],
            tip_is_estimate: !self.config.services.truth,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rodloop_plant::driver::SimDriver;
    use rodloop_shared::blocks::boxed;
    use rodloop_shared::driver::Driver;

    /// The record reaches the disk at least every `output.flush_ms` of simulated time: at any
    /// tick, a reader of the file as it is (the run could be killed now) gets every tick up to
    /// the last flush, which is at most 100 ms (500 ticks) old.
    #[test]
    fn the_record_on_disk_is_never_more_than_a_flush_behind() {
        let mut config = Config::default();
        config.rod.nodes = 5;
        config.sim.duration = 0.3;
        config.control.enabled = false;
        config.estimator.enabled = false;
        let out = std::env::temp_dir().join(format!("rodloop-flush-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let mut rec = Recorder::create(&config, &out).expect("recorder");
        let mut sim = SimDriver::new(&config).expect("valid");
        let (mut m, mut t) = (boxed::<Measurement>(), boxed::<Truth>());
        let every = (config.output.flush_ms * 1e-3 / config.sim.dt) as u64;
        assert_eq!(every, 500);
        for k in 0..=config.ticks() {
            let framed = sim.measure(k, &mut m).expect("a frame");
            sim.truth(k, &mut t).expect("the truth");
            rec.record(k, framed.then_some(&*m), Some(&t), None, None)
                .expect("recorded");
            if k % 50 == 49 {
                let on_disk = rodloop_replay::Recording::open(&out.join("run.mcap"))
                    .map(|r| r.ticks() as u64)
                    .unwrap_or(0);
                assert!(on_disk + every > k + 1, "tick {k}: {on_disk} ticks on disk");
                assert!(on_disk <= k + 1);
            }
            sim.apply(None).expect("finite");
        }
        rec.discard();
        let _ = std::fs::remove_dir_all(&out);
    }
}
