//! `rodloop`: the launcher (`crate::cli` is its command line).
use rodloop_telemetry::alloc_count::CountingAllocator;

// Counting allocations costs one relaxed atomic add per allocation; it lets `bench` prove that
// the hot loop allocates nothing.
#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

fn main() {
    std::process::exit(rodloop_launcher::cli::main());
}
