//! SO(3) helpers: hat/vee, the exponential and logarithm maps, and the small-angle series the
//! integrator uses so that the hot loop does not call `sin`/`cos` for angles of 1e-3 rad.
//!
//! Conventions follow the paper (section II): `hat(u) v = u × v`, `vee(hat(u)) = u`, rotations act
//! on the right for body-frame perturbations, `R' = R exp(δη^)`.

use nalgebra::{Matrix3, Vector3};

/// `u^`: the skew-symmetric matrix with `hat(u) v = u × v` (paper, section II).
#[inline]
pub fn hat(u: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -u.z, u.y, u.z, 0.0, -u.x, -u.y, u.x, 0.0)
}

/// `A^∨` of the skew part: for a skew-symmetric `A` this is the inverse of [`hat`]. For a general
/// matrix it returns the vee of `(A - Aᵀ)/2`.
#[inline]
pub fn vee(a: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(
        0.5 * (a[(2, 1)] - a[(1, 2)]),
        0.5 * (a[(0, 2)] - a[(2, 0)]),
        0.5 * (a[(1, 0)] - a[(0, 1)]),
    )
}

/// Below this squared angle the Rodrigues coefficients are summed as series: the truncation error
/// of the six-term series at θ² = 1e-2 is below 1e-21, far under one ulp of 1.
const SERIES_THETA_SQ: f64 = 1e-2;

/// Rodrigues coefficients `(sin θ / θ, (1 - cos θ) / θ²)` as functions of θ², exact to rounding.
#[inline]
pub fn rodrigues_coefficients(theta_sq: f64) -> (f64, f64) {
    if theta_sq < SERIES_THETA_SQ {
        rodrigues_series(theta_sq)
    } else {
        let theta = theta_sq.sqrt();
        (theta.sin() / theta, (1.0 - theta.cos()) / theta_sq)
    }
}

/// The six-term Taylor series of `(sin θ / θ, (1 - cos θ) / θ²)` in t = θ², valid (exact to
/// rounding) for t < 1e-2; branch-free and division-free so that loops over nodes vectorize.
#[inline(always)]
pub fn rodrigues_series(t: f64) -> (f64, f64) {
    // sin θ/θ = Σ (-t)^k/(2k+1)!,  (1 - cos θ)/θ² = Σ (-t)^k/(2k+2)!
    rodrigues_series_lanes(t)
}

/// [`rodrigues_series`] on one or four values at once (same operations, same rounding).
#[inline(always)]
pub fn rodrigues_series_lanes<T: crate::lanes::Lane>(t: T) -> (T, T) {
    const A: [f64; 6] = [
        1.0,
        -1.0 / 6.0,
        1.0 / 120.0,
        -1.0 / 5040.0,
        1.0 / 362880.0,
        -1.0 / 39916800.0,
    ];
    const B: [f64; 6] = [
        0.5,
        -1.0 / 24.0,
        1.0 / 720.0,
        -1.0 / 40320.0,
        1.0 / 3628800.0,
        -1.0 / 479001600.0,
    ];
    let c = T::splat;
    let horner = |k: &[f64; 6]| {
        t.mul_add(
            t.mul_add(
                t.mul_add(t.mul_add(t.mul_add(c(k[5]), c(k[4])), c(k[3])), c(k[2])),
                c(k[1]),
            ),
            c(k[0]),
        )
    };
    (horner(&A), horner(&B))
}

/// `exp(φ^)` by the Rodrigues formula `I + A φ^ + B φ^²`.
#[inline]
pub fn exp(phi: &Vector3<f64>) -> Matrix3<f64> {
    let (a, b) = rodrigues_coefficients(phi.norm_squared());
    let w = hat(phi);
    Matrix3::identity() + w * a + w * w * b
}

