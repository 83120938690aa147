//! The plant as its own process. Until the roles run as separate processes it runs the standalone
//! simulation exactly as `rodloop run` does (same arguments, same outputs).
use clap::Parser;
use rodloop_plant::cli::{execute, RunArgs};

#[derive(Parser)]
#[command(
    name = "rodloop-plant",
    version,
    about = "rodloop plant: the Cosserat rod simulator"
)]
struct Cli {
    #[command(flatten)]
    run: RunArgs,
}

fn main() {
    let cli = Cli::parse();
    std::process::exit(execute(&cli.run));
}
