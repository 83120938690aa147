//! Where the peers of one multi-process run meet (docs/driver.md, "The run's domain"): an
//! iceoryx2 *domain* of the run's own — a file prefix, a root folder created owner-only under
//! the user's runs folder, and a secret every service of the run carries — and the run file
//! that registers it while the launcher lives.
//!
//! - **Nobody else can reach it.** The runs folder (`/tmp/rodloop-<uid>`) and each run's root
//!   inside it are `rwx------`, so another user can neither list, open, create nor block the
//!   run's event sockets, service descriptions and node records. iceoryx2's shared memory lives
//!   in `/dev/shm` under the run's prefix; its segments are owner-only, and the one it makes
//!   world-writable (`…global_mgmt`, the node counter) is made owner-only as soon as the
//!   launcher's node has created it ([`seal_global_segment`]). The prefix is random, so a
//!   listing of `/dev/shm` tells neither a PID nor which user's run a file is.
//! - **A run is registered, not guessed.** The launcher writes `<runs>/<prefix>.run` (its PID,
//!   start time, mode, output folder) and holds an exclusive `flock` on it for the whole run.
//!   A run whose lock can be taken is over: [`remove_stale_runs`] removes exactly what such a
//!   run registered (its root folder and its prefix's shared memory) and nothing found by a name
//!   pattern; a lock is held by the kernel across PID namespaces, so a live run elsewhere is
//!   never taken for a dead one.

use crate::lockfile::{self, LockFile, Taken};
use std::fs::{self, File};
use std::io::Read;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// The environment variable that hands a role process its run's secret (a process's
/// environment is readable by its own user only; its command line by everyone).
pub const SECRET_ENV: &str = "RODLOOP_RUN_SECRET";

/// The longest prefix a user may choose (`--prefix`): iceoryx2 puts it in every file name and
/// event socket path, and a socket path must stay under the kernel's 108 bytes.
pub const MAX_PREFIX: usize = 24;

#[derive(Debug, thiserror::Error)]
pub enum DomainError {
    /// A prefix that cannot be one (bad input).
    #[error("{0}")]
    Prefix(String),
    /// The runs folder or a run's files cannot be made or read.
    #[error("{0}")]
    Io(String),
}

fn io(what: impl std::fmt::Display, e: std::io::Error) -> DomainError {
    DomainError::Io(format!("{what}: {e}"))
}

/// One run's domain as a peer sees it: the prefix, the root folder and the secret.
#[derive(Clone, Debug)]
pub struct Domain {
    pub prefix: String,
    pub root: PathBuf,
    secret: String,
}

impl Domain {
    /// The domain a role process was started into (`--prefix`, `--root`, the secret from
    /// [`SECRET_ENV`]).
    pub fn join(prefix: &str, root: &Path) -> Result<Domain, DomainError> {
        let secret = std::env::var(SECRET_ENV).map_err(|_| {
            DomainError::Io(format!(
                "no {SECRET_ENV} in the environment: a role process is started by `rodloop run`"
            ))
        })?;
        Ok(Domain::with_secret(prefix, root, &secret))
    }

    pub fn with_secret(prefix: &str, root: &Path, secret: &str) -> Domain {
        Domain {
            prefix: prefix.to_string(),
            root: root.to_path_buf(),
            secret: secret.to_string(),
        }
    }

    /// A fresh private domain (benchmarks, tests): a random prefix starting `tag`, its root
    /// folder created owner-only under [`runs_dir`].
    pub fn private(tag: &str) -> Result<Domain, DomainError> {
        let prefix = format!("{tag}{}_", hex(&random::<6>()?));
        Domain::create(&prefix)
    }

    /// The domain of `prefix`, its root folder created owner-only (refused if it exists).
    fn create(prefix: &str) -> Result<Domain, DomainError> {
        let root = runs_dir()?.join(prefix);
        fs::DirBuilder::new()
            .mode(0o700)
            .create(&root)
            .map_err(|e| io(format!("the run's folder {}", root.display()), e))?;
        Ok(Domain {
            prefix: prefix.to_string(),
            root,
            secret: hex(&random::<16>()?),
        })
    }

    /// The secret the run's services carry and its peers require.
    pub fn secret(&self) -> &str {
        &self.secret
    }

    /// Removes the domain's files: its root folder and its prefix's shared memory (for a domain
    /// whose every node is gone).
    pub fn remove(&self) {
        let _ = fs::remove_dir_all(&self.root);
        remove_shared_memory(&self.prefix);
    }
}