/// `log(R)^∨`, the rotation vector of `R`, with angle in [0, π].
///
/// Uses the quaternion-free form `θ/(2 sin θ) (R - Rᵀ)^∨` away from π and the symmetric part near π
/// (Barfoot, *State Estimation for Robotics*, 2017, section 7.1.3).
pub fn log(r: &Matrix3<f64>) -> Vector3<f64> {
    let cos_theta = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let s = vee(r); // sin θ · axis
    let sin_theta = s.norm();
    let theta = sin_theta.atan2(cos_theta);
    if theta < 1e-4 {
        // θ/sin θ = 1 + θ²/6 + O(θ⁴)
        return s * (1.0 + theta * theta / 6.0);
    }
    if theta < std::f64::consts::PI - 1e-3 {
        return s * (theta / sin_theta);
    }
    // Near π: sym(R) = cos θ·I + (1 - cos θ) a aᵀ; take the axis from the column of a aᵀ with the
    // largest diagonal entry.
    let b = ((r + r.transpose()) * 0.5 - Matrix3::identity() * cos_theta) / (1.0 - cos_theta);
    let k = (0..3)
        .max_by(|&i, &j| b[(i, i)].total_cmp(&b[(j, j)]))
        .unwrap_or(0);
    let mut axis = b.column(k).into_owned();
    axis /= axis.norm();
    // Fix the sign with the (small) skew part so that the result is continuous below π.
    if axis.dot(&s) < 0.0 {
        axis = -axis;
    }
    axis * theta
}

/// Rotation angle of `R`, in [0, π].
pub fn angle(r: &Matrix3<f64>) -> f64 {
    let cos_theta = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    vee(r).norm().atan2(cos_theta)
}

/// `sin φ` and `cos φ`, by series for small |φ| (the gyroscopic precession angle per sub-step is
/// ~1e-4 rad) and by libm otherwise.
#[inline]
pub fn sin_cos_small(phi: f64) -> (f64, f64) {
    let t = phi * phi;
    if t < SERIES_THETA_SQ {
        let (a, b) = rodrigues_coefficients(t);
        (phi * a, 1.0 - t * b)
    } else {
        phi.sin_cos()
    }
}

/// `‖RᵀR - I‖_max`: how far a matrix is from orthonormal.
pub fn orthonormality_error(r: &Matrix3<f64>) -> f64 {
    (r.transpose() * r - Matrix3::identity()).amax()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rot_x(a: f64) -> Matrix3<f64> {
        Matrix3::new(1.0, 0.0, 0.0, 0.0, a.cos(), -a.sin(), 0.0, a.sin(), a.cos())
    }

    #[test]
    fn hat_is_the_cross_product_and_vee_inverts_it() {
        let u = Vector3::new(0.3, -1.2, 2.5);
        let v = Vector3::new(-0.7, 0.4, 1.1);
        assert!((hat(&u) * v - u.cross(&v)).amax() < 1e-15);
        assert!((vee(&hat(&u)) - u).amax() < 1e-15);
    }

    #[test]
    fn exp_matches_the_closed_form_rotation_about_x() {
        for &a in &[1e-9, 1e-4, 0.05, 0.099, 0.1001, 0.7, 2.0, 3.1] {
            let e = exp(&Vector3::new(a, 0.0, 0.0));
            assert!((e - rot_x(a)).amax() < 2e-16 * 8.0, "angle {a}");
        }
    }

    #[test]
    fn series_coefficients_agree_with_libm_at_the_switch() {
        let t: f64 = 0.999 * SERIES_THETA_SQ;
        let (a, b) = rodrigues_coefficients(t);
        let th = t.sqrt();
        assert!((a - th.sin() / th).abs() < 4e-16);
        assert!((b - (1.0 - th.cos()) / t).abs() < 1e-14);
    }

    #[test]
    fn log_inverts_exp_including_near_pi() {
        for phi in [
            Vector3::new(1e-7, -2e-7, 3e-8),
            Vector3::new(0.3, -0.2, 0.9),
            Vector3::new(-1.5, 1.0, 0.4),
            Vector3::new(0.0, 0.0, std::f64::consts::PI - 1e-5),
            Vector3::new(1.7, 1.7, 1.7) * (std::f64::consts::PI - 1e-4) / (3.0f64.sqrt() * 1.7),
        ] {
            let back = log(&exp(&phi));
            assert!((back - phi).amax() < 1e-9, "{phi:?} -> {back:?}");
        }
    }

    #[test]
    fn exp_is_orthonormal_to_rounding() {
        let r = exp(&Vector3::new(0.01, -0.02, 0.005));
        assert!(orthonormality_error(&r) < 1e-15);
        assert!((r.determinant() - 1.0).abs() < 1e-15);
    }
}
