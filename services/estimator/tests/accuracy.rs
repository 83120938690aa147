//! The filter earns its keep: on the simulated rod, moving under gravity and a swinging
//! distributed force, with position noise of covariance 0.02 m² per axis (the paper's
//! "N(0, 0.02 I)"), the estimate's position error is far below the raw measurement's and its
//! velocity, rotation and angular-velocity errors stay bounded. Fixed seed.
mod common;

use rodloop_estimator::ekf::{CovarianceSteps, Ekf};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::V3;
use rodloop_shared::dynamics::AppliedLoads;
use rodloop_shared::sensor::PositionSensor;
use rodloop_shared::so3;

#[test]
fn estimation_error_is_ten_times_below_the_measurement_noise() {
    let config = Config::default();
    let n = config.rod.nodes;
    // The filter starts from the undeformed arm at rest ("precise initial estimates", paper
    // section V) while the true arm is already moving: a smooth bending velocity it must learn.
    let (mut plant, at_rest) = common::moving_arm(&config);
    // The prior covers that (`common::filter`): the sequential exact filter.
    let settings = common::filter(0, 1, CovarianceSteps::Plant);
    let mut ekf = Ekf::new(&config, at_rest, settings).expect("valid config");
    let mut sensor = PositionSensor::new(0.02, 2026).expect("valid variance");
    let mut u = AppliedLoads::zeros(n);
    let mut y = vec![V3::zeros(); n];
    let ticks = 5_000; // 1 s
    let (mut sq_est, mut sq_raw, mut count) = (0.0, 0.0, 0usize);
    let mut worst = [0.0f64; 3]; // v, R, ω after 0.5 s
    let mut early = [0.0f64; 3]; // the same over 0.5–0.75 s
    let mut late = [0.0f64; 3]; // and over the last 0.25 s
    let start = std::time::Instant::now();
    for k in 0..ticks {
        let t = k as f64 * config.sim.dt;
        let truth = plant.state().clone();
        sensor.measure(&truth, &mut y);
        ekf.update(&y).expect("filter stays positive definite");
        let x = ekf.estimate();
        if std::env::var("TRACE").is_ok() && k % 250 == 0 {
            let (mut ev, mut ew, mut ep, mut er) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
            let mut at = 0;
            for i in 1..n {
                ep = ep.max((x.position(i) - truth.position(i)).norm());
                let e = (x.velocity(i) - truth.velocity(i)).norm();
                if e > ev {
                    ev = e;
                    at = i;
                }
                ew = ew.max((x.angular_velocity(i) - truth.angular_velocity(i)).norm());
                er = er.max(so3::angle(&(x.rotation(i).transpose() * truth.rotation(i))));
            }
            eprintln!("t {t:.3} ε_p {ep:.3e} ε_R {er:.3e} ε_v {ev:.3e} (node {at}) ε_w {ew:.3e}");
        }
        if t >= 0.5 {
            for i in 1..n {
                sq_est += (x.position(i) - truth.position(i)).norm_squared();
                sq_raw += (y[i] - truth.position(i)).norm_squared();
                count += 1;
                let e = [
                    (x.velocity(i) - truth.velocity(i)).norm(),
                    so3::angle(&(x.rotation(i).transpose() * truth.rotation(i))),
                    (x.angular_velocity(i) - truth.angular_velocity(i)).norm(),
                ];
                for c in 0..3 {
                    worst[c] = worst[c].max(e[c]);
                    if t < 0.75 {
                        early[c] = early[c].max(e[c]);
                    }
                    if t >= 0.75 {
                        late[c] = late[c].max(e[c]);
                    }
                }
            }
        }
        // a swinging distributed force, known to the filter as the command
        common::swing(ekf.model(), t, &mut u);
        plant.set_applied(&u);
        plant.step();
        ekf.predict(&u);
    }
    let (rms_est, rms_raw) = (
        (sq_est / count as f64).sqrt(),
        (sq_raw / count as f64).sqrt(),
    );
    eprintln!(
        "RMS position error {rms_est:.4e} m vs raw {rms_raw:.4e} m (ratio {:.1}); max errors after 0.5 s: \
         v {:.3e} m/s, R {:.3e} rad, ω {:.3e} rad/s; {:.0} µs per tick",
        rms_raw / rms_est,
        worst[0],
        worst[1],
        worst[2],
        start.elapsed().as_secs_f64() * 1e6 / ticks as f64
    );
    assert!(rms_raw / rms_est >= 10.0, "{rms_est} vs {rms_raw}");
    // bounded: small against the motion (tip speeds ≈ 0.5 m/s, rotations ≈ 0.2 rad) and not
    // growing from the first to the second half of the window
    assert!(
        worst[0] < 0.3 && worst[1] < 0.05 && worst[2] < 6.0,
        "{worst:?}"
    );
    for c in 0..3 {
        assert!(
            late[c] < 1.5 * early[c],
            "error {c} grows: {} -> {}",
            early[c],
            late[c]
        );
    }
}
