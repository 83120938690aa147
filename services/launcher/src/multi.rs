//! `--mode multi`: the run as three processes — driver (the simulator, or the executable
//! `[services] driver` names), estimator, controller — exchanging blocks over iceoryx2 in
//! lockstep, started and watched by the launcher, which subscribes to every topic read-only and
//! records the run from what it receives: the same blocks, the same [`Recorder`], the same files
//! as `--mode single`.

use crate::closed_loop::progress;
use crate::record::Recorder;
use rodloop_launcher::process::PEER_TIMEOUT;
use rodloop_plant::scenario::{RunError, RunReport};
use rodloop_shared::config::Config;
use rodloop_shared::transport::{self, Topics, TransportError};
use serde_json::json;
use std::cell::RefCell;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A started role process.
struct Peer {
    role: &'static str,
    child: Child,
}

/// The role processes of a run; dropping it kills whatever still runs.
struct Peers(Vec<Peer>);

impl Peer {
    /// The last line the process wrote to stderr (its error line), or how it ended.
    fn last_words(&mut self, status: std::process::ExitStatus) -> String {
        let mut err = String::new();
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        match err.lines().last().map(str::trim) {
            Some(line) if !line.is_empty() => line.to_string(),
            _ => format!("the {} process ended ({status})", self.role),
        }
    }
}

impl Peers {
    /// `Some(why)` once a peer has exited with a failure (its one error line, if it left one).
    fn failed(&mut self) -> Option<String> {
        for p in &mut self.0 {
            if let Ok(Some(status)) = p.child.try_wait() {
                if !status.success() {
                    return Some(p.last_words(status));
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
                match p.child.try_wait() {
                    Ok(Some(s)) if s.success() => break,
                    Ok(Some(s)) => return Err(p.last_words(s)),
                    Ok(None) if start.elapsed() < timeout => {
                        std::thread::sleep(Duration::from_millis(2))
                    }
                    Ok(None) => return Err(format!("the {} process did not end", p.role)),
                    Err(e) => return Err(format!("the {} process: {e}", p.role)),
                }
            }
        }
        Ok(())
    }
}

impl Drop for Peers {
    fn drop(&mut self) {
        for p in &mut self.0 {
            if let Ok(None) = p.child.try_wait() {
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
    let mut command = Command::new(&exe.path);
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
    Ok(Peer { role, child })
}

fn transport(e: TransportError) -> RunError {
    RunError::Process(e.to_string())
}

pub fn run(config: &Config, out: &Path, realtime: bool) -> Result<RunReport, RunError> {
    let prefix = run_prefix();
    let result = run_with_prefix(config, out, &prefix, realtime);
    transport::remove_leftovers(&prefix);
    result
}

fn run_with_prefix(
    config: &Config,
    out: &Path,
    prefix: &str,
    realtime: bool,
) -> Result<RunReport, RunError> {
    let (estimating, controlling) = (config.estimator.enabled, config.control.enabled);
    if estimating {
        rodloop_estimator::role::check(config)?;
    }
    let mut rec = Recorder::create(config, out)?;
    let result = (|| {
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
        rodloop_launcher::process::pin(Some(recorder_core));
        let node = transport::node(prefix, "launcher").map_err(transport)?;
        let topics = Topics::open(&node, config.rod.nodes).map_err(transport)?;
        // subscribe before any role starts, so the startup barriers count the recorder
        let measurements = topics.measurement.subscriber().map_err(transport)?;
        let truths = topics.truth.subscriber().map_err(transport)?;
        let estimates = match estimating {
            true => Some(topics.estimate.subscriber().map_err(transport)?),
            false => None,
        };
        let commands = match controlling {
            true => Some(topics.command.subscriber().map_err(transport)?),
            false => None,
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
        let peers = RefCell::new(Peers(peers));
        let stop = || peers.borrow_mut().failed();
        let ticks = config.ticks();
        let bar = progress(config);
        let start = Instant::now();
        let loop_result = (|| {
            for k in 0..=ticks {
                let m = measurements
                    .next(k, PEER_TIMEOUT, &stop)
                    .map_err(transport)?;
                let t = truths.next(k, PEER_TIMEOUT, &stop).map_err(transport)?;
                let e = match &estimates {
                    Some(r) => Some(r.next(k, PEER_TIMEOUT, &stop).map_err(transport)?),
                    None => None,
                };
                let c = match (&commands, k < ticks) {
                    (Some(r), true) => Some(r.next(k, PEER_TIMEOUT, &stop).map_err(transport)?),
                    _ => None,
                };
                rec.record(&m, &t, e.as_deref(), c.as_deref())?;
                if let (Some(bar), true) = (&bar, k % 500 == 0) {
                    bar.set_position(k);
                }
            }
            Ok::<(), RunError>(())
        })();
        if let Some(bar) = bar {
            bar.finish_and_clear();
        }
        loop_result?;
        let wall = start.elapsed().as_secs_f64();
        for p in &mut peers.borrow_mut().0 {
            drop(p.child.stdin.take());
        }
        peers
            .borrow_mut()
            .join(Duration::from_secs(10))
            .map_err(RunError::Process)?;
        Ok(wall)
    })();
    match result {
        Ok(wall) => {
            // what the driver measured: deadline misses and latency percentiles
            let timing: serde_json::Value = std::fs::read_to_string(out.join("plant_timing.json"))
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok())
                .unwrap_or(serde_json::Value::Null);
            let _ = std::fs::remove_file(out.join("plant_timing.json"));
            let riccati: serde_json::Value =
                std::fs::read_to_string(out.join("estimator_timing.json"))
                    .ok()
                    .and_then(|t| serde_json::from_str(&t).ok())
                    .unwrap_or(serde_json::Value::Null);
            let _ = std::fs::remove_file(out.join("estimator_timing.json"));
            let mut report = rec.finish(
                out,
                wall,
                json!({
                    "mode": "multi",
                    "realtime": realtime,
                    "deadline_misses": timing["deadline_misses"],
                    "scheduling": timing["scheduling"],
                    "latency_us": {
                        "tick_period": timing["tick_period"],
                        "critical_path": timing["critical_path"],
                        "riccati": riccati["riccati"],
                    },
                    "prefix": prefix,
                }),
            )?;
            report
                .files
                .extend(["config.toml", "tick_period.hgrm", "critical_path.hgrm"]);
            if estimating {
                report.files.push("riccati.hgrm");
            }
            Ok(report)
        }
        Err(e) => {
            rec.discard();
            Err(e)
        }
    }
}
