//! The filter's gyros (`sensor.imus`): an IMU's gyro measures the body angular velocity of its
//! section, y = (1 − t) ω_a + t ω_{a+1} + w ([`Observation::with_gyros`]), fused beside the
//! markers in the same update — one H, one S, in the dense form ([`crate::covariance`]) and in
//! the sparse one ([`crate::subspace`], whose update is then the direct one). Each frame takes
//! the IMU sample captured with it; the gyros' noise variance per axis is σ_g²·f_s
//! ([`crate::role::gyro_variance`]). The accelerometers are simulated and published, not fused.

#[cfg(test)]
mod tests {
    use crate::covariance::{Covariance, Walk};
    use crate::ekf::apply_correction;
    use crate::observation::Observation;
    use crate::subspace::Subspace;
    use faer::Mat;
    use nalgebra::{DMatrix, DVector};
    use rodloop_shared::cosserat::{Grid, RodState, V3};
    use rodloop_shared::so3;

    /// A bent, spinning, moving arm: every state entry differs from node to node.
    fn moving_arm(grid: &Grid) -> RodState {
        let mut x = RodState::straight(grid, &V3::zeros(), &nalgebra::Matrix3::identity());
        for i in 0..grid.nodes {
            let s = grid.s(i);
            let r = so3::exp(&V3::new(1.1 * s, 0.4 * s, 0.3 * s * s));
            x.set_rotation(i, &r);
            x.set_velocity(i, &V3::new(0.2 * s, -0.1, 0.3 * s * s));
            x.set_angular_velocity(i, &V3::new(0.5 - s, 2.0 * s, 0.1 + s * s));
        }
        x
    }

    /// h(x): the markers' positions, then the gyros' rates.
    fn measure(obs: &Observation, x: &RodState) -> Vec<f64> {
        let mut p = vec![V3::zeros(); obs.markers_count()];
        let mut w = vec![V3::zeros(); obs.gyros_count()];
        obs.predict(x, &mut p);
        obs.predict_rates(x, &mut w);
        p.iter().chain(&w).flat_map(|v| [v.x, v.y, v.z]).collect()
    }

    /// H by central differences of h along x ⊕ ±ε e_c ([`apply_correction`]): the reference,
    /// independent of the rows [`Observation::row`] writes down.
    fn h_by_differences(obs: &Observation, x: &RodState, eps: f64) -> DMatrix<f64> {
        let n = 12 * (x.nodes() - 1);
        let rows = obs.rows();
        let mut h = DMatrix::zeros(rows, n);
        for c in 0..n {
            let mut dx = vec![0.0; n];
            let (mut plus, mut minus) = (x.clone(), x.clone());
            dx[c] = eps;
            apply_correction(&mut plus, &dx);
            dx[c] = -eps;
            apply_correction(&mut minus, &dx);
            let (a, b) = (measure(obs, &plus), measure(obs, &minus));
            for r in 0..rows {
                h[(r, c)] = (a[r] - b[r]) / (2.0 * eps);
            }
        }
        h
    }

    fn h_of_rows(obs: &Observation, free: usize) -> DMatrix<f64> {
        let mut h = DMatrix::zeros(obs.rows(), 12 * free);
        for j in 0..obs.rows() {
            for &(i, w) in &obs.row(j, free).0 {
                h[(j, i)] += w;
            }
        }
        h
    }

    fn setup() -> (Grid, Observation, f64) {
        let grid = Grid::new(0.5, 11);
        // markers between nodes, gyros at a node, between nodes and at the tip
        let ratio = 2.5;
        let obs = Observation::markers(&grid, &[0.12, 0.31, 0.5]).with_gyros(
            &grid,
            &[0.2, 0.333, 0.5],
            ratio,
        );
        (grid, obs, ratio)
    }

    /// The gyros' rows of H are the Jacobian of their h by finite differences (and the
    /// markers' rows stay the markers'): ω enters the error state additively, so the two agree
    /// to rounding.
    #[test]
    fn the_gyro_rows_are_the_jacobian_by_differences() {
        let (grid, obs, _) = setup();
        let x = moving_arm(&grid);
        let fd = h_by_differences(&obs, &x, 1e-6);
        let h = h_of_rows(&obs, grid.nodes - 1);
        let worst = (&fd - &h).abs().max();
        assert!(worst < 1e-7, "|H − H_fd| = {worst}");
        // the gyros see δω and nothing else
        let m = grid.nodes - 1;
        for j in 3 * obs.markers_count()..obs.rows() {
            for c in 0..12 * m {
                let on_omega = c >= 6 * m && (c - 6 * m) % 6 >= 3;
                assert!(on_omega || fd[(j, c)].abs() < 1e-7, "row {j}, column {c}");
            }
        }
    }

