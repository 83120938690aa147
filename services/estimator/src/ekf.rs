//! The extended Kalman filter on SO(3) of paper section IV: the state estimate is propagated by
//! the plant's own discrete dynamics, the error state ξ = (δp, δη, δv, δω) by the linearization
//! 𝒜_ξ, and a measurement of every free node's position corrects it multiplicatively,
//! R̂ ← R̂ exp(δη^). Pure library: `update` and `predict`, no I/O, no allocation per tick.

use crate::covariance::{Covariance, CovarianceError, Gain, Posterior, Walk};
use crate::form::{predict_dense_interval, CovarianceForm, CovarianceKind, IntervalScratch};
use crate::linearization::{linearize, Linearization};
use crate::material::{Material, Tuning, PARAMETERS};
use crate::observation::Observation;
use crate::riccati::Riccati;
use crate::subspace::Weights;
use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{AppliedLoads, RodModel, RodState, V3};
use rodloop_shared::dynamics::{Simulator, StepBound};
use rodloop_shared::so3;

/// x̂ ⊕ δx: positions and velocities add, rotations multiply, R̂ ← R̂ exp(δη^) (paper, appendix).
pub fn apply_correction(x: &mut RodState, dx: &[f64]) {
    let m = x.nodes() - 1;
    for a in 0..m {
        let i = a + 1;
        let part = |o: usize| V3::new(dx[o], dx[o + 1], dx[o + 2]);
        let (dp, deta) = (part(6 * a), part(6 * a + 3));
        let (dv, dw) = (part(6 * m + 6 * a), part(6 * m + 6 * a + 3));
        x.set_position(i, &(x.position(i) + dp));
        x.set_rotation(i, &(x.rotation(i) * so3::exp(&deta)));
        x.set_velocity(i, &(x.velocity(i) + dv));
        x.set_angular_velocity(i, &(x.angular_velocity(i) + dw));
    }
}

/// The tick map of `step` at `x` in the error-state coordinates, by central differences:
/// column c is (step(x ⊕ ε e_c) ⊖ step(x ⊕ −ε e_c)) / 2ε with ⊕ [`apply_correction`] and ⊖
/// [`difference`] (the differences of step(x ⊕ ±ε e_c) ⊖ step(x) give the same to O(ε²)).
/// What a linearization's F must match; for tests and diagnostics (it allocates).
pub fn jacobian_by_differences(
    x: &RodState,
    eps: f64,
    mut step: impl FnMut(&RodState) -> RodState,
) -> nalgebra::DMatrix<f64> {
    let dim = 12 * (x.nodes() - 1);
    let base = step(x);
    let mut out = nalgebra::DMatrix::zeros(dim, dim);
    let (mut dx, mut plus, mut minus) = (vec![0.0; dim], vec![0.0; dim], vec![0.0; dim]);
    for col in 0..dim {
        for (sign, d) in [(1.0, &mut plus), (-1.0, &mut minus)] {
            dx.fill(0.0);
            dx[col] = sign * eps;
            let mut y = x.clone();
            apply_correction(&mut y, &dx);
            difference(&step(&y), &base, d);
        }
        for row in 0..dim {
            out[(row, col)] = (plus[row] - minus[row]) / (2.0 * eps);
        }
    }
    out
}

/// a ⊖ b in the error-state coordinates of [`apply_correction`]: δp = p_a − p_b,
/// δη = log(R_bᵀR_a), δv, δω differences, per free node.
pub fn difference(a: &RodState, b: &RodState, out: &mut [f64]) {
    let m = a.nodes() - 1;
    for k in 0..m {
        let i = k + 1;
        let put = |out: &mut [f64], o: usize, v: V3| {
            out[o..o + 3].copy_from_slice(v.as_slice());
        };
        put(out, 6 * k, a.position(i) - b.position(i));
        put(
            out,
            6 * k + 3,
            so3::log(&b.rotation(i).tr_mul(&a.rotation(i))),
        );
        put(out, 6 * m + 6 * k, a.velocity(i) - b.velocity(i));
        put(
            out,
            6 * m + 6 * k + 3,
            a.angular_velocity(i) - b.angular_velocity(i),
        );
    }
}

/// Entry (k, l) of the prolongation (φ_a ⊗ I₃) B (φ_a' ⊗ I₃)ᵀ of a control nodes' 3M_c × 3M_c
/// block B between fine free nodes a, a' with hat weights φ_a, φ_a' (δx ≈ Φ δz,
/// [`crate::subspace`]): Σ_{b,c} φ_ab φ_a'c B[(3b + k, 3c + l)].
fn prolonged(block: &faer::Mat<f64>, wa: &Weights, wb: &Weights, k: usize, l: usize) -> f64 {
    let mut s = 0.0;
    for &(b, f) in wa {
        for &(c, g) in wb {
            if f != 0.0 && g != 0.0 {
                s += f * g * block[(3 * b + k, 3 * c + l)];
            }
        }
    }
    s
}

/// How many kick–drift–kick sub-steps the covariance's transition takes per tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CovarianceSteps {
    /// The plant's: the exact Jacobian of its tick.
    Plant,
    /// The fewest whose linearized step is stable, h < 2/ω_max (the plant keeps a safety
    /// factor below that): 1 at 21 nodes, where the plant takes 2.
    FewestStable,
    /// Exactly this many; refused if dt/N is at or above the stability limit.
    Exactly(u32),
}

