//! The estimator role over blocks: Measurement_k in, Estimate_k out (the update), then
//! the command the arm gets in (the prediction to k + 1). The single-process run, the
//! estimator process and the experiments all step it through its [`Role`] lifecycle.

use crate::covariance::{CovarianceError, Walk};
use crate::ekf::{CovarianceSteps, Ekf, FilterSettings, Sensor};
use rodloop_shared::blocks::{Block, Command, Estimate, Imu, Layout, Measurement};
use rodloop_shared::config::Role as RoleName;
use rodloop_shared::config::{Config, ConfigError, InitialPrior, MaterialModel};
use rodloop_shared::cosserat::{AppliedLoads, V3};
use rodloop_shared::guard::{Guard, Verdict};
use rodloop_shared::role::{Role, RoleError};
use rodloop_shared::schedule::Tick;
use rodloop_shared::so3;

/// The filter settings a configuration asks for.
pub fn settings(config: &Config) -> FilterSettings {
    let e = &config.estimator;
    FilterSettings {
        measurement_variance: config.sensor.noise_cov,
        process_noise: (e.process_noise_v, e.process_noise_w),
        initial_std: [
            e.initial_std_p,
            e.initial_std_eta,
            e.initial_std_v,
            e.initial_std_w,
        ],
        shape_prior: match e.initial_prior {
            InitialPrior::Nodes => None,
            InitialPrior::Shape => Some(Walk::Rotations),
            InitialPrior::Smooth => Some(Walk::Curvatures),
        },
        gain_delay: e.gain_delay as usize,
        gain_every: e.gain_every as usize,
        covariance_steps: match e.covariance_substeps {
            0 => CovarianceSteps::FewestStable,
            s => CovarianceSteps::Exactly(s as u32),
        },
        covariance_core: Some(e.covariance_core as usize),
        covariance: crate::form::CovarianceKind::from_config(
            e.covariance,
            e.covariance_nodes,
            e.nodes,
        ),
        estimate_material: match e.material {
            MaterialModel::Fixed => false,
            MaterialModel::Estimated => true,
        },
        catch_up_ticks: e.catch_up_ticks as usize,
    }
}

/// Checks what the estimator of `config` would refuse, without starting it (the launcher asks
/// before anything is written or spawned).
pub fn check(config: &Config) -> Result<(), ConfigError> {
    let bound = rodloop_shared::dynamics::step_bound(
        &rodloop_shared::cosserat::RodModel::new(&config.model_rod()),
        config.sim.dt,
        config.sim.max_substeps,
    )?;
    crate::ekf::covariance_substeps(config.sim.dt, &bound, settings(config).covariance_steps)
        .map(|_| ())
}

pub struct EstimatorRole {
    ekf: Ekf,
    guard: Guard,
    y: Vec<V3>,
    u: AppliedLoads,
    q: Vec<V3>,
    curvature: Vec<V3>,
    dt: f64,
    /// Estimate and Command: the estimator's grid; Measurement: the sensor's markers.
    layout: Layout,
    sensor: Layout,
    late: bool,
    /// The IMUs' layout, the gyros' readings of the last IMU frame and its capture tick.
    imu: Layout,
    gyro: Vec<V3>,
    gyro_capture: Option<u64>,
    gyros: bool,
}

/// The sensor as the filter reads it: the configured markers (or, when they are the free
/// nodes of its grid, the every-node sensor and its cheaper update), frame period, latency.
pub fn sensor(config: &Config) -> Sensor {
    let rod = config.model_rod();
    let ds = rod.length / (rod.nodes as f64 - 1.0);
    let s = config.marker_arclengths();
    let at_nodes = s.len() + 1 == rod.nodes
        && s.iter()
            .enumerate()
            .all(|(m, x)| (x - (m + 1) as f64 * ds).abs() <= 1e-12 * rod.length);
    Sensor {
        markers: (!at_nodes).then_some(s),
        frame_every: config.frame_every(),
        latency: config.latency_ticks(),
        gyros: (!config.sensor.imus.is_empty()).then(|| {
            (
                config.sensor.imus.clone(),
                gyro_variance(config) / config.sensor.noise_cov,
            )
        }),
    }
}

/// The gyros' noise variance per axis of one sample, rad²/s²: the white noise of density σ_g
/// sampled at f_s has variance σ_g²·f_s (shared/src/imu.rs). The filter's R for a gyro row;
/// it does not model the bias.
pub fn gyro_variance(config: &Config) -> f64 {
    let rate = 1.0 / (config.imu_every() as f64 * config.sim.dt);
    config.sensor.gyro_noise.powi(2) * rate
}

impl EstimatorRole {
    /// The estimate starts at the estimator's model of the arm undeformed and at rest (known
    /// precisely: paper, section V; a plant that starts bent is the uncertain start of the
    /// envelope) with the configured uncertainty.
    pub fn new(config: &Config) -> Result<EstimatorRole, ConfigError> {
        let model = config.model_config();
        let grid = rodloop_shared::cosserat::Grid::new(model.rod.length, model.rod.nodes);
        let initial = rodloop_shared::cosserat::RodState::straight(
            &grid,
            &V3::zeros(),
            &so3::exp(&V3::zeros()),
        );
        let n = model.rod.nodes;
        let sensor = sensor(config);
        let late = sensor.latency > 0;
        let ekf = Ekf::with_sensor(&model, initial, settings(config), sensor)?;
        Ok(EstimatorRole {
            y: vec![V3::zeros(); ekf.markers()],
            ekf,
            guard: Guard::new("Measurement", config),
            u: AppliedLoads::zeros(n),
            q: vec![V3::zeros(); n - 1],
            curvature: vec![V3::zeros(); n - 1],
            dt: config.sim.dt,
            layout: Layout::model(config),
            sensor: Layout::sensor(config),
            late,
            imu: Layout::imu(config),
            gyro: vec![V3::zeros(); config.sensor.imus.len()],
            gyro_capture: None,
            gyros: !config.sensor.imus.is_empty(),
        })
    }

