//! Between grids: the estimator (and the controller) work on a grid of their own, the plant on
//! its own, and the sensor sees markers at arclengths of neither. Three maps, each built once
//! and applied per tick without allocating:
//!
//! - [`Interpolation`]: values at arclengths from the nodes of a grid, piecewise linear in s —
//!   a marker's position from the nodes around it (the sensor; the estimator's measurement
//!   model, whose H has two entries per marker), a state on another grid ([`Interpolation::state`]).
//! - [`LoadMap`]: the command's load densities, piecewise linear in s on the controller's grid,
//!   onto the plant's grid by L² projection onto its hat functions (the consistent load
//!   vector): for hats φ_i of the target grid, Σ_j M_ij g_j = ∫ f φ_i ds with the mass matrix
//!   M_ij = ∫ φ_i φ_j ds. Since Σ_i φ_i = 1 and Σ_i s_i φ_i = s, the projection keeps ∫ f ds and
//!   ∫ s f ds exactly: the total force and its moment about the base, and the total moment
//!   density (finite elements: e.g. Hughes, *The Finite Element Method*, §1.16; the L² projection
//!   reproduces what lies in the target space).

use crate::cosserat::{AppliedLoads, Grid, RodState, V3};
use crate::so3;

/// Where arclength s falls on a grid: the node a at or below it and the fraction t ∈ [0, 1)
/// of the way to node a + 1 (an s beyond the grid's end is clamped to it; at a node, t = 0 and
/// node a + 1 is never read, so a may be the last node).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Place {
    pub a: usize,
    pub t: f64,
}

impl Place {
    pub fn on(grid: &Grid, s: f64) -> Place {
        let x = (s / grid.ds).clamp(0.0, (grid.nodes - 1) as f64);
        let a = (x.floor() as usize).min(grid.nodes - 2);
        let t = x - a as f64;
        // a place within rounding of a node is that node: a sample there is the node's value
        // bit for bit (nested grids sample their shared nodes exactly)
        match t {
            t if t < 1e-12 => Place { a, t: 0.0 },
            t if t > 1.0 - 1e-12 => Place { a: a + 1, t: 0.0 },
            t => Place { a, t },
        }
    }

    /// (1 − t) x_a + t x_{a+1}; x_a itself at t = 0.
    pub fn lerp(&self, xa: &V3, xb: impl FnOnce() -> V3) -> V3 {
        match self.t {
            0.0 => *xa,
            t => xa * (1.0 - t) + xb() * t,
        }
    }
}

/// Values at a list of arclengths from the nodes of one grid.
#[derive(Clone, Debug)]
pub struct Interpolation {
    places: Vec<Place>,
    /// Every place a node of its own index (the same grid): [`Interpolation::state`] copies.
    nodes_themselves: bool,
}

impl Interpolation {
    /// At arclengths `s` of `grid`.
    pub fn at(grid: &Grid, s: &[f64]) -> Interpolation {
        let places: Vec<Place> = s.iter().map(|&s| Place::on(grid, s)).collect();
        Interpolation {
            nodes_themselves: places.len() == grid.nodes
                && places
                    .iter()
                    .enumerate()
                    .all(|(i, pl)| pl.a == i && pl.t == 0.0),
            places,
        }
    }

    /// At the nodes of grid `to`.
    pub fn nodes_of(grid: &Grid, to: &Grid) -> Interpolation {
        let s: Vec<f64> = (0..to.nodes).map(|i| to.s(i)).collect();
        Interpolation::at(grid, &s)
    }

    pub fn places(&self) -> &[Place] {
        &self.places
    }

    /// The positions at the arclengths, from `x`'s nodes.
    pub fn positions(&self, x: &RodState, out: &mut [V3]) {
        for (o, pl) in out.iter_mut().zip(&self.places) {
            *o = pl.lerp(&x.position(pl.a), || x.position(pl.a + 1));
        }
    }

