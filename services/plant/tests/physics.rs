//! The simulator against independent physical references, with the paper's rod
//! (L 0.5 m, r 0.02 m, ρ 2000 kg/m³, E 0.03 GPa, G 0.01 GPa):
//! large-deflection statics, beam/bar/shaft frequencies, energy conservation, SO(3) invariants.

use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{RodModel, V3};
use rodloop_shared::dynamics::natural_frequencies;
use rodloop_shared::dynamics::{Simulator, STABILITY_SAFETY};
use rodloop_shared::so3;
use std::f64::consts::PI;

fn config(nodes: usize) -> Config {
    let mut c = Config::default();
    c.rod.nodes = nodes;
    c
}

/// Tip sag of the clamped rod under transverse gravity, settled with viscous damping.
fn static_sag(nodes: usize) -> (f64, f64) {
    sag_of(config(nodes))
}

fn sag_of(mut c: Config) -> (f64, f64) {
    c.rod.damping = 20.0; // ζ ≈ 0.6 on the first bending mode (ω₁ ≈ 17 rad/s)
    let mut sim = Simulator::new(&c).expect("valid config");
    for _ in 0..15_000 {
        sim.step();
    }
    let n = sim.model().grid.nodes;
    let speed = (0..n)
        .map(|i| sim.state().velocity(i).norm())
        .fold(0.0, f64::max);
    (sim.tip().y, speed)
}

#[test]
fn cantilever_sag_matches_large_deflection_statics() {
    // −0.0509 m: large-deflection Cosserat statics of the paper's rod under g = 9.81 m/s²
    // transverse (linear Euler–Bernoulli qL⁴/8EI gives −0.0511 m).
    let reference = -0.0509;
    let (sag21, speed21) = static_sag(21);
    assert!(speed21 < 1e-6, "not settled: {speed21} m/s");
    assert!(
        ((sag21 - reference) / reference).abs() < 0.05,
        "21 nodes: {sag21}"
    );
    let (sag81, _) = static_sag(81);
    eprintln!("sag: 21 nodes {sag21:.6} m, 81 nodes {sag81:.6} m (reference {reference})");
    assert!(
        ((sag81 - reference) / reference).abs() < 0.015,
        "81 nodes: {sag81}"
    );
    // The linear beam value is an upper bound of the magnitude: shortening of the moment arm.
    let linear = {
        let c = Config::default().rod;
        let area = PI * c.radius.powi(2);
        let inertia = PI * c.radius.powi(4) / 4.0;
        -c.density * area * 9.81 * c.length.powi(4) / (8.0 * c.youngs_modulus * inertia)
    };
    assert!(
        (linear + 0.0511).abs() < 1e-4 && sag81 > linear,
        "{sag81} vs linear {linear}"
    );
}

/// Frequency of a sampled signal from its zero crossings (linear interpolation).
fn frequency(t: &[f64], x: &[f64]) -> f64 {
    let mean = x.iter().sum::<f64>() / x.len() as f64;
    let mut crossings = Vec::new();
    for k in 1..x.len() {
        let (a, b) = (x[k - 1] - mean, x[k] - mean);
        if a == 0.0 || a.signum() != b.signum() {
            crossings.push(t[k - 1] + (t[k] - t[k - 1]) * a / (a - b));
        }
    }
    assert!(
        crossings.len() >= 5,
        "too few crossings: {}",
        crossings.len()
    );
    let span = crossings[crossings.len() - 1] - crossings[0];
    0.5 * (crossings.len() - 1) as f64 / span
}

/// Run a free, undamped, weightless rod started with velocities `init` and record `probe`.
fn free_vibration(
    nodes: usize,
    seconds: f64,
    init: impl Fn(f64, &mut V3, &mut V3),
    probe: impl Fn(&Simulator) -> f64,
) -> f64 {
    let mut c = config(nodes);
    c.sim.gravity = [0.0; 3];
    let mut sim = Simulator::new(&c).expect("valid config");
    let mut st = sim.state().clone();
    for i in 1..nodes {
        let (mut v, mut w) = (V3::zeros(), V3::zeros());
        init(sim.model().grid.s(i), &mut v, &mut w);
        st.set_velocity(i, &v);
        st.set_angular_velocity(i, &w);
    }
    sim.set_state(st);
    let ticks = (seconds / c.sim.dt).round() as usize;
    let (mut t, mut x) = (Vec::with_capacity(ticks), Vec::with_capacity(ticks));
    for _ in 0..ticks {
        sim.step();
        t.push(sim.time());
        x.push(probe(&sim));
    }
    frequency(&t, &x)
}

