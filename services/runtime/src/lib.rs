//! The runtime: the loop of each role process (`rodloop role <name>`) and of the driver
//! ([`driving`]), what the processes share ([`process`]), and the single-process loop that
//! calls the same role steps in one process ([`closed_loop`]).
pub mod block_contract;
pub mod closed_loop;
pub mod driving;
pub mod process;
pub mod roles;
