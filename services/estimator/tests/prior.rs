//! The "shape" prior (`Covariance::shape_prior`) against the rod it describes: draws from P₀,
//! applied to the straight arm by the filter's own retraction, are judged by the plant's strain
//! operator (`cosserat::edge_strains`, written for the dynamics, not for this prior) — they bend
//! the arm and barely stretch or shear it — and the rotations' variance grows along s as the
//! random walk it is, reaching σ_η² at the tip.
use rand::{Rng, SeedableRng};
use rodloop_estimator::covariance::Covariance;
use rodloop_estimator::ekf::apply_correction;
use rodloop_shared::cosserat::{edge_strains, Grid, RodState, M3, V3};

/// A standard normal draw by Box–Muller (rand's own distributions crate is not a dependency).
fn normal(rng: &mut impl Rng) -> f64 {
    let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
    (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
}

#[test]
fn draws_of_the_shape_prior_bend_an_inextensible_unsheared_arm() {
    let (nodes, length) = (21, 0.5);
    let grid = Grid::new(length, nodes);
    let m = nodes - 1;
    let n = 12 * m;
    // small enough that the retraction is linear to 1e-6
    let std = [1e-2, 1e-3, 0.3, 1e-3];
    let cov = Covariance::shape_prior(m, grid.ds, std);
    let p = &cov.p;
    // symmetric, and the rotations' variance a random walk along s: a/M σ_η² at node a
    for i in 0..n {
        for j in 0..i {
            assert_eq!(p[(i, j)], p[(j, i)]);
        }
    }
    for a in 0..m {
        for k in 0..3 {
            let var = p[(6 * a + 3 + k, 6 * a + 3 + k)];
            let want = (a + 1) as f64 / m as f64 * std[1] * std[1];
            assert!(
                (var - want).abs() < 1e-12 * want.max(1e-30) + 1e-18,
                "node {a} axis {k}"
            );
        }
    }
    // its Cholesky factor (P₀ is positive definite), by hand: P₀ = L Lᵀ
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
    let (mut bend, mut stretch_shear) = (0.0, 0.0);
    for _ in 0..200 {
        let z: Vec<f64> = (0..n).map(|_| normal(&mut rng)).collect();
        let dx: Vec<f64> = (0..n)
            .map(|i| (0..=i).map(|k| l[i * n + k] * z[k]).sum())
            .collect();
        let mut x = RodState::straight(&grid, &V3::zeros(), &M3::identity());
        apply_correction(&mut x, &dx);
        for j in 0..m {
            let (q, u) = edge_strains(
                grid.ds,
                &x.position(j),
                &x.position(j + 1),
                &x.rotation(j),
                &x.rotation(j + 1),
            );
            bend += (u.x * u.x + u.y * u.y) * grid.ds * grid.ds;
            stretch_shear += (q - V3::z()).norm_squared();
        }
    }
    // per edge: bending rotation ≈ σ_η/√M ≈ 2e-4 rad; stretch and shear only the floor
    // (1e-3 σ_p = 1e-5 m over ds = 0.025: 4e-4·√2 at most) and second-order terms
    let (bend, stretch_shear) = (
        (bend / (200.0 * m as f64)).sqrt(),
        (stretch_shear / (200.0 * m as f64)).sqrt(),
    );
    assert!(bend > 1e-4 && bend < 4e-4, "bending per edge {bend}");
    assert!(stretch_shear < 1e-3, "stretch and shear {stretch_shear}");
    // against independent nodes of the same σ_p: strains of σ_p/ds = 0.4
    let nodes_prior = Covariance::new(m, std);
    assert!(nodes_prior.p[(0, 0)].sqrt() / grid.ds > 100.0 * stretch_shear);
}