    /// Another process works on the covariance thread's core ([`Ekf::share_covariance_core`]).
    pub fn share_covariance_core(&self) {
        self.ekf.share_covariance_core();
    }

    pub fn ekf(&self) -> &Ekf {
        &self.ekf
    }

    /// Measurements rejected so far ([`Guard`]).
    pub fn rejected(&self) -> u64 {
        self.guard.rejected()
    }

    /// The IMU frame arriving at tick k (before that tick's [`EstimatorRole::update`]): its
    /// gyros are read with the marker frame of the same capture. `Err` when it is not of the
    /// configured IMUs.
    pub fn take_imu(&mut self, tick: u64, imu: &Imu) -> Result<(), RoleError> {
        self.imu.check(&imu.header, "Imu", tick)?;
        if imu.check_finite().is_err() {
            // a reading that is not a number is not used (the frame of its capture is then
            // not used either, as one without its gyros)
            self.gyro_capture = None;
            return Ok(());
        }
        imu.rates(&mut self.gyro);
        self.gyro_capture = Some(imu.header.capture);
        Ok(())
    }

    /// Estimate_k: with a frame arriving at k, x̂_k = x̂⁻_k ⊕ K_k(y − h(x̂⁻_k)) at its capture
    /// tick (late: applied there, and the mean stepped forward again), written to `out` with
    /// its strains; without one, the prediction x̂⁻_k. A rejected frame ([`Guard`]: not finite,
    /// or a jump no arm makes) is not used: the filter coasts on its prediction, and its
    /// covariance stays the prediction's, as for a frame that never came (the update runs
    /// with a zero innovation, so the covariance pipeline keeps its pace). `Err` when the
    /// covariance fails, `safety.max_rejections` frames in a row were rejected, or the frame
    /// is not of the sensor's markers.
    pub fn update(
        &mut self,
        tick: u64,
        frame: Option<&Measurement>,
        out: &mut Estimate,
    ) -> Result<Verdict, RoleError> {
        let mut verdict = Verdict::Good;
        if let Some(m) = frame {
            self.sensor.check(&m.header, "Measurement", tick)?;
            verdict = self.guard.admit(m)?;
            // with gyros, the frame is used with the IMU sample of its capture, or not at all
            let gyros_in = !self.gyros || self.gyro_capture == Some(m.header.capture);
            let y = match verdict {
                Verdict::Good if gyros_in => {
                    m.positions(&mut self.y);
                    Some(&self.y[..])
                }
                _ => None,
            };
            if self.gyros {
                self.ekf.set_gyros(gyros_in.then_some(&self.gyro[..]));
            }
            let r = match self.late {
                true => self.ekf.update_late(m.header.capture, y),
                false => self.ekf.update_frame(y),
            };
            r.map_err(|e: CovarianceError| RoleError::Covariance(e.to_string()))?;
        }
        self.ekf.strains(&mut self.q, &mut self.curvature);
        let header = self.layout.header(tick, self.dt);
        // the material the model ran with this tick: the controller's feedforward takes it
        let material = self.ekf.material_scales();
        out.fill(
            header,
            self.ekf.estimate(),
            &self.q,
            &self.curvature,
            material,
        );
        // the filter's uncertainty at each node (`Estimate::p_cov`: the posterior of
        // `Ekf::covariance_tick`)
        for i in 0..self.layout.nodes() {
            let (p, r) = self.ekf.node_covariance(i);
            out.set_covariance(i, &p, &r);
        }
        Ok(verdict)
    }

    /// x̂⁻_{k+1} = step(x̂_k, u_k); `None`: no controller, no loads.
    pub fn predict(&mut self, command: Option<&Command>) {
        match command {
            Some(c) => c.loads(&mut self.u),
            None => self.u.clear(),
        }
        self.ekf.predict(&self.u);
    }
}

impl Role for EstimatorRole {
    const NAME: RoleName = RoleName::Estimator;
    type Input = Measurement;
    type Output = Estimate;

    /// The frame arriving at the tick, when one does.
    fn input_at(&self, t: &Tick) -> Option<u64> {
        t.frame.map(|_| t.k)
    }

    /// An estimate every tick.
    fn answers(&self, _: &Tick) -> bool {
        true
    }

    fn takes_applied(&self) -> bool {
        true
    }

    fn process(
        &mut self,
        t: &Tick,
        frame: Option<&Measurement>,
        out: &mut Estimate,
    ) -> Result<(), RoleError> {
        self.update(t.k, frame, out).map(|_| ())
    }

    /// The prediction to t + 1 under what the arm got.
    fn after(&mut self, _: &Tick, applied: Option<&Command>) {
        self.predict(applied);
    }
}
