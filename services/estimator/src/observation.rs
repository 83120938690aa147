//! The measurement model: a sensor marker at arclength s sits on the estimator's centreline
//! between the nodes a and a + 1 around it, y = (1 − t) p_a + t p_{a+1} + w with t = s/ds − a
//! (piecewise linear in s, the same chord the sensor's simulation draws). Its Jacobian H has
//! two 3 × 3 blocks per marker, (1 − t)I on δp_a and tI on δp_{a+1} (none on the clamped base
//! node 0, which has no error state); checked against finite differences in
//! `tests/observation.rs`.
//!
//! A gyro at arclength s (an IMU, `sensor.imus`) measures the section's body angular velocity,
//! interpolated the same way: y = (1 − t) ω_a + t ω_{a+1} + w, so its H has the blocks (1 − t)I
//! on δω_a and tI on δω_{a+1} (ω is a body-frame state and the error δω adds to it,
//! [`crate::ekf::apply_correction`]: the rows are exact, not linearized). Its rows follow the
//! markers' (3 per gyro), with noise variance `gyro_ratio`·r (r the markers' variance), so that
//! whatever scales r for an update scales both alike.

use rodloop_shared::cosserat::{Grid, RodState, V3};
use rodloop_shared::grids::Interpolation;

/// Per marker, the (free node, weight) pairs of its row of H (a weight 0 where the marker has
/// no second node or the node is the base).
#[derive(Clone, Debug)]
pub struct Observation {
    entries: Vec<[(usize, f64); 2]>,
    at: Interpolation,
    /// The gyros' entries (on δω), where they sit, and their variance over the markers'.
    gyros: Vec<[(usize, f64); 2]>,
    gyros_at: Interpolation,
    gyro_ratio: f64,
}

/// H's entries of a grid's arclengths: (free node, weight) twice per place.
fn entries_of(grid: &Grid, at: &Interpolation) -> Vec<[(usize, f64); 2]> {
    at.places()
        .iter()
        .map(|pl| {
            // no entry for the base (no error state) or past the last node (t = 0)
            let entry = |node: usize, w: f64| match node {
                i if i == 0 || i >= grid.nodes || w == 0.0 => (0, 0.0),
                i => (i - 1, w),
            };
            [entry(pl.a, 1.0 - pl.t), entry(pl.a + 1, pl.t)]
        })
        .collect()
}

impl Observation {
    /// Markers at arclengths `s` of `grid`.
    pub fn markers(grid: &Grid, s: &[f64]) -> Observation {
        let at = Interpolation::at(grid, s);
        Observation {
            entries: entries_of(grid, &at),
            at,
            gyros: Vec::new(),
            gyros_at: Interpolation::at(grid, &[]),
            gyro_ratio: 1.0,
        }
    }

    /// The same markers and gyros at arclengths `s` whose noise variance is `ratio` times the
    /// markers'.
    pub fn with_gyros(mut self, grid: &Grid, s: &[f64], ratio: f64) -> Observation {
        self.gyros_at = Interpolation::at(grid, s);
        self.gyros = entries_of(grid, &self.gyros_at);
        self.gyro_ratio = ratio;
        self
    }

    pub fn gyros_count(&self) -> usize {
        self.gyros.len()
    }

    /// Rows of a measurement: 3 per marker, then 3 per gyro.
    pub fn rows(&self) -> usize {
        3 * (self.entries.len() + self.gyros.len())
    }

    /// Row j of H: its (error-state index, weight) pairs among `free` free nodes, and its
    /// noise variance as a multiple of the markers' (1 for a marker's row).
    pub fn row(&self, j: usize, free: usize) -> ([(usize, f64); 2], f64) {
        let (m, k) = (j / 3, j % 3);
        match m < self.entries.len() {
            true => {
                let e = self.entries[m];
                ([(6 * e[0].0 + k, e[0].1), (6 * e[1].0 + k, e[1].1)], 1.0)
            }
            false => {
                let e = self.gyros[m - self.entries.len()];
                let w = |a: usize| 6 * free + 6 * a + 3 + k;
                ([(w(e[0].0), e[0].1), (w(e[1].0), e[1].1)], self.gyro_ratio)
            }
        }
    }

    /// H's entries of gyro g: (free node, weight), twice.
    pub fn gyro_entries(&self, g: usize) -> &[(usize, f64); 2] {
        &self.gyros[g]
    }

    /// The gyros' variance over the markers'.
    pub fn gyro_ratio(&self) -> f64 {
        self.gyro_ratio
    }

    /// h(x) of the gyros: the body angular velocities at their places on `x`.
    pub fn predict_rates(&self, x: &RodState, out: &mut [V3]) {
        for (o, pl) in out.iter_mut().zip(self.gyros_at.places()) {
            *o = pl.lerp(&x.angular_velocity(pl.a), || x.angular_velocity(pl.a + 1));
        }
    }

    /// A marker at every free node of `grid` (the paper's sensor).
    pub fn every_free_node(grid: &Grid) -> Observation {
        let s: Vec<f64> = (1..grid.nodes).map(|i| grid.s(i)).collect();
        Observation::markers(grid, &s)
    }

    pub fn markers_count(&self) -> usize {
        self.entries.len()
    }

    /// H's entries of marker m: (free node, weight), twice.
    pub fn entries(&self, m: usize) -> &[(usize, f64); 2] {
        &self.entries[m]
    }

    /// h(x): the markers' positions on `x`.
    pub fn predict(&self, x: &RodState, out: &mut [V3]) {
        self.at.positions(x, out);
    }
}
