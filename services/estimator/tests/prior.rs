//! The shape priors (`Covariance::shape_prior`) against the rod they describe: draws from P₀,
//! applied to the straight arm by the filter's own retraction, are judged by the plant's strain
//! operator (`cosserat::edge_strains`, written for the dynamics, not for these priors) — they
//! bend the arm and barely stretch or shear it — and the variances grow along s as the random
//! walks they are: the rotations' walk reaches σ_η² at the tip linearly, the curvatures' walk
//! (the default, "smooth") makes the curvature the walk, so its draws' curvature variance grows
//! linearly along s and their curvature changes little from edge to edge.
use rand::{Rng, SeedableRng};
use rodloop_estimator::covariance::{Covariance, Walk};
use rodloop_estimator::ekf::apply_correction;
use rodloop_shared::cosserat::{edge_strains, Grid, RodState, M3, V3};

/// A standard normal draw by Box–Muller (rand's own distributions crate is not a dependency).
fn normal(rng: &mut impl Rng) -> f64 {
    let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
    (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
}

const NODES: usize = 21;
const LENGTH: f64 = 0.5;
/// Small enough that the retraction is linear to 1e-6.
const STD: [f64; 4] = [1e-2, 1e-3, 0.3, 1e-3];
const DRAWS: usize = 400;

/// P₀ of `walk`, checked symmetric, and the strains (q, u) of every edge of `DRAWS` arms drawn
/// from it (its Cholesky factor by hand: P₀ = L Lᵀ, which also checks it positive definite).
fn draws(walk: Walk) -> (Covariance, Vec<Vec<(V3, V3)>>) {
    let grid = Grid::new(LENGTH, NODES);
    let m = NODES - 1;
    let n = 12 * m;
    let cov = Covariance::shape_prior(m, grid.ds, STD, walk);
    let p = &cov.p;
    for i in 0..n {
        for j in 0..i {
            assert_eq!(p[(i, j)], p[(j, i)]);
        }
    }
    let mut l = vec![0.0; n * n];
    for j in 0..n {
        let mut d = p[(j, j)];
        for k in 0..j {
            d -= l[j * n + k] * l[j * n + k];
        }
        assert!(d > 0.0, "P₀ is positive definite (pivot {j})");
        l[j * n + j] = d.sqrt();
        for i in (j + 1)..n {
            let mut s = p[(i, j)];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            l[i * n + j] = s / l[j * n + j];
        }
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
    let arms = (0..DRAWS)
        .map(|_| {
            let z: Vec<f64> = (0..n).map(|_| normal(&mut rng)).collect();
            let dx: Vec<f64> = (0..n)
                .map(|i| (0..=i).map(|k| l[i * n + k] * z[k]).sum())
                .collect();
            let mut x = RodState::straight(&grid, &V3::zeros(), &M3::identity());
            apply_correction(&mut x, &dx);
            (0..m)
                .map(|j| {
                    edge_strains(
                        grid.ds,
                        &x.position(j),
                        &x.position(j + 1),
                        &x.rotation(j),
                        &x.rotation(j + 1),
                    )
                })
                .collect()
        })
        .collect();
    (cov, arms)
}

/// The rotation variance of free node a (0-based: node a + 1) has `want(a + 1)` σ_η².
fn assert_rotation_variance(cov: &Covariance, want: impl Fn(usize) -> f64) {
    for a in 0..NODES - 1 {
        for k in 0..3 {
            let var = cov.p[(6 * a + 3 + k, 6 * a + 3 + k)];
            let want = want(a + 1) * STD[1] * STD[1];
            assert!(
                (var - want).abs() < 1e-12 * want.max(1e-30) + 1e-18,
                "node {} axis {k}: {var} against {want}",
                a + 1
            );
        }
    }
}

/// Root mean squares over the draws and edges: bending rotation per edge (|u_⊥| ds), stretch
/// and shear (|q − e₃|), and the bending curvature's change from edge to edge (|Δu_⊥| ds).
fn strains(arms: &[Vec<(V3, V3)>]) -> (f64, f64, f64) {
    let ds = LENGTH / (NODES - 1) as f64;
    let (mut bend, mut stretch_shear, mut change) = (0.0, 0.0, 0.0);
    for arm in arms {
        for (j, (q, u)) in arm.iter().enumerate() {
            bend += (u.x * u.x + u.y * u.y) * ds * ds;
            stretch_shear += (q - V3::z()).norm_squared();
            if j > 0 {
                let du = u - arm[j - 1].1;
                change += (du.x * du.x + du.y * du.y) * ds * ds;
            }
        }
    }
    let edges = (arms.len() * arms[0].len()) as f64;
    let changes = (arms.len() * (arms[0].len() - 1)) as f64;
    (
        (bend / edges).sqrt(),
        (stretch_shear / edges).sqrt(),
        (change / changes).sqrt(),
    )
}

/// The stretch and shear the priors' floor alone gives an edge: independent node positions of
/// 1e-3 σ_p per axis, differenced over ds, three axes: √6·1e-3 σ_p/ds ≈ 9.8e-4.
fn floor() -> f64 {
    6f64.sqrt() * 1e-3 * STD[0] / (LENGTH / (NODES - 1) as f64)
}

#[test]
fn draws_of_the_shape_prior_bend_an_inextensible_unsheared_arm() {
    let m = NODES - 1;
    let (cov, arms) = draws(Walk::Rotations);
    // the rotations' variance a random walk along s: a/M σ_η² at node a
    assert_rotation_variance(&cov, |a| a as f64 / m as f64);
    // per edge: bending rotation ≈ σ_η/√M ≈ 2e-4 rad; stretch and shear only the floor and
    // second-order terms
    let (bend, stretch_shear, _) = strains(&arms);
    assert!(bend > 1e-4 && bend < 4e-4, "bending per edge {bend}");
    assert!(
        stretch_shear < 1.15 * floor(),
        "stretch and shear {stretch_shear}"
    );
    // against independent nodes of the same σ_p: strains of σ_p/ds = 0.4
    let nodes_prior = Covariance::new(m, STD);
    let ds = LENGTH / m as f64;
    assert!(nodes_prior.p[(0, 0)].sqrt() / ds > 100.0 * stretch_shear);
}

#[test]
fn draws_of_the_smooth_prior_are_arcs_whose_curvature_is_the_random_walk() {
    let m = NODES - 1;
    let (cov, arms) = draws(Walk::Curvatures);
    // δη_a = Σ_{f<a} (a − f) w_f: Var ∝ Σ_{i=1}^{a} i² = a(a + 1)(2a + 1)/6, σ_η² at the tip
    let sq = |a: usize| (a * (a + 1) * (2 * a + 1)) as f64 / 6.0;
    assert_rotation_variance(&cov, |a| sq(a) / sq(m));
    // the rates the same walk: σ_ω² at the tip
    let tip_w = cov.p[(6 * m + 6 * (m - 1) + 3, 6 * m + 6 * (m - 1) + 3)];
    assert!((tip_w - STD[3] * STD[3]).abs() < 1e-12 * STD[3] * STD[3]);
    // the draws' bending curvature u_⊥ ds on edge e has variance (e + 1) Var w per axis,
    // Var w = σ_η²/Σ(M − f)²: their mean over the edges' (e + 1) against it, to the sampling
    // error of 400 draws (≈ 2·√(2/400) = 14 % for one edge; the edges' mean is tighter)
    let ds = LENGTH / m as f64;
    let var_w = STD[1] * STD[1] / sq(m);
    let mut ratio = 0.0;
    for e in 0..m {
        let mean_sq: f64 = arms
            .iter()
            .map(|arm| {
                let u = arm[e].1;
                (u.x * u.x + u.y * u.y) * ds * ds / 2.0
            })
            .sum::<f64>()
            / arms.len() as f64;
        ratio += mean_sq / ((e + 1) as f64 * var_w) / m as f64;
    }
    assert!(
        (ratio - 1.0).abs() < 0.1,
        "curvature variance / walk {ratio}"
    );
    // inextensible and unsheared as the rotations' walk, and smooth: from edge to edge the
    // curvature changes by √Var w per axis, √(3/((M + 1)(2M + 1))) ≈ 0.06 of the rotations'
    // walk's change at the same σ_η at the tip (√2 σ_η/√M, its increments independent)
    let (_, stretch_shear, change) = strains(&arms);
    let (_, _, rough_change) = strains(&draws(Walk::Rotations).1);
    assert!(
        stretch_shear < 1.15 * floor(),
        "stretch and shear {stretch_shear}"
    );
    let want = (2.0 * var_w).sqrt();
    assert!(
        (change / want - 1.0).abs() < 0.1,
        "curvature change {change} against {want}"
    );
    assert!(
        change < 0.15 * rough_change,
        "{change} against {rough_change}"
    );
}
