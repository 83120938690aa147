//! The state of the discrete rod, per node: position p (global), rotation R (body → global),
//! global linear velocity v and body angular velocity ω — the states of the paper's "PDE model with
//! minimum number of states" (eq. (9)). Stored as structure-of-arrays so the per-node loops of the
//! integrator and of the internal-load operator vectorize.

use crate::cosserat::{Grid, M3, V3};
use crate::so3;

/// Three zeroed per-node columns (x, y, z) — the structure-of-arrays layout of a vector field.
pub fn zero_columns(nodes: usize) -> [Vec<f64>; 3] {
    std::array::from_fn(|_| vec![0.0; nodes])
}

#[derive(Clone, Debug, PartialEq)]
pub struct RodState {
    /// p, SoA x/y/z.
    pub p: [Vec<f64>; 3],
    /// R, SoA of the nine row-major entries R[3·row + col].
    pub r: [Vec<f64>; 9],
    /// v (global frame).
    pub v: [Vec<f64>; 3],
    /// ω (body frame).
    pub w: [Vec<f64>; 3],
}

impl RodState {
    /// Undeformed and at rest along `R0 e_z` from `p0`: p(s) = p0 + s R0 e_z, R(s) = R0.
    pub fn straight(grid: &Grid, p0: &V3, r0: &M3) -> RodState {
        let n = grid.nodes;
        let mut st = RodState {
            p: zero_columns(n),
            r: std::array::from_fn(|_| vec![0.0; n]),
            v: zero_columns(n),
            w: zero_columns(n),
        };
        let axis = r0.column(2).into_owned();
        for i in 0..n {
            st.set_position(i, &(p0 + axis * grid.s(i)));
            st.set_rotation(i, r0);
        }
        st
    }

    /// The arm bent to constant body curvature κ from its clamped base at the origin (along e_z
    /// there, like [`RodState::straight`] with R0 = I), inextensible and unsheared, and turning
    /// rigidly about the base with angular velocity `spin` (global frame):
    ///
    /// ```text
    /// R(s) = exp(s κ^),   p(s) = ∫₀ˢ R(σ) e_z dσ = s [I + A(φ) sκ^ + B(φ) (sκ^)²] e_z,
    /// A = (1 − cos φ)/φ²,  B = (φ − sin φ)/φ³,  φ = s|κ|,
    /// v(s) = spin × p(s),  ω(s) = R(s)ᵀ spin   (body frame, as the state stores it)
    /// ```
    ///
    /// p is the Rodrigues formula exp(σκ^) = I + sin(σθ)/θ κ^ + (1 − cos(σθ))/θ² κ^² (θ = |κ|)
    /// integrated term by term over σ ∈ [0, s]. κ ⊥ e_z is a circular arc of radius 1/|κ| in
    /// the plane normal to κ; a twist component makes it a helix. The clamped base (node 0)
    /// stays at rest. κ = 0 and spin = 0 give the straight state to the bit.
    ///
    /// The continuous arc sampled at the nodes: the discrete strains of its edges are
    /// q = (sin θ/θ) e_z for κ ⊥ e_z and the Cayley curvature (2 tan(θ/2)/θ) κ, θ = |κ| ds
    /// (`crate::cosserat` module docs) — at ds = 0.025 m and |κ| = 1 1/m, 1e-4 and 5e-5 off.
    pub fn arc(grid: &Grid, curvature: &V3, spin: &V3) -> RodState {
        let mut st = RodState::straight(grid, &V3::zeros(), &M3::identity());
        let e_z = V3::new(0.0, 0.0, 1.0);
        for i in 1..grid.nodes {
            let s = grid.s(i);
            let phi = curvature * s;
            let big_phi = so3::hat(&phi);
            let (a, b) = arc_coefficients(phi.norm_squared());
            let p = (e_z + big_phi * e_z * a + big_phi * (big_phi * e_z) * b) * s;
            let r = so3::exp(&phi);
            st.set_position(i, &p);
            st.set_rotation(i, &r);
            st.set_velocity(i, &spin.cross(&p));
            st.set_angular_velocity(i, &r.tr_mul(spin));
        }
        st
    }