/// The covariance's sub-steps per tick for the control tick `dt` and the plant's step bound,
/// or the error that names the stability limit (a linearized kick–drift–kick step is stable
/// for h < 2/ω_max: the same bound the plant integrates under).
pub fn covariance_substeps(
    dt: f64,
    bound: &StepBound,
    steps: CovarianceSteps,
) -> Result<u32, ConfigError> {
    // the smallest N with dt/N < h_limit
    let fewest = (dt / bound.h_limit).floor() as u32 + 1;
    let substeps = match steps {
        CovarianceSteps::Plant => bound.substeps,
        CovarianceSteps::FewestStable => fewest,
        CovarianceSteps::Exactly(s) => s,
    };
    if substeps < fewest {
        return Err(ConfigError::new(
            "estimator.covariance_substeps",
            format!(
                "= {substeps} is too few: a sub-step of dt/{substeps} = {:.4e} s is not below the \
                 stability limit 2/ω_max = {:.4e} s; accepted: 0 (the fewest stable, {fewest}) \
                 or at least {fewest}",
                dt / substeps.max(1) as f64,
                bound.h_limit
            ),
        ));
    }
    Ok(substeps)
}

/// Noise and initial-uncertainty settings of the filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FilterSettings {
    /// Measurement noise variance per axis, m² (R = σ²I).
    pub measurement_variance: f64,
    /// White acceleration noise densities on v (m²/s³) and ω (rad²/s³); the paper uses 0.
    pub process_noise: (f64, f64),
    /// Initial standard deviations of (p, η, v, ω).
    pub initial_std: [f64; 4],
    /// P₀ of an uncertain shape ([`Covariance::shape_prior`], its random walk in this), or
    /// `None`: independent nodes.
    pub shape_prior: Option<Walk>,
    /// 0: the covariance is updated on the calling thread, every tick, before the gain is used
    /// (the sequential exact filter). d ≥ 1: on a covariance thread; tick k's correction uses
    /// the gain that thread computed for tick k − d + 1 (d = 1: the same filter, off the
    /// critical path), fixed by configuration, never by timing.
    pub gain_delay: usize,
    /// k ≥ 1: the covariance takes the measurement update (and makes a gain) at ticks that are
    /// multiples of k only, and is propagated from one refresh to the next over the k ticks,
    /// the dense form linearizing each at the mean predicted from the refresh tick's estimate
    /// ([`predict_dense_interval`]), the sparse one at that estimate; the ticks between are
    /// corrected with that gain (1: the exact filter). Fixed by configuration, so a run stays
    /// deterministic.
    pub gain_every: usize,
    /// Sub-steps per tick of the covariance's transition.
    pub covariance_steps: CovarianceSteps,
    /// The core the covariance thread is pinned to (d ≥ 1).
    pub covariance_core: Option<usize>,
    /// The covariance's form: dense, or the reduced subspace (on the covariance thread only).
    pub covariance: CovarianceKind,
    /// Estimate the bending stiffness and the density ([`Material`]).
    pub estimate_material: bool,
    /// Late frames: the ticks over which a frame's re-propagation (capture → now) is spread
    /// ([`Ekf::update_late`]); 0: all of it at the frame's arrival.
    pub catch_up_ticks: usize,
}

impl FilterSettings {
    /// The exact filter: a dense covariance updated every tick on the calling thread, with
    /// the plant's own sub-steps, independent nodes at the start, the material fixed.
    pub fn exact(
        measurement_variance: f64,
        process_noise: (f64, f64),
        initial_std: [f64; 4],
    ) -> Self {
        FilterSettings {
            measurement_variance,
            process_noise,
            initial_std,
            shape_prior: None,
            gain_delay: 0,
            gain_every: 1,
            covariance_steps: CovarianceSteps::Plant,
            covariance_core: None,
            covariance: CovarianceKind::Dense,
            estimate_material: false,
            catch_up_ticks: 0,
        }
    }
}

/// The sensor the filter reads: its markers and its frames' period and latency.
#[derive(Clone, Debug, PartialEq)]
pub struct Sensor {
    /// The markers' arclengths; `None`: one at every free node of the filter's grid.
    pub markers: Option<Vec<f64>>,
    /// Ticks from one frame to the next (the capture ticks are its multiples).
    pub frame_every: u64,
    /// Ticks from a frame's capture to its arrival.
    pub latency: u64,
    /// Gyros (IMUs) read with each frame: their arclengths, and their noise variance over the
    /// markers' ([`Observation::with_gyros`]); `None`: none.
    pub gyros: Option<(Vec<f64>, f64)>,
}

impl Sensor {
    /// The paper's: every free node, every tick, at once.
    pub fn every_node() -> Sensor {
        Sensor {
            markers: None,
            frame_every: 1,
            latency: 0,
            gyros: None,
        }
    }
}

/// The last `latency` + 1 ticks of a filter whose frames arrive late: the prior x̂⁻_j and the
/// command u_j of each, so that a frame captured at c is applied at c and the mean propagated
/// again from there ("re-propagation"; Bar-Shalom et al., *Estimation with Applications to
/// Tracking and Navigation*, §8.8 on out-of-sequence measurements, the exact form).
struct History {
    priors: Vec<RodState>,
    commands: Vec<AppliedLoads>,
    /// With the material estimated: each prior's sensitivities.
    sensitivities: Vec<[Vec<f64>; PARAMETERS]>,
}

impl History {
    fn slot(&self, k: u64) -> usize {
        (k % self.priors.len() as u64) as usize
    }

