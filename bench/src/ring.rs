//! `rodloop bench loop`: what the transport costs the loop, measured in one run.
//!
//! 1. **One hop between cores**: a ping–pong of real blocks (Measurement out, Command back)
//!    between this process on core 0 and a peer process on core 1, over iceoryx2 (rodloop's
//!    transport; each end has its core and spins 50 µs before the event wait) and over a
//!    Unix-domain stream socket (blocking reads), the baseline a user would otherwise write; one
//!    hop = round trip / 2.
//! 2. **The loop's ring**: three processes on the critical core passing the loop's blocks
//!    around (driver → Measurement → "estimator" → Estimate → "controller" → Command → driver)
//!    with no work between, over both transports: the transport's share of the critical path.
//!    With `--realtime` also over iceoryx2 as a `--realtime` run's roles pass them: each under
//!    SCHED_FIFO at its role's priority, the driver sleeping to each tick at 1/dt — the floor
//!    of that run's critical path, its roles' work taken out.
//! 3. **The loop itself**: `rodloop run` (three processes, the real roles) for `--seconds`, its
//!    tick period, critical path and Riccati step on the second core (lockstep unless
//!    `--realtime`).

use rodloop_report::summary::Summary;
use rodloop_shared::blocks::{boxed, Block, Command, Estimate, Header, Measurement};
use rodloop_shared::config::Config;
use rodloop_shared::transport::{node, Domain, Receiver, Topic, Topics};
use rodloop_supervisor as supervisor;
use rodloop_telemetry::hgrm::{latency_histogram, nanos, write_hgrm};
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
    #[arg(long, value_enum)]
    pub role: PeerRole,
    #[arg(long, value_enum)]
    pub transport: Transport,
    #[arg(long)]
    pub prefix: String,
    /// The iceoryx2 root folder of the measurement's domain (its secret comes in the
    /// environment, as a role's does).
    #[arg(long)]
    pub root: PathBuf,
    /// Folder of the Unix sockets.
    #[arg(long)]
    pub dir: PathBuf,
    #[arg(long)]
    pub count: u64,
    #[arg(long)]
    pub core: usize,
    /// SCHED_FIFO priority (0: the ordinary scheduler).
    #[arg(long, default_value_t = 0)]
    pub priority: i32,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// rodloop's transport: iceoryx2 publish–subscribe with its wake-up events.
    Ipc,
    /// A Unix-domain stream socket per hop, blocking reads: the baseline.
    Uds,
}

/// The peers around the driver (this process).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerRole {
    /// The hop's far end: Measurement in, Command back.
    Echo,
    /// The ring's middle: Measurement in, Estimate out.
    Estimator,
    /// The ring's last: Estimate in, Command out (to the driver).
    Controller,
}

impl PeerRole {
    fn name(self) -> &'static str {
        match self {
            PeerRole::Echo => "echo",
            PeerRole::Estimator => "estimator",
            PeerRole::Controller => "controller",
        }
    }

    /// The Unix socket this peer writes to.
    fn downstream(self) -> &'static str {
        match self {
            PeerRole::Estimator => "controller",
            PeerRole::Echo | PeerRole::Controller => "driver",
        }
    }
}

impl Transport {
    fn name(self) -> &'static str {
        match self {
            Transport::Ipc => "ipc",
            Transport::Uds => "uds",
        }
    }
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
    rodloop_runtime::process::pin(Some(a.core));
    if a.priority > 0 {
        // a refusal leaves the ordinary scheduler: the driver's end reports its own
        let _ = rodloop_runtime::process::realtime_scheduling(a.priority);
    }
    match a.transport {
        Transport::Ipc => {
            let domain = Domain::join(&a.prefix, &a.root).map_err(|e| e.to_string())?;
            let node = node(&domain, a.role.name())?;
            let topics = Topics::open_all(&node, &domain, Header::new(0, DT, NODES).layout())?;
            match a.role {
                PeerRole::Echo => forward(
                    topics.measurement.subscriber()?.with_spin(CROSS_CORE_SPIN),
                    &topics.command,
                    a.count,
                )?,
                PeerRole::Estimator => {
                    forward(topics.measurement.subscriber()?, &topics.estimate, a.count)?
                }
                PeerRole::Controller => {
                    forward(topics.estimate.subscriber()?, &topics.command, a.count)?
                }
            }
            rodloop_runtime::process::linger();
            Ok(())
        }
        Transport::Uds => {
            let listener = UnixListener::bind(a.dir.join(format!("{}.sock", a.role.name())))
                .map_err(|e| format!("bind: {e}"))?;
            let mut out = connect(&a.dir.join(format!("{}.sock", a.role.downstream())))?;
            let (mut inp, _) = listener.accept().map_err(|e| format!("accept: {e}"))?;
            match a.role {
                PeerRole::Echo => forward_uds::<Measurement, Command>(&mut inp, &mut out, a.count),
                PeerRole::Estimator => {
                    forward_uds::<Measurement, Estimate>(&mut inp, &mut out, a.count)
                }
                PeerRole::Controller => {
                    forward_uds::<Estimate, Command>(&mut inp, &mut out, a.count)
                }
            }
        }
    }
}