    /// `x` (on the grid) at the nodes of `out`'s grid: positions, velocities and body angular
    /// velocities piecewise linear in s, rotations along the geodesic
    /// R_a exp(t log(R_aᵀ R_{a+1})) (the same interpolation the strains assume between nodes).
    pub fn state(&self, x: &RodState, out: &mut RodState) {
        // every place a node of its own index (the same grid): the copy the loop below would
        // make, bit for bit, without its per-node geodesics
        if self.nodes_themselves && out.nodes() == x.nodes() && self.places.len() == x.nodes() {
            out.load_from(x);
            return;
        }
        for (i, pl) in self.places.iter().enumerate() {
            let (a, b) = (pl.a, pl.a + 1);
            out.set_position(i, &pl.lerp(&x.position(a), || x.position(b)));
            out.set_velocity(i, &pl.lerp(&x.velocity(a), || x.velocity(b)));
            out.set_angular_velocity(
                i,
                &pl.lerp(&x.angular_velocity(a), || x.angular_velocity(b)),
            );
            let ra = x.rotation(a);
            let r = match pl.t {
                0.0 => ra,
                t => ra * so3::exp(&(so3::log(&(ra.transpose() * x.rotation(b))) * t)),
            };
            out.set_rotation(i, &r);
        }
    }
}

/// ∫ over [lo, hi] of the product of two functions linear there, from their end values:
/// (hi − lo)/6 · [f(lo)(2g(lo) + g(hi)) + f(hi)(g(lo) + 2g(hi))] (Simpson is exact on it).
fn product_integral(lo: f64, hi: f64, f: (f64, f64), g: (f64, f64)) -> f64 {
    (hi - lo) / 6.0 * (f.0 * (2.0 * g.0 + g.1) + f.1 * (g.0 + 2.0 * g.1))
}

/// The hat function of node i of `grid` at s.
fn hat(grid: &Grid, i: usize, s: f64) -> f64 {
    (1.0 - ((s - grid.s(i)) / grid.ds).abs()).max(0.0)
}

/// The command's densities from the controller's grid onto the plant's (see the module note).
pub struct LoadMap {
    /// Equal grids: a copy.
    same: bool,
    /// B (target node i × source node j) = ∫ φ_i ψ_j ds as (i, first j, entries), banded.
    rows: Vec<(usize, Vec<f64>)>,
    /// The mass matrix's Cholesky-free tridiagonal factors (Thomas): the modified upper
    /// diagonal c' and the pivots.
    upper: Vec<f64>,
    pivot: Vec<f64>,
    diag_off: f64,
    /// Scratch, node by node: the 12 columns' sources (f, l, ḟ, l̇ per axis), then their
    /// right-hand sides and solutions.
    sources: Vec<[f64; COLUMNS]>,
    work: Vec<[f64; COLUMNS]>,
}

/// The columns of a command's loads: force, moment and their rates, three axes each.
const COLUMNS: usize = 12;

impl LoadMap {
    pub fn new(from: &Grid, to: &Grid) -> LoadMap {
        let same = from.nodes == to.nodes && from.ds == to.ds;
        let n = to.nodes;
        // every breakpoint of either grid where both span the arm: between two, both the
        // source's linear pieces and the target's hats are linear (a density is 0 past its
        // grid's end)
        let end = to.s(n - 1).min(from.s(from.nodes - 1));
        let mut cuts: Vec<f64> = (0..to.nodes)
            .map(|i| to.s(i))
            .chain((0..from.nodes).map(|j| from.s(j)))
            .filter(|&s| s <= end)
            .collect();
        cuts.sort_by(f64::total_cmp);
        cuts.dedup_by(|a, b| (*a - *b).abs() < 1e-14);
        let mut b = vec![vec![0.0; from.nodes]; n];
        for w in cuts.windows(2) {
            let (lo, hi) = (w[0], w[1]);
            if hi - lo < 1e-15 {
                continue;
            }
            let mid = 0.5 * (lo + hi);
            let (ti, tj) = (Place::on(to, mid).a, (mid / from.ds).floor() as usize);
            for i in ti..=(ti + 1).min(n - 1) {
                for j in tj..=(tj + 1).min(from.nodes - 1) {
                    if j >= from.nodes {
                        continue;
                    }
                    b[i][j] += product_integral(
                        lo,
                        hi,
                        (hat(to, i, lo), hat(to, i, hi)),
                        (hat(from, j, lo), hat(from, j, hi)),
                    );
                }
            }
        }
        let rows = b
            .into_iter()
            .map(|row| {
                let first = row.iter().position(|x| *x != 0.0).unwrap_or(0);
                let last = row.iter().rposition(|x| *x != 0.0).unwrap_or(0);
                (first, row[first..=last.max(first)].to_vec())
            })
            .collect();
        // M of hats on a uniform grid: ds/3 at the two ends, 2ds/3 inside, ds/6 beside the
        // diagonal; Thomas' forward sweep once
        let h = to.ds;
        let diag = |i: usize| match i == 0 || i + 1 == n {
            true => h / 3.0,
            false => 2.0 * h / 3.0,
        };
        let off = h / 6.0;
        let (mut upper, mut pivot) = (vec![0.0; n], vec![0.0; n]);
        pivot[0] = diag(0);
        upper[0] = off / pivot[0];
        for i in 1..n {
            pivot[i] = diag(i) - off * upper[i - 1];
            upper[i] = off / pivot[i];
        }
        LoadMap {
            same,
            rows,
            upper,
            pivot,
            diag_off: off,
            sources: vec![[0.0; COLUMNS]; from.nodes],
            work: vec![[0.0; COLUMNS]; n],
        }
    }

