//! The plant's step allocates nothing after start-up, at every grid size and on both paths of
//! the rotation update (series and libm), with gravity, damping and applied loads.
use rodloop_bench::alloc_count::{counting_active, thread_allocations, CountingAllocator};
use rodloop_shared::config::{Config, ControlLaw};
use rodloop_shared::cosserat::V3;
use rodloop_shared::driver::Driver;
use rodloop_shared::dynamics::{AppliedLoads, Simulator};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// The counter is process-wide: tests that count take turns.
static COUNTING: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn stepping_allocates_nothing() {
    let _turn = COUNTING.lock().unwrap_or_else(|e| e.into_inner());
    assert!(
        counting_active(),
        "the counting allocator must be installed"
    );
    for nodes in [21usize, 41, 81] {
        let mut c = Config::default();
        c.rod.nodes = nodes;
        c.rod.damping = 0.5;
        let mut sim = Simulator::new(&c).expect("valid config");
        let mut applied = AppliedLoads::zeros(nodes);
        applied.moment[2][nodes - 1] = 0.3;
        applied.force[0][nodes / 2] = 1.0;
        sim.set_applied(&applied);
        // A fast spin at the tip sends the rotation update down its libm path too.
        let mut st = sim.state().clone();
        st.set_angular_velocity(nodes - 1, &V3::new(0.0, 0.0, 5000.0));
        sim.set_state(st);
        sim.step();
        let before = thread_allocations();
        for _ in 0..500 {
            sim.step();
        }
        assert_eq!(
            thread_allocations() - before,
            0,
            "{nodes} nodes: allocations in 500 ticks"
        );
    }
}

#[test]
fn the_filter_and_the_controller_allocate_nothing_per_tick() {
    let _turn = COUNTING.lock().unwrap_or_else(|e| e.into_inner());
    use rodloop_controller::tracking::{Controller, Gains};
    use rodloop_controller::trajectory::{ArcTrajectory, Profile, Shape};
    use rodloop_estimator::ekf::{Ekf, FilterSettings};
    let config = Config::default();
    let n = config.rod.nodes;
    let mut plant = Simulator::new(&config).expect("valid config");
    let settings = FilterSettings {
        measurement_variance: 0.02,
        process_noise: (0.0, 0.0),
        initial_std: [1e-6, 1e-6, 0.1, 0.1],
        shape_prior: None,
        gain_delay: 0,
        // the multi-rate form inline: refresh ticks and the ticks between both allocation-free
        gain_every: 2,
        covariance_steps: rodloop_estimator::ekf::CovarianceSteps::FewestStable,
        covariance_core: None,
        covariance: rodloop_estimator::form::CovarianceKind::Dense,
        estimate_material: false,
        catch_up_ticks: 0,
    };
    let mut ekf = Ekf::new(&config, plant.state().clone(), settings).expect("valid config");
    let tr = ArcTrajectory {
        shape: Shape::Swing,
        profile: Profile::Tapered,
        length: 0.5,
        amplitude: 2.0,
        period: 2.0,
        offset: 1.0,
        phase: 0.0,
        switch: None,
    };
    let mut ctl =
        Controller::new(&config, tr, Gains::uniform(n, 1.0, 2.0, 1.0, 2.0)).expect("valid config");
    // the default law (the reference feedforward) drives the plant; the paper's law runs beside it
    let mut paper = config.clone();
    paper.control.law = ControlLaw::Paper;
    let mut ctl_paper =
        Controller::new(&paper, tr, Gains::uniform(n, 1.0, 2.0, 1.0, 2.0)).expect("valid config");
    let mut u_paper = AppliedLoads::zeros(n);
    let mut u = AppliedLoads::zeros(n);
    let mut y = vec![V3::zeros(); n];
    let mut tick = |plant: &mut Simulator,
                    ekf: &mut Ekf,
                    ctl: &mut Controller,
                    u: &mut AppliedLoads,
                    y: &mut Vec<V3>| {
        for i in 0..n {
            y[i] = plant.state().position(i) + V3::new(0.01, -0.02, 0.005);
        }
        ekf.update(y).expect("SPD");
        ctl.step(ekf.estimate(), plant.time(), u);
        ctl_paper.step(ekf.estimate(), plant.time(), &mut u_paper);
        plant.set_applied(u);
        plant.step();
        ekf.predict(u);
    };
    tick(&mut plant, &mut ekf, &mut ctl, &mut u, &mut y);
    let before = thread_allocations();
    for _ in 0..20 {
        tick(&mut plant, &mut ekf, &mut ctl, &mut u, &mut y);
    }
    assert_eq!(
        thread_allocations() - before,
        0,
        "allocations in 20 closed-loop ticks (both laws)"
    );
}