#[test]
fn first_bending_frequency_matches_timoshenko() {
    // Euler–Bernoulli cantilever mode shape, βL = 1.8751 (Rao, Vibration of Continuous Systems,
    // 2007, §11.5); bending in the yz-plane rotates the section about x by −∂v_y/∂s.
    let l: f64 = 0.5;
    let beta = 1.875_104_07 / l;
    let sigma = ((beta * l).cosh() + (beta * l).cos()) / ((beta * l).sinh() + (beta * l).sin());
    let f = free_vibration(
        21,
        2.0,
        |s, v, w| {
            let x = beta * s;
            v.y = 0.01 * (x.cosh() - x.cos() - sigma * (x.sinh() - x.sin()));
            w.x = -0.01 * beta * (x.sinh() + x.sin() - sigma * (x.cosh() - x.cos()));
        },
        |sim| sim.tip().y,
    );
    eprintln!("first bending frequency {f:.4} Hz");
    // Timoshenko first frequency of the paper's rod: 2.73 Hz (Euler–Bernoulli 2.74 Hz).
    assert!((f / 2.73 - 1.0).abs() < 0.03, "bending {f} Hz");
}

#[test]
fn axial_and_torsional_frequencies_match_the_wave_equation() {
    // Fixed–free bar and shaft: f₁ = c/(4L), c = √(E/ρ) axial (61.2 Hz), √(G/ρ) torsion (35.4 Hz).
    let l = 0.5;
    let axial = free_vibration(
        21,
        0.2,
        |s, v, _| v.z = 0.01 * (PI * s / (2.0 * l)).sin(),
        |sim| sim.tip().z,
    );
    let c_axial = (0.03e9f64 / 2000.0).sqrt() / (4.0 * l);
    assert!((c_axial - 61.2).abs() < 0.1);
    assert!(
        (axial / c_axial - 1.0).abs() < 0.05,
        "axial {axial} Hz vs {c_axial}"
    );
    let torsion = free_vibration(
        21,
        0.3,
        |s, _, w| w.z = 1.0 * (PI * s / (2.0 * l)).sin(),
        |sim| {
            let r = sim.state().rotation(sim.model().grid.nodes - 1);
            r[(1, 0)].atan2(r[(0, 0)])
        },
    );
    let c_torsion = (0.01e9f64 / 2000.0).sqrt() / (4.0 * l);
    assert!((c_torsion - 35.4).abs() < 0.1);
    eprintln!(
        "axial {axial:.3} Hz (wave {c_axial:.3}), torsion {torsion:.3} Hz (wave {c_torsion:.3})"
    );
    assert!(
        (torsion / c_torsion - 1.0).abs() < 0.05,
        "torsion {torsion} Hz vs {c_torsion}"
    );
}

/// A large bent-and-twisted motion: bending in two planes, twist and stretch at once.
fn bent_and_twisted(c: &Config) -> Simulator {
    let mut sim = Simulator::new(c).expect("valid config");
    let mut st = sim.state().clone();
    let l = c.rod.length;
    for i in 1..c.rod.nodes {
        let x = sim.model().grid.s(i) / l;
        st.set_velocity(i, &V3::new(2.0 * x * x, -1.5 * x * x, 0.3 * x));
        st.set_angular_velocity(i, &V3::new(3.0 * x, 4.0 * x, 20.0 * x));
    }
    sim.set_state(st);
    sim
}

