//! The covariance off the critical path (docs/decisions/0002-covariance-off-the-critical-path.md):
//! a thread, pinned to its own core, runs the Riccati recursion — linearize at x̂_j,
//! P⁻_{j+1} = F_j P_j F_jᵀ + Q, factor the gain of P⁻_{j+1}, P_{j+1} = P⁻_{j+1} − K S Kᵀ — while
//! the state thread corrects x̂_k with a gain computed earlier and steps the rod. Which gain tick
//! k uses is fixed by the delay d: the one for tick k − d + 1 (the first gain for every tick
//! before d − 1). With d = 1 that is tick k's own gain, the sequential exact filter's arithmetic
//! to the bit; with d ≥ 2 the thread has d ticks to deliver, and the gain is d − 1 ticks stale.
//! The state thread blocks until its gain exists, so timing never changes a result. With a gain
//! every k ticks the thread works in refresh cycles, as the inline filter does: from the refresh
//! tick's x̂_r, P⁻_{r+k} over the k ticks (the dense form: P⁻_{t+1} = F_t P⁻_t F_tᵀ + Q dt, each
//! F_t at the mean predicted from x̂_r, [`crate::form::predict_dense_interval`]; the subspace:
//! one step over the k, linearized at x̂_r), its gain, P_{r+k}. The cycle for refresh r + k can
//! start as soon as x̂_r exists, k ticks before its gain is used (k + d − 1 with delay d).
//!
//! With each gain the thread hands over the posterior it had at the start of the cycle that
//! made it ([`crate::covariance::Posterior`]): the gain of refresh r carries P_{r−k}, the
//! first gain (r = 0) the prior P₀. So the covariance the state holds at tick t, with the gain
//! of refresh r = ⌊(t + 1 − d)/k⌋·k, is the posterior of tick r − k, d + k − 1 to d + 2k − 2
//! ticks behind t (1 with d = k = 1), and never timing-dependent (it moves with the gain).
//!
//! The downdate P_j = P⁻_j − K S Kᵀ of refresh j is made at the start of cycle j, when the point
//! x̂_j is handed over and with it whether tick j's frame was used: a frame that never came, or
//! was rejected, leaves P_j = P⁻_j, as the exact filter that skips the update (the gain of j
//! was made a cycle earlier, before that was known; the downdate keeps its own copy of the
//! factors, and nothing touches the covariance between, so a used frame gives the same bits as
//! downdating at once).

use crate::covariance::{CovarianceError, Gain};
use crate::ekf::FilterSettings;
use crate::form::{CovarianceForm, IntervalScratch};
use rodloop_shared::cosserat::{AppliedLoads, RodModel, RodState};
use rodloop_shared::dynamics::Simulator;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};

/// The slots both threads share (under one lock: the points are copied in and out, a few µs;
/// the gains are handed over by swapping their buffers).
struct Slots {
    /// (x̂_j, u_j) of the refresh ticks j among `handed` − points … `handed` − 1, at
    /// j % points, the material's scales the model had there (bending, density; 1, 1 when
    /// not estimated) and whether tick j's frame was used: the state thread runs up to
    /// d + k − 1 ticks ahead of the covariance (it waits only at refreshes).
    points: Vec<Point>,
    /// The gain factors of the refresh tick r (a multiple of `every`) at (r / every) % capacity,
    /// for the last `capacity` refreshes.
    gains: Vec<Gain>,
    /// The gains of the refresh ticks up to made − 1 exist.
    made: u64,
    /// The tick whose gain could not be made, and why.
    failed: Option<(u64, CovarianceError)>,
    stop: bool,
    /// Duration of each refresh cycle on the thread (downdate, linearize, propagate over the k
    /// ticks, factor), ns.
    steps: Option<hdrhistogram::Histogram<u64>>,
}

/// How long the covariance thread spins for the next point before it sleeps on the condition
/// variable, when its core is its own: a thread that sleeps between steps comes back slower,
/// and so does each refresh cycle (docs/decisions/0002-covariance-off-the-critical-path.md).
const SPIN_FOR_POINT: std::time::Duration = std::time::Duration::from_millis(2);
/// The same when another process works on its core ([`Riccati::share_core`]: the recorder of a
/// `--realtime` run). Spinning, the thread would hold most of that core while working a
/// fraction of it and leave the recorder only the rest; sleeping, it holds little more than its
/// work, and the loop's deadline misses are no worse
/// (docs/decisions/0002-covariance-off-the-critical-path.md).
const SPIN_FOR_POINT_SHARED: std::time::Duration = std::time::Duration::from_micros(20);

/// The covariance thread's scheduling. A real-time role's threads inherit its SCHED_FIFO, and
/// a FIFO thread that keeps its core busy — this one does whenever a refresh cycle takes as
/// long as its ticks — runs into the kernel's real-time throttle (95 % of each second), and
/// the whole loop then stands still for tens of milliseconds once a second
/// (docs/decisions/0010-realtime-clock.md). So it runs under the ordinary scheduler, at nice
/// −10: in a `--realtime` run the recorder shares its core, and a refresh held up behind the
/// recorder's work would make the loop wait for its gain (the gain a tick uses is fixed by
/// configuration); at −10 its CFS weight is ≈ 9.3× the recorder's at nice 0. Without the
/// privilege the nice value stays.
fn covariance_scheduling() {
    rodloop_telemetry::pinning::ordinary_scheduling();
    rodloop_telemetry::pinning::nice(-10);
}