/// Over iceoryx2: block k in on `rx`, a block of tick k out on `topic`.
fn forward<I: Block + std::fmt::Debug, O: Block + std::fmt::Debug>(
    rx: Receiver<I>,
    topic: &Topic<O>,
    count: u64,
) -> Result<(), String> {
    let never = || None;
    let tx = topic.publisher_for(1, 1, WAIT, &never)?;
    for k in 0..count {
        drop(rx.next(k, WAIT, &never)?);
        tx.send(|o| *o.header_mut() = Header::new(k, DT, NODES))?;
    }
    Ok(())
}

/// Over Unix sockets: the same, each block its bytes in full.
fn forward_uds<I: Block, O: Block>(
    inp: &mut UnixStream,
    out: &mut UnixStream,
    count: u64,
) -> Result<(), String> {
    let (mut i, mut o) = (boxed::<I>(), boxed::<O>());
    for k in 0..count {
        inp.read_exact(bytes_of_mut(&mut *i))
            .map_err(|e| format!("read: {e}"))?;
        *o.header_mut() = Header::new(k, DT, NODES);
        out.write_all(bytes_of(&*o))
            .map_err(|e| format!("write: {e}"))?;
    }
    Ok(())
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
    role: PeerRole,
    transport: Transport,
    domain: &Domain,
    dir: &Path,
    count: u64,
    core: usize,
    priority: i32,
) -> Result<Child, String> {
    let exe = std::env::current_exe().map_err(|e| format!("cannot find this executable: {e}"))?;
    Process::new(exe)
        .args(["bench", "peer", "--role", role.name()])
        .args(["--transport", transport.name(), "--prefix", &domain.prefix])
        .arg("--root")
        .arg(&domain.root)
        .env(rodloop_shared::domain::SECRET_ENV, domain.secret())
        .arg("--dir")
        .arg(dir)
        .args(["--count", &count.to_string(), "--core", &core.to_string()])
        .args(["--priority", &priority.to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| format!("cannot start a benchmark peer: {e}"))
}

/// How the ring's three processes are scheduled.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Pace {
    /// The ordinary scheduler, each round trip at once after the last.
    BackToBack,
    /// As a `--realtime` run: SCHED_FIFO at the roles' priorities (rising along the loop,
    /// `process::DRIVER_PRIORITY`), the driver sleeping to tick k at k·dt.
    Realtime,
}

/// What [`round_trips`] measured.
pub(crate) struct RoundTrips {
    /// The round trips after the warm-up.
    pub(crate) latency: hdrhistogram::Histogram<u64>,
    /// The scheduling this process got: "SCHED_OTHER", or with [`Pace::Realtime`] "SCHED_FIFO
    /// 42" or the refusal.
    scheduling: String,
    /// All of them, the warm-up's included, and the seconds they took.
    count: u64,
    wall_s: f64,
}

