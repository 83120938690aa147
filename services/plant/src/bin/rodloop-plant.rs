//! The plant as its own process: until the roles run as separate processes it runs the plant
//! alone — the rod released from rest under gravity, no controller, no estimator — with the
//! arguments of `rodloop run`, writing summary.json and tip.csv.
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
