//! `--mode multi`: the run as three processes — driver (the simulator, or the executable
//! `[services] driver` names), estimator, controller — exchanging blocks over iceoryx2 in
//! lockstep, started and watched by the launcher, which subscribes to every topic read-only and
//! records the run from what it receives: the same blocks, the same [`Recorder`], the same files
//! as `--mode single`.

use crate::closed_loop::progress;
use crate::process::{deadline, EXIT_STOPPED};
use crate::record::Recorder;
use rodloop_plant::scenario::{RunError, RunReport};
use rodloop_shared::blocks::{Command, Estimate, Measurement, Truth};
use rodloop_shared::config::Config;
use rodloop_shared::transport::{self, Topics, TransportError};
use rodloop_shared::transport::{Receiver, TopicName};
use serde_json::json;
use std::cell::RefCell;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

/// A started role process.
struct Peer {
    role: &'static str,
    child: Child,
    /// How it ended, once it has.
    status: Option<std::process::ExitStatus>,
}

/// The role processes of a run; dropping it kills whatever still runs.
struct Peers(Vec<Peer>);

/// The role a run failed by, and why.
#[derive(Clone, Debug)]
struct Culprit {
    role: &'static str,
    line: String,
}

impl Peer {
    /// The last line the process wrote to stderr (its error line), or how it ended.
    fn last_words(&mut self, status: std::process::ExitStatus) -> String {
        use std::os::unix::process::ExitStatusExt;
        let mut err = String::new();
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        match (err.lines().last().map(str::trim), status.signal()) {
            (_, Some(signal)) => format!(
                "the {} process was killed by signal {signal} ({})",
                self.role,
                signal_name(signal)
            ),
            (Some(line), None) if !line.is_empty() => line.to_string(),
            _ => format!("the {} process ended ({status})", self.role),
        }
    }

    /// Polls the process: `Some` once it has ended.
    fn poll(&mut self) -> Option<std::process::ExitStatus> {
        if self.status.is_none() {
            if let Ok(Some(s)) = self.child.try_wait() {
                self.status = Some(s);
            }
        }
        self.status
    }
}

/// How long the recorder sleeps when it has caught up with the loop before it looks again:
/// it lags by at most this (its subscriptions hold 256 ticks, 51 ms at 5 kHz).
const RECORDER_NAP: Duration = Duration::from_millis(1);

fn signal_name(signal: i32) -> &'static str {
    match signal {
        libc::SIGKILL => "SIGKILL",
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        libc::SIGBUS => "SIGBUS",
        libc::SIGFPE => "SIGFPE",
        _ => "signal",
    }
}

impl Peers {
    /// The first role that failed: ended by a signal, with an error of its own, or at all before
    /// the run was over. A role that stopped because a peer was lost ([`EXIT_STOPPED`]) is not
    /// one: the role it lost is.
    fn culprit(&mut self) -> Option<Culprit> {
        for p in &mut self.0 {
            if let Some(status) = p.poll() {
                if status.code() != Some(EXIT_STOPPED) {
                    let mut line = p.last_words(status);
                    if status.success() {
                        line = format!("the {} process ended before the run did", p.role);
                    }
                    return Some(Culprit { role: p.role, line });
                }
            }
        }
        None
    }

    /// Waits up to `timeout` for every peer to end; all must succeed.
    fn join(&mut self, timeout: Duration) -> Result<(), String> {
        let start = Instant::now();
        for p in &mut self.0 {
            loop {
                match p.poll() {
                    Some(s) if s.success() => break,
                    Some(s) => return Err(p.last_words(s)),
                    None if start.elapsed() < timeout => {
                        std::thread::sleep(Duration::from_millis(2))
                    }
                    None => return Err(format!("the {} process did not end", p.role)),
                }
            }
        }
        Ok(())
    }