#[test]
fn the_role_steps_over_blocks_allocate_nothing_per_tick() {
    // what each role process runs per tick (and --mode single): driver, estimator, controller
    let _turn = COUNTING.lock().unwrap_or_else(|e| e.into_inner());
    use rodloop_controller::role::ControllerRole;
    use rodloop_estimator::role::EstimatorRole;
    use rodloop_plant::driver::SimDriver;
    use rodloop_shared::blocks::{boxed, Command, Estimate, Imu, Measurement, Truth};
    // the paper's run, and a real arm's: the plant on its own grid (the loads mapped onto it),
    // a camera's markers at 1 kHz, 2 ms late (the filter steps back and forth)
    let realistic = Config::load(
        None,
        &[
            "rod.nodes=41".into(),
            "sensor.markers=5".into(),
            "sensor.rate_hz=1000".into(),
            "sensor.latency_ms=2".into(),
        ],
    )
    .expect("valid");
    // and a controller that predicts over a command delay (its model, its commands kept)
    let delayed = Config::load(None, &["link.delay_ticks=2".into()]).expect("valid");
    // and IMUs: two, a sample every tick, their gyros fused with each late frame
    let mut imus = realistic.clone();
    imus.sensor.imus = vec![0.25, 0.5];
    imus.sensor.imu_rate_hz = 5000.0;
    for config in [Config::default(), realistic, delayed, imus] {
        let mut driver = SimDriver::new(&config).expect("valid config");
        let mut estimator = EstimatorRole::new(&config).expect("valid config");
        let mut controller = ControllerRole::new(&config).expect("valid config");
        let (mut m, mut t) = (boxed::<Measurement>(), boxed::<Truth>());
        let (mut e, mut c) = (boxed::<Estimate>(), boxed::<Command>());
        let mut imu = boxed::<Imu>();
        let mut k = 0;
        let mut tick = || {
            let framed = driver.measure(k, &mut m).expect("a frame");
            if driver.imu(k, &mut imu).expect("an IMU frame") {
                estimator.take_imu(k, &imu).expect("the configured IMUs");
            }
            driver.truth(k, &mut t).expect("the truth");
            estimator
                .update(k, framed.then_some(&*m), &mut e)
                .expect("SPD");
            controller.command(&e, &mut c).expect("a good estimate");
            driver.apply(Some(&c)).expect("finite");
            estimator.predict(Some(&c));
            k += 1;
        };
        // past the first late frame: every path of a tick has run once
        for _ in 0..30 {
            tick();
        }
        let before = thread_allocations();
        for _ in 0..20 {
            tick();
        }
        assert_eq!(
            thread_allocations() - before,
            0,
            "allocations in 20 role ticks (plant {} nodes)",
            config.rod.nodes
        );
    }
}

#[test]
fn the_sparse_covariance_allocates_nothing_per_refresh() {
    // what the covariance thread runs per refresh with estimator.covariance = "sparse"
    let _turn = COUNTING.lock().unwrap_or_else(|e| e.into_inner());
    use rodloop_estimator::covariance::{Covariance, Gain};
    use rodloop_estimator::form::{CovarianceForm, CovarianceKind, IntervalScratch};
    for nodes in [21usize, 41] {
        let mut c = Config::default();
        c.rod.nodes = nodes;
        let sim = Simulator::new(&c).expect("valid config");
        let mut scratch = IntervalScratch::new(Simulator::new(&c).expect("valid config"));
        let u = AppliedLoads::zeros(nodes);
        let kind = CovarianceKind::Subspace { control_nodes: 15 };
        let prior = Covariance::new(nodes - 1, [1e-3, 1e-3, 0.3, 1.0]);
        let mut form = CovarianceForm::new(kind, prior);
        let mut theirs: Gain = form.new_gain();
        let innovation = vec![0.01; 3 * (nodes - 1)];
        let mut cycle = |form: &mut CovarianceForm, scratch: &mut IntervalScratch| {
            let point = (sim.model(), sim.state(), &u, [1.0, 1.0]);
            form.predict_interval(point, scratch, (2e-4, 1), 10, (1e-3, 1e-1));
            form.factor_interval(0.02, 10).expect("SPD");
            form.swap_gain(&mut theirs);
            form.downdate_interval(0.02, 10).expect("SPD");
            std::hint::black_box(theirs.correction(&innovation));
        };
        cycle(&mut form, &mut scratch);
        let before = thread_allocations();
        for _ in 0..5 {
            cycle(&mut form, &mut scratch);
        }
        assert_eq!(
            thread_allocations() - before,
            0,
            "{nodes} nodes: allocations in 5 refreshes"
        );
    }
}
