//! `rodloop`: the command line ([`rodloop::cli`]).

fn main() {
    std::process::exit(rodloop::cli::main());
}
