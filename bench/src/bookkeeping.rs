//! `rodloop bench bookkeeping`: what a run costs beyond its simulator. A plant-only
//! single-process run (no estimator, no controller) with the record off and on, against the
//! simulator alone (`bench sim`'s loop), alternated round by round in one process so that the
//! machine's drift falls on all three alike; the ratios are taken per round and their medians
//! reported, beside the targets (2× with the record off, 3× with it on:
//! docs/decisions/0009-record-off-the-loop.md).

use rodloop_runtime::closed_loop;
use rodloop_shared::config::Config;
use serde::Serialize;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct BookkeepingArgs {
    /// The plant's node count.
    #[arg(long, default_value_t = 21)]
    pub nodes: usize,
    /// Simulated seconds per run.
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
    /// Rounds (each: the simulator alone, the run with the record off, the run with it on).
    #[arg(long, default_value_t = 5)]
    pub rounds: usize,
    /// Write the report as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Override one key of the plant-only runs after the bench's own, e.g.
    /// `--set output.compression="none"`; repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

/// One round, in ms of wall time per simulated second.
#[derive(Debug, Clone, Serialize)]
pub struct Round {
    pub simulator_ms: f64,
    pub record_off_ms: f64,
    pub record_on_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BookkeepingReport {
    pub nodes: usize,
    pub seconds: f64,
    pub rounds: Vec<Round>,
    pub simulator_ms_median: f64,
    pub record_off_ms_median: f64,
    pub record_on_ms_median: f64,
    /// Medians of the per-round ratios to the simulator alone.
    pub record_off_ratio: f64,
    pub record_on_ratio: f64,
    pub record_off_target: f64,
    pub record_on_target: f64,
}

fn median(mut x: Vec<f64>) -> f64 {
    x.sort_by(f64::total_cmp);
    match x.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => x[n / 2],
        n => 0.5 * (x[n / 2 - 1] + x[n / 2]),
    }
}

/// A plant-only run of `args.seconds` into a scratch folder: ms of wall time per simulated
/// second (the loop's own clock, as `rodloop run` prints it).
fn plant_only(args: &BookkeepingArgs, record: bool, dir: &std::path::Path) -> Result<f64, String> {
    let sets: Vec<String> = [
        format!("rod.nodes={}", args.nodes),
        format!("sim.duration={}", args.seconds),
        "estimator.enabled=false".into(),
        "control.enabled=false".into(),
        format!("output.record={record}"),
    ]
    .into_iter()
    .chain(args.sets.iter().cloned())
    .collect();
    let config = Config::load(None, &sets).map_err(|e| e.to_string())?;
    let out = dir.join(if record { "on" } else { "off" });
    let report = closed_loop::run(&config, &out).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(&out);
    Ok(1e3 * report.wall_time_s / args.seconds)
}

pub fn run(args: &BookkeepingArgs) -> Result<BookkeepingReport, String> {
    if !(3..=161).contains(&args.nodes)
        || args.rounds == 0
        || !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 600.0)
    {
        return Err(format!(
            "--nodes {} --seconds {} --rounds {}: accepted are 3–161 nodes, 0 < seconds ≤ 600 and at least one round",
            args.nodes, args.seconds, args.rounds
        ));
    }
    let dir = std::env::temp_dir().join(format!("rodloop-bookkeeping-{}", std::process::id()));
    let mut rounds = Vec::with_capacity(args.rounds);
    let result = (|| {
        for _ in 0..args.rounds {
            let sim =
                crate::sim::measure(args.nodes, args.seconds, 1).map_err(|e| e.to_string())?;
            let record_off_ms = plant_only(args, false, &dir)?;
            let record_on_ms = plant_only(args, true, &dir)?;
            rounds.push(Round {
                simulator_ms: sim.ms_per_simulated_second_median,
                record_off_ms,
                record_on_ms,
            });
        }
        Ok::<(), String>(())
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result?;
    let of = |f: fn(&Round) -> f64| median(rounds.iter().map(f).collect());
    let report = BookkeepingReport {
        nodes: args.nodes,
        seconds: args.seconds,
        simulator_ms_median: of(|r| r.simulator_ms),
        record_off_ms_median: of(|r| r.record_off_ms),
        record_on_ms_median: of(|r| r.record_on_ms),
        record_off_ratio: of(|r| r.record_off_ms / r.simulator_ms),
        record_on_ratio: of(|r| r.record_on_ms / r.simulator_ms),
        record_off_target: 2.0,
        record_on_target: 3.0,
        rounds,
    };
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
        std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(report)
}

pub fn print(r: &BookkeepingReport) {
    println!(
        "plant-only single-process runs at {} nodes, {} simulated s each, {} rounds (ms per simulated second)",
        r.nodes,
        r.seconds,
        r.rounds.len()
    );
    println!("round  simulator  record off  record on");
    for (i, x) in r.rounds.iter().enumerate() {
        println!(
            "{:>5}  {:>9.2}  {:>10.2}  {:>9.2}",
            i + 1,
            x.simulator_ms,
            x.record_off_ms,
            x.record_on_ms
        );
    }
    println!(
        "median {:>8.2}  {:>10.2}  {:>9.2}",
        r.simulator_ms_median, r.record_off_ms_median, r.record_on_ms_median
    );
    println!(
        "× the simulator (median of the rounds' ratios): record off {:.2} (target {}), record on {:.2} (target {})",
        r.record_off_ratio, r.record_off_target, r.record_on_ratio, r.record_on_target
    );
}
