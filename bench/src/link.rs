//! `rodloop bench link`: what the hop between two hosts costs the loop, beside the hop between
//! two cores of one host, measured in one run.
//!
//! - **Over the link**: each block of the loop, in the wire encoding the link sends (its
//!   header and its grid's entries: `Block::encode`), at each `--nodes`, put by one Zenoh
//!   peer and echoed back by another, the two meeting over TCP on `--endpoint` (loopback by
//!   default) with the link's own Zenoh settings (`rodloop_link::peer`: peer mode, no
//!   scouting, express, real-time priority). One block every tick (`sim.dt`, 200 µs), as the
//!   loop sends them; one hop = round trip / 2. The echo answers from Zenoh's receiving thread.
//! - **Over iceoryx2**: the same ping–pong between this process on core 0 and a peer process on
//!   core 1 (`bench loop`'s hop: rodloop's transport, zero-copy, so one hop whatever the
//!   block's size).
//!
//! The two alternate, round by round, so that a noisy host weighs on both alike; the ratio of
//! each block's hop to iceoryx2's is reported beside the microseconds.

use crate::ring::{self, Transport};
use rodloop_link::peer::Peer;
use rodloop_shared::blocks::{boxed, Block, Command, Estimate, Header, Measurement, Truth};
use rodloop_shared::config::Config;
use rodloop_telemetry::hgrm::{latency_histogram, nanos};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(clap::Args, Debug, Clone)]
pub struct LinkBenchArgs {
    /// The grids measured (nodes of the rod, base included).
    #[arg(long, value_delimiter = ',', default_value = "21,81")]
    pub nodes: Vec<usize>,
    /// Round trips per block and grid in each round.
    #[arg(long, default_value_t = 2000)]
    pub round_trips: u64,
    /// Rounds, each measuring every block and iceoryx2 once, alternated.
    #[arg(long, default_value_t = 2)]
    pub rounds: u64,
    /// The TCP endpoint the echo listens on.
    #[arg(long, default_value = "tcp/127.0.0.1:7499")]
    pub endpoint: String,
    /// Write the results as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// The encoded size of each block of the loop on a grid of `nodes` (markers: the free nodes).
fn encoded_sizes(nodes: usize) -> [(&'static str, usize); 4] {
    fn size<B: Block>(nodes: usize) -> usize {
        let mut b = boxed::<B>();
        *b.header_mut() = Header::new(0, 2e-4, nodes);
        let mut out = Vec::new();
        b.encode(&mut out);
        out.len()
    }
    let markers = nodes - 1;
    [
        ("Measurement", size::<Measurement>(markers)),
        ("Truth", size::<Truth>(nodes)),
        ("Estimate", size::<Estimate>(nodes)),
        ("Command", size::<Command>(nodes)),
    ]
}

/// Round trips of `bytes`-long payloads between two Zenoh peers, one every tick.
fn zenoh_round_trips(
    a: &Peer,
    b: &Peer,
    bytes: usize,
    count: u64,
) -> Result<hdrhistogram::Histogram<u64>, String> {
    use zenoh::qos::{CongestionControl, Priority};
    let z = |e: zenoh::Error| e.to_string();
    let publisher = |s: &Peer, key: &str| {
        s.declare_publisher(key.to_string())
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::RealTime)
            .express(true)
            .wait()
    };
    let pong = publisher(b, "rodloop/bench/pong").map_err(z)?;
    let _echo = b
        .declare_subscriber("rodloop/bench/ping")
        .callback(move |s| {
            let _ = pong.put(s.payload().clone()).wait();
        })
        .wait()
        .map_err(z)?;
    let (tx, rx) = std::sync::mpsc::channel();
    let _back = a
        .declare_subscriber("rodloop/bench/pong")
        .callback(move |_| {
            let _ = tx.send(Instant::now());
        })
        .wait()
        .map_err(z)?;
    let ping = publisher(a, "rodloop/bench/ping").map_err(z)?;
    // the declarations reach the other peer
    std::thread::sleep(Duration::from_millis(300));
    let payload = vec![0x5au8; bytes];
    let mut h = latency_histogram()?;
    let dt = Duration::from_secs_f64(2e-4);
    let warm = count / 10;
    let start = Instant::now();
    for k in 0..count + warm {
        let due = start + dt * k as u32;
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        let sent = Instant::now();
        ping.put(payload.as_slice()).wait().map_err(z)?;
        let back = rx
            .recv_timeout(Duration::from_secs(2))
            .map_err(|_| format!("no echo of a {bytes}-byte block within 2 s"))?;
        if k >= warm {
            h.saturating_record(nanos(back - sent));
        }
    }
    Ok(h)
}

fn hop_us(h: &hdrhistogram::Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 2e3
}

pub fn run(args: &LinkBenchArgs) -> Result<serde_json::Value, String> {
    if args.round_trips < 100 {
        return Err("--round-trips must be at least 100".into());
    }
    if let Some(n) = args
        .nodes
        .iter()
        .find(|n| !(3..=rodloop_shared::config::MAX_NODES).contains(*n))
    {
        return Err(format!(
            "--nodes {n}: accepted: 3 to {} nodes",
            rodloop_shared::config::MAX_NODES
        ));
    }
    let mut listen = Config::default();
    listen.link.listen = vec![args.endpoint.clone()];
    let mut connect = Config::default();
    connect.link.connect = vec![args.endpoint.clone()];
    rodloop_runtime::process::pin(Some(0));
    let a = rodloop_link::peer::open(&listen).map_err(|e| e.to_string())?;
    let b = rodloop_link::peer::open(&connect).map_err(|e| e.to_string())?;
    let mut ipc = latency_histogram()?;
    let mut blocks: Vec<(usize, &'static str, usize, hdrhistogram::Histogram<u64>)> = Vec::new();
    for &n in &args.nodes {
        for (name, bytes) in encoded_sizes(n) {
            blocks.push((n, name, bytes, latency_histogram()?));
        }
    }
    for _ in 0..args.rounds {
        let rt = ring::round_trips(
            Transport::Ipc,
            false,
            args.round_trips,
            0,
            1,
            ring::Pace::BackToBack,
        )?;
        ipc.add(&rt.latency).map_err(|e| e.to_string())?;
        rodloop_runtime::process::pin(Some(0));
        for (_, _, bytes, h) in &mut blocks {
            let got = zenoh_round_trips(&a, &b, *bytes, args.round_trips)?;
            h.add(&got).map_err(|e| e.to_string())?;
        }
    }
    let _ = a.close().wait();
    let _ = b.close().wait();
    let ipc_p50 = hop_us(&ipc, 0.5);
    let rows: Vec<serde_json::Value> = blocks
        .iter()
        .map(|(n, name, bytes, h)| {
            serde_json::json!({
                "nodes": n,
                "block": name,
                "bytes": bytes,
                "hop_p50_us": hop_us(h, 0.5),
                "hop_p99_us": hop_us(h, 0.99),
                "hop_p999_us": hop_us(h, 0.999),
                "ratio_p50_to_iceoryx2": hop_us(h, 0.5) / ipc_p50,
            })
        })
        .collect();
    let report = serde_json::json!({
        "endpoint": args.endpoint,
        "round_trips_per_round": args.round_trips,
        "rounds": args.rounds,
        "iceoryx2_hop": {
            "p50_us": ipc_p50,
            "p99_us": hop_us(&ipc, 0.99),
            "p999_us": hop_us(&ipc, 0.999),
        },
        "link_hops": rows,
    });
    if let Some(path) = &args.json {
        std::fs::write(
            path,
            serde_json::to_string_pretty(&report).unwrap_or_default(),
        )
        .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(report)
}

/// The report as the terminal shows it: a Markdown table.
pub fn print(report: &serde_json::Value) {
    let ipc = &report["iceoryx2_hop"];
    println!(
        "one hop, µs (round trip / 2, one block a tick); iceoryx2 between two cores: p50 {:.1}, p99 {:.1}, p99.9 {:.1}\n",
        ipc["p50_us"].as_f64().unwrap_or(f64::NAN),
        ipc["p99_us"].as_f64().unwrap_or(f64::NAN),
        ipc["p999_us"].as_f64().unwrap_or(f64::NAN)
    );
    println!("| nodes | block | bytes | p50 | p99 | p99.9 | p50 / iceoryx2 |");
    println!("|---:|---|---:|---:|---:|---:|---:|");
    for r in report["link_hops"].as_array().into_iter().flatten() {
        println!(
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1}× |",
            r["nodes"],
            r["block"].as_str().unwrap_or("?"),
            r["bytes"],
            r["hop_p50_us"].as_f64().unwrap_or(f64::NAN),
            r["hop_p99_us"].as_f64().unwrap_or(f64::NAN),
            r["hop_p999_us"].as_f64().unwrap_or(f64::NAN),
            r["ratio_p50_to_iceoryx2"].as_f64().unwrap_or(f64::NAN)
        );
    }
}
