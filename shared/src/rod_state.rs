//! The state of the discrete rod, per node: position p (global), rotation R (body → global),
//! global linear velocity v and body angular velocity ω — the states of the paper's "PDE model with
//! minimum number of states" (eq. (9)). Stored as structure-of-arrays so the per-node loops of the
//! integrator and of the internal-load operator vectorize.

use crate::cosserat::{Grid, M3, V3};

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
    pub fn is_finite(&self) -> bool {
        self.p
            .iter()
            .chain(self.r.iter())
            .chain(self.v.iter())
            .chain(self.w.iter())
            .all(|c| c.iter().all(|x| x.is_finite()))
    }
}
