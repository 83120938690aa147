//! The measurement model: a sensor marker at arclength s sits on the estimator's centreline
//! between the nodes a and a + 1 around it, y = (1 − t) p_a + t p_{a+1} + w with t = s/ds − a
//! (piecewise linear in s, the same chord the sensor's simulation draws). Its Jacobian H has
//! two 3 × 3 blocks per marker, (1 − t)I on δp_a and tI on δp_{a+1} (none on the clamped base
//! node 0, which has no error state); checked against finite differences in
//! `tests/observation.rs`.

use rodloop_shared::cosserat::{Grid, RodState, V3};
use rodloop_shared::grids::Interpolation;

/// Per marker, the (free node, weight) pairs of its row of H (a weight 0 where the marker has
/// no second node or the node is the base).
#[derive(Clone, Debug)]
pub struct Observation {
    entries: Vec<[(usize, f64); 2]>,
    at: Interpolation,
}

impl Observation {
    /// Markers at arclengths `s` of `grid`.
    pub fn markers(grid: &Grid, s: &[f64]) -> Observation {
        let at = Interpolation::at(grid, s);
        let entries = at
            .places()
            .iter()
            .map(|pl| {
                // no entry for the base (no error state) or past the last node (t = 0)
                let entry = |node: usize, w: f64| match node {
                    i if i == 0 || i >= grid.nodes || w == 0.0 => (0, 0.0),
                    i => (i - 1, w),
                };
                [entry(pl.a, 1.0 - pl.t), entry(pl.a + 1, pl.t)]
            })
            .collect();
        Observation { entries, at }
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