    /// The loads of `from` (on the source grid) as densities on the target grid: per column,
    /// g = M⁻¹ B f. The twelve columns go together, node by node: each Thomas sweep is a
    /// chain of divisions, and twelve side by side overlap (and vectorize) where one alone
    /// waits on each. Each column's operations are those of one column alone, in the same
    /// order (the same bits: `tests::columns_together_are_the_columns_alone`).
    pub fn apply(&mut self, from: &AppliedLoads, to: &mut AppliedLoads) {
        if self.same {
            to.copy_from(from);
            return;
        }
        for (j, src) in self.sources.iter_mut().enumerate() {
            for k in 0..3 {
                src[4 * k] = from.force[k][j];
                src[4 * k + 1] = from.moment[k][j];
                src[4 * k + 2] = from.force_rate[k][j];
                src[4 * k + 3] = from.moment_rate[k][j];
            }
        }
        // the right-hand sides B f: a sum over the row's band in order, from −0.0 as
        // `Iterator::sum` starts
        for ((first, row), r) in self.rows.iter().zip(self.work.iter_mut()) {
            let mut acc = [-0.0; COLUMNS];
            for (b, src) in row.iter().zip(&self.sources[*first..]) {
                for c in 0..COLUMNS {
                    acc[c] += b * src[c];
                }
            }
            *r = acc;
        }
        // Thomas: forward substitution, then back
        let n = self.work.len();
        let (off, pivot, upper) = (self.diag_off, &self.pivot, &self.upper);
        for c in 0..COLUMNS {
            self.work[0][c] /= pivot[0];
        }
        for i in 1..n {
            let before = self.work[i - 1];
            let g = &mut self.work[i];
            for c in 0..COLUMNS {
                g[c] = (g[c] - off * before[c]) / pivot[i];
            }
        }
        for i in (0..n - 1).rev() {
            let after = self.work[i + 1];
            let g = &mut self.work[i];
            for c in 0..COLUMNS {
                g[c] -= upper[i] * after[c];
            }
        }
        for (i, g) in self.work.iter().enumerate() {
            for k in 0..3 {
                to.force[k][i] = g[4 * k];
                to.moment[k][i] = g[4 * k + 1];
                to.force_rate[k][i] = g[4 * k + 2];
                to.moment_rate[k][i] = g[4 * k + 3];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// g = M⁻¹ B f for one column alone: the reference that [`LoadMap::apply`]'s twelve
    /// columns together must match bit for bit.
    fn column_alone(map: &LoadMap, f: &[f64], g: &mut [f64]) {
        let n = g.len();
        let rhs: Vec<f64> = map
            .rows
            .iter()
            .map(|(first, row)| row.iter().zip(&f[*first..]).map(|(b, x)| b * x).sum())
            .collect();
        g[0] = rhs[0] / map.pivot[0];
        for i in 1..n {
            g[i] = (rhs[i] - map.diag_off * g[i - 1]) / map.pivot[i];
        }
        for i in (0..n - 1).rev() {
            g[i] -= map.upper[i] * g[i + 1];
        }
    }

    #[test]
    fn columns_together_are_the_columns_alone() {
        for (a, b) in [(21, 81), (81, 21), (21, 41), (41, 21)] {
            let (from, to) = (Grid::new(0.5, a), Grid::new(0.5, b));
            let mut u = AppliedLoads::zeros(a);
            for j in 0..a {
                let s = from.s(j);
                for k in 0..3 {
                    let x = (k + 1) as f64;
                    u.force[k][j] = (7.0 * s * x).sin() - 0.3;
                    u.moment[k][j] = (3.0 * s + x).cos() * 1e-2;
                    u.force_rate[k][j] = s * s * x - 0.1;
                    u.moment_rate[k][j] = if j % 3 == 0 { -0.0 } else { 0.0 };
                }
            }
            let mut map = LoadMap::new(&from, &to);
            let mut v = AppliedLoads::zeros(b);
            map.apply(&u, &mut v);
            let mut g = vec![0.0; b];
            for k in 0..3 {
                for (f, got) in [
                    (&u.force[k], &v.force[k]),
                    (&u.moment[k], &v.moment[k]),
                    (&u.force_rate[k], &v.force_rate[k]),
                    (&u.moment_rate[k], &v.moment_rate[k]),
                ] {
                    column_alone(&map, f, &mut g);
                    for (x, y) in g.iter().zip(got.iter()) {
                        assert_eq!(x.to_bits(), y.to_bits(), "{a} → {b}: {x} against {y}");
                    }
                }
            }
        }
    }

    /// ∫ f ds and ∫ s f ds of a density piecewise linear on `grid` (exact: Simpson on each
    /// piece), per axis.
    fn integrals(grid: &Grid, f: &[Vec<f64>; 3]) -> (V3, V3) {
        let (mut total, mut first) = (V3::zeros(), V3::zeros());
        for k in 0..3 {
            for a in 0..grid.nodes - 1 {
                let (lo, hi) = (grid.s(a), grid.s(a + 1));
                let fa = (f[k][a], f[k][a + 1]);
                total[k] += product_integral(lo, hi, fa, (1.0, 1.0));
                first[k] += product_integral(lo, hi, fa, (lo, hi));
            }
        }
        (total, first)
    }

    fn loads(grid: &Grid, seed: f64) -> AppliedLoads {
        let mut u = AppliedLoads::zeros(grid.nodes);
        for i in 0..grid.nodes {
            let s = grid.s(i);
            for k in 0..3 {
                let w = seed + k as f64;
                u.force[k][i] = (7.0 * w * s).sin() + 0.3 * w;
                u.moment[k][i] = (3.0 * s + w).cos() * s;
                u.force_rate[k][i] = s * s * w - 0.1;
                u.moment_rate[k][i] = (11.0 * s * w).sin();
            }
        }
        u
    }

    /// Total force ∫ f ds and total moment about the base of the straight arm along z,
    /// ∫ (s ẑ × f + l) ds, of each pair of columns (f, l) and (ḟ, l̇).
    fn totals(grid: &Grid, u: &AppliedLoads) -> [V3; 4] {
        let moment = |f: &[Vec<f64>; 3], l: &[Vec<f64>; 3]| {
            let (_, sf) = integrals(grid, f);
            let (li, _) = integrals(grid, l);
            V3::z().cross(&sf) + li
        };
        [
            integrals(grid, &u.force).0,
            moment(&u.force, &u.moment),
            integrals(grid, &u.force_rate).0,
            moment(&u.force_rate, &u.moment_rate),
        ]
    }

    #[test]
    fn the_load_map_keeps_total_force_and_moment_about_the_base() {
        for (a, b) in [(21, 81), (81, 21), (21, 21), (41, 21), (21, 34)] {
            let (from, to) = (Grid::new(0.5, a), Grid::new(0.5, b));
            let u = loads(&from, 0.7);
            let mut v = AppliedLoads::zeros(b);
            LoadMap::new(&from, &to).apply(&u, &mut v);
            let (want, got) = (totals(&from, &u), totals(&to, &v));
            for (w, g) in want.iter().zip(&got) {
                let err = (w - g).norm() / w.norm();
                assert!(err < 1e-12, "{a} → {b}: {w} vs {g}: {err:e}");
            }
        }
    }

    #[test]
    fn a_finer_grid_gets_the_coarse_density_itself_and_an_equal_grid_a_copy() {
        let (coarse, fine) = (Grid::new(0.5, 21), Grid::new(0.5, 81));
        let u = loads(&coarse, 0.2);
        let mut v = AppliedLoads::zeros(81);
        LoadMap::new(&coarse, &fine).apply(&u, &mut v);
        // a piecewise linear density on the coarse grid lies in the fine grid's space: its
        // projection is itself, so the fine node 4j carries the coarse node j's value
        for j in 0..21 {
            for k in 0..3 {
                assert!((v.force[k][4 * j] - u.force[k][j]).abs() < 1e-11);
            }
        }
        let mut w = AppliedLoads::zeros(21);
        LoadMap::new(&coarse, &coarse).apply(&u, &mut w);
        assert_eq!(w, u);
    }

    #[test]
    fn a_state_resampled_on_its_own_grid_is_itself_bit_for_bit() {
        let grid = Grid::new(0.5, 21);
        let mut x = RodState::arc(&grid, &V3::new(0.3, -1.2, 0.4), &V3::new(0.1, 0.2, 0.0));
        for i in 0..21 {
            let s = i as f64;
            x.set_velocity(i, &V3::new(0.1 * s, -0.02 * s, 0.3));
            x.set_angular_velocity(i, &V3::new(-0.5, 0.01 * s * s, 0.2 * s));
        }
        let mut y = RodState::straight(&grid, &V3::zeros(), &so3::exp(&V3::zeros()));
        Interpolation::nodes_of(&grid, &grid).state(&x, &mut y);
        assert_eq!(y, x);
    }

    #[test]
    fn a_state_resampled_on_a_nested_grid_is_its_nodes_and_between_them_an_arc() {
        let fine = Grid::new(0.5, 81);
        let kappa = V3::new(0.0, 2.0, 0.5);
        let x = RodState::arc(&fine, &kappa, &V3::new(0.1, 0.0, 0.0));
        let coarse = Grid::new(0.5, 21);
        let mut y = RodState::straight(&coarse, &V3::zeros(), &so3::exp(&V3::zeros()));
        Interpolation::nodes_of(&fine, &coarse).state(&x, &mut y);
        for j in 0..21 {
            assert_eq!(y.position(j), x.position(4 * j));
            assert_eq!(y.rotation(j), x.rotation(4 * j));
        }
        // the other way the rotations are the arc's own: exp(s κ^) is a geodesic in s
        let back = RodState::arc(&coarse, &kappa, &V3::zeros());
        let mut z = RodState::straight(&fine, &V3::zeros(), &so3::exp(&V3::zeros()));
        Interpolation::nodes_of(&coarse, &fine).state(&back, &mut z);
        let exact = RodState::arc(&fine, &kappa, &V3::zeros());
        for i in 0..81 {
            assert!(
                (z.rotation(i) - exact.rotation(i)).norm() < 1e-12,
                "node {i}"
            );
        }
    }

    #[test]
    fn a_marker_between_nodes_is_where_the_chord_is() {
        let g = Grid::new(0.5, 21);
        let x = RodState::arc(&g, &V3::new(1.0, 0.0, 0.0), &V3::zeros());
        let m = Interpolation::at(&g, &[0.0125, 0.5, 0.1]);
        let mut out = vec![V3::zeros(); 3];
        m.positions(&x, &mut out);
        assert_eq!(out[0], (x.position(0) + x.position(1)) * 0.5);
        assert_eq!(out[1], x.position(20));
        assert_eq!(out[2], x.position(4));
    }
}