/// A refresh tick's estimate, command, material scales, and whether its frame was used.
type Point = (RodState, AppliedLoads, [f64; 2], bool);

pub struct Riccati {
    shared: Arc<(Mutex<Slots>, Condvar)>,
    /// The points handed over reach tick handed − 1 (refresh ticks only are handed over).
    /// Stored under the lock, so a waiter on the condition variable cannot miss it; read
    /// without it while spinning.
    handed: Arc<AtomicU64>,
    /// How long the thread spins for a point, ns (see [`Riccati::share_core`]).
    spin_ns: Arc<AtomicU64>,
    delay: u64,
    every: u64,
    capacity: usize,
    points: usize,
    worker: Option<std::thread::JoinHandle<()>>,
}

impl Riccati {
    /// Starts the covariance thread from P⁻_0 of `cov`; the gain of tick 0 is made first (its
    /// downdate waits for x̂_0: whether frame 0 was used).
    /// `delay`: the gain delay d; `measured`: the frames each refresh's gain is applied to (k
    /// with a frame every tick, 1 with a frame per refresh interval); `rod`: a stepper of the
    /// model, which carries the predicted mean across each refresh interval (the thread's own).
    ///
    /// Long because the thread's whole cycle — wait for the point, propagate, refresh the gain,
    /// downdate, hand the gain over — is the closure it runs; its state lives on its own stack.
    pub fn start(
        mut cov: CovarianceForm,
        (model, rod): (RodModel, Simulator),
        settings: FilterSettings,
        (h, substeps): (f64, u32),
        (delay, measured): (usize, usize),
    ) -> Riccati {
        let every = settings.gain_every.max(1) as u64;
        let n = model.grid.nodes;
        let capacity = delay + 1;
        let points = delay + every as usize;
        let straight = RodState::straight(
            &model.grid,
            &rodloop_shared::cosserat::V3::zeros(),
            &nalgebra::Matrix3::identity(),
        );
        let mut slots = Slots {
            points: (0..points)
                .map(|_| (straight.clone(), AppliedLoads::zeros(n), [1.0, 1.0], false))
                .collect(),
            gains: (0..capacity).map(|_| cov.new_gain()).collect(),
            made: 0,
            failed: None,
            stop: false,
            steps: rodloop_telemetry::hgrm::latency_histogram().ok(),
        };
        let r = settings.measurement_variance;
        let first = measured;
        // the first gain carries the prior P₀ (no frame's posterior exists yet)
        cov.keep_posterior(None);
        match cov.factor_interval(r, first) {
            Ok(()) => {
                cov.swap_gain(&mut slots.gains[0]);
                slots.made = 1;
            }
            Err(e) => slots.failed = Some((0, e)),
        }
        let shared = Arc::new((Mutex::new(slots), Condvar::new()));
        let theirs = Arc::clone(&shared);
        let handed = Arc::new(AtomicU64::new(0));
        let handed_theirs = Arc::clone(&handed);
        let spin_ns = Arc::new(AtomicU64::new(SPIN_FOR_POINT.as_nanos() as u64));
        let spin_theirs = Arc::clone(&spin_ns);
        let model_nominal = model.section.clone();
        let core = settings.covariance_core;
        let worker = std::thread::Builder::new()
            .name("riccati".into())
            .spawn(move || {
                if let Some(id) = core {
                    let _ = rodloop_telemetry::pinning::pin_to(id);
                }
                covariance_scheduling();
                let mut scratch = IntervalScratch::new(rod);
                let mut point: Point = (straight, AppliedLoads::zeros(n), [1.0, 1.0], false);
                // the model the thread linearizes: the configured one at the point's material
                let (mut model, mut scales) = (model, [1.0, 1.0]);
                let (lock, ready) = &*theirs;
                let lock_slots = || lock.lock().unwrap_or_else(|e| e.into_inner());
                // refresh cycles: P_j from P⁻_j (downdated if frame j was used), to P⁻_{j+k}
                // over k ticks from (x̂_j, u_j) (`CovarianceForm::predict_interval`), its gain
                for j in (0u64..).step_by(every as usize) {
                    // wait for (x̂_j, u_j): spin a while, then sleep
                    let spin_from = std::time::Instant::now();
                    let spin = std::time::Duration::from_nanos(spin_theirs.load(Ordering::Relaxed));
                    while handed_theirs.load(Ordering::Acquire) <= j && spin_from.elapsed() < spin {
                        std::hint::spin_loop();
                    }
                    {
                        let mut s = lock_slots();
                        while handed_theirs.load(Ordering::Acquire) <= j
                            && !s.stop
                            && s.failed.is_none()
                        {
                            s = ready.wait(s).unwrap_or_else(|e| e.into_inner());
                        }
                        if s.stop || s.failed.is_some() {
                            return;
                        }
                        let at = (j % points as u64) as usize;
                        point.0.load_from(&s.points[at].0);
                        point.1.copy_from(&s.points[at].1);
                        point.2 = s.points[at].2;
                        point.3 = s.points[at].3;
                    }
                    if point.2 != scales {
                        // as the state thread's model takes it (`Simulator::scale_material`)
                        scales = point.2;
                        model.section = model_nominal.scaled(scales[0], scales[1]);
                    }
                    let began = std::time::Instant::now();
                    let refresh = j + every;
                    if point.3 {
                        if let Err(e) = cov.downdate_interval(r, measured) {
                            let mut s = lock_slots();
                            s.failed = Some((refresh, e));
                            ready.notify_all();
                            return;
                        }
                    }
                    // P_j travels with the gain of refresh j + k (`Gain::posterior`)
                    cov.keep_posterior(Some(j));
                    cov.predict_interval(
                        (&model, &point.0, &point.1, scales),
                        &mut scratch,
                        (h, substeps),
                        every as u32,
                        settings.process_noise,
                    );
                    let made = cov.factor_interval(r, measured);
                    if made.is_ok() {
                        let mut s = lock_slots();
                        let at = ((refresh / every) % capacity as u64) as usize;
                        // hand the gain over without copying it (see Covariance::swap_gain)
                        cov.swap_gain(&mut s.gains[at]);
                        s.made = refresh + 1;
                    }
                    if let Err(e) = made {
                        let mut s = lock_slots();
                        s.failed = Some((refresh, e));
                        ready.notify_all();
                        return;
                    }
                    ready.notify_all();
                    let took = u64::try_from(began.elapsed().as_nanos()).unwrap_or(u64::MAX);
                    if let Some(h) = lock_slots().steps.as_mut() {
                        h.saturating_record(took);
                    }
                }
            })
            .ok();
        Riccati {
            shared,
            handed,
            spin_ns,
            delay: delay as u64,
            every,
            capacity,
            points,
            worker,
        }
    }