/// `n` random bytes from the kernel.
fn random<const N: usize>() -> Result<[u8; N], DomainError> {
    let mut bytes = [0u8; N];
    File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .map_err(|e| io("/dev/urandom", e))?;
    Ok(bytes)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The user's runs folder, `/tmp/rodloop-<uid>`, made `rwx------` if it is not there. One
/// that is not a folder of this user's, or that others may enter, is refused (another user
/// could have made it to watch or block the runs).
pub fn runs_dir() -> Result<PathBuf, DomainError> {
    // SAFETY: getuid cannot fail.
    let uid = unsafe { libc::getuid() };
    let dir = PathBuf::from(format!("/tmp/rodloop-{uid}"));
    match fs::DirBuilder::new().mode(0o700).create(&dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(io(format!("the runs folder {}", dir.display()), e)),
    }
    let meta = fs::symlink_metadata(&dir)
        .map_err(|e| io(format!("the runs folder {}", dir.display()), e))?;
    if !meta.is_dir() || meta.uid() != uid {
        return Err(DomainError::Io(format!(
            "the runs folder {} is not a folder of this user's (uid {uid}): remove it",
            dir.display()
        )));
    }
    if meta.mode() & 0o077 != 0 {
        // ours, but open to others: close it
        fs::set_permissions(&dir, fs::Permissions::from_mode(0o700))
            .map_err(|e| io(format!("the runs folder {}", dir.display()), e))?;
    }
    Ok(dir)
}

/// Makes the domain's world-writable iceoryx2 segment (`<prefix>…global_mgmt` in /dev/shm, the
/// node counter) owner-only. Called once the first node of the run exists; every later node
/// of the run is this user's and opens it as the owner.
pub fn seal_global_segment(prefix: &str) -> Result<(), DomainError> {
    let Ok(entries) = fs::read_dir("/dev/shm") else {
        return Ok(());
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with(prefix) && name.ends_with(".global_mgmt") {
            fs::set_permissions(entry.path(), fs::Permissions::from_mode(0o600))
                .map_err(|e| io(format!("/dev/shm/{name}"), e))?;
        }
    }
    Ok(())
}

/// Removes the shared memory of `prefix` in /dev/shm (iceoryx2's global segment outlives the
/// last node of a run).
fn remove_shared_memory(prefix: &str) {
    if prefix.is_empty() {
        return;
    }
    if let Ok(dir) = fs::read_dir("/dev/shm") {
        for entry in dir.flatten() {
            if entry.file_name().to_string_lossy().starts_with(prefix) {
                let _ = fs::remove_file(entry.path());
            }
        }
    }
}

/// A prefix a user chose: letters, digits and `_`, at most [`MAX_PREFIX`] bytes.
pub fn check_prefix(prefix: &str) -> Result<(), DomainError> {
    let ok = !prefix.is_empty()
        && prefix.len() <= MAX_PREFIX
        && prefix
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_');
    match ok {
        true => Ok(()),
        false => Err(DomainError::Prefix(format!(
            "--prefix `{prefix}`: accepted are 1 to {MAX_PREFIX} letters, digits and `_`"
        ))),
    }
}

/// A prefix a user chose that a new run may take: well formed ([`check_prefix`]) and held by
/// no live run of this user's (checked again, under the run file's lock, when the run
/// registers: this look lets a launcher refuse before it touches its output folder).
pub fn check_free(prefix: &str) -> Result<(), DomainError> {
    check_prefix(prefix)?;
    match live_runs()?.into_iter().find(|r| r.prefix == prefix) {
        Some(r) => Err(DomainError::Prefix(format!(
            "--prefix `{prefix}`: a live run (pid {}) has it; `rodloop runs` lists the live runs",
            r.pid
        ))),
        None => Ok(()),
    }
}

/// What a run file says of its run.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct RunInfo {
    pub prefix: String,
    pub root: PathBuf,
    pub pid: u32,
    /// When the run started, seconds since the Unix epoch.
    pub started_unix_s: f64,
    pub out: PathBuf,
    pub mode: String,
}

/// A live run's registration: its run file, locked while this lives; the file goes with it.
pub struct Registration {
    lock: Option<LockFile>,
    pub domain: Domain,
}

/// The run is over (every node of its domain gone): its files, then its run file, go.
impl Drop for Registration {
    fn drop(&mut self) {
        self.domain.remove();
        if let Some(lock) = self.lock.take() {
            lock.release();
        }
    }
}

