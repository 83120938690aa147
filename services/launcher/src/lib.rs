//! The launcher's library side: the role processes' loops (`roles`), run as `rodloop role
//! <name>` — one executable, so that `cargo run -p rodloop-launcher` builds all of them — and
//! what they share (`process`).
pub mod bench_bookkeeping;
pub mod bench_loop;
pub mod block_contract;
pub mod cli;
pub mod closed_loop;
pub mod driving;
pub mod envelope;
pub mod identifiability;
pub mod process;
pub mod record;
pub mod roles;
pub mod supervisor;

// Counting allocations costs one relaxed atomic add per allocation; it lets `bench` prove that
// the hot loop allocates nothing. It is the allocator of every executable built on this library
// (`rodloop`, and the end-to-end tests' copy of it in `tests/`).
#[global_allocator]
static ALLOCATOR: rodloop_telemetry::alloc_count::CountingAllocator =
    rodloop_telemetry::alloc_count::CountingAllocator;
