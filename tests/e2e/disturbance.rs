//! The plant's disturbance (`sim.disturbance_*`, `rodloop_shared::disturbance`) against the
//! theory of white and Ornstein–Uhlenbeck forcing, and the filter's process noise it maps to
//! (`process_noise_for_disturbance`) against the χ² band of the filter's NEES.
//!
//! The plant checks use a rod so soft and heavy (E = G = 100 Pa, ρ = 1e5 kg/m³, no gravity, no
//! damping) that its fastest mode turns by < 0.1 rad over the window: every free node is then
//! a free mass, whose velocity, driven by a held density of intensity σ² from rest, has the
//! per-component variance σ²t/(ρA)² (white) or σ²(t − τ(1 − e^{−t/τ}))/(ρA)² (the OU process of
//! time constant τ started stationary: Var ∫₀ᵗx = 2s²τ²(t/τ − 1 + e^{−t/τ}), s² = σ²/2τ), and
//! angular velocity per body axis k the same with ρJ_k.
#[path = "support/summary.rs"]
mod support;

use rodloop_experiments::envelope::run_one;
use rodloop_shared::config::Config;
use rodloop_shared::disturbance::process_noise_for_disturbance;
use std::path::Path;
use std::process::Command;

/// The soft, heavy rod of the module docs, at rest, with the disturbance `sets`.
fn soft_rod(seed: u64, sets: &[String]) -> Config {
    let mut all: Vec<String> = [
        "rod.youngs_modulus=100",
        "rod.shear_modulus=100",
        "rod.density=1e5",
        "sim.gravity=[0,0,0]",
        "control.enabled=false",
        "estimator.enabled=false",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    all.extend(sets.iter().cloned());
    all.push(format!("sim.seed={seed}"));
    Config::load(None, &all).expect("a valid configuration")
}

/// Mean squares over seeds after `ticks` of the plant (`rodloop_plant::scenario::plant`, the
/// driver's): of the global velocity components over the interior free nodes, of the tip's,
/// and of the body angular velocity's bending (x, y) and torsion (z) components over every
/// free node.
struct Spread {
    v: f64,
    v_tip: f64,
    w_bend: f64,
    w_twist: f64,
}

fn spread(sets: &[String], seeds: u64, ticks: usize) -> (Spread, Config) {
    let mut s = Spread {
        v: 0.0,
        v_tip: 0.0,
        w_bend: 0.0,
        w_twist: 0.0,
    };
    let mut config = soft_rod(0, sets);
    for seed in 0..seeds {
        config = soft_rod(seed, sets);
        let mut plant = rodloop_plant::scenario::plant(&config).expect("a valid plant");
        let omega_t = plant.bound().omega_max * ticks as f64 * config.sim.dt;
        assert!(
            omega_t < 0.1,
            "the rod is not free over the window: ω_max t = {omega_t}"
        );
        for _ in 0..ticks {
            plant.step();
        }
        let n = config.rod.nodes;
        let st = plant.state();
        for i in 1..n {
            let (v, w) = (st.velocity(i), st.angular_velocity(i));
            if i + 1 == n {
                s.v_tip += v.norm_squared() / 3.0;
            } else {
                s.v += v.norm_squared() / (3.0 * (n - 2) as f64);
            }
            s.w_bend += (w.x * w.x + w.y * w.y) / (2.0 * (n - 1) as f64);
            s.w_twist += w.z * w.z / (n - 1) as f64;
        }
    }
    let k = seeds as f64;
    s.v /= k;
    s.v_tip /= k;
    s.w_bend /= k;
    s.w_twist /= k;
    (s, config)
}

/// Section constants of `config`'s rod: ρA, ρJ₁, ρJ₃.
fn section(config: &Config) -> (f64, f64, f64) {
    let r = config.rod.radius;
    let rho = config.rod.density;
    let i = std::f64::consts::PI * r.powi(4) / 4.0;
    (rho * std::f64::consts::PI * r * r, rho * i, rho * 2.0 * i)
}

fn sets(force: f64, moment: f64, tau: f64) -> Vec<String> {
    vec![
        format!("sim.disturbance_force={force}"),
        format!("sim.disturbance_moment={moment}"),
        format!("sim.disturbance_time_constant={tau}"),
    ]
}

/// Whether the measured mean squares are the theory's `theory(σ_f², σ_l²)`, within
/// `tol` (the interior nodes, the bending axes) and 3·`tol` (the tip's 3 and the torsion axis's
/// one component a node: fewer samples).
fn matches(s: &Spread, expected: (f64, f64, f64), tol: f64) -> Result<(), String> {
    let (v, w_bend, w_twist) = expected;
    let checks = [
        ("interior velocity", s.v, v, tol),
        ("tip velocity", s.v_tip, v, 3.0 * tol),
        ("bending rate", s.w_bend, w_bend, tol),
        ("torsion rate", s.w_twist, w_twist, 2.0 * tol),
    ];
    for (what, got, want, t) in checks {
        let r = got / want;
        if (r - 1.0).abs() > t {
            return Err(format!(
                "{what}: {got:.4e} against {want:.4e} (ratio {r:.3})"
            ));
        }
    }
    Ok(())
}

/// 200 seeds × 19 interior nodes × 3 components = 11 400 squares: a mean square's relative
/// standard error is √(2/11400) ≈ 1.3 %, the tip's (600) 5.8 %, the torsion axis's (4000)
/// 2.2 %; 8 % (24 % for the tip, 16 % for torsion) is ≥ 4 standard errors.
const SEEDS: u64 = 200;
const TOL: f64 = 0.08;

/// White forcing: E[v²] = σ_f²t/(ρA)², at the tip too (its half length carries half the
/// mass), E[ω_k²] = σ_l²t/(ρJ_k)² — and the same check fails for a density off by √2 (twice
/// the intensity).
#[test]
fn a_free_node_takes_the_velocity_variance_white_forcing_gives() {
    let (f, l, ticks) = (2.0, 1e-3, 25);
    let (s, config) = spread(&sets(f, l, 0.0), SEEDS, ticks);
    let t = ticks as f64 * config.sim.dt;
    let (ra, rj1, rj3) = section(&config);
    let theory = |f: f64, l: f64| {
        (
            f * f * t / (ra * ra),
            l * l * t / (rj1 * rj1),
            l * l * t / (rj3 * rj3),
        )
    };
    eprintln!(
        "white: v² {:.4e} tip {:.4e} ω² bend {:.4e} twist {:.4e}; theory {:?}",
        s.v,
        s.v_tip,
        s.w_bend,
        s.w_twist,
        theory(f, l)
    );
    if let Err(e) = matches(&s, theory(f, l), TOL) {
        panic!("{e}");
    }
    // twice the intensity (the density × √2) is told apart
    let (twice, _) = spread(&sets(f * 2f64.sqrt(), l * 2f64.sqrt(), 0.0), SEEDS, ticks);
    assert!(
        matches(&twice, theory(f, l), TOL).is_err(),
        "twice the intensity passes as the configured one"
    );
}

/// OU forcing of time constant τ over t = 3τ: E[v²] = σ_f²(t − τ(1 − e^{−t/τ}))/(ρA)², 0.68 of
/// the white forcing's σ_f²t — which the same check rejects.
#[test]
fn a_free_node_takes_the_velocity_variance_ou_forcing_gives() {
    let (f, l, ticks) = (2.0, 1e-3, 60);
    let config = soft_rod(0, &[]);
    let tau = 20.0 * config.sim.dt;
    let (s, config) = spread(&sets(f, l, tau), SEEDS, ticks);
    let t = ticks as f64 * config.sim.dt;
    let (ra, rj1, rj3) = section(&config);
    let integral = |tau: f64| {
        if tau > 0.0 {
            t - tau * (1.0 - (-t / tau).exp())
        } else {
            t
        }
    };
    let theory = |tau: f64| {
        let g = integral(tau);
        (
            f * f * g / (ra * ra),
            l * l * g / (rj1 * rj1),
            l * l * g / (rj3 * rj3),
        )
    };
    eprintln!(
        "OU: v² {:.4e} tip {:.4e} ω² bend {:.4e} twist {:.4e}; theory {:?}",
        s.v,
        s.v_tip,
        s.w_bend,
        s.w_twist,
        theory(tau)
    );
    if let Err(e) = matches(&s, theory(tau), TOL) {
        panic!("{e}");
    }
    assert!(
        matches(&s, theory(0.0), TOL).is_err(),
        "the OU forcing passes as white"
    );
}

/// The paper's arm under the disturbance, `ticks` ticks: the plant's positions.
fn paper_plant(seed: u64, sets: &[String], ticks: usize) -> Vec<[f64; 3]> {
    let mut all = sets.to_vec();
    all.push(format!("sim.seed={seed}"));
    let config = Config::load(None, &all).expect("a valid configuration");
    let mut plant = rodloop_plant::scenario::plant(&config).expect("a valid plant");
    for _ in 0..ticks {
        plant.step();
    }
    (0..config.rod.nodes)
        .map(|i| plant.state().position(i).into())
        .collect()
}

/// Same seed, same bits; another seed, another arm; no density, the undisturbed arm's bits
/// whatever the time constant.
#[test]
fn the_disturbance_is_the_seeds_and_none_is_nothing() {
    let on = sets(0.1, 1e-4, 0.0);
    let a = paper_plant(3, &on, 200);
    assert_eq!(a, paper_plant(3, &on, 200), "one seed, two arms");
    assert_ne!(a, paper_plant(4, &on, 200), "two seeds, one arm");
    let plain = paper_plant(3, &[], 200);
    assert_ne!(a, plain, "the disturbance moves nothing");
    assert_eq!(
        plain,
        paper_plant(3, &sets(0.0, 0.0, 0.5), 200),
        "zero densities change the arm"
    );
}

#[global_allocator]
static ALLOCATOR: rodloop_telemetry::alloc_count::CountingAllocator =
    rodloop_telemetry::alloc_count::CountingAllocator;

/// A disturbed plant's tick allocates nothing (white and OU, force and moment).
#[test]
fn a_disturbed_tick_allocates_nothing() {
    use rodloop_telemetry::alloc_count::{counting_active, thread_allocations};
    assert!(
        counting_active(),
        "the counting allocator is not this test's"
    );
    for tau in [0.0, 0.01] {
        let config = Config::load(None, &sets(0.1, 1e-4, tau)).expect("a valid configuration");
        let mut plant = rodloop_plant::scenario::plant(&config).expect("a valid plant");
        plant.step();
        let before = thread_allocations();
        for _ in 0..100 {
            plant.step();
        }
        assert_eq!(thread_allocations() - before, 0, "τ = {tau}");
    }
}

/// `rodloop run --mode single ARGS --out DIR`, its digest.
fn digest(dir: &Path, args: &[&str]) -> String {
    let _ = std::fs::remove_dir_all(dir);
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .args(["run", "--mode", "single"])
        .args(args)
        .args(["--out", dir.to_str().expect("utf-8")])
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let d = support::summary(dir).digest;
    let _ = std::fs::remove_dir_all(dir);
    d
}

/// The default run with the keys set to 0 is the default run: the paper's digest
/// (`rodloop run --out X`, docs/guide.md "Digests"); a density is another run.
#[test]
fn zero_densities_leave_the_default_runs_digest() {
    let dir = std::env::temp_dir().join(format!("rodloop-disturb-{}", std::process::id()));
    let zero = digest(
        &dir,
        &[
            "--set",
            "sim.disturbance_force=0",
            "--set",
            "sim.disturbance_moment=0",
            "--set",
            "sim.disturbance_time_constant=0.5",
        ],
    );
    assert_eq!(zero, "00c1544a71a7e7ac86c6534fcaff421d");
    let short = ["--set", "sim.duration=0.2"];
    let on = digest(
        &dir,
        &[short[0], short[1], "--set", "sim.disturbance_force=0.01"],
    );
    assert_ne!(
        on,
        digest(&dir, &short),
        "a density leaves the run as it was"
    );
}

/// The closed loop of the paper's row (`rodloop bench envelope` row 1: 21 nodes, the dense
/// filter with a gain every tick on the calling thread, its covariance on the plant's two
/// sub-steps a tick) under the disturbance, its NEES/d over the second half of 1.5 s (76
/// samples of d = 60: the 95 % χ² band of K·d = 4560 is 0.96–1.04 of d, for independent
/// samples) with Q `scale` times the mapping's.
fn nees(seed: u64, scale: f64) -> f64 {
    let disturbance = sets(0.08, 8e-5, 0.0);
    let config = Config::load(None, &disturbance).expect("a valid configuration");
    let (q_v, q_w) = process_noise_for_disturbance(&config);
    let mut extra = disturbance;
    extra.extend([
        format!("estimator.process_noise_v={}", q_v * scale),
        format!("estimator.process_noise_w={}", q_w * scale),
        "estimator.gain_every=1".to_string(),
        // the covariance's default, the fewest stable sub-steps (1 at 21 nodes), steps the
        // rod's fast modes unlike the plant and reads NEES/d ≈ 0.7 here (docs/estimator.md)
        "estimator.covariance_substeps=2".to_string(),
    ]);
    let o = run_one(1, seed, 1.5, &extra).expect("a valid row");
    eprintln!(
        "seed {seed}, Q × {scale}: q = ({:.3e}, {:.3e}), NEES/d {:.3} (band {:.3}–{:.3}, {} samples), {}",
        q_v * scale,
        q_w * scale,
        o.nees.per_dim,
        o.nees.lo,
        o.nees.hi,
        o.nees.samples,
        o.status
    );
    assert!(o.nees.samples >= 50, "{o:?}");
    o.nees.per_dim
}

/// With Q from the mapping the filter is consistent — NEES/d within 0.5–2: the χ² band's
/// 0.96–1.04 holds for independent samples, and these, 10 ms apart, share the slow modes'
/// errors (over 5 seeds of 3 s: 0.82–1.10, mean 0.95) — and with Q ten times too small it is
/// overconfident, NEES/d above 3.
#[test]
fn the_mapped_process_noise_makes_the_filter_consistent() {
    for seed in [1, 2] {
        let matched = nees(seed, 1.0);
        assert!(
            (0.5..=2.0).contains(&matched),
            "seed {seed}: NEES/d {matched:.3} with the mapped Q"
        );
    }
    let small = nees(1, 0.1);
    assert!(
        small > 3.0,
        "NEES/d {small:.3} with a tenth of the mapped Q"
    );
}
