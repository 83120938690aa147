//! The linearization 𝒜_ξ of the discrete rod dynamics (paper, appendix) about a state, in the
//! error coordinates ξ = (δp, δη, δv, δω) per free node with R' = R exp(δη^):
//!
//! ```text
//! δṗ = δv
//! δη̇ = −ω^ δη + δω
//! δv̇_i = m_i⁻¹ Σ_j (∂F_i/∂p_j δp_j + ∂F_i/∂η_j δη_j)
//! δω̇_i = (ρJw_i)⁻¹ [Σ_j (∂C_i/∂p_j δp_j + ∂C_i/∂η_j δη_j) + (R_iᵀ l_i)^ δη_i
//!        + ((ρJω)^ − ω^ρJ) δω_i]                                      (paper's 𝒜₄₄)
//! ```
//!
//! F_i, C_i are the plant's nodal loads (`rodloop_shared::cosserat`): their derivatives come from
//! forward-mode dual numbers through the same kernel the plant integrates (`edge_jacobian`), so
//! this is the exact Jacobian of the spatially discrete dynamics, not a second derivation of the
//! appendix's formulas; node i couples to its neighbours only (block tridiagonal).

use nalgebra::Matrix6;
use rodloop_shared::cosserat::{edge_jacobian, AppliedLoads, RodModel, RodState, M3, V3};
use rodloop_shared::so3::hat;

/// 𝒜_ξ's non-trivial blocks per free node a = i − 1 (node 0 is clamped and has no state).
#[derive(Clone, Debug)]
pub struct Linearization {
    /// `coupling[a][jj]`: rows (δv̇, δω̇) of node a, columns (δp, δη) of free node a − 1 + jj.
    pub coupling: Vec<[Matrix6<f64>; 3]>,
    /// The gyroscopic block (ρJ)⁻¹((ρJω)^ − ω^ρJ) of each node.
    pub gyro: Vec<M3>,
    /// ω of each node (for the δη row).
    pub omega: Vec<V3>,
}

impl Linearization {
    pub fn new(nodes: usize) -> Linearization {
        let m = nodes - 1;
        Linearization {
            coupling: vec![[Matrix6::zeros(); 3]; m],
            gyro: vec![M3::zeros(); m],
            omega: vec![V3::zeros(); m],
        }
    }

    /// Free nodes (state blocks).
    pub fn free_nodes(&self) -> usize {
        self.gyro.len()
    }
}

/// Fill `out` with 𝒜_ξ at `x` under the applied moments of `applied` (densities, global).
pub fn linearize(model: &RodModel, x: &RodState, applied: &AppliedLoads, out: &mut Linearization) {
    let n = model.grid.nodes;
    let m = n - 1;
    for blocks in out.coupling.iter_mut() {
        for b in blocks.iter_mut() {
            *b = Matrix6::zeros();
        }
    }
    // Edge j joins nodes j and j+1; its Jacobian columns: δp_j, δθ_j, δp_{j+1}, δθ_{j+1}.
    for j in 0..n - 1 {
        let jac = edge_jacobian(model, x, j);
        // node j gets +n (force) and +ca (couple); node j+1 gets −n and +cb.
        for (node, force_sign, couple_rows) in [(j, 1.0, 3usize), (j + 1, -1.0, 6usize)] {
            if node == 0 {
                continue;
            }
            let a = node - 1;
            for (end, col0) in [(j, 0usize), (j + 1, 6usize)] {
                if end == 0 {
                    continue;
                }
                let jj = end + 1 - node; // 0, 1 or 2: neighbour below, itself, above
                let block = &mut out.coupling[a][jj];
                for c in 0..6 {
                    for r in 0..3 {
                        block[(r, c)] += force_sign * jac[r][col0 + c];
                        block[(3 + r, c)] += jac[couple_rows + r][col0 + c];
                    }
                }
            }
        }
    }
    let rho_j = model.section.rho_inertia;
    for a in 0..m {
        let i = a + 1;
        let w = model.grid.weight(i);
        // the applied moment turned into the body frame: ∂(Rᵀl)/∂η = (Rᵀl)^
        let l = applied.moment(i) * w;
        let rl = x.rotation(i).transpose() * l;
        let h = hat(&rl);
        for r in 0..3 {
            for c in 0..3 {
                out.coupling[a][1][(3 + r, 3 + c)] += h[(r, c)];
            }
        }
        let (inv_m, inv_j) = (1.0 / model.mass(i), model.inertia(i).map(|v| 1.0 / v));
        for block in out.coupling[a].iter_mut() {
            for c in 0..6 {
                for r in 0..3 {
                    block[(r, c)] *= inv_m;
                    block[(3 + r, c)] *= inv_j[r];
                }
            }
        }
        let omega = x.angular_velocity(i);
        let jw = rho_j.component_mul(&omega);
        let jmat = M3::from_diagonal(&rho_j);
        out.gyro[a] = M3::from_diagonal(&rho_j.map(|v| 1.0 / v)) * (hat(&jw) - hat(&omega) * jmat);
        out.omega[a] = omega;
    }
}
