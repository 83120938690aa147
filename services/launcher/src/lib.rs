//! The launcher's library side: what the role processes (`src/bin/`) share.
pub mod process;