    /// Stops the roles still running: SIGTERM (the driver applies the safe command, the others
    /// end), up to `grace` for them to end, then SIGKILL.
    fn stop(&mut self, grace: Duration) {
        for p in &mut self.0 {
            if p.poll().is_none() {
                // SAFETY: kill() sends a signal to a child of ours that has not been reaped.
                unsafe { libc::kill(p.child.id() as libc::pid_t, libc::SIGTERM) };
            }
        }
        let start = Instant::now();
        while self.0.iter_mut().any(|p| p.poll().is_none()) && start.elapsed() < grace {
            std::thread::sleep(Duration::from_millis(1));
        }
        for p in &mut self.0 {
            if p.poll().is_none() {
                let _ = p.child.kill();
                p.status = p.child.wait().ok();
            }
        }
    }
}

impl Drop for Peers {
    fn drop(&mut self) {
        for p in &mut self.0 {
            if p.poll().is_none() {
                let _ = p.child.kill();
                let _ = p.child.wait();
            }
        }
    }
}

/// A per-run iceoryx2 prefix: short (the event socket path must stay under the Unix limit) and
/// unique among concurrent runs on this machine.
fn run_prefix() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    format!("rl{}_{:x}_", std::process::id(), nanos)
}

/// How a role process is started: an executable, and the `rodloop role <name>` words when it
/// is this one.
struct Exe {
    path: PathBuf,
    role: Option<&'static str>,
}

/// A built-in role: this executable, `rodloop role <name>`.
fn builtin(name: &'static str) -> Result<Exe, RunError> {
    let path = std::env::current_exe()
        .map_err(|e| RunError::Process(format!("cannot find this executable: {e}")))?;
    Ok(Exe {
        path,
        role: Some(name),
    })
}

/// What every role process is started with.
struct Launch<'a> {
    config_file: &'a Path,
    prefix: &'a str,
    out: &'a Path,
    realtime: bool,
}

fn spawn(role: &'static str, exe: &Exe, launch: &Launch, core: usize) -> Result<Peer, RunError> {
    let mut command = std::process::Command::new(&exe.path);
    if let Some(name) = exe.role {
        command.arg("role").arg(name);
    }
    command
        .arg("--config")
        .arg(launch.config_file)
        .arg("--prefix")
        .arg(launch.prefix)
        .arg("--out")
        .arg(launch.out)
        .arg("--core")
        .arg(core.to_string());
    if launch.realtime {
        command.arg("--realtime");
    }
    let child = command
        // closed by the launcher once it has recorded every block: the role's cue to end
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| RunError::Process(format!("cannot start `{}`: {e}", exe.path.display())))?;
    Ok(Peer {
        role,
        child,
        status: None,
    })
}

fn transport(e: TransportError) -> RunError {
    RunError::Process(e.to_string())
}

/// The recorder's subscription to `topic`: taken in batches, a nap of [`RECORDER_NAP`] apart
/// (`Receiver::with_naps`).
fn recording<B: rodloop_shared::blocks::Block + std::fmt::Debug>(
    topic: &transport::Topic<B>,
) -> Result<Receiver<B>, RunError> {
    Ok(topic
        .subscriber()
        .map_err(transport)?
        .with_naps(RECORDER_NAP))
}

pub fn run(config: &Config, out: &Path, realtime: bool) -> Result<RunReport, RunError> {
    // a Ctrl-C (or SIGTERM) stops the run cleanly: the roles stop, the record is finished
    crate::process::catch_termination();
    // what runs killed before their end left in /dev/shm and /tmp/iceoryx2
    let stale = transport::remove_stale_runs();
    let prefix = run_prefix();
    let result = run_with_prefix(config, out, &prefix, realtime, &stale);
    transport::remove_leftovers(&prefix);
    result
}

/// The role that publishes `topic`'s blocks.
fn publisher_role(topic: TopicName) -> &'static str {
    match topic {
        TopicName::Measurement | TopicName::Truth => "driver",
        TopicName::Estimate => "estimator",
        TopicName::Command => "controller",
    }
}

/// A JSON file a role leaves in DIR (its timing, what it rejected), read and removed.
fn take_json(out: &Path, name: &str) -> serde_json::Value {
    let path = out.join(name);
    let value = std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    let _ = std::fs::remove_file(path);
    value
}

