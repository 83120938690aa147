//! The simulated IMU: at each of `sensor.imus` it measures its section's body-frame angular
//! velocity (the gyro) and specific force (the accelerometer), each with white noise, the gyro
//! with a bias random walk too. Its noise is a ChaCha20 stream of its own ([`IMU_STREAM`]), so a
//! run without IMUs draws the marker noise it always did.
//!
//! - The section at arclength s sits between the plant's nodes a and a + 1 around it, as a
//!   marker does ([`Place`]): ω = (1 − t) ω_a + t ω_{a+1} (the body frames of neighbouring nodes
//!   differ by O(ds·κ), the interpolation's own order), R = R_a exp(t log(R_aᵀR_{a+1})) (the
//!   geodesic the strains assume between nodes), v alike ω.
//! - A sample is the mean over its interval, as an integrating IMU reports it (the increments
//!   Δθ/Δt and Δv/Δt of a strapdown unit; Savage, *Strapdown Analytics*, §7): the gyro's is the
//!   mean of ω over the interval's ticks (c − N, c] (N ticks from one sample to the next), which
//!   keeps the arm's slow motion and averages out what oscillates faster than the sample rate —
//!   a Cosserat rod's shear, stretch and torsion modes ring at kHz, and a point sample at 500 Hz
//!   would alias them into the band the filter reads (the box average is the simplest
//!   anti-aliasing filter: its gain at f is |sinc(πf/f_s)|).
//! - The specific force is f = Rᵀ(a − g) (what an accelerometer at rest reads is −Rᵀg: it
//!   measures the contact force per mass; e.g. Groves, *Principles of GNSS, Inertial, and
//!   Multisensor Integrated Navigation Systems*, §2.4.7), with R the section's at the sample and
//!   a its mean acceleration over the interval, the difference (v_c − v_{c−N})/(N dt) of the
//!   interpolated global velocity (the plant's kick–drift–kick step changes v over a tick by
//!   exactly its impulse/mass); the first sample (tick 0) has a = 0 and ω the state's.
//! - Noise: white noise of density σ sampled at rate f_s is a discrete sequence of standard
//!   deviation σ√f_s (the band-limited white noise of a sample-and-hold: its variance is the
//!   density times the Nyquist band, 2 · σ²/2 · f_s); the bias takes a step b_{j+1} = b_j +
//!   σ_b √Δ n_j per sample interval Δ = 1/f_s (the Wiener process of density σ_b; IEEE Std
//!   952-1997, annex C, the "rate random walk"), from b_0 = 0.

use crate::config::{Config, ConfigError};
use crate::cosserat::{Grid, RodState, V3};
use crate::grids::Place;
use crate::so3;
use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, StandardNormal};

/// The ChaCha stream of the IMUs' noise (streams of one seed are independent; the markers'
/// is [`crate::sensor::MEASUREMENT_STREAM`], the disturbance's
/// [`crate::disturbance::DISTURBANCE_STREAM`]).
pub const IMU_STREAM: u64 = 3;

/// One IMU sample: per IMU the gyro's reading (rad/s) and the accelerometer's (m/s²), both in
/// the section's body frame.
#[derive(Clone, Debug, PartialEq)]
pub struct ImuSample {
    pub capture: u64,
    pub w: Vec<V3>,
    pub f: Vec<V3>,
}

impl ImuSample {
    pub fn zeros(imus: usize) -> ImuSample {
        ImuSample {
            capture: 0,
            w: vec![V3::zeros(); imus],
            f: vec![V3::zeros(); imus],
        }
    }
}

/// The noise-free readings of IMUs at `places` of a state: body angular velocity, the section's
/// rotation and its global velocity (see the module docs for the interpolation).
pub fn section(x: &RodState, pl: &Place) -> (V3, crate::cosserat::M3, V3) {
    let (a, b) = (pl.a, pl.a + 1);
    let w = pl.lerp(&x.angular_velocity(a), || x.angular_velocity(b));
    let v = pl.lerp(&x.velocity(a), || x.velocity(b));
    let ra = x.rotation(a);
    let r = match pl.t {
        0.0 => ra,
        t => ra * so3::exp(&(so3::log(&(ra.transpose() * x.rotation(b))) * t)),
    };
    (w, r, v)
}