    /// Keeps `x` (and the material's sensitivities) as tick k's.
    fn keep(&mut self, k: u64, x: &RodState, material: Option<&Material>) {
        let at = self.slot(k);
        self.priors[at].load_from(x);
        if let Some(m) = material {
            m.save(&mut self.sensitivities[at]);
        }
    }
}

/// A late frame's corrected estimate on its way from the capture to the current tick
/// ([`Ekf::update_late`] with `catch_up_ticks` D ≥ 1): `per_tick` steps at each prediction,
/// beside the live estimate, which it replaces once it has reached it — D ticks after the
/// frame's arrival — with the estimate the same frame gives undelayed.
struct CatchUp {
    active: bool,
    /// The tick `x` is at.
    at: u64,
    x: RodState,
    /// With the material estimated: the branch's sensitivities, and the live ones' while the
    /// branch steps.
    sensitivities: [Vec<f64>; PARAMETERS],
    live: [Vec<f64>; PARAMETERS],
    /// The steps each prediction takes, ⌈(L + D)/D⌉ for a frame L ticks late.
    per_tick: u64,
}

pub struct Ekf {
    model: RodModel,
    /// The plant's discrete dynamics, run on the estimate.
    rod: Simulator,
    x: RodState,
    lin: Linearization,
    /// The scratch of the inline refresh's prediction along the predicted mean.
    chain: IntervalScratch,
    cov: Covariance,
    settings: FilterSettings,
    innovation: Vec<f64>,
    /// The covariance's sub-step and sub-steps per tick.
    h: f64,
    substeps: u32,
    /// The tick the estimate is at.
    tick: u64,
    /// The covariance thread (gain_delay ≥ 1) and the gain in use.
    riccati: Option<Riccati>,
    gain: Gain,
    /// The refresh tick whose gain `gain` holds (covariance thread).
    gain_of: Option<u64>,
    /// The markers (`None`: every free node) and their predicted positions.
    obs: Option<Observation>,
    predicted: Vec<V3>,
    /// [`Ekf::update`]'s frame: the free nodes' positions.
    frame: Vec<V3>,
    /// The gyros' readings for the next frame ([`Ekf::set_gyros`]), whether there are any,
    /// and their predicted values.
    gyro_y: Vec<V3>,
    gyro_in: bool,
    gyro_predicted: Vec<V3>,
    /// Ticks between frames: the covariance's refresh ticks are the capture ticks.
    every: u64,
    /// With late frames: the ticks since the oldest frame in flight.
    history: Option<History>,
    /// With late frames: the last capture tick whose covariance cycle is made or handed to the
    /// covariance thread (its frame applied, or known never to come).
    handed: Option<u64>,
    /// The tick of the last frame applied (not a rejected one's zero innovation).
    used: Option<u64>,
    /// With late frames and `catch_up_ticks` ≥ 1: the corrected estimate catching up.
    catch_up: Option<CatchUp>,
    /// The material estimated ([`Material`]), or `None`: `estimator.rod`'s.
    material: Option<Material>,
    /// Whether the innovation in hand is a frame's (not a rejected one's zero).
    framed: bool,
    /// The reduced subspace's hat weights φ (`gain.posterior` is P_z's, prolonged on demand:
    /// [`Ekf::position_covariance`]); `None`: the dense form (`gain.posterior` is P's).
    phi: Option<Vec<Weights>>,
    /// The last late frame's capture tick and the node positions of the estimate it corrected
    /// there, x̂_c (the one the posterior of tick c describes: [`Ekf::captured_estimate`]).
    captured: (Option<u64>, Vec<V3>),
}

impl Ekf {
    /// A filter for the configured rod starting from the estimate `initial`.
    pub fn new(
        config: &Config,
        initial: RodState,
        settings: FilterSettings,
    ) -> Result<Ekf, ConfigError> {
        Ekf::with_sensor(config, initial, settings, Sensor::every_node())
    }

