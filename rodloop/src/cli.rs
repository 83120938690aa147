//! `rodloop`'s command line: `run` executes the configured scenario, `role` is one process of a
//! multi-process run, `bench` measures, `diag` runs the filter's diagnostics.
use crate::run::{execute_with, RunArgs};
use clap::{Parser, Subcommand};
use rodloop_bench::riccati::RiccatiBenchArgs;
use rodloop_bench::ring as bench_loop;
use rodloop_bench::sim::SimBenchArgs;
use rodloop_experiments::{envelope, identifiability};
use rodloop_runtime::{block_contract, closed_loop, process, roles};

#[derive(Parser)]
#[command(
    name = "rodloop",
    version,
    about = "PDE-based control and estimation of a soft robotic arm (Zheng & Lin): plant, estimator and controller"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the configured scenario — by default the paper's: the tracking controller driven by
    /// the EKF's estimate from noisy positions, plant, estimator and controller as three
    /// processes over iceoryx2 — and write summary.json, tip.csv, errors.csv, errors.svg and
    /// tracking.svg to the output folder.
    Run(LaunchArgs),
    /// One role of a multi-process run (started by `rodloop run`, not by hand).
    #[command(hide = true)]
    Role {
        #[command(subcommand)]
        which: RoleCmd,
    },
    /// Print the block contract as JSON: each block's iceoryx2 type name, size, alignment and
    /// field offsets, the layout hash and contract attribute of a grid, the topics' services
    /// (for drivers written in other languages: docs/driver.md).
    Blocks(block_contract::BlocksArgs),
    /// The live multi-process runs of this user, one JSON line each: prefix, iceoryx2 root
    /// folder, launcher PID, start time, mode, output folder (docs/driver.md, "The run's
    /// domain").
    Runs,
    /// The configuration's keys: `--reference` prints every key with its type, default,
    /// accepted values and meaning, as Markdown (docs/reference/config.md is this output).
    Config {
        #[arg(long)]
        reference: bool,
    },
    /// The filter's diagnostics in a single-process run (not part of the suite): its
    /// covariance in the closed loop, a held gain's error map, the estimate's angular errors.
    Diag {
        #[command(subcommand)]
        which: DiagCmd,
    },
    /// Benchmarks on a pinned core.
    Bench {
        #[command(subcommand)]
        which: BenchCmd,
    },
}

#[derive(clap::Args)]
struct LaunchArgs {
    #[command(flatten)]
    run: RunArgs,
    /// multi: plant, estimator and controller as three processes in lockstep; single: the same
    /// steps in this process. Both give bit-identical blocks (summary.json `digest`).
    #[arg(long, value_enum, default_value_t = Mode::Multi)]
    mode: Mode,
    /// The driver ticks on the wall clock at 1/dt; a command that misses its tick is a counted
    /// deadline miss (summary.json, and latency histograms in DIR). Multi-process mode only.
    #[arg(long)]
    realtime: bool,
    /// The run's iceoryx2 prefix (multi-process mode; letters, digits and `_`, at most 24):
    /// where a monitor finds it. By default a random one, printed at the start.
    #[arg(long)]
    prefix: Option<String>,
}

