//! The output folder of a run: locked while the run writes it, refused when another run holds it
//! or it holds another run's record (unless `--overwrite`), and never emptied of the record a
//! replay plays.

use rodloop_report::RunError;
use rodloop_shared::config::{Config, DriverProcess};
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// The lock file in the output folder: its `flock(2)` is held for the whole run, and it holds
/// the process id of the run that holds it.
pub const LOCK_FILE: &str = ".rodloop.lock";

/// The files a run writes to its folder: a folder holding [`RECORD_FILES`] holds a run's
/// record, and `--overwrite` removes these (and their staged `.tmp`) before the run.
pub const OUTPUT_FILES: [&str; 13] = [
    "summary.json",
    "run.mcap",
    "tip.csv",
    "errors.csv",
    "errors.svg",
    "tracking.svg",
    "config.toml",
    "tick_period.hgrm",
    "critical_path.hgrm",
    "riccati.hgrm",
    "plant_timing.json",
    "estimator_timing.json",
    "controller_timing.json",
];

/// What marks a folder as holding a run's record: a finished run's summary, or the record a
/// failed or killed run leaves.
pub const RECORD_FILES: [&str; 2] = ["summary.json", "run.mcap"];

/// The output folder, locked: no other `rodloop run` writes into it while this one goes. The
/// lock is an exclusive `flock(2)` on [`LOCK_FILE`] inside the folder, which the kernel releases
/// when the process ends however it ends; a run killed leaves the file, and the next run takes
/// its lock. A three-process run's roles write their reports (`*_timing.json`) into the folder
/// too; the launcher holds the lock until they have ended.
pub struct OutputLock {
    file: File,
    path: PathBuf,
}

fn output_error(out: &Path, reason: String) -> RunError {
    RunError::Output {
        path: out.to_path_buf(),
        reason,
    }
}

impl OutputLock {
    /// Creates `out` if need be and locks it; refuses (exit code 2, nothing in the folder
    /// written) a folder another run holds, naming its process, and — unless `overwrite` — a
    /// folder holding another run's record. With `overwrite` the earlier record's files are
    /// removed; never the record a replay plays (`services.record`).
    pub fn take(out: &Path, overwrite: bool, config: &Config) -> Result<OutputLock, RunError> {
        std::fs::create_dir_all(out)
            .map_err(|e| output_error(out, format!("cannot create it: {e}")))?;
        let path = out.join(LOCK_FILE);
        let mut lock = OutputLock::acquire(out, &path)?;
        if let Some(held) = RECORD_FILES.iter().find(|f| out.join(f).exists()) {
            if !overwrite {
                lock.release();
                return Err(output_error(
                    out,
                    format!(
                        "holds another run's record ({held}); accepted: a new or empty folder, or --overwrite to replace that record"
                    ),
                ));
            }
            if let Some(played) = played_record_in(out, config) {
                lock.release();
                return Err(output_error(
                    out,
                    format!(
                        "holds the record this run replays (services.record = `{}`): --overwrite would remove it; accepted: another --out",
                        played.display()
                    ),
                ));
            }
            for name in OUTPUT_FILES {
                for file in [out.join(name), out.join(format!("{name}.tmp"))] {
                    match std::fs::remove_file(&file) {
                        Ok(()) => {}
                        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                        Err(e) => {
                            lock.release();
                            return Err(output_error(
                                out,
                                format!("cannot remove {name} of the earlier run: {e}"),
                            ));
                        }
                    }
                }
            }
        }
        lock.write_pid()
            .map_err(|e| output_error(out, format!("cannot write {LOCK_FILE}: {e}")))?;
        Ok(lock)
    }

    /// The lock on `path`: the file opened (created if need be, never truncated: its holder's
    /// pid stays readable) and locked without waiting. A file that another run removed between
    /// the open and the lock (it releases by removing, then unlocking) is opened again.
    fn acquire(out: &Path, path: &Path) -> Result<OutputLock, RunError> {
        use std::os::unix::fs::MetadataExt;
        for _ in 0..100 {
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(path)
                .map_err(|e| output_error(out, format!("cannot create {LOCK_FILE}: {e}")))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    let mut text = String::new();
                    let _ = file.read_to_string(&mut text);
                    let holder = match text.trim().parse::<u32>() {
                        Ok(pid) => format!("process {pid}"),
                        Err(_) => "a process starting".to_string(),
                    };
                    return Err(output_error(
                        out,
                        format!(
                            "is in use: another run ({holder}) holds its lock {LOCK_FILE} and writes there; accepted: a folder no run is writing"
                        ),
                    ));
                }
                Err(std::fs::TryLockError::Error(e)) => {
                    return Err(output_error(out, format!("cannot lock {LOCK_FILE}: {e}")))
                }
            }
            let same = match (file.metadata(), std::fs::metadata(path)) {
                (Ok(held), Ok(named)) => held.ino() == named.ino() && held.dev() == named.dev(),
                _ => false,
            };
            if same {
                return Ok(OutputLock {
                    file,
                    path: path.to_path_buf(),
                });
            }
        }
        Err(output_error(
            out,
            format!("cannot lock {LOCK_FILE}: it is removed and made again without end"),
        ))
    }

    fn write_pid(&mut self) -> std::io::Result<()> {
        self.file.set_len(0)?;
        self.file.rewind()?;
        writeln!(self.file, "{}", std::process::id())?;
        self.file.flush()
    }

    /// Removes the lock file, then unlocks (the file is closed): a run waiting to open it
    /// opens the new one another run makes, never this one unlocked.
    pub fn release(self) {
        let _ = std::fs::remove_file(&self.path);
        drop(self.file);
    }
}

/// The record `services.record` names when this run replays one that lies in `out`.
fn played_record_in(out: &Path, config: &Config) -> Option<PathBuf> {
    if config.services.driver != DriverProcess::Replay {
        return None;
    }
    let record = Path::new(&config.services.record).canonicalize().ok()?;
    let out = out.canonicalize().ok()?;
    record.starts_with(&out).then_some(record)
}
