//! The covariance's tick map F against central finite differences of the plant's own tick.
use rodloop_estimator::covariance::Covariance;
use rodloop_estimator::linearization::{linearize, Linearization};
use rodloop_plant::simulator::{AppliedLoads, Simulator};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{RodState, V3};
use rodloop_shared::so3;

fn perturb(x: &RodState, col: usize, eps: f64, m: usize) -> RodState {
    let mut y = x.clone();
    let (block, a, k) = (col / (6 * m), (col % (6 * m)) / 6, col % 6);
    let i = a + 1;
    let mut d = V3::zeros();
    d[k % 3] = eps;
    match (block, k / 3) {
        (0, 0) => y.set_position(i, &(x.position(i) + d)),
        (0, _) => y.set_rotation(i, &(x.rotation(i) * so3::exp(&d))),
        (_, 0) => y.set_velocity(i, &(x.velocity(i) + d)),
        _ => y.set_angular_velocity(i, &(x.angular_velocity(i) + d)),
    }
    y
}

/// x_a ⊖ x_b in the error-state coordinates.
fn difference(a: &RodState, b: &RodState, m: usize) -> Vec<f64> {
    let mut out = vec![0.0; 12 * m];
    rodloop_estimator::ekf::difference(a, b, &mut out);
    out
}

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
    let base = step(&x);
    let eps = 1e-7;
    let (mut worst, mut scale) = (vec![0.0f64; 4], vec![0.0f64; 4]);
    for col in 0..12 * m {
        let plus = difference(&step(&perturb(&x, col, eps, m)), &base, m);
        let minus = difference(&step(&perturb(&x, col, -eps, m)), &base, m);
        for row in 0..12 * m {
            let fd = (plus[row] - minus[row]) / (2.0 * eps);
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