#[derive(Subcommand)]
enum RoleCmd {
    /// The simulator as the driver.
    Plant(process::ProcessArgs),
    /// The recorded run of `services.record` as the driver.
    Replay(process::ProcessArgs),
    Estimator(process::ProcessArgs),
    Controller(process::ProcessArgs),
    /// The simulator as the driver, its measurements poisoned where RODLOOP_POISON says
    /// (fault injection: tests and drills).
    Poison(process::ProcessArgs),
    /// One host's side of a run split across two (`services.here`): the blocks between the
    /// hosts, over Zenoh.
    Link(process::ProcessArgs),
    /// The arm on ROS 2 topics (rmw_zenoh's wire format), from the observer copies (`[ros]`).
    Ros(process::ProcessArgs),
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Mode {
    Multi,
    Single,
}

#[derive(Subcommand)]
enum DiagCmd {
    /// The filter's covariance in the closed loop, and the spectral radius of its tick map at
    /// a controlled state.
    Closed(rodloop_experiments::diag::closed::ClosedArgs),
    /// Whether a gain held over the next tick is a stable filter for the estimator's stiff
    /// modes, at a tick of an envelope row's run.
    HeldGain(rodloop_experiments::diag::held_gain::HeldGainArgs),
    /// Where the estimate's angular-velocity error lives along the arm.
    Stiff(rodloop_experiments::diag::stiff::StiffArgs),
}

#[derive(Subcommand)]
enum BenchCmd {
    /// One simulated second of the plant at 21/41/81 nodes against PyElastica 1.0.
    Sim(SimBenchArgs),
    /// The covariance (Riccati) step of each estimator variant at 21/41/81 nodes: HDR
    /// percentiles, FLOPs, and the fraction of this machine's measured matmul peak.
    Riccati(RiccatiBenchArgs),
    /// The controller's step on the critical path: prepared, with a new material arriving
    /// with the estimate (bending, density), and unprepared, alternated round by round.
    Controller(rodloop_bench::controller::ControllerBenchArgs),
    /// The transport's cost: one hop between cores and the three-process ring over iceoryx2
    /// and over Unix sockets (the baseline), and the loop itself (tick period, critical path,
    /// Riccati on the second core).
    Loop(bench_loop::LoopBenchArgs),
    /// The real-time loop for `--minutes` (10) with a CPU hog on the other core: deadline
    /// misses, p99.99 latencies and each process's memory growth after the warm-up.
    Soak(bench_loop::SoakArgs),
    /// The robustness envelope: every scenario of the matrix (uncertain and wrong starts,
    /// harsher swings, a bent setpoint, other sensor noises) for every seed, single-process:
    /// converged or not, final tracking error, estimation error, filter consistency (NEES);
    /// envelope.md, envelope.json and envelope.svg in --out.
    Envelope(envelope::EnvelopeArgs),
    /// How well a row's sensor could know the arm's material, whatever the estimator: the
    /// Cramér–Rao bound of its run on E and ρ, carried to the final position, against the
    /// tracking target.
    Identifiability(identifiability::IdentifiabilityArgs),
    /// A plant-only single-process run, record off and on, against the simulator alone,
    /// alternated round by round: what the run's bookkeeping costs (medians and ratios).
    Bookkeeping(rodloop_bench::bookkeeping::BookkeepingArgs),
    /// The hop between two hosts of a split run: each block at each grid over the link's Zenoh
    /// peer (TCP, loopback by default), beside iceoryx2's hop between two cores, alternated.
    Link(rodloop_bench::link::LinkBenchArgs),
    /// Where the roles' core's tick goes, part by part, at each estimator grid: the three
    /// roles' steps in one process on a pinned core, each part timed, the grids alternated.
    Budget(rodloop_bench::budget::BudgetBenchArgs),
    /// A peer process of `bench loop` (started by it, not by hand).
    #[command(hide = true)]
    Peer(bench_loop::PeerArgs),
}

/// A benchmark's or a diagnostic's end: its report printed and exit code 0, or its one error
/// line and 2.
fn finish<T, E: std::fmt::Display>(result: Result<T, E>, print: impl FnOnce(&T)) -> i32 {
    match result {
        Ok(report) => {
            print(&report);
            0
        }
        Err(e) => {
            eprintln!("rodloop: error: {e:#}");
            2
        }
    }
}

/// Parses the command line, runs it, and gives the process's exit code.
///
/// Long because it is one `match` over the subcommands, each arm a call into the crate that
/// owns it and the mapping of its error to an exit code: a table, read top to bottom.
pub fn main() -> i32 {
    let cli = Cli::parse();
    let code = match cli.command {
        Cmd::Run(args) => match (args.mode, args.realtime) {
            // a bad prefix, or one a live run has, is bad input, refused before the output
            // folder is made
            (Mode::Multi, _)
                if args
                    .prefix
                    .as_deref()
                    .is_some_and(|p| rodloop_shared::domain::check_free(p).is_err()) =>
            {
                if let Some(Err(e)) = args
                    .prefix
                    .as_deref()
                    .map(rodloop_shared::domain::check_free)
                {
                    eprintln!("rodloop: error: {e}");
                }
                2
            }
            (Mode::Multi, realtime) => execute_with(&args.run, &|config, out| {
                rodloop_supervisor::run(config, out, realtime, args.prefix.as_deref())
            }),
            (Mode::Single, _) if args.prefix.is_some() => {
                eprintln!("rodloop: error: --prefix needs --mode multi (a single-process run has no iceoryx2 domain)");
                2
            }
            (Mode::Single, false) => {
                let mut run = args.run.clone();
                run.one_process = true;
                execute_with(&run, &closed_loop::run)
            }
            (Mode::Single, true) => {
                eprintln!("rodloop: error: --realtime needs --mode multi (the driver process is the clock)");
                2
            }
        },
        Cmd::Config { reference } => {
            match reference {
                true => {
                    print!("{}", rodloop_shared::config_reference::markdown());
                    0
                }
                false => {
                    eprintln!("rodloop: error: `rodloop config` needs --reference (the only thing it prints)");
                    2
                }
            }
        }
        Cmd::Diag { which } => {
            use rodloop_experiments::diag;
            let result = match which {
                DiagCmd::Closed(a) => diag::closed::run(&a),
                DiagCmd::HeldGain(a) => diag::held_gain::run(&a),
                DiagCmd::Stiff(a) => diag::stiff::run(&a),
            };
            finish(result, |()| {})
        }
        Cmd::Blocks(args) => match block_contract::for_args(&args) {
            Ok(contract) => {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&contract).unwrap_or_default()
                );
                0
            }
            Err(e) => {
                eprintln!("rodloop: error: {e}");
                2
            }
        },
        Cmd::Runs => match rodloop_shared::domain::live_runs() {
            Ok(runs) => {
                for r in runs {
                    println!("{}", serde_json::to_string(&r).unwrap_or_default());
                }
                0
            }
            Err(e) => {
                eprintln!("rodloop: error: {e}");
                1
            }
        },
        Cmd::Role { which } => match which {
            RoleCmd::Plant(a) => roles::plant::main(&a),
            RoleCmd::Replay(a) => roles::replay::main(&a),
            RoleCmd::Estimator(a) => roles::estimator::main(&a),
            RoleCmd::Controller(a) => roles::controller::main(&a),
            RoleCmd::Poison(a) => roles::poison::main(&a),
            RoleCmd::Link(a) => rodloop_link::main(&a),
            RoleCmd::Ros(a) => rodloop_link::ros::main(&a),
        },
        Cmd::Bench { which } => match which {
            BenchCmd::Sim(args) => {
                finish(rodloop_bench::sim::run(&args), rodloop_bench::sim::print)
            }
            BenchCmd::Riccati(args) => finish(
                rodloop_bench::riccati::run_and_write(&args),
                rodloop_bench::riccati::print,
            ),
            BenchCmd::Controller(args) => finish(
                rodloop_bench::controller::run(&args),
                rodloop_bench::controller::print,
            ),
            BenchCmd::Loop(args) => finish(bench_loop::run(&args), |report| {
                println!(
                    "{}",
                    serde_json::to_string_pretty(report).unwrap_or_default()
                )
            }),
            BenchCmd::Soak(args) => finish(bench_loop::soak(&args), |report| {
                println!(
                    "{}",
                    serde_json::to_string_pretty(report).unwrap_or_default()
                )
            }),
            BenchCmd::Envelope(args) => finish(
                envelope::run(&args).and_then(|outcomes| {
                    envelope::write(&outcomes, &args.out, args.json.as_deref())?;
                    Ok(outcomes)
                }),
                |outcomes| {
                    print!("{}", envelope::markdown(outcomes));
                    println!(
                        "(envelope.md, envelope.json, envelope.svg in {})",
                        args.out.display()
                    );
                },
            ),
            BenchCmd::Identifiability(args) => finish(identifiability::run(&args), |bounds| {
                print!("{}", identifiability::markdown(bounds))
            }),
            BenchCmd::Bookkeeping(args) => finish(
                rodloop_bench::bookkeeping::run(&args),
                rodloop_bench::bookkeeping::print,
            ),
            BenchCmd::Link(args) => {
                finish(rodloop_bench::link::run(&args), rodloop_bench::link::print)
            }
            BenchCmd::Budget(args) => finish(rodloop_bench::budget::run_and_write(&args), |b| {
                rodloop_bench::budget::print(b)
            }),
            BenchCmd::Peer(args) => match bench_loop::peer(&args) {
                Ok(()) => 0,
                Err(e) => {
                    eprintln!("rodloop bench peer: error: {e}");
                    1
                }
            },
        },
    };
    code
}