    /// A filter of `config.rod` (its model of the arm) reading `sensor`. Frames less often than
    /// every tick set the covariance's refresh ticks to their capture ticks (`gain_every` is
    /// for a sensor of every tick). Late frames use the capture's covariance
    /// ([`Ekf::update_late`]): on the covariance thread, in the configured form, with
    /// `gain_delay` ≥ 1 (d = 1: the capture's own gain; the thread is handed the corrected
    /// capture when its frame arrives), else the dense one on the calling thread.
    ///
    /// Long because every form (inline or threaded, dense or sparse, late frames, material) is
    /// decided here once, from the configuration, so that the per-tick paths branch on nothing.
    pub fn with_sensor(
        config: &Config,
        initial: RodState,
        mut settings: FilterSettings,
        sensor: Sensor,
    ) -> Result<Ekf, ConfigError> {
        if sensor.frame_every > 1 {
            settings.gain_every = sensor.frame_every as usize;
        }
        if sensor.latency > 0 {
            // late frames are applied at capture time (`update_late`) from the covariance of
            // the capture: on the covariance thread (d = 1), in either form, or inline (d = 0)
            // from the dense one
            settings.gain_delay = settings.gain_delay.min(1);
            if settings.gain_delay == 0 {
                settings.covariance = CovarianceKind::Dense;
            }
        }
        let rod = Simulator::with_state(config, initial.clone())?;
        let model = rod.model().clone();
        let n = model.grid.nodes;
        let substeps = covariance_substeps(config.sim.dt, rod.bound(), settings.covariance_steps)?;
        let h = config.sim.dt / substeps as f64;
        let prior = || match settings.shape_prior {
            Some(walk) => Covariance::shape_prior(n - 1, model.grid.ds, settings.initial_std, walk),
            None => Covariance::new(n - 1, settings.initial_std),
        };
        let obs = match (&sensor.markers, &sensor.gyros) {
            (None, None) => None,
            (Some(s), None) => Some(Observation::markers(&model.grid, s)),
            // gyros beside the markers (every free node's, or the given ones)
            (markers, Some((at, ratio))) => Some(
                match markers {
                    Some(s) => Observation::markers(&model.grid, s),
                    None => Observation::every_free_node(&model.grid),
                }
                .with_gyros(&model.grid, at, *ratio),
            ),
        };
        let gyros = obs.as_ref().map_or(0, |o| o.gyros_count());
        let rows = obs.as_ref().map_or(3 * (n - 1), |o| o.rows());
        let markers = rows / 3 - gyros;
        let prior = || {
            let mut cov = prior();
            if let Some(o) = &obs {
                cov.observe(o.clone());
            }
            cov
        };
        let cov = prior();
        let mut gain = Gain::with_rows(n - 1, rows);
        cov.posterior_into(&mut gain.posterior, None);
        let mut phi = None;
        let material = match settings.estimate_material {
            false => None,
            true if settings.gain_delay == 0 && settings.gain_every <= 1 => {
                return Err(ConfigError::new(
                    "estimator.material",
                    "= \"estimated\" needs the filter's gain (the sequential exact filter never \
                     forms it); accepted: \"estimated\" with estimator.gain_delay >= 1 or \
                     estimator.gain_every >= 2, or \"fixed\"",
                ))
            }
            true => Some(Material::new(
                config,
                &initial,
                rows,
                settings.measurement_variance,
                sensor.frame_every.max(1) as f64 * config.sim.dt,
            )?),
        };
        // the frames each refresh's gain is applied to: every tick's, or the one capture's
        let measured = (settings.gain_every.max(1) as u64 / sensor.frame_every.max(1)).max(1);
        let riccati = match (settings.gain_delay, settings.covariance) {
            // inline, the dense covariance: the sparse one is the covariance thread's
            // (`Config::validate` refuses "sparse" with gain_delay 0)
            (0, _) => None,
            (d, kind) => {
                let mut form = CovarianceForm::new(kind, prior());
                form.keep_posterior(None);
                gain = form.new_gain();
                phi = form.hat_weights();
                Some(Riccati::start(
                    form,
                    (
                        model.clone(),
                        Simulator::with_state(config, initial.clone())?,
                    ),
                    settings,
                    (h, substeps),
                    (d, measured as usize),
                ))
            }
        };
        Ok(Ekf {
            lin: Linearization::new(n),
            chain: IntervalScratch::new(Simulator::with_state(config, initial.clone())?),
            cov,
            tick: 0,
            riccati,
            gain,
            gain_of: None,
            innovation: vec![0.0; rows],
            predicted: vec![V3::zeros(); markers],
            frame: vec![V3::zeros(); markers],
            gyro_y: vec![V3::zeros(); gyros],
            gyro_in: false,
            gyro_predicted: vec![V3::zeros(); gyros],
            every: settings.gain_every.max(1) as u64,
            history: (sensor.latency > 0).then(|| {
                let len = sensor.latency as usize + 1;
                History {
                    priors: vec![initial.clone(); len],
                    commands: vec![AppliedLoads::zeros(n); len],
                    sensitivities: match &material {
                        Some(m) => vec![m.blank(); len],
                        None => Vec::new(),
                    },
                }
            }),
            handed: None,
            used: None,
            catch_up: (sensor.latency > 0 && settings.catch_up_ticks > 0).then(|| {
                // done before the next frame arrives: within the frames' interval
                let ticks = (settings.catch_up_ticks as u64).min(sensor.frame_every.max(1));
                let blank = || match &material {
                    Some(m) => m.blank(),
                    None => [Vec::new(), Vec::new()],
                };
                CatchUp {
                    active: false,
                    at: 0,
                    x: initial.clone(),
                    sensitivities: blank(),
                    live: blank(),
                    per_tick: (sensor.latency + ticks).div_ceil(ticks),
                }
            }),
            material,
            framed: false,
            phi,
            captured: (None, vec![V3::zeros(); initial.nodes()]),
            obs,
            x: initial,
            model,
            rod,
            settings,
            h,
            substeps,
        })
    }

    /// Another process works on the covariance thread's core ([`Riccati::share_core`]).
    pub fn share_covariance_core(&self) {
        if let Some(r) = &self.riccati {
            r.share_core();
        }
    }

    /// With a covariance thread: the durations of its Riccati steps so far (ns).
    pub fn riccati_steps(&self) -> Option<hdrhistogram::Histogram<u64>> {
        self.riccati.as_ref().and_then(|r| r.steps())
    }

    pub fn estimate(&self) -> &RodState {
        &self.x
    }

    /// The inline filter's dense covariance (with a covariance thread, only its start: the
    /// thread's runs there; the posterior the estimate has is [`Ekf::position_covariance`]).
    pub fn covariance(&self) -> &Covariance {
        &self.cov
    }