#[test]
fn undamped_energy_is_conserved_and_rotations_stay_on_so3() {
    let mut c = config(21);
    c.sim.gravity = [0.0; 3];
    let mut sim = bent_and_twisted(&c);
    let e0 = sim.energy().total();
    assert!(e0 > 0.1, "the test motion must be energetic: {e0} J");
    let base_p = sim.state().position(0);
    let base_r = sim.state().rotation(0);
    let mut worst = 0.0f64;
    let mut max_elastic = 0.0f64;
    for tick in 1..=100_000u32 {
        sim.step();
        if tick <= 50_000 && tick % 10 == 0 {
            let e = sim.energy();
            worst = worst.max((e.total() - e0).abs() / e0);
            max_elastic = max_elastic.max(e.elastic / e0);
        }
    }
    assert!(
        max_elastic > 0.3,
        "energy must slosh between kinetic and elastic: {max_elastic}"
    );
    assert!(worst < 1e-3, "energy drift over 10 s: {worst:e}");
    eprintln!("energy: E0 {e0:.4} J, worst relative drift {worst:.3e}, elastic share up to {max_elastic:.2}");
    let n = c.rod.nodes;
    let ortho = (0..n)
        .map(|i| so3::orthonormality_error(&sim.state().rotation(i)))
        .fold(0.0, f64::max);
    eprintln!("orthonormality error after 1e5 ticks {ortho:.3e}");
    assert!(ortho < 1e-12, "R left SO(3) by {ortho:e} after 1e5 ticks");
    assert_eq!(sim.state().position(0), base_p, "the clamped base moved");
    assert_eq!(sim.state().rotation(0), base_r, "the clamped base rotated");
    assert!(sim.state().is_finite());
}

#[test]
fn finer_grids_stay_stable_from_a_bent_and_twisted_start() {
    // The same large motion at 41 and 81 nodes (3 and 6 sub-steps per tick): bounded, energy kept.
    for nodes in [41usize, 81] {
        let mut c = config(nodes);
        c.sim.gravity = [0.0; 3];
        let mut sim = bent_and_twisted(&c);
        let e0 = sim.energy().total();
        let mut worst = 0.0f64;
        for tick in 1..=5_000u32 {
            sim.step();
            if tick % 50 == 0 {
                worst = worst.max((sim.energy().total() - e0).abs() / e0);
            }
        }
        assert!(sim.state().is_finite(), "{nodes} nodes diverged");
        assert!(
            worst < 1e-3,
            "{nodes} nodes: energy drift {worst:e} over 1 s"
        );
    }
}

#[test]
fn damping_dissipates_energy_at_the_configured_rate() {
    // Force density −c ρA v and moment −c ρJ ω on a free linear vibration: every mode's energy
    // decays as exp(−c t).
    let mut c = config(21);
    c.sim.gravity = [0.0; 3];
    c.rod.damping = 5.0;
    let mut sim = Simulator::new(&c).expect("valid config");
    let mut st = sim.state().clone();
    for i in 1..21 {
        let s = sim.model().grid.s(i);
        st.set_velocity(i, &V3::new(0.0, 0.0, 0.01 * (PI * s / 1.0).sin()));
    }
    sim.set_state(st);
    let e0 = sim.energy().total();
    let ticks = 2_000; // 0.4 s: 24 axial periods, so the kinetic/elastic phase averages out
    for _ in 0..ticks {
        sim.step();
    }
    let ratio = sim.energy().total() / e0;
    let expected = (-5.0 * ticks as f64 * c.sim.dt).exp();
    eprintln!("damped energy ratio {ratio:.5} vs exp(-ct) {expected:.5}");
    assert!(
        (ratio / expected - 1.0).abs() < 0.03,
        "decay {ratio} vs {expected}"
    );
}

#[test]
fn the_stable_step_is_the_discrete_axial_wave_limit() {
    // A fixed–free chain of M = N−1 equal masses with a half-mass tip is half of a fixed–fixed
    // chain of 2M: ω_max = (2c/ds) sin((2M−1)π/(4M)), c = √(E/ρ).
    for nodes in [21usize, 41, 81] {
        let c = config(nodes);
        let sim = Simulator::new(&c).expect("valid config");
        let m = (nodes - 1) as f64;
        let ds = 0.5 / m;
        let wave =
            2.0 * (0.03e9f64 / 2000.0).sqrt() / ds * ((2.0 * m - 1.0) * PI / (4.0 * m)).sin();
        let b = sim.bound();
        assert!(
            (b.omega_max / wave - 1.0).abs() < 5e-3,
            "{nodes}: {} vs {wave}",
            b.omega_max
        );
        assert!(b.h <= STABILITY_SAFETY * b.h_limit * (1.0 + 1e-12));
    }
    // The paper's tick at 21 nodes is at 98 % of the limit; the simulator sub-steps it.
    let sim = Simulator::new(&config(21)).expect("valid config");
    assert!((2e-4 / sim.bound().h_limit - 0.98).abs() < 0.01);
    assert_eq!(sim.bound().substeps, 2);
}

