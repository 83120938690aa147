//! Diagnostic: tick-by-tick view of the free tip under the tracking law (not part of the suite).
use rodloop_controller::tracking::{node_errors, Controller, Gains};
use rodloop_controller::trajectory::{ArcTrajectory, Profile, Shape};
use rodloop_plant::simulator::{AppliedLoads, Simulator};
use rodloop_shared::config::Config;
use rodloop_shared::so3;
fn main() {
    let mut config = Config::default();
    config.sim.gravity = [0.0; 3];
    config.sim.dt = std::env::var("DT")
        .ok()
        .and_then(|x| x.parse().ok())
        .unwrap_or(2e-4);
    let Ok(mut sim) = Simulator::new(&config) else {
        return;
    };
    let model = sim.model().clone();
    let profile = if std::env::var("TAPER").is_ok() {
        Profile::Tapered
    } else {
        Profile::Uniform
    };
    let shape = if std::env::var("SWING").is_ok() {
        Shape::Swing
    } else {
        Shape::Setpoint
    };
    let tr = ArcTrajectory {
        shape,
        profile,
        length: 0.5,
        amplitude: 2.0,
        period: 2.0,
        offset: 1.0,
    };
    let Ok(mut ctl) = Controller::new(&config, tr, Gains::uniform(21, 1.0, 2.0, 1.0, 2.0)) else {
        return;
    };
    let mut u = AppliedLoads::zeros(21);
    let ticks = (10.0 / config.sim.dt) as usize;
    for k in 0..=ticks {
        let x = sim.state().clone();
        if k + 6 > ticks || k % (ticks / 10) == 0 {
            let d = tr.at(0.5, sim.time());
            let e = node_errors(
                &x.position(20),
                &x.rotation(20),
                &x.velocity(20),
                &x.angular_velocity(20),
                &d,
            );
            let sup = ctl.errors(&x, sim.time());
            println!(
                "k {k} sup e_p {:.3e} e_R {:.3e} e_v {:.3e} e_w {:.3e}",
                sup.p, sup.r, sup.v, sup.w
            );
            let rel = so3::log(&(x.rotation(19).transpose() * x.rotation(20)));
            println!(
                "k {k} e_R {:+.6e} e_w {:+.6e} w19 {:+.6e} w20 {:+.6e} rel {:+.9e} l_c {:+.6e}",
                e.e_r.x,
                e.e_w.x,
                x.angular_velocity(19).x,
                x.angular_velocity(20).x,
                rel.x,
                u.moment(20).x
            );
        }
        ctl.step(&x, sim.time(), &mut u);
        sim.set_applied(&u);
        sim.step();
        if k == 10000 {
            let x1 = sim.state();
            for i in 1..21 {
                let d = tr.at(model.grid.s(i), x.velocity(0).x + k as f64 * config.sim.dt);
                let (r, w) = (x.rotation(i), x.angular_velocity(i));
                let e = node_errors(&x.position(i), &r, &x.velocity(i), &w, &d);
                let rt_rd = r.tr_mul(&d.r);
                let l_star = rt_rd * d.w_t - e.e_r - e.e_w * 2.0 - w.cross(&(rt_rd * d.w));
                let f_star = d.v_t - e.e_p - e.e_v * 2.0;
                let wdot = (x1.angular_velocity(i) - w) / config.sim.dt;
                let vdot = (x1.velocity(i) - x.velocity(i)) / config.sim.dt;
                println!("node {i}: l*x {:+.4e} ω̇x {:+.4e} | f*y {:+.4e} v̇y {:+.4e} f*z {:+.4e} v̇z {:+.4e}", l_star.x, wdot.x, f_star.y, vdot.y, f_star.z, vdot.z);
            }
        }
    }
}
