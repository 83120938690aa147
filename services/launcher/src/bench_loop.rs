//! `rodloop bench loop`: what the transport costs the loop, measured in one run.
//!
//! 1. **One hop between cores**: a ping–pong of real blocks (Measurement out, Command back)
//!    between this process on core 0 and a peer process on core 1, over iceoryx2 (rodloop's
//!    transport; each end has its core and spins 50 µs before the event wait) and over a Unix-domain stream socket (blocking
//!    reads), the baseline a user would otherwise write; one hop = round trip / 2.
//! 2. **The loop's ring**: three processes on the critical core passing the loop's blocks
//!    around (driver → Measurement → "estimator" → Estimate → "controller" → Command → driver)
//!    with no work between, over both transports: the transport's share of the critical path.
//! 3. **The loop itself**: `rodloop run` (three processes, the real roles) for `--seconds`, its
//!    tick period, critical path and Riccati step on the second core (lockstep unless
//!    `--realtime`).

use crate::multi;
use rodloop_bench::hgrm::{latency_histogram, write_hgrm};
use rodloop_shared::blocks::{boxed, Command, Estimate, Header, Measurement};
use rodloop_shared::config::Config;
use rodloop_shared::transport::{self, node, Receiver, Topics};
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process, Stdio};
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug, Clone)]
pub struct LoopBenchArgs {
    /// Nodes of the rod in the loop run (the blocks are fixed-size either way).
    #[arg(long, default_value_t = 21)]
    pub nodes: usize,
    /// Simulated seconds of the loop run.
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
    /// Round trips per transport in the hop and ring measurements.
    #[arg(long, default_value_t = 20_000)]
    pub round_trips: u64,
    /// Run the loop on the wall clock at 1/dt (deadline misses counted).
    #[arg(long)]
    pub realtime: bool,
    /// Write the results as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Folder for the `.hgrm` files, `loop.svg` and the loop run's own output.
    #[arg(long, value_name = "DIR", default_value = "runs/bench-loop")]
    pub out: PathBuf,
}

/// A hidden peer of the hop and ring measurements (started by `bench loop`).
#[derive(clap::Args, Debug, Clone)]
pub struct PeerArgs {
    /// echo (the hop's far end), estimator or controller (the ring's middle and last).
    #[arg(long)]
    pub role: String,
    /// ipc or uds.
    #[arg(long)]
    pub transport: String,
    #[arg(long)]
    pub prefix: String,
    /// Folder of the Unix sockets.
    #[arg(long)]
    pub dir: PathBuf,
    #[arg(long)]
    pub count: u64,
    #[arg(long)]
    pub core: usize,
}

const NODES: usize = 21;
const DT: f64 = 2e-4;
const WAIT: Duration = Duration::from_secs(10);
/// How long the two ends of a hop between cores spin before the blocking wait (each has its
/// core; the ring's peers share one and do not spin: `transport::SPIN`).
const CROSS_CORE_SPIN: Duration = Duration::from_micros(50);

fn bytes_of<T>(b: &T) -> &[u8] {
    // SAFETY: blocks are #[repr(C)] plain integers and floats: every byte is initialized.
    unsafe { std::slice::from_raw_parts((b as *const T).cast::<u8>(), size_of::<T>()) }
}

fn bytes_of_mut<T>(b: &mut T) -> &mut [u8] {
    // SAFETY: as above; any byte pattern is a valid block (integers and floats only).
    unsafe { std::slice::from_raw_parts_mut((b as *mut T).cast::<u8>(), size_of::<T>()) }
}

