//! A number type that is either one `f64` or four of them in a SIMD register (`wide::f64x4`), so
//! that each per-edge and per-node kernel is written once and runs four edges/nodes at a time,
//! with the scalar form for the remainder. Only +, −, ×, ÷ are used (no fused multiply-add), so
//! the vector and scalar forms give bit-identical results for the same inputs. Fused multiply-add
//! ([`Lane::mul_add`]) is one rounding in every form when the target has FMA, and an unfused
//! multiply and add in every form when it has not.

use std::ops::{Add, Div, Mul, Neg, Sub};
use wide::{f64x4, f64x8};

/// The lane types, re-exported for [`over_lanes`].
pub type F64x4 = f64x4;
pub type F64x8 = f64x8;

/// The arithmetic the rod kernels are written in: `f64`, SIMD lanes of it, or dual numbers
/// (forward-mode derivatives, `crate::dual`).
pub trait Real:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    fn splat(x: f64) -> Self;
    /// `self · a + b`.
    fn mul_add(self, a: Self, b: Self) -> Self;
}

/// A [`Real`] that is one or several `f64` loaded from and stored to slices.
pub trait Lane: Real {
    /// How many values one `Self` holds.
    const WIDTH: usize;
    /// `WIDTH` consecutive values of `s` from index `i`.
    fn load(s: &[f64], i: usize) -> Self;
    /// Write the `WIDTH` values to `s` from index `i`.
    fn store(self, s: &mut [f64], i: usize);
    /// The largest of the values (NaN if any is NaN).
    fn max_element(self) -> f64;
}

/// `a₀b₀ + a₁b₁ + a₂b₂` with fused multiply-adds.
#[inline(always)]
pub fn dot3<T: Real>(a0: T, b0: T, a1: T, b1: T, a2: T, b2: T) -> T {
    a2.mul_add(b2, a1.mul_add(b1, a0 * b0))
}

/// `ab − cd` with one fused multiply-add.
#[inline(always)]
pub fn diff_of_products<T: Real>(a: T, b: T, c: T, d: T) -> T {
    a.mul_add(b, -(c * d))
}

impl Real for f64 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        if cfg!(target_feature = "fma") {
            f64::mul_add(self, a, b)
        } else {
            self * a + b
        }
    }
}

impl Lane for f64 {
    const WIDTH: usize = 1;
    #[inline(always)]
    fn load(s: &[f64], i: usize) -> Self {
        s[i]
    }
    #[inline(always)]
    fn store(self, s: &mut [f64], i: usize) {
        s[i] = self;
    }
    #[inline(always)]
    fn max_element(self) -> f64 {
        self
    }
}

impl Real for f64x4 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        f64x4::splat(x)
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        if cfg!(target_feature = "fma") {
            f64x4::mul_add(self, a, b)
        } else {
            self * a + b
        }
    }
}

impl Lane for f64x4 {
    const WIDTH: usize = 4;
    #[inline(always)]
    fn load(s: &[f64], i: usize) -> Self {
        let mut a = [0.0; 4];
        a.copy_from_slice(&s[i..i + 4]);
        f64x4::new(a)
    }
    #[inline(always)]
    fn store(self, s: &mut [f64], i: usize) {
        s[i..i + 4].copy_from_slice(&self.to_array());
    }
    #[inline(always)]
    fn max_element(self) -> f64 {
        self.to_array().into_iter().fold(
            f64::NEG_INFINITY,
            |m, x| if x > m || x.is_nan() { x } else { m },
        )
    }
}

impl Real for f64x8 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        f64x8::splat(x)
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        if cfg!(target_feature = "fma") {
            f64x8::mul_add(self, a, b)
        } else {
            self * a + b
        }
    }
}

impl Lane for f64x8 {
    const WIDTH: usize = 8;
    #[inline(always)]
    fn load(s: &[f64], i: usize) -> Self {
        let mut a = [0.0; 8];
        a.copy_from_slice(&s[i..i + 8]);
        f64x8::new(a)
    }
    #[inline(always)]
    fn store(self, s: &mut [f64], i: usize) {
        s[i..i + 8].copy_from_slice(&self.to_array());
    }
    #[inline(always)]
    fn max_element(self) -> f64 {
        self.to_array().into_iter().fold(
            f64::NEG_INFINITY,
            |m, x| if x > m || x.is_nan() { x } else { m },
        )
    }
}

/// Call `$kernel::<T>(.., i)` for i in 0..len: with `f64x4` four at a time, then with `f64`.
#[macro_export]
macro_rules! over_lanes {
    ($len:expr, |$i:ident, $t:ident| $body:expr) => {{
        let len = $len;
        let mut $i = 0usize;
        while $i + 8 <= len {
            {
                type $t = $crate::lanes::F64x8;
                $body;
            }
            $i += 8;
        }
        while $i + 4 <= len {
            {
                type $t = $crate::lanes::F64x4;
                $body;
            }
            $i += 4;
        }
        while $i < len {
            {
                type $t = f64;
                $body;
            }
            $i += 1;
        }
    }};
}