#[test]
fn a_tick_the_integrator_cannot_take_is_refused_naming_the_bound() {
    let mut c = config(21);
    c.sim.dt = 5e-3;
    let err = Simulator::new(&c)
        .err()
        .expect("dt of 25 limits must be refused");
    assert_eq!(err.key, "sim.dt");
    assert!(
        err.message.contains("2.04") && err.message.contains("max_substeps"),
        "{err}"
    );
    c.sim.max_substeps = 64;
    assert!(
        Simulator::new(&c).is_ok(),
        "more sub-steps make the same dt acceptable"
    );
}

/// Settle the weightless rod with damping under the applied densities set by `apply`.
fn settle_under(apply: impl Fn(usize, &mut rodloop_shared::dynamics::AppliedLoads)) -> Simulator {
    let mut c = config(21);
    c.sim.gravity = [0.0; 3];
    c.rod.damping = 20.0;
    let mut sim = Simulator::new(&c).expect("valid config");
    let mut loads = rodloop_shared::dynamics::AppliedLoads::zeros(21);
    for i in 0..21 {
        apply(i, &mut loads);
    }
    sim.set_applied(&loads);
    for _ in 0..15_000 {
        sim.step();
    }
    sim
}

#[test]
fn a_tip_moment_bends_the_rod_into_the_exact_circular_arc() {
    // A pure end moment M makes every section carry m = M: a circular arc of curvature M/(EI)
    // is the exact Cosserat solution (no shear force, no axial force).
    let c = Config::default().rod;
    let ei = c.youngs_modulus * PI * c.radius.powi(4) / 4.0;
    let moment = 1.0; // N·m about +x: bends the tip toward −y
    let tip_weight = 0.5 * c.length / 20.0;
    let sim = settle_under(|i, l| {
        if i == 20 {
            l.moment[0][i] = moment / tip_weight;
        }
    });
    let kappa = moment / ei;
    let angle = kappa * c.length;
    let r = sim.state().rotation(20);
    let measured = r[(2, 1)].atan2(r[(1, 1)]);
    assert!(
        (measured / angle - 1.0).abs() < 5e-3,
        "tip rotation {measured} vs {angle}"
    );
    let tip = sim.tip();
    let (y, z) = (-(1.0 - angle.cos()) / kappa, angle.sin() / kappa);
    eprintln!(
        "tip moment: rotation {measured:.6} rad (arc {angle:.6}), tip y {:.6} (arc {y:.6})",
        tip.y
    );
    assert!(
        (tip.y / y - 1.0).abs() < 1e-2 && (tip.z - z).abs() < 1e-4,
        "tip {tip:?} vs ({y}, {z})"
    );
}

#[test]
fn an_applied_force_density_acts_like_the_weight_it_equals() {
    let c = Config::default().rod;
    let weight_density = c.density * PI * c.radius.powi(2) * 9.81;
    let sim = settle_under(|i, l| l.force[1][i] = -weight_density);
    let (sag, _) = static_sag(21);
    assert!(
        (sim.tip().y - sag).abs() < 1e-9,
        "{} vs gravity sag {sag}",
        sim.tip().y
    );
}

