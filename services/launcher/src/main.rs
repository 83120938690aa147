//! `rodloop`: the launcher (`rodloop_launcher::cli` is its command line).

fn main() {
    std::process::exit(rodloop_launcher::cli::main());
}
