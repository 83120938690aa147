//! The encoders allocate only while the caller's buffer grows: a buffer reused for the same
//! messages allocates nothing (counted by a global allocator of this test binary).
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use rodloop_ros::msgs::{float64_multi_array, joint_state, point_stamped, pose_array, Time};

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

struct Counting;

// SAFETY: every call is forwarded unchanged to the system allocator; the count is a side effect.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

fn encode_all(buf: &mut [Vec<u8>; 4], k: f64) {
    let stamp = Time::from_nanos(1_700_000_000_123_456_789);
    let poses = (0..81).map(|i| ([i as f64 * k, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]));
    pose_array(&mut buf[0], stamp, "rod_base", poses).expect("pose array");
    point_stamped(&mut buf[1], stamp, "rod_base", [k, 2.0, 3.0]).expect("point");
    let data = [k; 81 * 13];
    float64_multi_array(
        &mut buf[2],
        &[("node", 81, 81 * 13), ("field", 13, 13)],
        0,
        &data,
    )
    .expect("array");
    let names = ["a0", "a1", "a2", "a3"];
    joint_state(&mut buf[3], stamp, "", &names, &[k; 4], &[], &[k; 4]).expect("joints");
}

#[test]
fn a_reused_buffer_allocates_only_on_the_first_message() {
    // the allocator is this binary's: a Box counts
    let before = allocations();
    drop(std::hint::black_box(Box::new(0u64)));
    assert_eq!(
        allocations(),
        before + 1,
        "the counting allocator is active"
    );

    let mut bufs: [Vec<u8>; 4] = Default::default();
    encode_all(&mut bufs, 1.0);
    let before = allocations();
    for i in 0..100 {
        encode_all(&mut bufs, i as f64);
    }
    assert_eq!(
        allocations(),
        before,
        "allocations after the first encoding"
    );
    // the first encoding reserved enough: one allocation per buffer
    let mut fresh: [Vec<u8>; 4] = Default::default();
    let before = allocations();
    encode_all(&mut fresh, 1.0);
    assert_eq!(allocations() - before, 4, "one reserve per message");
}