    /// The tick j whose posterior P_j [`Ekf::position_covariance`] and [`Ekf::node_covariance`]
    /// give; `None`: the prior P₀, before any frame's. Inline, every tick, it is the current
    /// tick's (after its update); inline with a gain every k, the last refresh's; with a
    /// covariance thread (gain delay d, gain every k), the posterior travels with the gain, and
    /// at tick t it is that of refresh ⌊(t + 1 − d)/k⌋·k − k (t − 1 with d = k = 1; see
    /// [`crate::riccati`]).
    pub fn covariance_tick(&self) -> Option<u64> {
        self.gain.posterior.tick
    }

    /// A late frame's corrected estimate at its capture tick c — x̂_c after the frame's update,
    /// before it is stepped forward to the current tick ([`Ekf::update_late`]) — as c and the
    /// node positions (the base's included); `None` before any late frame. With late frames it
    /// is the estimate the posterior of tick c ([`Ekf::covariance_tick`]) is the covariance of.
    pub fn captured_estimate(&self) -> Option<(u64, &[V3])> {
        self.captured.0.map(|c| (c, self.captured.1.as_slice()))
    }

    /// The blocks the posterior is kept in ([`Posterior`]: P's, or the reduced subspace's P_z's
    /// before the prolongation), as the covariance handed them over.
    pub fn posterior(&self) -> &Posterior {
        &self.gain.posterior
    }

    /// The free nodes' positions' posterior covariance of tick [`Ekf::covariance_tick`], d × d
    /// with d = 3(n − 1), column-major: `out[i + d·j]` = cov(δp_a,k, δp_b,l) with i = 3a + k,
    /// j = 3b + l over the free nodes a, b (node a + 1), in m² (the layout of
    /// [`Covariance::position_block`]). Dense: P's block as it is; the reduced subspace: the
    /// prolongation Σ_p = Φ_p P_z[p, p] Φ_pᵀ of its control nodes' block (δp ≈ Φ_p δp_z,
    /// [`crate::subspace`]), entry by entry Σ_{b,c} φ_ab φ_a'c P_z[(b, k), (c, l)].
    pub fn position_covariance(&self, out: &mut [f64]) {
        let d = 3 * (self.model.grid.nodes - 1);
        let pz = &self.gain.posterior.position;
        match &self.phi {
            None => {
                for j in 0..d {
                    for i in 0..d {
                        out[i + d * j] = pz[(i, j)];
                    }
                }
            }
            Some(phi) => {
                for j in 0..d {
                    let (a2, l) = (j / 3, j % 3);
                    for i in 0..d {
                        let (a1, k) = (i / 3, i % 3);
                        out[i + d * j] = prolonged(pz, &phi[a1], &phi[a2], k, l);
                    }
                }
            }
        }
    }

    /// Node i's (0 the clamped base, whose error is zero) position and rotation-error
    /// covariance of tick [`Ekf::covariance_tick`], 3 × 3 each (m², rad²: δη the body-frame
    /// error of R̂ ← R̂ exp(δη^), [`apply_correction`]): the diagonal blocks of
    /// [`Ekf::position_covariance`] and of its rotations' counterpart.
    pub fn node_covariance(&self, node: usize) -> (nalgebra::Matrix3<f64>, nalgebra::Matrix3<f64>) {
        let zero = nalgebra::Matrix3::zeros();
        if node == 0 || node >= self.model.grid.nodes {
            return (zero, zero);
        }
        let a = node - 1;
        let post = &self.gain.posterior;
        match &self.phi {
            None => (
                nalgebra::Matrix3::from_fn(|k, l| post.position[(3 * a + k, 3 * a + l)]),
                nalgebra::Matrix3::from_fn(|k, l| post.rotation[(k, 3 * a + l)]),
            ),
            Some(phi) => (
                nalgebra::Matrix3::from_fn(|k, l| {
                    prolonged(&post.position, &phi[a], &phi[a], k, l)
                }),
                nalgebra::Matrix3::from_fn(|k, l| {
                    prolonged(&post.rotation, &phi[a], &phi[a], k, l)
                }),
            ),
        }
    }

    pub fn model(&self) -> &RodModel {
        &self.model
    }

    /// The sensor's markers: `Some` unless it sees every free node.
    pub fn observation(&self) -> Option<&Observation> {
        self.obs.as_ref()
    }

    /// Entries of a frame: the markers, or the free nodes.
    pub fn markers(&self) -> usize {
        self.predicted.len()
    }

    /// The every-node sensor's update: x̂_k = x̂⁻_k ⊕ K_k (y_k − p̂⁻_k) with `y[i]` the
    /// measured position of node i (node 0, the clamped base, is not used).
    pub fn update(&mut self, y: &[V3]) -> Result<(), CovarianceError> {
        let r = (0..self.predicted.len()).try_for_each(|m| {
            let p = y.get(m + 1).ok_or(())?;
            self.frame[m] = *p;
            Ok::<(), ()>(())
        });
        if r.is_err() {
            return self.update_frame(None);
        }
        let frame = std::mem::take(&mut self.frame);
        let done = self.update_frame(Some(&frame));
        self.frame = frame;
        done
    }

    /// x̂_k = x̂⁻_k ⊕ K_k (y_k − h(x̂⁻_k)) with `y[m]` the measured position of marker m (of
    /// free node m + 1 for the every-node sensor); `None`: a frame not to be used, whose
    /// innovation is 0: the gain sequence keeps its pace, and the covariance is not downdated
    /// (P_k = P⁻_k, the exact filter without that measurement).
    pub fn update_frame(&mut self, y: Option<&[V3]>) -> Result<(), CovarianceError> {
        self.set_innovation(y);
        self.correct_with_innovation()
    }