    /// Copy `other` into this state's buffers (same node count; no allocation).
    pub fn load_from(&mut self, other: &RodState) {
        let dst = self
            .p
            .iter_mut()
            .chain(self.r.iter_mut())
            .chain(self.v.iter_mut())
            .chain(self.w.iter_mut());
        let src = other
            .p
            .iter()
            .chain(other.r.iter())
            .chain(other.v.iter())
            .chain(other.w.iter());
        for (d, s) in dst.zip(src) {
            d.copy_from_slice(s);
        }
    }

    pub fn nodes(&self) -> usize {
        self.p[0].len()
    }

    #[inline]
    pub fn position(&self, i: usize) -> V3 {
        V3::new(self.p[0][i], self.p[1][i], self.p[2][i])
    }

    #[inline]
    pub fn set_position(&mut self, i: usize, x: &V3) {
        for k in 0..3 {
            self.p[k][i] = x[k];
        }
    }

    #[inline]
    pub fn rotation(&self, i: usize) -> M3 {
        M3::from_fn(|row, col| self.r[3 * row + col][i])
    }

    #[inline]
    pub fn set_rotation(&mut self, i: usize, m: &M3) {
        for row in 0..3 {
            for col in 0..3 {
                self.r[3 * row + col][i] = m[(row, col)];
            }
        }
    }

    #[inline]
    pub fn velocity(&self, i: usize) -> V3 {
        V3::new(self.v[0][i], self.v[1][i], self.v[2][i])
    }

    #[inline]
    pub fn set_velocity(&mut self, i: usize, x: &V3) {
        for k in 0..3 {
            self.v[k][i] = x[k];
        }
    }

    #[inline]
    pub fn angular_velocity(&self, i: usize) -> V3 {
        V3::new(self.w[0][i], self.w[1][i], self.w[2][i])
    }

    #[inline]
    pub fn set_angular_velocity(&mut self, i: usize, x: &V3) {
        for k in 0..3 {
            self.w[k][i] = x[k];
        }
    }

    /// True if every entry is finite.
    #[expect(
        clippy::eq_op,
        reason = "x − x is the test: +0 exactly when x is finite"
    )]
    pub fn is_finite(&self) -> bool {
        // x − x is +0 for every finite x (exactly, however large) and NaN for ±∞ and NaN, so
        // a sum of them stays +0 unless one is NaN. Four sums side by side, a column's
        // entries four at a time: one vector add each, where an `or` of each entry's test per
        // column would leave most of a 21-entry column to its scalar tail.
        let mut sum = [0.0f64; 4];
        let columns: [&[Vec<f64>]; 4] = [&self.p, &self.r, &self.v, &self.w];
        for c in columns.into_iter().flatten() {
            let (quads, tail) = c.as_chunks::<4>();
            for q in quads {
                for l in 0..4 {
                    sum[l] += q[l] - q[l];
                }
            }
            for (l, x) in tail.iter().enumerate() {
                sum[l] += x - x;
            }
        }
        sum == [0.0; 4]
    }
}