/// Round trips from this process (the driver, on `core`): Measurement out, Command back — to the
/// echo peer on `peer_core` (`ring` false) or around the estimator and controller peers, which
/// share the driver's core as the loop's roles do. With [`Pace::Realtime`] this process returns
/// to the ordinary scheduler afterwards.
///
/// Long because the two transports (iceoryx2, Unix sockets) and the two shapes (echo, ring)
/// share one timed loop, so that the baseline and the measured path differ only in the hop.
pub(crate) fn round_trips(
    transport: Transport,
    ring: bool,
    count: u64,
    core: usize,
    peer_core: usize,
    pace: Pace,
) -> Result<RoundTrips, String> {
    let domain = Domain::private("rlb").map_err(|e| e.to_string())?;
    let dir = std::env::temp_dir().join(&domain.prefix);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    rodloop_runtime::process::pin(Some(core));
    let warm = count / 10;
    let total = count + warm;
    let mut h = latency_histogram()?;
    let never = || None;
    let (roles, peer_core) = match ring {
        true => (&[PeerRole::Estimator, PeerRole::Controller][..], core),
        false => (&[PeerRole::Echo][..], peer_core),
    };
    let priority = |r: PeerRole| match (pace, r) {
        (Pace::BackToBack, _) => 0,
        (Pace::Realtime, PeerRole::Controller) => rodloop_runtime::process::CONTROLLER_PRIORITY,
        (Pace::Realtime, _) => rodloop_runtime::process::ESTIMATOR_PRIORITY,
    };
    let scheduling = match pace {
        Pace::BackToBack => "SCHED_OTHER".to_string(),
        Pace::Realtime => {
            rodloop_runtime::process::realtime_scheduling(rodloop_runtime::process::DRIVER_PRIORITY)
        }
    };
    // the peers start once this end's subscriber (or socket) exists
    let spawn = || -> Result<Peers, String> {
        let peers = roles
            .iter()
            .map(|&r| spawn_peer(r, transport, &domain, &dir, total, peer_core, priority(r)));
        Ok(Peers(peers.collect::<Result<_, _>>()?))
    };
    // tick k is due at k·dt from the first (a FIFO thread's sleep has no timer slack)
    let start = Instant::now();
    let dt = Duration::from_secs_f64(DT);
    let due = |k: u64| {
        if pace == Pace::Realtime {
            let at = start + dt * u32::try_from(k).unwrap_or(u32::MAX);
            let now = Instant::now();
            if at > now {
                std::thread::sleep(at - now);
            }
        }
    };
    let mut record = |k: u64, began: Instant| {
        if k >= warm {
            h.saturating_record(nanos(began.elapsed()));
        }
    };
    let result = (|| match transport {
        Transport::Ipc => {
            let node = node(&domain, "driver")?;
            let topics = Topics::create_all(&node, &domain, Header::new(0, DT, NODES).layout())?;
            let rx: Receiver<Command> = match ring {
                false => topics.command.subscriber()?.with_spin(CROSS_CORE_SPIN),
                true => topics.command.subscriber()?,
            };
            let _peers = spawn()?;
            let tx = topics.measurement.publisher_for(1, 1, WAIT, &never)?;
            for k in 0..total {
                due(k);
                let began = Instant::now();
                tx.send(|m| m.header = Header::new(k, DT, NODES))?;
                drop(rx.next(k, WAIT, &never)?);
                record(k, began);
            }
            Ok::<(), String>(())
        }
        Transport::Uds => {
            let listener =
                UnixListener::bind(dir.join("driver.sock")).map_err(|e| format!("bind: {e}"))?;
            let _peers = spawn()?;
            let mut out = connect(&dir.join(format!("{}.sock", roles[0].name())))?;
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
                record(k, began);
            }
            Ok(())
        }
    })();
    if pace == Pace::Realtime {
        rodloop_telemetry::pinning::ordinary_scheduling();
    }
    domain.remove();
    let _ = std::fs::remove_dir_all(&dir);
    result.map(|()| RoundTrips {
        latency: h,
        scheduling,
        count: total,
        wall_s: start.elapsed().as_secs_f64(),
    })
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
    let back_to_back = |transport, ring, peer_core| {
        round_trips(transport, ring, n, 0, peer_core, Pace::BackToBack).map(|r| r.latency)
    };
    let hop_ipc = back_to_back(Transport::Ipc, false, 1)?;
    let hop_uds = back_to_back(Transport::Uds, false, 1)?;
    let ring_ipc = back_to_back(Transport::Ipc, true, 0)?;
    let ring_uds = back_to_back(Transport::Uds, true, 0)?;
    let ring_rt = match args.realtime {
        true => Some(round_trips(Transport::Ipc, true, n, 0, 0, Pace::Realtime)?),
        false => None,
    };
    let mut histograms = vec![
        ("hop-iceoryx2", &hop_ipc),
        ("hop-uds", &hop_uds),
        ("ring-iceoryx2", &ring_ipc),
        ("ring-uds", &ring_uds),
    ];
    if let Some(r) = &ring_rt {
        histograms.push(("ring-iceoryx2-realtime", &r.latency));
    }
    for (name, h) in histograms {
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
    supervisor::run(&config, &loop_dir, args.realtime, None).map_err(|e| e.to_string())?;
    let s = Summary::read(&loop_dir)?;
    let m = s
        .multi
        .as_ref()
        .ok_or("the loop's summary has no three-process keys")?;
    let hop_ratio = us(&hop_uds, 0.5, 1.0) / us(&hop_ipc, 0.5, 1.0);
    let mut out = serde_json::json!({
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
            "ticks": s.ticks,
            "deadline_misses": m.deadline_misses,
            "latency_us": m.latency_us,
            "wall_time_s": s.wall_time_s,
        },
    });
    let mut curves = vec![
        ("one hop, iceoryx2", &hop_ipc, 0.5),
        ("one hop, Unix socket", &hop_uds, 0.5),
        ("3-process ring, iceoryx2", &ring_ipc, 1.0),
        ("3-process ring, Unix socket", &ring_uds, 1.0),
    ];
    if let Some(r) = &ring_rt {
        out["ring_three_processes_one_core"]["iceoryx2_realtime"] = serde_json::json!({
            "latency": summary(&r.latency, 1.0),
            "driver_scheduling": r.scheduling,
            "period_us": DT * 1e6,
            // the warm-up's round trips included
            "round_trips": r.count,
            "wall_s": r.wall_s,
            "over_back_to_back_p99": us(&r.latency, 0.99, 1.0) / us(&ring_ipc, 0.99, 1.0),
        });
        curves.push((
            "3-process ring, iceoryx2, SCHED_FIFO at 1/dt",
            &r.latency,
            1.0,
        ));
    }
    rodloop_recorder::figures::latency_svg(&args.out.join("loop.svg"), &curves)?;
    write_json_to(args.json.as_deref(), &out)?;
    Ok(out)
}

