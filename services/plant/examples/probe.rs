use rodloop_plant::simulator::Simulator;
use rodloop_shared::config::Config;
fn main() {
    for nodes in [21usize, 41, 81] {
        let mut c = Config::default();
        c.rod.nodes = nodes;
        c.rod.damping = 20.0;
        let mut sim = Simulator::new(&c).unwrap();
        let t0 = std::time::Instant::now();
        for _ in 0..10000 { sim.step(); }
        let el = t0.elapsed();
        println!("nodes {nodes}: bound {:?} tip {:?} {:.3} us/tick", sim.bound(), sim.tip().as_slice(), el.as_secs_f64()*1e6/10000.0);
    }
}