pub struct ImuSensor {
    places: Vec<Place>,
    /// Ticks from one sample to the next, and the tick's length.
    every: u64,
    dt: f64,
    /// The discrete noise standard deviations σ√f_s of the gyro and the accelerometer, and the
    /// bias's step σ_b√Δ.
    gyro_std: f64,
    accel_std: f64,
    bias_step: f64,
    gravity: V3,
    rng: Box<ChaCha20Rng>,
    bias: Vec<V3>,
    /// The global velocity at each IMU at the last sample ([`ImuSensor::tick`]), and the sum
    /// of ω over the ticks since it.
    last_v: Vec<V3>,
    sum_w: Vec<V3>,
    ticks: u64,
    seen: bool,
}

impl ImuSensor {
    /// The IMUs of `config` (`sensor.imus`) on `grid` (the plant's), or `None` when it has
    /// none.
    pub fn new(config: &Config, grid: &Grid) -> Result<Option<ImuSensor>, ConfigError> {
        let s = &config.sensor;
        if s.imus.is_empty() {
            return Ok(None);
        }
        let every = config.imu_every();
        let dt = config.sim.dt;
        let interval = every as f64 * dt;
        let mut rng = ChaCha20Rng::seed_from_u64(config.sim.seed);
        rng.set_stream(IMU_STREAM);
        Ok(Some(ImuSensor {
            places: s.imus.iter().map(|&x| Place::on(grid, x)).collect(),
            every,
            dt,
            gyro_std: s.gyro_noise / interval.sqrt(),
            accel_std: s.accel_noise / interval.sqrt(),
            bias_step: s.gyro_bias_walk * interval.sqrt(),
            gravity: V3::from(config.sim.gravity),
            rng: Box::new(rng),
            bias: vec![V3::zeros(); s.imus.len()],
            last_v: vec![V3::zeros(); s.imus.len()],
            sum_w: vec![V3::zeros(); s.imus.len()],
            ticks: 0,
            seen: false,
        }))
    }

    pub fn count(&self) -> usize {
        self.places.len()
    }

    /// Ticks from one sample to the next.
    pub fn every(&self) -> u64 {
        self.every
    }

    /// The discrete gyro noise's standard deviation per axis, rad/s.
    pub fn gyro_std(&self) -> f64 {
        self.gyro_std
    }

    /// The discrete accelerometer noise's standard deviation per axis, m/s².
    pub fn accel_std(&self) -> f64 {
        self.accel_std
    }

    fn normal3(&mut self) -> V3 {
        let mut n = || -> f64 { StandardNormal.sample(&mut *self.rng) };
        V3::new(n(), n(), n())
    }

