//! 𝒜_ξ against central finite differences of the spatially discrete dynamics it linearizes:
//! v̇_i = F_i(p, R)/m_i + g + f_c,i/ρσ, ω̇_i = (ρJw_i)⁻¹(C_i(p, R) + R_iᵀ w_i l_i) − J⁻¹ω×Jω.
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rodloop_estimator::linearization::{linearize, Linearization};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{internal_loads, AppliedLoads, Loads, RodModel, RodState, V3};
use rodloop_shared::so3;

fn accelerations(model: &RodModel, x: &RodState, u: &AppliedLoads, g: &V3) -> (Vec<V3>, Vec<V3>) {
    let n = model.grid.nodes;
    let mut loads = Loads::new(n);
    internal_loads(model, x, &mut loads);
    let rho_j = model.section.rho_inertia;
    let mut vdot = vec![V3::zeros(); n];
    let mut wdot = vec![V3::zeros(); n];
    for i in 1..n {
        let w = model.grid.weight(i);
        vdot[i] = loads.force(i) / model.mass(i) + g + u.force(i) / model.section.rho_area;
        let om = x.angular_velocity(i);
        let torque = loads.couple(i) + x.rotation(i).transpose() * (u.moment(i) * w);
        let jw = model.inertia(i).component_mul(&om);
        wdot[i] = (torque - om.cross(&jw)).component_div(&(rho_j * w));
    }
    (vdot, wdot)
}

fn random_state(model: &RodModel, rng: &mut rand_chacha::ChaCha8Rng) -> RodState {
    let mut x = RodState::straight(&model.grid, &V3::zeros(), &nalgebra::Matrix3::identity());
    let mut r = nalgebra::Matrix3::identity();
    let mut p = V3::zeros();
    for i in 1..model.grid.nodes {
        // a bent, twisted, stretched, sheared and moving rod
        r *= so3::exp(&V3::new(
            rng.random_range(-0.2..0.2),
            rng.random_range(-0.2..0.2),
            rng.random_range(-0.3..0.3),
        ));
        p += r * V3::new(
            rng.random_range(-0.002..0.002),
            rng.random_range(-0.002..0.002),
            model.grid.ds * rng.random_range(0.98..1.02),
        );
        x.set_position(i, &p);
        x.set_rotation(i, &r);
        x.set_velocity(
            i,
            &V3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ),
        );
        x.set_angular_velocity(
            i,
            &V3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
            ),
        );
    }
    x
}

#[test]
fn the_linearization_matches_finite_differences_of_the_discrete_dynamics() {
    let mut config = Config::default();
    config.rod.nodes = 9;
    let model = RodModel::new(&config.rod);
    let g = Vector3::from(config.sim.gravity);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for trial in 0..3 {
        let x = random_state(&model, &mut rng);
        let mut u = AppliedLoads::zeros(9);
        for i in 1..9 {
            let (f, l) = (
                V3::new(0.3, -0.2, 0.1) * i as f64,
                V3::new(-0.05, 0.02, 0.04) * i as f64,
            );
            u.set(i, &f, &l);
        }
        let mut lin = Linearization::new(9);
        linearize(&model, &x, &u, &mut lin);
        let h = 1e-6;
        // worst error and largest entry per column kind (δp, δη, δω) and row kind (v̇, ω̇), so a
        // small block (the gyroscopic one) is held to its own scale
        let mut worst = [[0.0f64; 2]; 3];
        let mut scale = [[0.0f64; 2]; 3];
        for a in 0..8 {
            let node = a + 1;
            for comp in 0..9 {
                // comp 0..3: δp, 3..6: δη, 6..9: δω
                // ω enters quadratically: a central difference is exact at any step, and a large
                // one keeps the rounding of the big elastic terms out of the small gyroscopic block
                let h = if comp < 6 { h } else { 1e-2 };
                let perturbed = |sign: f64| {
                    let mut x2 = x.clone();
                    let mut d = V3::zeros();
                    d[comp % 3] = sign * h;
                    match comp / 3 {
                        0 => x2.set_position(node, &(x.position(node) + d)),
                        1 => x2.set_rotation(node, &(x.rotation(node) * so3::exp(&d))),
                        _ => x2.set_angular_velocity(node, &(x.angular_velocity(node) + d)),
                    }
                    accelerations(&model, &x2, &u, &g)
                };
                let ((vp, wp), (vm, wm)) = (perturbed(1.0), perturbed(-1.0));
                for b in 0..8 {
                    let row_node = b + 1;
                    for k in 0..3 {
                        let fd_v = (vp[row_node][k] - vm[row_node][k]) / (2.0 * h);
                        let fd_w = (wp[row_node][k] - wm[row_node][k]) / (2.0 * h);
                        let (an_v, an_w) = if comp < 6 {
                            match (a + 1).checked_sub(b) {
                                Some(d) if d <= 2 => {
                                    let blk = &lin.coupling[b][d];
                                    (blk[(k, comp)], blk[(3 + k, comp)])
                                }
                                _ => (0.0, 0.0),
                            }
                        } else if a == b {
                            (0.0, lin.gyro[b][(k, comp - 6)])
                        } else {
                            (0.0, 0.0)
                        };
                        let c = comp / 3;
                        worst[c][0] = worst[c][0].max((fd_v - an_v).abs());
                        worst[c][1] = worst[c][1].max((fd_w - an_w).abs());
                        scale[c][0] = scale[c][0].max(fd_v.abs());
                        scale[c][1] = scale[c][1].max(fd_w.abs());
                    }
                }
            }
        }
        for c in 0..3 {
            for r in 0..2 {
                let rel = worst[c][r] / scale[c][r].max(1e-300);
                eprintln!("trial {trial}: column kind {c} row kind {r}: relative error {rel:.3e} (scale {:.3e})", scale[c][r]);
                if scale[c][r] > 0.0 {
                    assert!(rel < 1e-6, "trial {trial}, block ({c},{r}): {rel}");
                }
            }
        }
    }
}
