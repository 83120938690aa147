//! The plant's step allocates nothing after start-up, at every grid size and on both paths of
//! the rotation update (series and libm), with gravity, damping and applied loads.
use rodloop_bench::alloc_count::{allocations, counting_active, CountingAllocator};
use rodloop_plant::simulator::{AppliedLoads, Simulator};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::V3;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn stepping_allocates_nothing() {
    assert!(
        counting_active(),
        "the counting allocator must be installed"
    );
    for nodes in [21usize, 41, 81] {
        let mut c = Config::default();
        c.rod.nodes = nodes;
        c.rod.damping = 0.5;
        let mut sim = Simulator::new(&c).expect("valid config");
        let mut applied = AppliedLoads::zeros(nodes);
        applied.moment[2][nodes - 1] = 0.3;
        applied.force[0][nodes / 2] = 1.0;
        sim.set_applied(&applied);
        // A fast spin at the tip sends the rotation update down its libm path too.
        let mut st = sim.state().clone();
        st.set_angular_velocity(nodes - 1, &V3::new(0.0, 0.0, 5000.0));
        sim.set_state(st);
        sim.step();
        let before = allocations();
        for _ in 0..500 {
            sim.step();
        }
        assert_eq!(
            allocations() - before,
            0,
            "{nodes} nodes: allocations in 500 ticks"
        );
    }
}
