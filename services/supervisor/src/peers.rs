//! The role processes of a multi-process run: how each is started, watched and stopped, and
//! which of them failed a run.

use rodloop_report::RunError;
use rodloop_runtime::process::{EXIT_BAD_BLOCK, EXIT_STOPPED};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

/// A started role process.
pub(super) struct Peer {
    pub(super) role: &'static str,
    pub(super) child: Child,
    /// How it ended, once it has.
    status: Option<std::process::ExitStatus>,
    /// Whether the launcher had to kill it ([`Peers::stop`]).
    killed: bool,
    /// Its last words, once read ([`Peer::last_words`]: stderr is read once).
    words: Option<String>,
}

/// The role processes of a run; dropping it kills whatever still runs.
pub(super) struct Peers(pub(super) Vec<Peer>);

/// The role a run failed by, and why.
#[derive(Clone, Debug)]
pub(super) struct Culprit {
    pub(super) role: &'static str,
    pub(super) line: String,
}

impl Peer {
    /// The last line the process wrote to stderr (its error line), or how it ended.
    fn last_words(&mut self, status: std::process::ExitStatus) -> String {
        if let Some(words) = &self.words {
            return words.clone();
        }
        let words = self.read_last_words(status);
        self.words = Some(words.clone());
        words
    }

    fn read_last_words(&mut self, status: std::process::ExitStatus) -> String {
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

/// The role a `<role>: bad block from the <peer>: ...` line names.
fn blamed(line: &str) -> Option<&'static str> {
    let peer = line.split_once("bad block from the ")?.1;
    ["driver", "estimator", "controller"]
        .into_iter()
        .find(|r| peer.starts_with(&format!("{r}:")))
}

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
    pub(super) fn culprit(&mut self) -> Option<Culprit> {
        for p in &mut self.0 {
            if let Some(status) = p.poll() {
                if status.code() != Some(EXIT_STOPPED) {
                    let mut line = p.last_words(status);
                    if status.success() {
                        line = format!("the {} process ended before the run did", p.role);
                    }
                    // a role that stopped on a peer's bad block names the peer: the culprit
                    let role = match status.code() {
                        Some(EXIT_BAD_BLOCK) => blamed(&line).unwrap_or(p.role),
                        _ => p.role,
                    };
                    return Some(Culprit { role, line });
                }
            }
        }
        None
    }

    /// Waits up to `timeout` for every peer to end; all must succeed.
    pub(super) fn join(&mut self, timeout: Duration) -> Result<(), String> {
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
    pub(super) fn stop(&mut self, grace: Duration) {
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
                p.killed = true;
                p.status = p.child.wait().ok();
            }
        }
    }

    /// Waits until the link says the other host is there (`linked <host> <roles>`), up to
    /// `link.wait_s` and a second: `false` when the link ended first — it fails by itself, and
    /// says why, when the other host does not come or disagrees on the run; the record loop
    /// then finds it.
    pub(super) fn await_link(
        &mut self,
        config: &rodloop_shared::config::Config,
    ) -> Result<bool, RunError> {
        let Some(link) = self.0.iter_mut().find(|p| p.role == "link") else {
            return Ok(true);
        };
        let Some(stdout) = link.child.stdout.take() else {
            return Ok(true);
        };
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = std::io::BufRead::read_line(&mut std::io::BufReader::new(stdout), &mut line);
            let _ = tx.send(line);
        });
        let wait = Duration::from_secs_f64(config.link.wait_s + 1.0);
        let began = Instant::now();
        loop {
            match rx.recv_timeout(Duration::from_millis(5)) {
                Ok(line) if line.starts_with("linked ") => {
                    let mut words = line.split_whitespace().skip(1);
                    let (host, roles) = (words.next().unwrap_or("?"), words.next().unwrap_or("?"));
                    let mut out = std::io::stdout().lock();
                    let _ = std::io::Write::write_all(
                        &mut out,
                        format!(
                            "rodloop: linked to the host `{host}` ({})\n",
                            roles.replace('+', ", ")
                        )
                        .as_bytes(),
                    );
                    return Ok(true);
                }
                // the link ended (its line says why): the record loop finds it at once
                Ok(_) | Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return Ok(false),
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            }
            if self.culprit().is_some() {
                return Ok(false);
            }
            if rodloop_runtime::process::terminated() {
                return Err(RunError::Process(
                    "the run was interrupted (SIGINT or SIGTERM) before the other host came".into(),
                ));
            }
            if began.elapsed() > wait {
                return Err(RunError::Process(format!(
                    "the link did not reach the other host within link.wait_s = {} s",
                    config.link.wait_s
                )));
            }
        }
    }

    /// Whether the launcher had to kill the `role` process.
    pub(super) fn killed(&self, role: &str) -> bool {
        self.0.iter().any(|p| p.role == role && p.killed)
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

/// How a role process is started: an executable, and the `rodloop role <name>` words when it
/// is this one.
pub(super) struct Exe {
    pub(super) path: PathBuf,
    pub(super) role: Option<&'static str>,
}

/// A built-in role: this executable, `rodloop role <name>`.
pub(super) fn builtin(name: &'static str) -> Result<Exe, RunError> {
    let path = std::env::current_exe()
        .map_err(|e| RunError::Process(format!("cannot find this executable: {e}")))?;
    Ok(Exe {
        path,
        role: Some(name),
    })
}

/// What every role process is started with.
pub(super) struct Launch<'a> {
    pub(super) config_file: &'a Path,
    pub(super) domain: &'a rodloop_shared::transport::Domain,
    pub(super) out: &'a Path,
    pub(super) realtime: bool,
}

pub(super) fn spawn(
    role: &'static str,
    exe: &Exe,
    launch: &Launch,
    core: usize,
) -> Result<Peer, RunError> {
    let mut command = std::process::Command::new(&exe.path);
    if let Some(name) = exe.role {
        command.arg("role").arg(name);
    }
    command
        .arg("--config")
        .arg(launch.config_file)
        .arg("--prefix")
        .arg(&launch.domain.prefix)
        .arg("--root")
        .arg(&launch.domain.root)
        .arg("--out")
        .arg(launch.out)
        .arg("--core")
        .arg(core.to_string());
    if launch.realtime {
        command.arg("--realtime");
    }
    let child = command
        // the run's secret: a process's environment is its user's to read, its arguments anyone's
        .env(rodloop_shared::domain::SECRET_ENV, launch.domain.secret())
        // a `go` line when every port of the run is there and checked; closed by the launcher once it has recorded every block: the role's cue to end
        .stdin(Stdio::piped())
        // the link says on stdout when the other host is there (`Peers::await_link`), the ros
        // role which setpoints it took (`setpoints::Intake`)
        .stdout(match role {
            "link" | "ros" => Stdio::piped(),
            _ => Stdio::null(),
        })
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| RunError::Process(format!("cannot start `{}`: {e}", exe.path.display())))?;
    Ok(Peer {
        role,
        child,
        status: None,
        killed: false,
        words: None,
    })
}