    /// Another process works on the covariance thread's core: the thread sleeps for its next
    /// point instead of spinning for it ([`SPIN_FOR_POINT_SHARED`]).
    pub fn share_core(&self) {
        self.spin_ns
            .store(SPIN_FOR_POINT_SHARED.as_nanos() as u64, Ordering::Relaxed);
    }

    /// The gain tick `k` uses — that of the last refresh at or before tick max(0, k − d + 1) —
    /// moved into `out` unless `out` already holds it (`has`: its refresh tick); blocks until
    /// the covariance thread has made it. Returns the refresh tick `out` now holds.
    pub fn wait_for_gain(
        &self,
        k: u64,
        has: Option<u64>,
        out: &mut Gain,
    ) -> Result<u64, CovarianceError> {
        let want = (k + 1).saturating_sub(self.delay);
        let refresh = want - want % self.every;
        if has == Some(refresh) {
            return Ok(refresh);
        }
        let (lock, ready) = &*self.shared;
        let mut s = lock.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if s.made > refresh {
                let at = ((refresh / self.every) % self.capacity as u64) as usize;
                // the slot's gain is this tick's to keep (each refresh's gain is taken once:
                // `has`); the slot gets `out`'s old buffers, which the covariance thread
                // overwrites with a later refresh's
                std::mem::swap(out, &mut s.gains[at]);
                return Ok(refresh);
            }
            if let Some((tick, e)) = &s.failed {
                if *tick <= refresh {
                    return Err(e.clone());
                }
            }
            if self.worker.is_none() {
                return Err(CovarianceError::Stopped);
            }
            s = ready.wait(s).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// The durations of the thread's Riccati steps so far (ns).
    pub fn steps(&self) -> Option<hdrhistogram::Histogram<u64>> {
        let (lock, _) = &*self.shared;
        lock.lock().unwrap_or_else(|e| e.into_inner()).steps.clone()
    }

    /// Hands (x̂_k, u_k) to the covariance thread — at refresh ticks only: the thread reads no
    /// other tick's point and waits on nothing else, so the ticks between take neither the lock
    /// nor a wake-up (on the roles' core, each is a futex call inside a 200 µs tick). `framed`:
    /// whether tick k's frame was used (its covariance is downdated only then).
    pub fn hand_over(
        &self,
        k: u64,
        (x, u): (&RodState, &AppliedLoads),
        material: [f64; 2],
        framed: bool,
    ) {
        if !k.is_multiple_of(self.every) {
            return;
        }
        let (lock, ready) = &*self.shared;
        let mut s = lock.lock().unwrap_or_else(|e| e.into_inner());
        let at = (k % self.points as u64) as usize;
        s.points[at].0.load_from(x);
        s.points[at].1.copy_from(u);
        s.points[at].2 = material;
        s.points[at].3 = framed;
        self.handed.store(k + 1, Ordering::Release);
        ready.notify_all();
    }
}

impl Drop for Riccati {
    fn drop(&mut self) {
        let (lock, ready) = &*self.shared;
        lock.lock().unwrap_or_else(|e| e.into_inner()).stop = true;
        ready.notify_all();
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}
