//! Forward-mode dual numbers with N tangent directions: evaluating a kernel written over
//! [`Real`] with `Dual<N>` inputs gives its exact first derivatives (to rounding) along N seeds —
//! how the estimator gets the Jacobian of the very same discrete operator the plant integrates.

use crate::lanes::Real;
use std::ops::{Add, Div, Mul, Neg, Sub};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dual<const N: usize> {
    /// Value.
    pub v: f64,
    /// Derivatives along the N seed directions.
    pub d: [f64; N],
}

impl<const N: usize> Dual<N> {
    pub fn constant(v: f64) -> Self {
        Dual { v, d: [0.0; N] }
    }

    /// `v` with derivative 1 along seed `k`.
    pub fn variable(v: f64, k: usize) -> Self {
        let mut d = [0.0; N];
        d[k] = 1.0;
        Dual { v, d }
    }
}

impl<const N: usize> Add for Dual<N> {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Dual {
            v: self.v + o.v,
            d: std::array::from_fn(|k| self.d[k] + o.d[k]),
        }
    }
}

impl<const N: usize> Sub for Dual<N> {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        Dual {
            v: self.v - o.v,
            d: std::array::from_fn(|k| self.d[k] - o.d[k]),
        }
    }
}

#[allow(clippy::suspicious_arithmetic_impl)] // the product rule adds
impl<const N: usize> Mul for Dual<N> {
    type Output = Self;
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        Dual {
            v: self.v * o.v,
            d: std::array::from_fn(|k| self.d[k] * o.v + self.v * o.d[k]),
        }
    }
}

#[allow(clippy::suspicious_arithmetic_impl)] // the quotient rule
impl<const N: usize> Div for Dual<N> {
    type Output = Self;
    #[inline(always)]
    fn div(self, o: Self) -> Self {
        let inv = 1.0 / o.v;
        let v = self.v * inv;
        // (a/b)' = (a' − (a/b) b')/b
        Dual {
            v,
            d: std::array::from_fn(|k| (self.d[k] - v * o.d[k]) * inv),
        }
    }
}

impl<const N: usize> Neg for Dual<N> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        Dual {
            v: -self.v,
            d: self.d.map(|x| -x),
        }
    }
}

impl<const N: usize> Real for Dual<N> {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        Dual::constant(x)
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        self * a + b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derivatives_of_a_rational_function() {
        // f(x, y) = (x² y − 3x)/(1 + y), checked against the hand derivative.
        let (x, y) = (1.7, -0.4);
        let (dx, dy) = (Dual::<2>::variable(x, 0), Dual::<2>::variable(y, 1));
        let f = (dx * dx * dy - Dual::splat(3.0) * dx) / (Dual::splat(1.0) + dy);
        let g = |x: f64, y: f64| (x * x * y - 3.0 * x) / (1.0 + y);
        assert!((f.v - g(x, y)).abs() < 1e-15);
        let fx = (2.0 * x * y - 3.0) / (1.0 + y);
        let fy = (x * x * (1.0 + y) - (x * x * y - 3.0 * x)) / (1.0 + y).powi(2);
        assert!((f.d[0] - fx).abs() < 1e-14 && (f.d[1] - fy).abs() < 1e-14);
    }
}
