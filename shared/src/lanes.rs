//! A number type that is either one `f64` or four of them in a SIMD register (`wide::f64x4`), so
//! that each per-edge and per-node kernel is written once and runs four edges/nodes at a time,
//! with the scalar form for the remainder. Only +, −, ×, ÷ are used (no fused multiply-add), so
//! the vector and scalar forms give bit-identical results for the same inputs.

use std::ops::{Add, Div, Mul, Neg, Sub};
use wide::{f64x4, f64x8};

/// The lane types, re-exported for [`over_lanes`].
pub type F64x4 = f64x4;
pub type F64x8 = f64x8;

pub trait Lane:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    /// How many values one `Self` holds.
    const WIDTH: usize;
    fn splat(x: f64) -> Self;
    /// `WIDTH` consecutive values of `s` from index `i`.
    fn load(s: &[f64], i: usize) -> Self;
    /// Write the `WIDTH` values to `s` from index `i`.
    fn store(self, s: &mut [f64], i: usize);
}

impl Lane for f64 {
    const WIDTH: usize = 1;
    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn load(s: &[f64], i: usize) -> Self {
        s[i]
    }
    #[inline(always)]
    fn store(self, s: &mut [f64], i: usize) {
        s[i] = self;
    }
}

impl Lane for f64x4 {
    const WIDTH: usize = 4;
    #[inline(always)]
    fn splat(x: f64) -> Self {
        f64x4::splat(x)
    }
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
}

impl Lane for f64x8 {
    const WIDTH: usize = 8;
    #[inline(always)]
    fn splat(x: f64) -> Self {
        f64x8::splat(x)
    }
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