fn run_with_prefix(
    config: &Config,
    out: &Path,
    prefix: &str,
    realtime: bool,
    stale: &[String],
) -> Result<RunReport, RunError> {
    let (estimating, controlling) = (config.estimator.enabled, config.control.enabled);
    if estimating {
        rodloop_estimator::role::check(config)?;
    }
    let mut rec = Recorder::create(config, out)?;
    let started = (|| {
        // the run's configuration, as the roles read it
        let config_file = out.join("config.toml");
        let text = toml::to_string(config)
            .map_err(|e| RunError::Process(format!("cannot write the configuration: {e}")))?;
        std::fs::write(&config_file, text).map_err(|e| RunError::Output {
            path: config_file.clone(),
            reason: e.to_string(),
        })?;
        let launch = Launch {
            config_file: &config_file,
            prefix,
            out,
            realtime,
        };
        // the recorder keeps off the critical path's core unless the covariance thread has
        // another one: then it shares the roles' core, which mostly waits in lockstep
        let critical = config.services.critical_core as usize;
        let covariance_core = (estimating && config.estimator.gain_delay >= 1)
            .then_some(config.estimator.covariance_core as usize);
        let recorder_core = match covariance_core {
            Some(c) if c != critical => critical,
            _ => usize::from(critical == 0),
        };
        crate::process::pin(Some(recorder_core));
        let node = transport::node(prefix, "launcher").map_err(transport)?;
        let topics = Topics::open(&node, config.rod.nodes).map_err(transport)?;
        // subscribe before any role starts, so the startup barriers count the recorder; it
        // takes the blocks in batches, a millisecond apart (`Receiver::with_naps`)
        let ports = Ports {
            measurements: recording(&topics.measurement)?,
            truths: (config.services.truth)
                .then(|| recording(&topics.truth))
                .transpose()?,
            estimates: estimating
                .then(|| recording(&topics.estimate))
                .transpose()?,
            commands: controlling
                .then(|| recording(&topics.command))
                .transpose()?,
        };
        // the critical path on core 0 (driver, estimator's update, controller)
        let driver = match config.services.driver.as_str() {
            "sim" => builtin("plant")?,
            "replay" => builtin("replay")?,
            path => Exe {
                path: PathBuf::from(path),
                role: None,
            },
        };
        let mut peers = vec![spawn("driver", &driver, &launch, critical)?];
        if estimating {
            peers.push(spawn(
                "estimator",
                &builtin("estimator")?,
                &launch,
                critical,
            )?);
        }
        if controlling {
            peers.push(spawn(
                "controller",
                &builtin("controller")?,
                &launch,
                critical,
            )?);
        }
        Ok::<_, RunError>((node, topics, ports, Peers(peers)))
    })();
    let (_node, _topics, ports, peers) = match started {
        Ok(s) => s,
        Err(e) => {
            rec.discard();
            return Err(e);
        }
    };
    let peers = RefCell::new(peers);
    let culprit: RefCell<Option<Culprit>> = RefCell::new(None);
    // a wait gives up once the launcher is interrupted or a role has failed (which one is kept)
    // the moment the launcher first knew the run was broken
    let noticed: std::cell::Cell<Option<u64>> = std::cell::Cell::new(None);
    let note = |c: Culprit| {
        let line = c.line.clone();
        noticed.set(noticed.get().or(Some(crate::process::monotonic_ns())));
        *culprit.borrow_mut() = Some(c);
        line
    };
    let interrupted = || {
        crate::process::terminated()
            .then(|| "the run was interrupted (SIGINT or SIGTERM)".to_string())
    };
    let stop = || {
        if let Some(why) = interrupted() {
            noticed.set(noticed.get().or(Some(crate::process::monotonic_ns())));
            return Some(why);
        }
        let c = peers.borrow_mut().culprit()?;
        Some(note(c))
    };
    let ticks = config.ticks();
    let bar = progress(config);
    let start = Instant::now();
    let mut last_complete: Option<u64> = None;
    let mut failure: Option<(u64, TransportError)> = None;
    // the recorder may run behind the loop (its subscriptions buffer 256 ticks): it looks at
    // its peers every millisecond of its own work too, not only when it waits, and once one has
    // failed it takes only what is already there — the last complete tick is the loop's
    let mut looked = Instant::now();
    let mut draining: Option<String> = None;
    let second = ((1.0 / config.sim.dt).round() as u64).max(1);
    let mut memory = Memory::new(&peers.borrow(), ticks, config.sim.dt);
    for k in 0..=ticks {
        if k % second == 0 {
            memory.sample(k);
        }
        let wait = deadline(config, k);
        if draining.is_none() && looked.elapsed() >= Duration::from_millis(1) {
            looked = Instant::now();
            draining = interrupted().or_else(|| peers.borrow_mut().culprit().map(&note));
        }
        // a block that does not come ends the loop; what came of the tick is recorded
        macro_rules! take {
            ($receiver:expr) => {
                take!($receiver, {})
            };
            ($receiver:expr, $partial:block) => {{
                let got = match &draining {
                    None => $receiver.next(k, wait, &stop),
                    Some(why) => $receiver
                        .try_next(k)
                        .and_then(|b| b.ok_or_else(|| TransportError::Stopped(why.clone()))),
                };
                match got {
                    Ok(b) => b,
                    Err(e) => {
                        $partial
                        failure = Some((k, e));
                        break;
                    }
                }
            }};
        }
        let m = take!(ports.measurements);
        let t = match &ports.truths {
            Some(r) => Some(take!(r)),
            None => None,
        };
        let e = match &ports.estimates {
            Some(r) => Some(take!(r, {
                // a tick without its estimate is recordable only against the truth
                if t.is_some() {
                    rec.record(&m, t.as_deref(), None, None)?;
                }
            })),
            None => None,
        };
        let c = match (&ports.commands, k < ticks) {
            (Some(r), true) => Some(take!(r, {
                rec.record(&m, t.as_deref(), e.as_deref(), None)?;
            })),
            _ => None,
        };
        rec.record(&m, t.as_deref(), e.as_deref(), c.as_deref())?;
        last_complete = Some(k);
        if let (Some(bar), true) = (&bar, k % 500 == 0) {
            bar.set_position(k);
        }
    }
    if let Some(bar) = bar {
        bar.finish_and_clear();
    }
    let wall = start.elapsed().as_secs_f64();
    let mut peers = peers.into_inner();
    let broken = match failure {
        None => {
            for p in &mut peers.0 {
                drop(p.child.stdin.take());
            }
            peers.join(Duration::from_secs(10)).err()
        }
        // the loop broke: stop the rest first (the driver holds the safe command for
        // safety.hold_ms, in simulated time, or on the wall clock in a real-time run), then
        // read what each wrote of its end
        Some(_) => {
            peers.stop(Duration::from_secs_f64(2.0 + config.safety.hold_ms * 1e-3));
            None
        }
    };
    let timing = take_json(out, "plant_timing.json");
    let estimator_timing = take_json(out, "estimator_timing.json");
    let controller_timing = take_json(out, "controller_timing.json");
    let rejected = json!({
        "measurement": estimator_timing["rejected"]["measurement"],
        "estimate_or_truth": controller_timing["rejected"]["source"],
        "command": timing["rejected"]["command"],
    });
    let extra = json!({
        "mode": "multi",
        "realtime": realtime,
        "deadline_misses": timing["deadline_misses"],
        "scheduling": timing["scheduling"],
        "latency_us": {
            "tick_period": timing["tick_period"],
            "critical_path": timing["critical_path"],
            "riccati": estimator_timing["riccati"],
        },
        "rejected": rejected,
        "memory": memory.json(),
        "prefix": prefix,
        // the earlier runs (rl<launcher pid>) whose leftover iceoryx2 files this run removed
        "stale_runs_removed": stale,
    });
    let (k, error) = match (failure, broken) {
        (None, None) => {
            let mut report = rec.finish(out, wall, extra, None)?;
            report
                .files
                .extend(["config.toml", "tick_period.hgrm", "critical_path.hgrm"]);
            if estimating {
                report.files.push("riccati.hgrm");
            }
            return Ok(report);
        }
        (Some((k, error)), _) => (k, error),
        (None, Some(line)) => (ticks, TransportError::Protocol(line)),
    };
    // the loop broke at tick k: who broke it
    let noticed = noticed.get().unwrap_or_else(crate::process::monotonic_ns);
    let culprit = match error {
        TransportError::Stopped(why) => culprit.into_inner().unwrap_or(Culprit {
            role: "launcher",
            line: why,
        }),
        TransportError::Silent { topic, .. } => Culprit {
            role: publisher_role(topic),
            line: format!(
                "the {} published no {} of tick {k} within {} ms (safety.peer_deadline_ms): it is hung, stopped or gone",
                publisher_role(topic),
                topic.block(),
                config.safety.peer_deadline_ms
            ),
        },
        other => Culprit {
            role: "launcher",
            line: other.to_string(),
        },
    };
    let safe = timing["safe"].clone();
    // the last complete tick is the last the loop closed: recorded whole and its command
    // applied (the driver may have given up on a command its controller was still about to
    // send, when it saw another peer die: that tick is recorded, but the arm got the safe
    // command instead)
    let last_complete = match (last_complete, safe["from_tick"].as_u64()) {
        (Some(k), Some(from)) => from.checked_sub(1).map(|applied| k.min(applied)),
        (k, _) => k,
    };
    let after = match last_complete {
        Some(k) => format!("after tick {k}"),
        None => "before tick 0 was complete".to_string(),
    };
    let safe_line = match safe["from_tick"].as_u64() {
        Some(from) => format!(
            "the driver applied the safe command ({}) from tick {from}",
            if safe["command"] == "hold" {
                "the last good command held"
            } else {
                "zero input"
            }
        ),
        None if culprit.role == "driver" => "no driver is left to apply the safe command".into(),
        None => "the driver did not report the safe command".into(),
    };
    let ended = json!({
        "status": "failed",
        "role": culprit.role,
        "reason": culprit.line,
        "last_complete_tick": last_complete,
        "noticed_monotonic_ns": noticed,
        "safe_command": safe,
    });
    rec.finish(out, wall, extra, Some(&ended))?;
    Err(RunError::Process(match last_complete {
        // it never ran: the failure is all there is to say
        None => culprit.line,
        Some(_) => format!(
            "{} ({after}); {safe_line}; the record in {} ends there",
            culprit.line,
            out.display()
        ),
    }))
}