/// The far end of one hop, or a middle peer of the ring: receive block k, send the next one.
pub fn peer(a: &PeerArgs) -> Result<(), String> {
    rodloop_launcher::process::pin(Some(a.core));
    let never = || None;
    match a.transport.as_str() {
        "ipc" => {
            let node = node(&a.prefix, &a.role)?;
            let topics = Topics::open(&node, NODES)?;
            match a.role.as_str() {
                "echo" => {
                    let rx = topics.measurement.subscriber()?.with_spin(CROSS_CORE_SPIN);
                    let tx = topics.command.publisher_for(1, WAIT, &never)?;
                    for k in 0..a.count {
                        let m = rx.next(k, WAIT, &never)?;
                        drop(m);
                        tx.send(|c| c.header = Header::new(k, DT, NODES))?;
                    }
                }
                "estimator" => {
                    let rx = topics.measurement.subscriber()?;
                    let tx = topics.estimate.publisher_for(1, WAIT, &never)?;
                    for k in 0..a.count {
                        drop(rx.next(k, WAIT, &never)?);
                        tx.send(|e| e.header = Header::new(k, DT, NODES))?;
                    }
                }
                "controller" => {
                    let rx = topics.estimate.subscriber()?;
                    let tx = topics.command.publisher_for(1, WAIT, &never)?;
                    for k in 0..a.count {
                        drop(rx.next(k, WAIT, &never)?);
                        tx.send(|c| c.header = Header::new(k, DT, NODES))?;
                    }
                }
                other => return Err(format!("unknown peer role `{other}`")),
            }
            rodloop_launcher::process::linger();
            Ok(())
        }
        "uds" => {
            let (inbound, downstream) = match a.role.as_str() {
                "echo" => ("echo", "driver"),
                "estimator" => ("estimator", "controller"),
                "controller" => ("controller", "driver"),
                other => return Err(format!("unknown peer role `{other}`")),
            };
            let listener = UnixListener::bind(a.dir.join(format!("{inbound}.sock")))
                .map_err(|e| format!("bind: {e}"))?;
            let mut out = connect(&a.dir.join(format!("{downstream}.sock")))?;
            let (mut inp, _) = listener.accept().map_err(|e| format!("accept: {e}"))?;
            let mut m = boxed::<Measurement>();
            let mut e = boxed::<Estimate>();
            let mut c = boxed::<Command>();
            for k in 0..a.count {
                match a.role.as_str() {
                    "controller" => inp.read_exact(bytes_of_mut(&mut *e)),
                    _ => inp.read_exact(bytes_of_mut(&mut *m)),
                }
                .map_err(|err| format!("read: {err}"))?;
                match a.role.as_str() {
                    "estimator" => {
                        e.header = Header::new(k, DT, NODES);
                        out.write_all(bytes_of(&*e))
                    }
                    _ => {
                        c.header = Header::new(k, DT, NODES);
                        out.write_all(bytes_of(&*c))
                    }
                }
                .map_err(|err| format!("write: {err}"))?;
            }
            Ok(())
        }
        other => Err(format!("unknown transport `{other}`; accepted: ipc, uds")),
    }
}

fn connect(path: &Path) -> Result<UnixStream, String> {
    let start = Instant::now();
    loop {
        match UnixStream::connect(path) {
            Ok(s) => return Ok(s),
            Err(e) if start.elapsed() > WAIT => {
                return Err(format!("connect {}: {e}", path.display()))
            }
            Err(_) => std::thread::sleep(Duration::from_millis(1)),
        }
    }
}

struct Peers(Vec<Child>);

