use rodloop_plant::simulator::Simulator;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::{internal_loads, Loads};
fn main() {
    for nodes in [21usize, 41, 81] {
        let mut c = Config::default();
        c.rod.nodes = nodes;
        let mut sim = Simulator::new(&c).unwrap();
        for _ in 0..2000 { sim.step(); }
        let t0 = std::time::Instant::now();
        for _ in 0..20000 { sim.step(); }
        let el = t0.elapsed(); dbg(&sim);
        let mut loads = Loads::new(nodes);
        let t1 = std::time::Instant::now();
        for _ in 0..100000 { internal_loads(sim.model(), std::hint::black_box(sim.state()), &mut loads); }
        let el2 = t1.elapsed();
        println!("nodes {nodes}: {:.3} us/tick ({} substeps), loads {:.3} us", el.as_secs_f64()*1e6/20000.0, sim.bound().substeps, el2.as_secs_f64()*1e6/100000.0);
    }
}
#[allow(dead_code)]
fn dbg(sim: &Simulator) { let st = sim.state(); let m = (0..st.nodes()).map(|i| st.angular_velocity(i).norm()).fold(0.0, f64::max); println!("max |w| {m}"); }
