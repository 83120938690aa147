//! The launcher's library side: the role processes' loops (`roles`), run as `rodloop role
//! <name>` — one executable, so that `cargo run -p rodloop-launcher` builds all of them — and
//! what they share (`process`).
pub mod bench_loop;
pub mod cli;
pub mod closed_loop;
pub mod figures;
pub mod multi;
pub mod process;
pub mod record;
pub mod roles;