    fn correct_with_innovation(&mut self) -> Result<(), CovarianceError> {
        let every = self.every;
        let material = match (self.framed, self.material.as_mut()) {
            (true, Some(m)) => Some(m.observe(self.obs.as_ref(), &self.innovation)),
            _ => None,
        };
        if self.framed {
            self.used = Some(self.tick);
        }
        // a rejected frame (no innovation) leaves the covariance at P⁻_k: the exact filter
        // without that measurement (Kalman: no update, P_k = P⁻_k)
        match &self.riccati {
            None if every == 1 => {
                if self.framed {
                    let dx = self
                        .cov
                        .update(&self.innovation, self.settings.measurement_variance)?;
                    apply_correction(&mut self.x, dx);
                }
                self.cov
                    .posterior_into(&mut self.gain.posterior, Some(self.tick));
            }
            None => {
                // a refresh tick: the gain of P⁻_k, kept for the ticks up to the next refresh
                if self.tick.is_multiple_of(every) {
                    self.cov.factor(self.settings.measurement_variance)?;
                    self.cov.swap_gain(&mut self.gain);
                    if self.framed {
                        self.cov.downdate();
                    }
                    self.cov
                        .posterior_into(&mut self.gain.posterior, Some(self.tick));
                }
                let dx = self.gain.correction(&self.innovation);
                apply_correction(&mut self.x, dx);
            }
            Some(pipe) => {
                self.gain_of = Some(pipe.wait_for_gain(self.tick, self.gain_of, &mut self.gain)?);
                let dx = self.gain.correction(&self.innovation);
                apply_correction(&mut self.x, dx);
            }
        }
        if let (Some(scales), Some(m)) = (material, self.material.as_mut()) {
            // a gain in hand: every branch but the sequential exact filter's (refused)
            m.correct(&mut self.gain);
            self.use_material(scales);
        }
        Ok(())
    }

    /// The model (the mean's, and the linearization's) at the material's scales.
    fn use_material(&mut self, scales: [f64; PARAMETERS]) {
        self.rod.scale_material(scales[0], scales[1]);
        self.model.section = self.rod.model().section.clone();
    }

    /// The material's estimator, when estimated.
    pub fn material_estimator(&self) -> Option<&Material> {
        self.material.as_ref()
    }

    /// Set the material's scales and the method's constants (a test's frozen θ: `max_rate` 0).
    pub fn set_material(&mut self, scales: [f64; PARAMETERS], tuning: Tuning) {
        if let Some(m) = self.material.as_mut() {
            m.set_scales(scales);
            m.set_tuning(tuning);
            self.use_material(scales);
        }
    }

    /// The material's scales (bending stiffness, density) of `estimator.rod`'s, when estimated.
    pub fn material(&self) -> Option<[f64; PARAMETERS]> {
        self.material.as_ref().map(Material::scales)
    }

    /// The scales the model runs with: the material's when estimated, else 1, 1 (the
    /// configured `estimator.rod`).
    pub fn material_scales(&self) -> [f64; PARAMETERS] {
        self.material().unwrap_or([1.0; PARAMETERS])
    }

    /// A late frame, captured at tick `capture` (at most the sensor's latency ago): the filter
    /// goes back to x̂⁻_capture, applies the frame there as [`Ekf::update`] would have then
    /// (the same gain, the covariance at capture time: propagated from one capture to the next
    /// along the mean predicted from the corrected estimate, [`predict_dense_interval`]), and
    /// steps the mean forward again with the commands it had, to the current tick. Once caught up, the estimate is the one
    /// the same frame would have given undelayed (`tests/late_frames.rs`).
    ///
    /// With `catch_up_ticks` D ≥ 1 the stepping forward is spread over the next D predictions
    /// (off the loop's critical path, which then carries only the correction at capture): the
    /// estimate stays the live one until the corrected one has caught up with it, D ticks after
    /// the frame's arrival, and is from then on the one the same frame gives undelayed.
    pub fn update_late(&mut self, capture: u64, y: Option<&[V3]>) -> Result<(), CovarianceError> {
        // a frame still catching up is finished first (it cannot: D is within the frames'
        // interval; a driver's frames may come closer)
        self.advance_catch_up(true);
        let now = self.tick;
        let Some(h) = &self.history else {
            return self.update_frame(y);
        };
        if capture > now || now - capture >= h.priors.len() as u64 {
            // outside the window the history holds: cannot happen with the configured latency
            return Ok(());
        }
        let at = h.slot(capture);
        if !capture.is_multiple_of(self.every) || self.handed.is_some_and(|c| capture <= c) {
            // not a capture tick, or one applied already (or given up): nothing the
            // covariance can take
            return Ok(());
        }
        // captures before this one whose frames have not come (frames out of order: the ones
        // that do not come at all are covered when their latency is up, `predict`): covered
        // now from the nearest prior the history has
        let first = self.handed.map_or(0, |c| c + self.every);
        let oldest = (now + 1).saturating_sub(h.priors.len() as u64);
        for j in (first..capture).step_by(self.every as usize) {
            self.cover_missing(j, j.max(oldest))?;
        }
        let Some(h) = &self.history else {
            return Ok(());
        };
        if let Some(cu) = self.catch_up.as_mut() {
            // the live estimate (and its sensitivities) goes on until the branch is back
            cu.x.load_from(&self.x);
            if let Some(m) = self.material.as_ref() {
                m.save(&mut cu.live);
            }
        }
        self.x.load_from(&h.priors[at]);
        if let Some(m) = self.material.as_mut() {
            m.restore(&h.sensitivities[at]);
        }
        self.tick = capture;
        self.set_innovation(y);
        self.correct_with_innovation()?;
        self.captured.0 = Some(capture);
        for (i, p) in self.captured.1.iter_mut().enumerate() {
            *p = self.x.position(i);
        }
        // the covariance to the next capture, linearized here (as `predict` at a refresh tick):
        // on the covariance thread, which has the frames' interval to make that capture's gain,
        // or on this one
        let scales = self.material_scales();
        if let Some(hist) = &self.history {
            match &self.riccati {
                Some(pipe) => {
                    let framed = (&self.x, &hist.commands[at]);
                    pipe.hand_over(capture, framed, scales, y.is_some());
                }
                None => predict_dense_interval(
                    &mut self.cov,
                    (&self.model, &self.x, &hist.commands[at], scales),
                    &mut self.chain,
                    (self.h, self.substeps),
                    self.every as u32,
                    self.settings.process_noise,
                ),
            }
            self.handed = Some(capture);
        }
        if let Some(cu) = self.catch_up.as_mut() {
            // the corrected capture becomes the branch; the live estimate comes back
            std::mem::swap(&mut self.x, &mut cu.x);
            if let Some(m) = self.material.as_mut() {
                m.save(&mut cu.sensitivities);
                m.restore(&cu.live);
            }
            cu.at = capture;
            cu.active = true;
            self.tick = now;
            return Ok(());
        }
        // the mean again, capture → now, with the commands of those ticks
        if let Some(mut hist) = self.history.take() {
            for j in capture..now {
                self.step_state(&hist.commands[hist.slot(j)]);
                hist.keep(j + 1, &self.x, self.material.as_ref());
            }
            self.history = Some(hist);
        }
        self.tick = now;
        Ok(())
    }