/// `rodloop bench soak`: the real-time loop for a long time, with a CPU hog on the other core.
#[derive(clap::Args, Debug, Clone)]
pub struct SoakArgs {
    /// Wall-clock minutes of the real-time loop.
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    /// Nodes of the rod.
    #[arg(long, default_value_t = 21)]
    pub nodes: usize,
    /// Without the CPU hog on the other core.
    #[arg(long)]
    pub no_hog: bool,
    /// The controller fed by the true state (no estimator in the loop).
    #[arg(long)]
    pub truth_fed: bool,
    /// Write the results as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Folder of the soak run's own output (summary.json, .hgrm files; no run.mcap).
    #[arg(long, value_name = "DIR", default_value = "runs/bench-soak")]
    pub out: PathBuf,
}

/// Runs the soak: `rodloop run --realtime` of the paper scenario for `--minutes`, the record off
/// (it would grow ~10 kB a tick) and `tip.csv` decimated, while a thread of this process spins
/// on the core that is not the critical path's (the covariance thread's core). Reports the
/// deadline misses, the tail latencies (p99.99 and max) and each process's memory growth after
/// the warm-up.
pub fn soak(args: &SoakArgs) -> Result<serde_json::Value, String> {
    if !(args.minutes.is_finite() && args.minutes > 0.0) {
        return Err(format!("--minutes must be > 0, got {}", args.minutes));
    }
    let mut config = Config::default();
    config.rod.nodes = args.nodes;
    config.sim.duration = args.minutes * 60.0;
    config.output.record = false;
    config.output.tip_every = 5000;
    config.estimator.enabled = !args.truth_fed;
    config.validate().map_err(|e| e.to_string())?;
    let hog_core = usize::from(config.services.critical_core == 0);
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let hog = (!args.no_hog).then(|| {
        let done = done.clone();
        std::thread::spawn(move || {
            rodloop_runtime::process::pin(Some(hog_core));
            let mut x = 1.0f64;
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                for _ in 0..10_000 {
                    x = std::hint::black_box(x * 1.000_000_1 + 1e-9);
                }
            }
        })
    });
    let result = supervisor::run(&config, &args.out, true, None);
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    if let Some(h) = hog {
        let _ = h.join();
    }
    result.map_err(|e| e.to_string())?;
    let s = Summary::read(&args.out)?;
    let m = s
        .multi
        .as_ref()
        .ok_or("the soak's summary has no three-process keys")?;
    let ticks = s.ticks;
    let misses = m.deadline_misses.unwrap_or(0);
    let out = serde_json::json!({
        "minutes": args.minutes,
        "nodes": args.nodes,
        "hog_on_core": (!args.no_hog).then_some(hog_core),
        "estimator": !args.truth_fed,
        "scheduling": m.scheduling,
        "ticks": ticks,
        "deadline_misses": misses,
        "miss_fraction": misses as f64 / ticks.max(1) as f64,
        "latency_us": m.latency_us,
        "memory": m.memory,
        "ended": s.ended,
    });
    write_json_to(args.json.as_deref(), &out)?;
    Ok(out)
}

/// Writes a benchmark's JSON results to `path`, if one was asked for.
fn write_json_to(path: Option<&std::path::Path>, out: &serde_json::Value) -> Result<(), String> {
    match path {
        Some(path) => std::fs::write(
            path,
            serde_json::to_string_pretty(out).unwrap_or_default() + "\n",
        )
        .map_err(|e| format!("{}: {e}", path.display())),
        None => Ok(()),
    }
}
