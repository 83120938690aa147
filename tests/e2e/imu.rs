//! IMUs end to end (`sensor.imus`): the simulated gyro against the plant's own state, the
//! filter fusing it against the same run without it, and bad input refused with one line and
//! exit code 2.
use rodloop_runtime::closed_loop::SingleLoop;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{Grid, V3};
use rodloop_shared::grids::Place;
use std::ops::ControlFlow;
use std::process::Command;

fn config(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::load(None, &sets).expect("valid configuration")
}

/// The RMS over the run's second half of the error of the estimate's angular velocity at
/// arclength `s` against the plant's (the truth's own, interpolated as the sensor does), and
/// the IMU frames the estimator took.
fn rate_error_at(sets: &[&str], s: f64) -> (f64, u64) {
    let c = config(sets);
    let mut l = SingleLoop::new(&c).expect("the loop starts");
    let plant = Place::on(&l.driver.simulator().model().grid, s);
    let model = c.model_rod();
    let est = Place::on(&Grid::new(model.length, model.nodes), s);
    let half = c.ticks() / 2;
    let (mut sum, mut n, mut imus) = (0.0, 0u64, 0u64);
    l.run(|l, t| {
        imus += l.imu_framed as u64;
        if t.k >= half {
            let x = l.driver.simulator().state();
            let truth = plant.lerp(&x.angular_velocity(plant.a), || {
                x.angular_velocity(plant.a + 1)
            });
            let e = l.estimator.as_ref().expect("an estimator").ekf().estimate();
            let w: V3 = est.lerp(&e.angular_velocity(est.a), || e.angular_velocity(est.a + 1));
            sum += (truth - w).norm_squared();
            n += 1;
        }
        ControlFlow::Continue(())
    })
    .expect("the run completes");
    ((sum / n as f64).sqrt(), imus)
}

/// An arm that starts turning (a spin of 2 rad/s about the base's x axis) while the estimate
/// starts at rest, uncertain in ω (3 rad/s), seen by five markers at 100 Hz, with the dense
/// covariance: a tip IMU's gyro (0.01 rad/s/√Hz at 500 Hz) brings the tip's rate error down
/// to under half — the plant's own ω against the estimate's, not one output against another.
#[test]
fn a_tip_gyro_brings_the_tips_rate_error_down() {
    let base = [
        "sim.duration=1",
        "sensor.markers=5",
        "sensor.rate_hz=100",
        "sim.initial_spin=[2, 0, 0]",
        "estimator.initial_std_w=3",
        "estimator.covariance=\"dense\"",
        "estimator.gain_delay=0",
    ];
    let (without, none) = rate_error_at(&base, 0.5);
    let mut with_imu = base.to_vec();
    with_imu.extend([
        "sensor.imus=[0.5]",
        "sensor.imu_rate_hz=500",
        "sensor.gyro_noise=0.01",
    ]);
    let (with, frames) = rate_error_at(&with_imu, 0.5);
    eprintln!("tip ε_ω RMS: without the IMU {without:.3} rad/s, with it {with:.3} rad/s");
    assert_eq!(none, 0);
    // 500 Hz over 1 s: a sample every 10 ticks from tick 0 to 5000
    assert_eq!(frames, 501);
    assert!(with < 0.5 * without, "with {with}, without {without}");
}

fn rodloop(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .args(args)
        .output()
        .expect("rodloop starts")
}

/// Bad IMU settings: one line on stderr naming the key and what is accepted, exit code 2,
/// nothing written.
#[test]
fn bad_imu_input_is_refused_with_one_line() {
    let out = std::env::temp_dir().join(format!("rodloop-imu-bad-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let dir = out.to_str().expect("a UTF-8 path");
    for (sets, key, mode) in [
        (vec!["sensor.imus=[0.7]"], "sensor.imus", "single"),
        (vec!["sensor.imus=[0.5, \"tip\"]"], "sensor.imus", "single"),
        (
            vec!["sensor.imus=[0.5]", "sensor.imu_rate_hz=300"],
            "sensor.imu_rate_hz",
            "single",
        ),
        (
            vec![
                "sensor.imus=[0.5]",
                "sensor.rate_hz=100",
                "sensor.imu_rate_hz=40",
            ],
            "sensor.imu_rate_hz",
            "single",
        ),
        (vec!["sensor.gyro_noise=0"], "sensor.gyro_noise", "single"),
        (
            vec!["sensor.gyro_bias_walk=-1"],
            "sensor.gyro_bias_walk",
            "single",
        ),
        (vec!["sensor.imus=[0.5]"], "sensor.imus", "multi"),
    ] {
        let mut args = vec![
            "run",
            "--mode",
            mode,
            "--set",
            "sim.duration=0.01",
            "--out",
            dir,
        ];
        for s in &sets {
            args.extend(["--set", s]);
        }
        let o = rodloop(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{sets:?}: {err}");
        assert_eq!(err.lines().count(), 1, "{sets:?}: {err}");
        assert!(
            err.contains(key) && err.contains("accepted"),
            "{sets:?}: {err}"
        );
        assert!(!out.exists(), "{sets:?}: {dir} written");
    }
}
