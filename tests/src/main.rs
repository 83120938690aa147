//! `rodloop-e2e`: the `rodloop` executable, built in this package so that its end-to-end tests
//! can start it (`CARGO_BIN_EXE_rodloop-e2e`); the roles it spawns are itself.

fn main() {
    std::process::exit(rodloop::cli::main());
}
