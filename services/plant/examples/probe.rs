//! Quick timing of the plant step: minimum over chunks of one simulated second, pinned by the
//! caller (e.g. `taskset -c 1`). The benchmark proper is `rodloop bench sim`.
use rodloop_shared::config::Config;
use rodloop_shared::dynamics::Simulator;
fn main() {
    for nodes in [21usize, 41, 81] {
        let mut c = Config::default();
        c.rod.nodes = nodes;
        let Ok(mut sim) = Simulator::new(&c) else {
            return;
        };
        for _ in 0..2000 {
            sim.step();
        }
        let mut best = f64::INFINITY;
        for _ in 0..20 {
            let t0 = std::time::Instant::now();
            for _ in 0..5000 {
                sim.step();
            }
            best = best.min(t0.elapsed().as_secs_f64() * 1e6 / 5000.0);
        }
        println!(
            "nodes {nodes}: best {best:.3} us/tick ({} substeps)",
            sim.bound().substeps
        );
    }
}