/// (A, B) = ((1 − cos φ)/φ², (φ − sin φ)/φ³) of φ² ([`RodState::arc`]): closed forms, and
/// Taylor series below φ = 0.1 where they cancel (first omitted terms φ⁸/10! and φ⁸/11!,
/// below 3e-15).
fn arc_coefficients(phi_sq: f64) -> (f64, f64) {
    let x = phi_sq;
    if x < 1e-2 {
        (
            0.5 - x / 24.0 * (1.0 - x / 30.0 * (1.0 - x / 56.0)),
            1.0 / 6.0 - x / 120.0 * (1.0 - x / 42.0 * (1.0 - x / 72.0)),
        )
    } else {
        let phi = x.sqrt();
        let (sn, cs) = phi.sin_cos();
        ((1.0 - cs) / x, (phi - sn) / (x * phi))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cosserat::edge_strains;
    use crate::so3::{hat, vee};

    const E_Z: V3 = V3::new(0.0, 0.0, 1.0);

    #[test]
    fn one_entry_that_is_not_a_finite_number_anywhere_makes_the_state_not_finite() {
        let grid = Grid::new(0.5, 21);
        let x = RodState::straight(&grid, &V3::zeros(), &M3::identity());
        assert!(x.is_finite());
        let huge = RodState {
            v: [vec![f64::MAX; 21], vec![-f64::MAX; 21], vec![0.0; 21]],
            ..x.clone()
        };
        assert!(huge.is_finite(), "large finite numbers are finite");
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            for column in 0..18 {
                for node in [0, 7, 20] {
                    let mut y = x.clone();
                    let c = match column {
                        0..3 => &mut y.p[column],
                        3..12 => &mut y.r[column - 3],
                        12..15 => &mut y.v[column - 12],
                        _ => &mut y.w[column - 15],
                    };
                    c[node] = bad;
                    assert!(!y.is_finite(), "{bad} in column {column}, node {node}");
                }
            }
        }
    }

    #[test]
    fn the_series_and_the_closed_forms_of_the_arc_coefficients_agree_at_the_switch() {
        let (a, b) = arc_coefficients(1e-2 - 1e-12);
        let (phi, (sn, cs)) = (0.1f64, 0.1f64.sin_cos());
        assert!((a - (1.0 - cs) / 1e-2).abs() < 1e-13, "A {a}");
        assert!((b - (phi - sn) / 1e-3).abs() < 1e-11, "B {b}");
        assert_eq!(arc_coefficients(0.0), (0.5, 1.0 / 6.0));
    }

    #[test]
    fn an_arc_without_curvature_or_spin_is_the_straight_rod_to_the_bit() {
        let grid = Grid::new(0.5, 21);
        assert_eq!(
            RodState::arc(&grid, &V3::zeros(), &V3::zeros()),
            RodState::straight(&grid, &V3::zeros(), &M3::identity())
        );
    }

    /// κ ⊥ e_z: the positions lie on the circle of radius 1/|κ| about c = (κ × e_z)/|κ|² (the
    /// base tangent is e_z, the initial normal dt/ds = κ × e_z), in the plane p·κ = 0.
    #[test]
    fn a_curvature_across_the_rod_is_a_circular_arc_of_radius_one_over_kappa() {
        let grid = Grid::new(0.5, 21);
        for kappa in [
            V3::new(0.2, 0.0, 0.0),
            V3::new(-1.3, 0.7, 0.0),
            V3::new(0.0, 12.0, 0.0), // more than a full turn over 0.5 m
            V3::new(1e-4, 0.0, 0.0), // the series path
        ] {
            let st = RodState::arc(&grid, &kappa, &V3::zeros());
            let k2 = kappa.norm_squared();
            let centre = kappa.cross(&E_Z) / k2;
            let radius = 1.0 / kappa.norm();
            for i in 0..grid.nodes {
                let p = st.position(i);
                let off = ((p - centre).norm() - radius).abs();
                assert!(
                    off < 1e-12 * radius.max(1.0),
                    "κ {kappa:?} node {i}: {off:e}"
                );
                assert!(
                    p.dot(&kappa).abs() < 1e-14,
                    "κ {kappa:?} node {i} out of plane"
                );
                // and the arc length to the node is s: the angle subtended is s|κ|
                let (u, w) = (-centre, p - centre);
                let angle = u.cross(&w).norm().atan2(u.dot(&w));
                let turned = (grid.s(i) * kappa.norm()) % std::f64::consts::TAU;
                let turned = turned.min(std::f64::consts::TAU - turned);
                assert!((angle - turned).abs() < 1e-9, "κ {kappa:?} node {i}");
                assert!(so3::orthonormality_error(&st.rotation(i)) < 1e-14);
            }
        }
    }

    /// On a fine grid, by central differences along s: the tangent p_s is R e_z, so the strain
    /// q = Rᵀp_s = e_z (inextensible, unsheared), and the curvature (RᵀR_s)^∨ is κ — for a
    /// twisted curvature (a helix) too.
    #[test]
    fn the_arc_is_inextensible_and_unsheared_with_the_curvature_asked_for() {
        let grid = Grid::new(0.5, 2001);
        let h = grid.ds;
        for kappa in [
            V3::new(0.2, 0.0, 0.0),
            V3::new(1.2, -0.7, 2.0),
            V3::new(0.0, 0.0, 3.0),
        ] {
            let st = RodState::arc(&grid, &kappa, &V3::zeros());
            for i in (1..grid.nodes - 1).step_by(97) {
                let r = st.rotation(i);
                let p_s = (st.position(i + 1) - st.position(i - 1)) / (2.0 * h);
                let r_s = (st.rotation(i + 1) - st.rotation(i - 1)) / (2.0 * h);
                // central differences: O(h²|κ|³) ≈ 1e-6 at |κ| ≈ 2.5
                assert!((p_s - r * E_Z).norm() < 1e-6, "κ {kappa:?} node {i}: p_s");
                assert!((r.tr_mul(&p_s) - E_Z).norm() < 1e-6, "κ {kappa:?}: q");
                assert!(
                    (vee(&r.tr_mul(&r_s)) - kappa).norm() < 1e-6,
                    "κ {kappa:?}: u"
                );
            }
        }
    }

    /// What the plant's discrete strains (`cosserat::edge_strains`) make of the sampled arc, by
    /// hand for an edge that turns θ = |κ|ds about κ: q = (sin θ/θ) e_z and the Cayley
    /// curvature 2 tan(θ/2)/ds along κ.
    #[test]
    fn the_discrete_strains_of_the_arc_are_its_sampled_chords() {
        let grid = Grid::new(0.5, 21);
        let kappa = V3::new(-1.3, 0.7, 0.0);
        let st = RodState::arc(&grid, &kappa, &V3::zeros());
        let theta = kappa.norm() * grid.ds;
        for j in 0..grid.nodes - 1 {
            let (q, k) = edge_strains(
                grid.ds,
                &st.position(j),
                &st.position(j + 1),
                &st.rotation(j),
                &st.rotation(j + 1),
            );
            assert!(
                (q - E_Z * (theta.sin() / theta)).norm() < 1e-13,
                "edge {j}: q {q:?}"
            );
            let cayley = kappa * (2.0 * (0.5 * theta).tan() / theta);
            assert!((k - cayley).norm() < 1e-11, "edge {j}: κ {k:?}");
        }
    }

    /// The spin is a rigid rotation about the base: along x(t) = exp(t spin^) x, the velocity
    /// is the time derivative of p and ω^ = RᵀṘ, by central differences in time.
    #[test]
    fn the_spin_turns_the_arm_rigidly_about_its_base() {
        let grid = Grid::new(0.5, 21);
        let kappa = V3::new(0.2, 0.0, 0.0);
        let spin = V3::new(0.5, -0.3, 1.1);
        let st = RodState::arc(&grid, &kappa, &spin);
        let still = RodState::arc(&grid, &kappa, &V3::zeros());
        let eps = 1e-6;
        let (ahead, behind) = (so3::exp(&(spin * eps)), so3::exp(&(spin * -eps)));
        assert_eq!(st.velocity(0), V3::zeros(), "the clamped base is at rest");
        assert_eq!(st.angular_velocity(0), V3::zeros());
        for i in 1..grid.nodes {
            let (p, r) = (still.position(i), still.rotation(i));
            assert_eq!(st.position(i), p, "the spin does not move the arc");
            let v = (ahead * p - behind * p) / (2.0 * eps);
            assert!((st.velocity(i) - v).norm() < 1e-9, "node {i}: v");
            assert!((st.velocity(i) - spin.cross(&p)).norm() < 1e-15);
            let w = vee(&r.tr_mul(&((ahead * r - behind * r) / (2.0 * eps))));
            assert!((st.angular_velocity(i) - w).norm() < 1e-9, "node {i}: ω");
            // body frame: the global spin seen from the section
            assert!((hat(&(r * st.angular_velocity(i))) - hat(&spin)).norm() < 1e-14);
        }
    }
}