#[test]
fn at_static_equilibrium_the_internal_force_density_balances_the_weight() {
    // Paper eqs. (5)–(6) at rest: n_s + f = 0 and m_s + p_s × n + l = 0 at every free node.
    use rodloop_shared::cosserat::{internal_loads, Loads};
    let mut c = config(21);
    c.rod.damping = 20.0;
    let mut sim = Simulator::new(&c).expect("valid config");
    for _ in 0..15_000 {
        sim.step();
    }
    let mut loads = Loads::new(21);
    internal_loads(sim.model(), sim.state(), &mut loads);
    let weight = sim.model().section.rho_area * 9.81;
    for i in 1..21 {
        let n_s = loads.force_density(&sim.model().grid, i);
        assert!(
            (n_s - V3::new(0.0, weight, 0.0)).amax() < 1e-6 * weight,
            "node {i}: {n_s:?}"
        );
        let m = loads.couple_density(&sim.model().grid, i);
        assert!(m.amax() < 1e-6 * weight, "node {i}: couple density {m:?}");
    }
}

#[test]
fn a_first_order_hold_applies_the_load_rate_within_the_tick() {
    // A transverse force density ramping from 0 at rate ḟ over one tick moves the free nodes
    // away from the base by the same amount (no strain between them), so their velocity change is
    // that of a free mass: Δv = ḟ dt²/(2ρσ) — half of what the end-of-tick value held would give.
    let mut c = config(21);
    c.sim.gravity = [0.0; 3];
    let mut sim = Simulator::new(&c).expect("valid config");
    let mut u = rodloop_shared::dynamics::AppliedLoads::zeros(21);
    let rate = 50.0; // N/(m·s)
    for i in 1..21 {
        u.set_rates(i, &V3::new(0.0, rate, 0.0), &V3::zeros());
    }
    sim.set_applied(&u);
    sim.step();
    let rho_a = sim.model().section.rho_area;
    let expected = rate * c.sim.dt * c.sim.dt / (2.0 * rho_a);
    let dv = sim.state().velocity(10).y;
    assert!((dv / expected - 1.0).abs() < 1e-9, "Δv {dv} vs {expected}");
}

/// `rod.continuum_inertia` gives a coarse grid the continuous rod's lumped inertia: its first
/// frequency is the continuum's — extrapolated here from grids of 81 and 161 nodes, not from the
/// 21 and 41 the factor uses — its second bending frequency, which it was not fitted to, moves
/// towards the continuum's, and its static sag under gravity (the continuum's already) stays.
#[test]
fn continuum_inertia_gives_a_coarse_grid_the_continuum_s_frequencies_and_keeps_its_sag() {
    let modes = |nodes: usize, continuum: bool| {
        let mut c = config(nodes);
        c.rod.continuum_inertia = continuum;
        let w = natural_frequencies(&RodModel::new(&c.rod));
        // the bending pairs: the first two, then the next two
        assert!((w[1] / w[0] - 1.0).abs() < 1e-6 && (w[3] / w[2] - 1.0).abs() < 1e-6);
        (w[0], w[2])
    };
    let ((a81, b81), (a161, b161)) = (modes(81, false), modes(161, false));
    let (first, second) = (a161 + (a161 - a81) / 3.0, b161 + (b161 - b81) / 3.0);
    for nodes in [11, 21, 31] {
        let ((a, b), (ac, bc)) = (modes(nodes, false), modes(nodes, true));
        eprintln!(
            "{nodes} nodes: ω₁ {a:.7} → {ac:.7} (continuum {first:.7}), ω₂ {b:.6} → {bc:.6} \
             (continuum {second:.6}) rad/s"
        );
        assert!(
            (ac - first).abs() < 0.05 * (a - first).abs(),
            "{nodes} nodes: ω₁ {ac} against {first} (uncorrected {a})"
        );
        assert!(
            (bc - second).abs() < 0.1 * (b - second).abs(),
            "{nodes} nodes: ω₂ {bc} against {second} (uncorrected {b})"
        );
    }
    let sag = |continuum: bool| {
        let mut c = config(21);
        c.rod.continuum_inertia = continuum;
        sag_of(c)
    };
    let ((plain, _), (corrected, speed)) = (sag(false), sag(true));
    eprintln!("sag at 21 nodes {plain:.9} → {corrected:.9} m");
    assert!(speed < 1e-6, "not settled: {speed} m/s");
    assert!(
        ((corrected - plain) / plain).abs() < 1e-6,
        "sag {corrected} against {plain}"
    );
}