    /// A random-looking, well-conditioned covariance with correlations between every kind.
    fn mixed_prior(grid: &Grid) -> Covariance {
        let m = grid.nodes - 1;
        let mut dense =
            Covariance::shape_prior(m, grid.ds, [0.02, 0.05, 0.1, 0.3], Walk::Rotations);
        let n = 12 * m;
        let f = Mat::<f64>::from_fn(n, n, |i, j| match i == j {
            true => 1.0,
            false => 0.05 * (((i * 7 + j * 13) % 17) as f64 / 17.0 - 0.5),
        });
        dense.p = &f * &dense.p * f.transpose();
        dense
    }

    /// The dense form's correction with gyros is the Kalman gain's, K = P Hᵀ (H P Hᵀ + R)⁻¹,
    /// with H by finite differences and R = diag(r I, ratio·r I) solved by nalgebra — and so is
    /// its posterior P − K H P.
    #[test]
    fn the_dense_update_with_gyros_is_the_kalman_update() {
        let (grid, obs, ratio) = setup();
        let x = moving_arm(&grid);
        let m = grid.nodes - 1;
        let n = 12 * m;
        let mut dense = mixed_prior(&grid);
        dense.observe(obs.clone());
        let p = DMatrix::from_fn(n, n, |i, j| dense.p[(i, j)]);
        let h = h_by_differences(&obs, &x, 1e-6);
        let r = 1e-3;
        let markers = 3 * obs.markers_count();
        let rm = DMatrix::from_fn(obs.rows(), obs.rows(), |i, j| match (i == j, i < markers) {
            (false, _) => 0.0,
            (true, true) => r,
            (true, false) => ratio * r,
        });
        let s = &h * &p * h.transpose() + rm;
        let k = &p * h.transpose() * s.try_inverse().expect("S invertible");
        let nu = DVector::from_fn(obs.rows(), |j, _| 0.01 * ((j * 31 % 11) as f64 - 5.0));
        let expect = &k * &nu;
        let nu_vec: Vec<f64> = nu.iter().copied().collect();
        let got = dense
            .update(&nu_vec, r)
            .expect("positive definite")
            .to_vec();
        let scale = expect.amax();
        for i in 0..n {
            assert!(
                (expect[i] - got[i]).abs() < 1e-6 * scale,
                "δx[{i}]: {} vs {}",
                expect[i],
                got[i]
            );
        }
        let post = &p - &k * &h * &p;
        let pscale = p.amax();
        for j in 0..n {
            for i in 0..n {
                assert!(
                    (post[(i, j)] - dense.p[(i, j)]).abs() < 1e-6 * pscale,
                    "P[{i}, {j}]"
                );
            }
        }
    }

    /// The fine index of reduced entry `zi` with a control node at every node (φ = I).
    fn fine(zi: usize, m: usize) -> usize {
        let (b, j) = (zi / 12, zi % 12);
        match j < 6 {
            true => 6 * b + j,
            false => 6 * m + 6 * b + (j - 6),
        }
    }

    /// With a control node at every node (φ = I) the sparse form's update with gyros is the
    /// dense one's: the same correction and the same posterior.
    #[test]
    fn the_sparse_update_with_gyros_is_the_dense_one() {
        let (grid, obs, _) = setup();
        let m = grid.nodes - 1;
        let n = 12 * m;
        let mut dense = mixed_prior(&grid);
        dense.observe(obs.clone());
        let mut sub = Subspace::new(m, grid.nodes, &dense.p, dense.observation());
        let r = 1e-3;
        let nu: Vec<f64> = (0..obs.rows())
            .map(|j| 0.01 * ((j * 31 % 11) as f64 - 5.0))
            .collect();
        let mut g_dense = dense.factor(r).expect("positive definite").clone();
        let expect = g_dense.correction(&nu).to_vec();
        sub.factor(r).expect("positive definite");
        let mut g_sub = sub.new_gain();
        sub.swap_gain(&mut g_sub);
        let got = g_sub.correction(&nu);
        let scale = expect.iter().fold(0.0f64, |a, x| a.max(x.abs()));
        for (i, (a, b)) in expect.iter().zip(got).enumerate() {
            assert!(
                (a - b).abs() <= 1e-9 * scale,
                "state {i}: dense {a}, subspace {b}"
            );
        }
        dense.downdate();
        sub.downdate();
        let scale = (0..n).fold(0.0f64, |a, i| a.max(dense.p[(i, i)]));
        for j in 0..n {
            for i in 0..n {
                let (fi, fj) = (fine(i, m), fine(j, m));
                assert!(
                    (dense.p[(fi, fj)] - sub.p[(i, j)]).abs() <= 1e-9 * scale,
                    "P[{i}, {j}]"
                );
            }
        }
    }
}
