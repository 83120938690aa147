//! The covariance's tick map F against central finite differences of the plant's own tick.
use rodloop_estimator::covariance::Covariance;
use rodloop_estimator::ekf::jacobian_by_differences;
use rodloop_estimator::linearization::{linearize, Linearization};
use rodloop_plant::simulator::{AppliedLoads, Simulator};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::RodState;

#[test]
fn the_tick_map_matches_finite_differences_of_the_plant() {
    let config = Config::default();
    let n = config.rod.nodes;
    let m = n - 1;
    let mut plant = Simulator::new(&config).expect("valid config");
    let u = AppliedLoads::zeros(n);
    for _ in 0..2000 {
        plant.step(); // a rod swinging under gravity
    }
    let x = plant.state().clone();
    let mut lin = Linearization::new(n);
    linearize(plant.model(), &x, &u, &mut lin);
    let mut cov = Covariance::new(m, [1.0; 4]);
    let mut f = faer::Mat::zeros(1, 1);
    cov.transition(&lin, plant.bound().h, plant.bound().substeps, &mut f);
    let mut sim = Simulator::new(&config).expect("valid config");
    let mut step = |s: &RodState| {
        sim.load_state(s);
        sim.step();
        sim.state().clone()
    };
    let fd = jacobian_by_differences(&x, 1e-7, &mut step);
    let (mut worst, mut scale) = (vec![0.0f64; 4], vec![0.0f64; 4]);
    for col in 0..12 * m {
        for row in 0..12 * m {
            let fd = fd[(row, col)];
            let kind = 2 * (row / (6 * m)) + (row % 6) / 3; // p, η, v, ω rows
            worst[kind] = worst[kind].max((f[(row, col)] - fd).abs());
            scale[kind] = scale[kind].max(fd.abs());
        }
    }
    for k in 0..4 {
        eprintln!(
            "rows {}: worst |F − FD| {:.3e}, largest entry {:.3e}, relative {:.3e}",
            ["p", "η", "v", "ω"][k],
            worst[k],
            scale[k],
            worst[k] / scale[k]
        );
        // 𝒜 frozen over the tick and a first-order drift: O(dt·|ẋ|) relative, measured ≈ 2e-4
        assert!(
            worst[k] < 1e-3 * scale[k],
            "rows {k}: {} of {}",
            worst[k],
            scale[k]
        );
    }
}