impl Drop for Peers {
    fn drop(&mut self) {
        for c in &mut self.0 {
            drop(c.stdin.take());
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn spawn_peer(
    role: &str,
    transport: &str,
    prefix: &str,
    dir: &Path,
    count: u64,
    core: usize,
) -> Result<Child, String> {
    let exe = std::env::current_exe().map_err(|e| format!("cannot find this executable: {e}"))?;
    Process::new(exe)
        .args([
            "bench",
            "peer",
            "--role",
            role,
            "--transport",
            transport,
            "--prefix",
            prefix,
        ])
        .arg("--dir")
        .arg(dir)
        .args(["--count", &count.to_string(), "--core", &core.to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| format!("cannot start a benchmark peer: {e}"))
}

/// Round trips from this process (the driver, on `core`): Measurement out, Command back — to the
/// echo peer on `peer_core` (`ring` false) or around the estimator and controller peers.
fn round_trips(
    transport: &str,
    ring: bool,
    count: u64,
    core: usize,
    peer_core: usize,
) -> Result<hdrhistogram::Histogram<u64>, String> {
    let prefix = format!(
        "rlb{}_{}_{}_",
        std::process::id(),
        transport,
        u8::from(ring)
    );
    let dir = std::env::temp_dir().join(&prefix);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    rodloop_launcher::process::pin(Some(core));
    let warm = count / 10;
    let total = count + warm;
    let mut h = latency_histogram()?;
    let never = || None;
    let roles: &[&str] = if ring {
        &["estimator", "controller"]
    } else {
        &["echo"]
    };
    let result = (|| match transport {
        "ipc" => {
            let node = node(&prefix, "driver")?;
            let topics = Topics::open(&node, NODES)?;
            let rx: Receiver<Command> = match ring {
                false => topics.command.subscriber()?.with_spin(CROSS_CORE_SPIN),
                true => topics.command.subscriber()?,
            };
            let _peers = Peers(
                roles
                    .iter()
                    .map(|r| {
                        spawn_peer(
                            r,
                            "ipc",
                            &prefix,
                            &dir,
                            total,
                            if ring { core } else { peer_core },
                        )
                    })
                    .collect::<Result<_, _>>()?,
            );
            let tx = topics.measurement.publisher_for(1, WAIT, &never)?;
            for k in 0..total {
                let began = Instant::now();
                tx.send(|m| m.header = Header::new(k, DT, NODES))?;
                drop(rx.next(k, WAIT, &never)?);
                if k >= warm {
                    h.saturating_record(
                        u64::try_from(began.elapsed().as_nanos()).unwrap_or(u64::MAX),
                    );
                }
            }
            Ok::<(), String>(())
        }
        "uds" => {
            let listener =
                UnixListener::bind(dir.join("driver.sock")).map_err(|e| format!("bind: {e}"))?;
            let _peers = Peers(
                roles
                    .iter()
                    .map(|r| {
                        spawn_peer(
                            r,
                            "uds",
                            &prefix,
                            &dir,
                            total,
                            if ring { core } else { peer_core },
                        )
                    })
                    .collect::<Result<_, _>>()?,
            );
            let mut out = connect(&dir.join(format!("{}.sock", roles[0])))?;
            let (mut inp, _) = listener.accept().map_err(|e| format!("accept: {e}"))?;
            let mut m = boxed::<Measurement>();
            let mut c = boxed::<Command>();
            for k in 0..total {
                let began = Instant::now();
                m.header = Header::new(k, DT, NODES);
                out.write_all(bytes_of(&*m))
                    .map_err(|e| format!("write: {e}"))?;
                inp.read_exact(bytes_of_mut(&mut *c))
                    .map_err(|e| format!("read: {e}"))?;
                if c.header.tick != k {
                    return Err(format!(
                        "uds ring: command of tick {} for tick {k}",
                        c.header.tick
                    ));
                }
                if k >= warm {
                    h.saturating_record(
                        u64::try_from(began.elapsed().as_nanos()).unwrap_or(u64::MAX),
                    );
                }
            }
            Ok(())
        }
        other => Err(format!("unknown transport {other}")),
    })();
    transport::remove_leftovers(&prefix);
    let _ = std::fs::remove_dir_all(&dir);
    result.map(|()| h)
}

fn us(h: &hdrhistogram::Histogram<u64>, q: f64, scale: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1e3 * scale
}

fn summary(h: &hdrhistogram::Histogram<u64>, scale: f64) -> serde_json::Value {
    serde_json::json!({
        "count": h.len(),
        "p50_us": us(h, 0.5, scale),
        "p99_us": us(h, 0.99, scale),
        "p999_us": us(h, 0.999, scale),
        "max_us": h.max() as f64 / 1e3 * scale,
    })
}

pub fn run(args: &LoopBenchArgs) -> Result<serde_json::Value, String> {
    if args.round_trips < 100 {
        return Err("--round-trips must be at least 100".into());
    }
    if !args.seconds.is_finite() || args.seconds <= 0.0 {
        return Err(format!("--seconds must be > 0, got {}", args.seconds));
    }
    std::fs::create_dir_all(&args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    let n = args.round_trips;
    let hop_ipc = round_trips("ipc", false, n, 0, 1)?;
    let hop_uds = round_trips("uds", false, n, 0, 1)?;
    let ring_ipc = round_trips("ipc", true, n, 0, 0)?;
    let ring_uds = round_trips("uds", true, n, 0, 0)?;
    for (name, h) in [
        ("hop-iceoryx2", &hop_ipc),
        ("hop-uds", &hop_uds),
        ("ring-iceoryx2", &ring_ipc),
        ("ring-uds", &ring_uds),
    ] {
        let path = args.out.join(format!("{name}.hgrm"));
        let mut w = std::io::BufWriter::new(
            std::fs::File::create(&path).map_err(|e| format!("{}: {e}", path.display()))?,
        );
        write_hgrm(h, &mut w)
            .and_then(|()| w.flush())
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    // the real loop
    let mut config = Config::default();
    config.rod.nodes = args.nodes;
    config.sim.duration = args.seconds;
    config.validate().map_err(|e| e.to_string())?;
    let loop_dir = args.out.join("run");
    let report = multi::run(&config, &loop_dir, args.realtime).map_err(|e| e.to_string())?;
    let _ = report;
    let s: serde_json::Value = std::fs::read_to_string(loop_dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    let hop_ratio = us(&hop_uds, 0.5, 1.0) / us(&hop_ipc, 0.5, 1.0);
    let out = serde_json::json!({
        "payload_bytes": { "measurement": size_of::<Measurement>(), "estimate": size_of::<Estimate>(), "command": size_of::<Command>() },
        "hop_between_cores": {
            "iceoryx2": summary(&hop_ipc, 0.5),
            "uds": summary(&hop_uds, 0.5),
            "uds_over_iceoryx2_p50": hop_ratio,
        },
        "ring_three_processes_one_core": {
            "iceoryx2": summary(&ring_ipc, 1.0),
            "uds": summary(&ring_uds, 1.0),
            "uds_over_iceoryx2_p50": us(&ring_uds, 0.5, 1.0) / us(&ring_ipc, 0.5, 1.0),
        },
        "loop": {
            "nodes": args.nodes,
            "seconds": args.seconds,
            "realtime": args.realtime,
            "ticks": s["ticks"],
            "deadline_misses": s["deadline_misses"],
            "latency_us": s["latency_us"],
            "wall_time_s": s["wall_time_s"],
        },
    });
    crate::figures::latency_svg(
        &args.out.join("loop.svg"),
        &[
            ("one hop, iceoryx2", &hop_ipc, 0.5),
            ("one hop, Unix socket", &hop_uds, 0.5),
            ("3-process ring, iceoryx2", &ring_ipc, 1.0),
            ("3-process ring, Unix socket", &ring_uds, 1.0),
        ],
    )?;
    if let Some(path) = &args.json {
        std::fs::write(
            path,
            serde_json::to_string_pretty(&out).unwrap_or_default() + "\n",
        )
        .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(out)
}
