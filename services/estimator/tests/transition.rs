//! The covariance's tick map F against central finite differences of the plant's own tick.
use rodloop_estimator::covariance::Covariance;
use rodloop_estimator::ekf::jacobian_by_differences;
use rodloop_estimator::linearization::{linearize, Linearization};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::RodState;
use rodloop_shared::dynamics::{AppliedLoads, Simulator};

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
        // 𝒜 frozen over the tick and a first-order drift: O(dt·|ẋ|) relative
        assert!(
            worst[k] < 1e-3 * scale[k],
            "rows {k}: {} of {}",
            worst[k],
            scale[k]
        );
    }
}

/// The largest |entry| of a − b over the largest |entry| of b.
fn relative_max(a: &faer::Mat<f64>, b: &nalgebra::DMatrix<f64>) -> f64 {
    let (mut worst, mut scale) = (0.0f64, 0.0f64);
    for c in 0..b.ncols() {
        for r in 0..b.nrows() {
            worst = worst.max((a[(r, c)] - b[(r, c)]).abs());
            scale = scale.max(b[(r, c)].abs());
        }
    }
    worst / scale
}

/// A refresh interval of the dense every-k form: P⁻ = F P Fᵀ from P = I (Q = 0) is J Jᵀ, J the
/// k-tick map of the estimator's own tick with the command held, by central differences. The
/// form linearizes each tick at the mean predicted from the refresh tick; one linearization
/// at the refresh tick alone (`Covariance::predict` with k ticks of sub-steps) misses J over an
/// interval in which the arm turns (docs/decisions/0008-every-k-linearized-per-tick.md).
#[test]
fn a_refresh_interval_matches_finite_differences_of_its_k_ticks() {
    use rodloop_estimator::form::{predict_dense_interval, IntervalScratch};
    let mut config = Config::default();
    // the arm turning about its base at 3 rad/s, under a load: its linearization moves
    config.sim.initial_spin = [0.0, 3.0, 0.0];
    let n = config.rod.nodes;
    let m = n - 1;
    let mut plant = Simulator::new(&config).expect("valid config");
    let mut u = AppliedLoads::zeros(n);
    for i in 1..n {
        let s = plant.model().grid.s(i);
        u.set(
            i,
            &rodloop_shared::cosserat::V3::new(0.0, 2.0 * s, 0.5 * s),
            &rodloop_shared::cosserat::V3::new(0.0, 0.0, 0.2),
        );
    }
    plant.set_applied(&u);
    for _ in 0..500 {
        plant.step();
    }
    let x = plant.state().clone();
    let (h, substeps) = (plant.bound().h, plant.bound().substeps);
    for ticks in [10u32, 50] {
        let mut sim = Simulator::new(&config).expect("valid config");
        let mut k_ticks = |s: &RodState| {
            sim.load_state(s);
            sim.set_applied(&u);
            for _ in 0..ticks {
                sim.step();
            }
            sim.state().clone()
        };
        let j = jacobian_by_differences(&x, 1e-7, &mut k_ticks);
        let jjt = &j * j.transpose();
        let mut chain = Covariance::new(m, [1.0; 4]);
        let mut scratch = IntervalScratch::new(Simulator::new(&config).expect("valid config"));
        let point = (plant.model(), &x, &u, [1.0, 1.0]);
        predict_dense_interval(
            &mut chain,
            point,
            &mut scratch,
            (h, substeps),
            ticks,
            (0.0, 0.0),
        );
        let mut once = Covariance::new(m, [1.0; 4]);
        let mut lin = Linearization::new(n);
        linearize(plant.model(), &x, &u, &mut lin);
        once.predict(&lin, h, substeps * ticks, (0.0, 0.0));
        let (along, held) = (relative_max(&chain.p, &jjt), relative_max(&once.p, &jjt));
        eprintln!(
            "{ticks} ticks: |P⁻ − J Jᵀ| / |J Jᵀ|: along the predicted mean {along:.3e}, \
             linearized once {held:.3e}"
        );
        // each tick's 𝒜 is frozen over the tick (O(dt·|ẋ|), above), so the chain is held to
        // that; one linearization's error grows with the interval
        assert!(along < 1e-3, "{ticks} ticks: {along}");
        assert!(along < 0.3 * held, "{ticks} ticks: {along} against {held}");
    }
}
