//! How far a covariance form's estimate is from the exact filter's: the same truth, the same
//! measurements, the same Q > 0, RMSE of (p, R, v, ω) over the true state, as a ratio to the
//! exact every-tick filter's. With Q = 0 the exact filter is overconfident (a stale gain can
//! score better than it), so the truth here is driven by the very process noise the
//! filters assume: white accelerations of density (q_v, q_ω) on every free node, added to v and
//! ω each tick as N(0, q·dt) — the model P⁻ = F P Fᵀ + Q dt describes — on top of a swinging
//! distributed force both filters know.

use anyhow::{anyhow, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, Normal};
use rodloop_estimator::ekf::{Ekf, FilterSettings};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::V3;
use rodloop_shared::dynamics::{AppliedLoads, Simulator};
use rodloop_shared::sensor::PositionSensor;
use serde::Serialize;

/// The process noise densities of the accuracy scenario (truth and every filter): q_v m²/s³,
/// q_ω rad²/s³. Over the 0.6 s run a free node's velocity random walk reaches ≈ 0.025 m/s and
/// its rate ≈ 0.25 rad/s — of the order of the swing's own velocities, so Q matters.
pub const PROCESS_NOISE: (f64, f64) = (1e-3, 1e-1);

/// The ChaCha stream of the truth's process noise (the sensor uses stream 1).
const PROCESS_STREAM: u64 = 7;

/// RMS estimation errors over the scored ticks: position (m), rotation angle |log(R̂ᵀR)| (rad),
/// velocity (m/s), angular velocity (rad/s), over every free node.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Rmse {
    pub p: f64,
    #[serde(rename = "R")]
    pub r: f64,
    pub v: f64,
    pub w: f64,
}

impl Rmse {
    /// Each error over the reference's.
    pub fn ratio(&self, reference: &Rmse) -> Rmse {
        Rmse {
            p: self.p / reference.p,
            r: self.r / reference.r,
            v: self.v / reference.v,
            w: self.w / reference.w,
        }
    }
}

/// The scenario's length.
#[derive(Debug, Clone, Copy)]
pub struct Span {
    pub ticks: usize,
    /// Errors are scored from this tick on (the start-up transient left out).
    pub from: usize,
}

impl Span {
    /// `seconds` scored after a start-up of 0.1 s, at dt.
    pub fn seconds(seconds: f64, dt: f64) -> Span {
        let from = (0.1 / dt).round() as usize;
        Span {
            ticks: from + (seconds / dt).round() as usize,
            from,
        }
    }
}

/// The exact every-tick filter with Q = [`PROCESS_NOISE`]: the plant's sub-steps, the update
/// every tick, inline — the reference.
pub fn exact_settings(r: f64) -> FilterSettings {
    FilterSettings::exact(r, PROCESS_NOISE, [1e-6, 1e-6, 0.3, 1.0])
}

/// The filter of `settings` on the scenario of `nodes` nodes: the arm moving (a tip-heavy
/// velocity and a bending rate) under the swinging force and the process noise, the filter
/// starting from the arm at rest, every free node's position measured with the paper's noise.
pub fn run(nodes: usize, settings: FilterSettings, span: Span, seed: u64) -> Result<Rmse> {
    run_with_truth_noise(nodes, settings, span, seed, settings.process_noise)
}

/// [`run`] with the truth's process noise `truth_q` instead of the filter's Q.
pub fn run_with_truth_noise(
    nodes: usize,
    settings: FilterSettings,
    span: Span,
    seed: u64,
    truth_q: (f64, f64),
) -> Result<Rmse> {
    let mut config = Config::default();
    config.rod.nodes = nodes;
    let dt = config.sim.dt;
    let mut plant = Simulator::new(&config).map_err(|e| anyhow!("{e}"))?;
    let at_rest = plant.state().clone();
    let mut moving = at_rest.clone();
    for i in 1..nodes {
        let x = plant.model().grid.s(i) / config.rod.length;
        moving.set_velocity(i, &V3::new(0.0, 0.3 * x * x, 0.0));
        moving.set_angular_velocity(i, &V3::new(-0.6 * x / config.rod.length, 0.0, 0.0));
    }
    plant.set_state(moving);
    let mut ekf = Ekf::new(&config, at_rest, settings).map_err(|e| anyhow!("{e}"))?;
    let mut sensor =
        PositionSensor::new(settings.measurement_variance, seed).map_err(|e| anyhow!("{e}"))?;
    let mut rng = ChaCha20Rng::seed_from_u64(seed);
    rng.set_stream(PROCESS_STREAM);
    let (q_v, q_w) = truth_q;
    let kick_v = Normal::new(0.0, (q_v * dt).sqrt()).map_err(|e| anyhow!("{e}"))?;
    let kick_w = Normal::new(0.0, (q_w * dt).sqrt()).map_err(|e| anyhow!("{e}"))?;
    let model = plant.model().clone();
    let mut u = AppliedLoads::zeros(nodes);
    let mut y = vec![V3::zeros(); nodes];
    let (mut sums, mut count) = ([0.0f64; 4], 0usize);
    for k in 0..span.ticks {
        sensor.measure(plant.state(), &mut y);
        ekf.update(&y)
            .map_err(|e| anyhow!("tick {k}: covariance: {e}"))?;
        if k >= span.from {
            let (x, truth) = (ekf.estimate(), plant.state());
            for i in 1..nodes {
                let angle =
                    rodloop_shared::so3::log(&(x.rotation(i).transpose() * truth.rotation(i)));
                sums[0] += (x.position(i) - truth.position(i)).norm_squared();
                sums[1] += angle.norm_squared();
                sums[2] += (x.velocity(i) - truth.velocity(i)).norm_squared();
                sums[3] += (x.angular_velocity(i) - truth.angular_velocity(i)).norm_squared();
                count += 1;
            }
        }
        let t = k as f64 * dt;
        let amp = 2.0 * (2.0 * std::f64::consts::PI * 1.5 * t).sin();
        for i in 1..nodes {
            u.set(i, &V3::new(0.0, amp * model.grid.s(i), 0.0), &V3::zeros());
        }
        plant.set_applied(&u);
        plant.step();
        // the process noise, on the truth only
        let mut state = plant.state().clone();
        for i in 1..nodes {
            let mut draw = |d: &Normal<f64>| {
                V3::new(d.sample(&mut rng), d.sample(&mut rng), d.sample(&mut rng))
            };
            let dv = draw(&kick_v);
            let dw = draw(&kick_w);
            state.set_velocity(i, &(state.velocity(i) + dv));
            state.set_angular_velocity(i, &(state.angular_velocity(i) + dw));
        }
        plant.set_state(state);
        ekf.predict(&u);
    }
    let rms = |s: f64| (s / count.max(1) as f64).sqrt();
    Ok(Rmse {
        p: rms(sums[0]),
        r: rms(sums[1]),
        v: rms(sums[2]),
        w: rms(sums[3]),
    })
}