/// The resident memory of the run's processes (VmRSS), sampled every simulated second: the
/// first sample after the warm-up (a tenth of the run, at least a second) and the last. A loop
/// that allocates nothing after start-up does not grow between them.
struct Memory {
    pids: Vec<(&'static str, u32)>,
    warm_from: u64,
    warm: Vec<Option<u64>>,
    last: Vec<Option<u64>>,
}

fn rss_kb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

impl Memory {
    fn new(peers: &Peers, ticks: u64, dt: f64) -> Memory {
        let mut pids = vec![("launcher", std::process::id())];
        pids.extend(peers.0.iter().map(|p| (p.role, p.child.id())));
        let second = (1.0 / dt).round() as u64;
        Memory {
            warm: vec![None; pids.len()],
            last: vec![None; pids.len()],
            pids,
            warm_from: (ticks / 10).max(second),
        }
    }

    fn sample(&mut self, k: u64) {
        for (i, (_, pid)) in self.pids.iter().enumerate() {
            let now = rss_kb(*pid);
            if k >= self.warm_from && self.warm[i].is_none() {
                self.warm[i] = now;
            }
            if now.is_some() {
                self.last[i] = now;
            }
        }
    }

    fn json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for (i, (role, _)) in self.pids.iter().enumerate() {
            m.insert(
                role.to_string(),
                json!({
                    "after_warmup": self.warm[i],
                    "end": self.last[i],
                    "growth": self.warm[i].zip(self.last[i]).map(|(w, l)| l as i64 - w as i64),
                }),
            );
        }
        json!({ "warmup_ticks": self.warm_from, "kb": m })
    }
}

/// The launcher's read-only subscriptions: every block of the run passes through them.
struct Ports {
    measurements: Receiver<Measurement>,
    truths: Option<Receiver<Truth>>,
    estimates: Option<Receiver<Estimate>>,
    commands: Option<Receiver<Command>>,
}
