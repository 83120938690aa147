//! The `rodloop` executable's library: its command line ([`cli`]). The roles of a multi-process
//! run are this executable too (`rodloop role <name>`), so that one build gives all of them.
pub mod cli;
pub mod output_folder;
pub mod run;

// Counting allocations costs one relaxed atomic add per allocation; it lets `bench` prove that
// the hot loop allocates nothing. It is the allocator of every executable built on this library
// (`rodloop`, and the end-to-end tests' copy of it in `tests/`).
#[global_allocator]
static ALLOCATOR: rodloop_telemetry::alloc_count::CountingAllocator =
    rodloop_telemetry::alloc_count::CountingAllocator;
