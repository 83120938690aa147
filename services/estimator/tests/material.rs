//! The material's sensitivities ∂x̂/∂θ, which the recursive prediction-error method propagates
//! beside the filter (one forward difference of the model's step per parameter, and the gain's
//! correction M = W − K H W at each frame), against central differences of whole filters: the
//! same frames and loads run through filters whose bending stiffness or density differs by
//! e^{±δ}, their estimates subtracted on SO(3). The RPEM neglects ∂K/∂θ; with the gain of one
//! refresh held over the run (`gain_every` longer than it, frames every tick so that the
//! refreshes are not the frames', and the refresh at tick 0 from the prior, which no material
//! changes) the two must agree to the differences' own error.
mod common;

use common::{filter, moving_arm, swing};
use rodloop_estimator::covariance::Walk;
use rodloop_estimator::ekf::{difference, CovarianceSteps, Ekf, Sensor};
use rodloop_estimator::material::{Tuning, PARAMETERS};
use rodloop_estimator::observation::Observation;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::V3;
use rodloop_shared::dynamics::AppliedLoads;
use rodloop_shared::sensor::PositionSensor;

const MARKERS: [f64; 5] = [0.1, 0.2, 0.3, 0.4, 0.5];
const DELTA: f64 = 1e-4;
/// The sensor's variance, m² (1 cm).
const VARIANCE: f64 = 1e-4;

/// Filters at material scales `scales`, θ frozen (the sensitivities still propagated).
fn filters(config: &Config, scales: &[[f64; 2]], frame_every: u64) -> Vec<Ekf> {
    let (_, at_rest) = moving_arm(config);
    scales
        .iter()
        .map(|s| {
            let sensor = Sensor {
                markers: Some(MARKERS.to_vec()),
                frame_every,
                latency: 0,
                gyros: None,
            };
            // a gain made once, at tick 0, held to the end; an uncertain shape and a precise
            // sensor, so that the gain corrects (without frames it never acts)
            let mut settings = filter(0, 1000, CovarianceSteps::FewestStable);
            settings.estimate_material = true;
            settings.shape_prior = Some(Walk::Curvatures);
            settings.initial_std = [1e-5, 0.002, 0.002, 0.02];
            settings.measurement_variance = VARIANCE;
            let mut ekf =
                Ekf::with_sensor(config, at_rest.clone(), settings, sensor).expect("valid");
            let frozen = Tuning {
                max_rate: 0.0,
                ..Tuning::default()
            };
            ekf.set_material(*s, frozen);
            ekf
        })
        .collect()
}

/// Runs 600 ticks of the swinging arm, a frame every `frame_every` ticks (`None`: no frames),
/// and returns per parameter the relative error of M against the central difference, for the
/// positions and the velocities, and the difference's size.
fn sensitivity_errors(frame_every: Option<u64>) -> Vec<(f64, f64, f64)> {
    let config = Config::default();
    let (mut plant, _) = moving_arm(&config);
    let grid = plant.model().grid.clone();
    let up = DELTA.exp();
    let down = (-DELTA).exp();
    let mut ekfs = filters(
        &config,
        &[[1.0, 1.0], [up, 1.0], [1.0, up], [down, 1.0], [1.0, down]],
        frame_every.unwrap_or(1),
    );
    let mut camera = PositionSensor::new(VARIANCE, 3).expect("valid");
    let at = Observation::markers(&grid, &MARKERS);
    let mut u = AppliedLoads::zeros(grid.nodes);
    let mut y = vec![V3::zeros(); MARKERS.len()];
    for k in 0..600u64 {
        if frame_every.is_some_and(|e| k % e == 0) {
            at.predict(plant.state(), &mut y);
            camera.perturb(&mut y);
            for e in ekfs.iter_mut() {
                e.update_frame(Some(&y)).expect("positive definite");
            }
        }
        swing(plant.model(), k as f64 * config.sim.dt, &mut u);
        for e in ekfs.iter_mut() {
            e.predict(&u);
        }
        plant.set_applied(&u);
        plant.step();
    }
    let dim = 12 * (grid.nodes - 1);
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    (0..PARAMETERS)
        .map(|j| {
            let (mut a, mut b) = (vec![0.0; dim], vec![0.0; dim]);
            difference(ekfs[1 + j].estimate(), ekfs[0].estimate(), &mut a);
            difference(ekfs[3 + j].estimate(), ekfs[0].estimate(), &mut b);
            let fd: Vec<f64> = a
                .iter()
                .zip(&b)
                .map(|(p, q)| (p - q) / (2.0 * DELTA))
                .collect();
            let m = ekfs[0]
                .material_estimator()
                .expect("estimated")
                .sensitivity(j);
            let err: Vec<f64> = fd.iter().zip(m).map(|(p, q)| p - q).collect();
            let h = dim / 2;
            (
                norm(&err[..h]) / norm(&fd[..h]),
                norm(&err[h..]) / norm(&fd[h..]),
                norm(&fd[..h]),
            )
        })
        .collect()
}

#[test]
fn open_loop_sensitivities_are_the_differences_of_whole_filters() {
    for (j, (p, v, size)) in sensitivity_errors(None).into_iter().enumerate() {
        eprintln!("θ_{j}: positions {p:.2e}, velocities {v:.2e} (|∂p/∂θ| {size:.3} m)");
        // a difference of 0.3 m per unit θ: the test sees a real sensitivity
        assert!(size > 0.05, "θ_{j}: the arm barely depends on it ({size})");
        assert!(
            p < 1e-4 && v < 1e-3,
            "θ_{j}: positions {p:.2e}, velocities {v:.2e}"
        );
    }
}

#[test]
fn sensitivities_through_the_frames_corrections_are_the_differences_of_whole_filters() {
    let open = sensitivity_errors(None);
    for (j, (p, v, size)) in sensitivity_errors(Some(1)).into_iter().enumerate() {
        eprintln!("θ_{j}: positions {p:.2e}, velocities {v:.2e} (|∂p/∂θ| {size:.3} m)");
        // the corrections take a real part of the sensitivity, so a wrong M = W − K H W
        // would show
        assert!(
            size < 0.8 * open[j].2,
            "θ_{j}: the frames barely correct ({size} against {} open loop)",
            open[j].2
        );
        // second order in the corrections (their SO(3) transport, which M neglects), growing
        // with the gain
        assert!(
            p < 2e-3 && v < 1e-2,
            "θ_{j}: positions {p:.2e}, velocities {v:.2e}"
        );
    }
}