    /// The state x_k of tick k (call once per tick, in order): when k is a sample tick, its
    /// readings into `out` (`true`). No allocation.
    pub fn tick(&mut self, k: u64, x: &RodState, out: &mut ImuSample) -> bool {
        let sample = k.is_multiple_of(self.every);
        self.ticks += 1;
        let interval = self.ticks as f64 * self.dt;
        for i in 0..self.places.len() {
            let (w, r, v) = section(x, &self.places[i]);
            self.sum_w[i] += w;
            if sample {
                let a = match self.seen {
                    true => (v - self.last_v[i]) / interval,
                    false => V3::zeros(),
                };
                let mean_w = self.sum_w[i] / self.ticks as f64;
                if self.bias_step > 0.0 {
                    let step = self.normal3() * self.bias_step;
                    self.bias[i] += step;
                }
                let nw = self.normal3() * self.gyro_std;
                let nf = self.normal3() * self.accel_std;
                out.w[i] = mean_w + self.bias[i] + nw;
                out.f[i] = r.transpose() * (a - self.gravity) + nf;
                self.last_v[i] = v;
                self.sum_w[i] = V3::zeros();
            }
        }
        if sample {
            out.capture = k;
            self.ticks = 0;
            self.seen = true;
        }
        sample
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn config(sets: &[&str]) -> Config {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Config::load(None, &sets).expect("valid")
    }

    /// Placed at a node, the noise-free gyro is that node's ω bit for bit, and the specific
    /// force of a rod at rest is −Rᵀg: against the state's own entries and gravity.
    #[test]
    fn at_a_node_the_gyro_reads_the_nodes_rate() {
        let c = config(&[
            "sensor.imus=[0.25, 0.5]",
            "sensor.gyro_noise=1e-300",
            "sensor.accel_noise=1e-300",
            "sim.initial_spin=[0.3, -0.2, 0.5]",
            "sim.initial_curvature=[1.0, 0.5, 0.2]",
        ]);
        let grid = Grid::new(c.rod.length, c.rod.nodes);
        let mut x = RodState::straight(&grid, &V3::zeros(), &Matrix3::identity());
        // a bent, spinning arm: ω differs from node to node
        let kappa = V3::new(1.0, 0.5, 0.2);
        let spin = V3::new(0.3, -0.2, 0.5);
        for i in 0..grid.nodes {
            let r = so3::exp(&(kappa * grid.s(i)));
            x.set_rotation(i, &r);
            x.set_angular_velocity(i, &(r.transpose() * spin));
        }
        let mut imu = ImuSensor::new(&c, &grid).expect("valid").expect("two IMUs");
        let mut out = ImuSample::zeros(2);
        assert!(imu.tick(0, &x, &mut out));
        let g = V3::from(c.sim.gravity);
        for (m, s) in [0.25, 0.5].iter().enumerate() {
            let i = (s / grid.ds).round() as usize;
            assert!((out.w[m] - x.angular_velocity(i)).norm() < 1e-250, "{m}");
            let f = -(x.rotation(i).transpose() * g);
            assert!((out.f[m] - f).norm() < 1e-12, "{m}: {} vs {f}", out.f[m]);
        }
    }

    /// The accelerometer reads Rᵀ(a − g) with a the velocity's change over the tick.
    #[test]
    fn the_accelerometer_reads_the_velocitys_change() {
        let c = config(&[
            "sensor.imus=[0.5]",
            "sensor.accel_noise=1e-300",
            "sensor.imu_rate_hz=0",
        ]);
        let grid = Grid::new(c.rod.length, c.rod.nodes);
        let mut x = RodState::straight(&grid, &V3::zeros(), &Matrix3::identity());
        let mut imu = ImuSensor::new(&c, &grid).expect("valid").expect("one IMU");
        let mut out = ImuSample::zeros(1);
        imu.tick(0, &x, &mut out);
        let tip = grid.nodes - 1;
        x.set_velocity(tip, &V3::new(1e-3, 0.0, 0.0));
        imu.tick(1, &x, &mut out);
        let a = V3::new(1e-3, 0.0, 0.0) / c.sim.dt;
        let f = a - V3::from(c.sim.gravity);
        assert!(
            (out.f[0] - f).norm() < 1e-9 * f.norm(),
            "{} vs {f}",
            out.f[0]
        );
    }

    /// A sample is its interval's mean: at 500 Hz (10 ticks) the gyro reads the mean of ω over
    /// ticks 1–10, the accelerometer the velocity's change over the 10 ticks over their length.
    #[test]
    fn a_sample_is_its_intervals_mean() {
        let c = config(&[
            "sensor.imus=[0.5]",
            "sensor.gyro_noise=1e-300",
            "sensor.accel_noise=1e-300",
            "sensor.rate_hz=100",
            "sensor.imu_rate_hz=500",
        ]);
        let grid = Grid::new(c.rod.length, c.rod.nodes);
        let mut x = RodState::straight(&grid, &V3::zeros(), &Matrix3::identity());
        let mut imu = ImuSensor::new(&c, &grid).expect("valid").expect("one IMU");
        let mut out = ImuSample::zeros(1);
        let tip = grid.nodes - 1;
        for k in 0..=10u64 {
            x.set_angular_velocity(tip, &V3::new(0.1 * k as f64, 0.0, 0.0));
            x.set_velocity(tip, &V3::new(1e-3 * k as f64, 0.0, 0.0));
            let sampled = imu.tick(k, &x, &mut out);
            assert_eq!(sampled, k == 0 || k == 10, "tick {k}");
        }
        // (0.1 + 0.2 + … + 1.0)/10
        assert!((out.w[0].x - 0.55).abs() < 1e-12, "{}", out.w[0]);
        let a = V3::new(1e-2 / (10.0 * c.sim.dt), 0.0, 0.0);
        let f = a - V3::from(c.sim.gravity);
        assert!(
            (out.f[0] - f).norm() < 1e-9 * f.norm(),
            "{} vs {f}",
            out.f[0]
        );
    }

    /// The gyro's noise has standard deviation σ√f_s: n = 3·4000 draws at rest, whose sample
    /// variance s² satisfies (n − 1)s²/σ_d² ~ χ²(n − 1), within ±5 standard deviations
    /// (√(2(n − 1))) of its mean n − 1.
    #[test]
    fn the_gyro_noise_has_the_density_times_root_rate() {
        for (rate, every) in [(500.0, 10u64), (0.0, 1)] {
            let rate_set = format!("sensor.imu_rate_hz={rate}");
            let c = config(&[
                "sensor.imus=[0.5]",
                "sensor.gyro_noise=0.01",
                "sensor.rate_hz=100",
                &rate_set,
            ]);
            let grid = Grid::new(c.rod.length, c.rod.nodes);
            let x = RodState::straight(&grid, &V3::zeros(), &Matrix3::identity());
            let mut imu = ImuSensor::new(&c, &grid).expect("valid").expect("one IMU");
            let sigma = 0.01 * (1.0 / (every as f64 * c.sim.dt)).sqrt();
            assert!((imu.gyro_std() - sigma).abs() < 1e-12 * sigma);
            let mut out = ImuSample::zeros(1);
            let (mut sum, mut sq, mut n) = (0.0, 0.0, 0usize);
            for k in 0..4000 * every {
                if imu.tick(k, &x, &mut out) {
                    for j in 0..3 {
                        sum += out.w[0][j];
                        sq += out.w[0][j] * out.w[0][j];
                        n += 1;
                    }
                }
            }
            assert_eq!(n, 12_000);
            let mean = sum / n as f64;
            let var = (sq - n as f64 * mean * mean) / (n as f64 - 1.0);
            let chi2 = (n as f64 - 1.0) * var / (sigma * sigma);
            let spread = (2.0 * (n as f64 - 1.0)).sqrt();
            assert!(
                (chi2 - (n as f64 - 1.0)).abs() < 5.0 * spread,
                "rate {rate}: χ² {chi2} for {} dof",
                n - 1
            );
        }
    }

    /// The bias wanders as a random walk: after J samples its variance is J σ_b² Δ; over 200
    /// IMUs of the final bias, per axis, is within the χ²
    /// bound of that.
    #[test]
    fn the_bias_walks() {
        let imus: Vec<String> = (1..=16)
            .map(|i| format!("{}", 0.5 * i as f64 / 16.0))
            .collect();
        let set = format!("sensor.imus=[{}]", imus.join(","));
        let c = config(&[
            &set,
            "sensor.gyro_noise=1e-300",
            "sensor.gyro_bias_walk=0.1",
            "sensor.rate_hz=100",
            "sensor.imu_rate_hz=500",
        ]);
        let grid = Grid::new(c.rod.length, c.rod.nodes);
        let x = RodState::straight(&grid, &V3::zeros(), &Matrix3::identity());
        let mut imu = ImuSensor::new(&c, &grid).expect("valid").expect("IMUs");
        let mut out = ImuSample::zeros(16);
        let samples = 400u64;
        for k in 0..samples * imu.every() {
            imu.tick(k, &x, &mut out);
        }
        let delta = imu.every() as f64 * c.sim.dt;
        let expect = samples as f64 * 0.01 * delta;
        let n = 48.0;
        let ms = out.w.iter().map(|w| w.norm_squared()).sum::<f64>() / n;
        // n ms/expect ~ χ²(n): mean n, std √(2n)
        let chi2 = n * ms / expect;
        assert!((chi2 - n).abs() < 5.0 * (2.0 * n).sqrt(), "χ² {chi2}");
    }

    /// Without IMUs there is no sensor, and so no draws.
    #[test]
    fn no_imus_no_sensor() {
        let c = config(&[]);
        let grid = Grid::new(c.rod.length, c.rod.nodes);
        assert!(ImuSensor::new(&c, &grid).expect("valid").is_none());
    }
}