impl Registration {
    /// Registers a new run: its domain (the prefix given, or a random one), its run file,
    /// locked. A prefix a live run has is refused; one a dead run left is cleaned first.
    pub fn register(
        prefix: Option<&str>,
        out: &Path,
        mode: &str,
    ) -> Result<Registration, DomainError> {
        let dir = runs_dir()?;
        let prefix = match prefix {
            Some(p) => {
                check_prefix(p)?;
                p.to_string()
            }
            None => format!("rl{}_", hex(&random::<6>()?)),
        };
        let path = dir.join(format!("{prefix}.run"));
        let mut lock = match LockFile::take(&path).map_err(|e| io(path.display(), e))? {
            Taken::Held(lock) => lock,
            Taken::Busy(text) => {
                let holder = serde_json::from_str::<RunInfo>(&text)
                    .map_or(String::new(), |i| format!(" (pid {})", i.pid));
                return Err(DomainError::Prefix(format!(
                    "--prefix `{prefix}`: a live run{holder} has it; `rodloop runs` lists the live runs"
                )));
            }
        };
        // a dead run of this prefix left its files: they are its, and go
        Domain::with_secret(&prefix, &dir.join(&prefix), "").remove();
        let domain = Domain::create(&prefix)?;
        let info = RunInfo {
            prefix: prefix.clone(),
            root: domain.root.clone(),
            pid: std::process::id(),
            started_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64()),
            out: std::path::absolute(out).unwrap_or_else(|_| out.to_path_buf()),
            mode: mode.to_string(),
        };
        let text = serde_json::to_string(&info).map_err(|e| DomainError::Io(e.to_string()))?;
        lock.write(&text).map_err(|e| io(path.display(), e))?;
        Ok(Registration {
            lock: Some(lock),
            domain,
        })
    }
}

/// Made within the last minute.
fn young(file: &File) -> bool {
    file.metadata()
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .is_none_or(|age| age < std::time::Duration::from_secs(60))
}

fn read_info(path: &Path) -> Option<RunInfo> {
    serde_json::from_str(&fs::read_to_string(path).ok()?).ok()
}

/// The live runs of this user: each run file whose lock is held.
pub fn live_runs() -> Result<Vec<RunInfo>, DomainError> {
    let mut runs = Vec::new();
    for (path, file) in run_files()? {
        if !lockfile::held(&file) {
            continue; // over (its launcher is gone, or about to remove it)
        }
        if let Some(info) = read_info(&path) {
            runs.push(info);
        }
    }
    runs.sort_by(|a, b| a.started_unix_s.total_cmp(&b.started_unix_s));
    Ok(runs)
}

fn run_files() -> Result<Vec<(PathBuf, File)>, DomainError> {
    let dir = runs_dir()?;
    let entries = fs::read_dir(&dir).map_err(|e| io(dir.display(), e))?;
    Ok(entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "run"))
        .filter_map(|p| File::open(&p).ok().map(|f| (p, f)))
        .collect())
}

/// Removes what the runs of this user that are over left behind — the root folder and the
/// shared memory each registered, then its run file — and returns their prefixes. A run is
/// over when its run file's lock can be taken; files no run registered are never touched.
pub fn remove_stale_runs() -> Vec<String> {
    let Ok(files) = run_files() else {
        return Vec::new();
    };
    let mut stale = Vec::new();
    for (path, file) in files {
        if lockfile::held(&file) {
            continue;
        }
        match read_info(&path) {
            Some(info) => {
                if info.root.parent() == path.parent() {
                    Domain::with_secret(&info.prefix, &info.root, "").remove();
                }
                stale.push(info.prefix);
            }
            // a run file without its words is one a launcher has just made and not yet
            // locked, or one a launcher killed at that moment left: only an old one goes
            None if !young(&file) => {}
            None => continue,
        }
        let _ = fs::remove_file(&path);
    }
    stale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chosen_prefix_is_checked() {
        assert!(check_prefix("lab_arm1").is_ok());
        for bad in ["", "a/b", "x y", "../up", &"p".repeat(MAX_PREFIX + 1)] {
            let e = check_prefix(bad)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(e.contains("accepted are"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_registered_run_is_live_until_dropped_then_its_prefix_is_free() {
        let out = std::env::temp_dir();
        let r = Registration::register(None, &out, "multi").expect("registered");
        let prefix = r.domain.prefix.clone();
        let meta = fs::metadata(&r.domain.root).expect("root");
        assert_eq!(meta.mode() & 0o777, 0o700);
        assert!(live_runs()
            .expect("runs")
            .iter()
            .any(|i| i.prefix == prefix && i.pid == std::process::id()));
        // the same prefix while it lives: refused, naming the holder
        let again = Registration::register(Some(&prefix), &out, "multi");
        let e = again.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("a live run") && e.contains("pid"), "{e}");
        drop(r);
        assert!(!live_runs()
            .expect("runs")
            .iter()
            .any(|i| i.prefix == prefix));
        let r = Registration::register(Some(&prefix), &out, "multi").expect("free again");
        drop(r);
    }
}