    /// A capture whose frame never came (or has not come in order): its covariance cycle
    /// without a measurement — P_j = P⁻_j, propagated to the next capture along the mean
    /// predicted from the history's prior of tick `about` (j's own while the history has it:
    /// then this is the exact filter that skips the update) — on the covariance thread, or
    /// here. On the thread the cycle before it is waited for first: the points' slots are
    /// reused, so what the thread reads never depends on timing, and the thread is at most one
    /// cycle behind (its next wait, at the next frame, never ends without it).
    fn cover_missing(&mut self, capture: u64, about: u64) -> Result<(), CovarianceError> {
        let scales = self.material_scales();
        let Some(h) = &self.history else {
            return Ok(());
        };
        let at = h.slot(about);
        match &self.riccati {
            Some(pipe) => {
                self.gain_of = Some(pipe.wait_for_gain(capture, self.gain_of, &mut self.gain)?);
                let point = (&h.priors[at], &h.commands[at]);
                pipe.hand_over(capture, point, scales, false);
            }
            None => predict_dense_interval(
                &mut self.cov,
                (&self.model, &h.priors[at], &h.commands[at], scales),
                &mut self.chain,
                (self.h, self.substeps),
                self.every as u32,
                self.settings.process_noise,
            ),
        }
        self.handed = Some(capture);
        Ok(())
    }

    /// A late frame's corrected estimate ([`CatchUp`]) steps towards the current tick, its
    /// `per_tick` steps (`all`: every step left), keeping each tick's prior as the history's;
    /// once there it is the estimate.
    fn advance_catch_up(&mut self, all: bool) {
        let Some(mut cu) = self.catch_up.take() else {
            return;
        };
        if cu.active {
            let target = self.tick;
            std::mem::swap(&mut self.x, &mut cu.x);
            if let Some(m) = self.material.as_mut() {
                m.save(&mut cu.live);
                m.restore(&cu.sensitivities);
            }
            if let Some(mut hist) = self.history.take() {
                let mut steps = 0;
                while cu.at < target && (all || steps < cu.per_tick) {
                    self.step_state(&hist.commands[hist.slot(cu.at)]);
                    cu.at += 1;
                    hist.keep(cu.at, &self.x, self.material.as_ref());
                    steps += 1;
                }
                self.history = Some(hist);
            }
            if cu.at >= target {
                // caught up: the branch (and its sensitivities) is the estimate from here on
                cu.active = false;
            } else {
                if let Some(m) = self.material.as_mut() {
                    m.save(&mut cu.sensitivities);
                    m.restore(&cu.live);
                }
                std::mem::swap(&mut self.x, &mut cu.x);
            }
        }
        self.catch_up = Some(cu);
    }

    /// The gyros' readings of the next frame (`None`: none came): with gyros, the next update
    /// or late update takes them beside the markers; a frame without them has a zero
    /// innovation in the gyros' rows (the prediction's own rate).
    pub fn set_gyros(&mut self, w: Option<&[V3]>) {
        match w {
            Some(w) if w.len() == self.gyro_y.len() => {
                self.gyro_y.copy_from_slice(w);
                self.gyro_in = true;
            }
            _ => self.gyro_in = false,
        }
    }

