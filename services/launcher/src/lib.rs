//! The launcher's library side: the role processes' loops (`roles`), run as `rodloop role
//! <name>` — one executable, so that `cargo run -p rodloop-launcher` builds all of them — and
//! what they share (`process`).
pub mod process;
pub mod roles;