    fn set_innovation(&mut self, y: Option<&[V3]>) {
        self.framed = y.is_some();
        match &self.obs {
            Some(o) => o.predict(&self.x, &mut self.predicted),
            None => {
                for (m, p) in self.predicted.iter_mut().enumerate() {
                    *p = self.x.position(m + 1);
                }
            }
        }
        for (m, p) in self.predicted.iter().enumerate() {
            let r = match y {
                Some(y) => y[m] - p,
                None => V3::zeros(),
            };
            for k in 0..3 {
                self.innovation[3 * m + k] = r[k];
            }
        }
        if let Some(o) = self.obs.as_ref().filter(|o| o.gyros_count() > 0) {
            o.predict_rates(&self.x, &mut self.gyro_predicted);
            let at = 3 * self.predicted.len();
            for (g, p) in self.gyro_predicted.iter().enumerate() {
                let r = match (y.is_some(), self.gyro_in) {
                    (true, true) => self.gyro_y[g] - p,
                    _ => V3::zeros(),
                };
                for k in 0..3 {
                    self.innovation[at + 3 * g + k] = r[k];
                }
            }
            self.gyro_in = false;
        }
    }

    /// x̂⁻_{k+1} = step(x̂_k, u_k) with the plant's dynamics, and the covariance (on this
    /// thread, or handed with (x̂_k, u_k) to the covariance thread): with a gain every tick,
    /// P⁻_{k+1} = F_k P_k F_kᵀ + Q dt; with a gain every k ticks, at each refresh tick r
    /// P⁻_{t+1} = F_t P⁻_t F_tᵀ + Q dt for t = r … r + k − 1 (from P_r), each F_t linearized at
    /// the mean predicted from (x̂_r, u_r) ([`predict_dense_interval`]) — the ticks between change
    /// nothing the covariance needs.
    pub fn predict(&mut self, u: &AppliedLoads) {
        if let Some(h) = &self.history {
            // the frame captured L ticks ago (L the latency) had its one chance this tick
            // (`update_late` takes none older): if it did not come, it never will, and its
            // covariance cycle goes on without it, from its own prior (still in the history,
            // and final: a branch catching up is back within the frames' interval)
            let latency = h.priors.len() as u64 - 1;
            if let Some(c) = self.tick.checked_sub(latency) {
                if c.is_multiple_of(self.every) && self.handed.is_none_or(|h| c > h) {
                    // an error is the covariance thread's own, kept there: the next frame's
                    // wait for its gain returns it
                    let _ = self.cover_missing(c, c);
                }
            }
        }
        if let Some(h) = self.history.as_mut() {
            // late frames: the covariance moves at capture time (`update_late`); here the mean
            // and what re-propagation needs
            let at = h.slot(self.tick);
            h.commands[at].copy_from(u);
            h.keep(self.tick, &self.x, self.material.as_ref());
            self.step_state(u);
            self.tick += 1;
            if let Some(h) = self.history.as_mut() {
                h.keep(self.tick, &self.x, self.material.as_ref());
            }
            self.advance_catch_up(false);
            return;
        }
        match &self.riccati {
            None => {
                let every = self.every;
                if self.tick.is_multiple_of(every) {
                    // on this thread, as the covariance thread does it
                    let scales = self.material_scales();
                    predict_dense_interval(
                        &mut self.cov,
                        (&self.model, &self.x, u, scales),
                        &mut self.chain,
                        (self.h, self.substeps),
                        every as u32,
                        self.settings.process_noise,
                    );
                }
                self.step_state(u);
            }
            Some(pipe) => {
                // a tick without a frame used has not waited for its gain: waited for here,
                // before its point takes a slot (the points' slots are reused, so the thread
                // reads what a frame's tick would have let it; with a frame, a no-op). An error
                // is the thread's own, kept there: the next frame's wait returns it.
                if let Ok(of) = pipe.wait_for_gain(self.tick, self.gain_of, &mut self.gain) {
                    self.gain_of = Some(of);
                }
                let framed = self.used == Some(self.tick);
                pipe.hand_over(self.tick, (&self.x, u), self.material_scales(), framed);
                self.step_state(u);
            }
        }
        self.tick += 1;
    }

    /// Diagnostic: as `predict`, but the covariance is propagated along the linearization at
    /// `about` (e.g. the true state) instead of the estimate (sequential filters with a gain
    /// every tick only).
    pub fn predict_about(&mut self, u: &AppliedLoads, about: &RodState) {
        linearize(&self.model, about, u, &mut self.lin);
        self.propagate(u);
        self.tick += 1;
    }

    /// P along the current linearization, x̂ along the plant's dynamics.
    fn propagate(&mut self, u: &AppliedLoads) {
        self.cov.predict(
            &self.lin,
            self.h,
            self.substeps,
            self.settings.process_noise,
        );
        self.step_state(u);
    }

    /// x̂ ← f(x̂, u), and with the material estimated its sensitivities with it.
    fn step_state(&mut self, u: &AppliedLoads) {
        self.rod.load_state(&self.x);
        self.rod.set_applied(u);
        self.rod.step();
        if let Some(m) = self.material.as_mut() {
            m.step(&self.x, self.rod.state(), u);
        }
        self.x.load_from(self.rod.state());
    }

    /// q̂ = R̂ᵀp̂_s and û = (R̂ᵀR̂_s)^∨ per edge (the discrete strains of the estimate).
    pub fn strains(&self, q: &mut [V3], u: &mut [V3]) {
        let ds = self.model.grid.ds;
        for j in 0..self.model.grid.nodes - 1 {
            let (qj, uj) = rodloop_shared::cosserat::edge_strains(
                ds,
                &self.x.position(j),
                &self.x.position(j + 1),
                &self.x.rotation(j),
                &self.x.rotation(j + 1),
            );
            q[j] = qj;
            u[j] = uj;
        }
    }
}
