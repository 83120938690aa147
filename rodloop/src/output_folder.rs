//! The output folder of a run: locked while the run writes it, refused when another run holds it
//! or it holds another run's record (unless `--overwrite`), and never emptied of the record a
//! replay plays.

use rodloop_report::RunError;
use rodloop_shared::config::{Config, DriverProcess};
use rodloop_shared::lockfile::{LockFile, Taken};
use std::path::{Path, PathBuf};

/// The lock file in the output folder: its `flock(2)` is held for the whole run, and it holds
/// the process id of the run that holds it.
pub const LOCK_FILE: &str = ".rodloop.lock";

/// The files a run writes to its folder: a folder holding [`RECORD_FILES`] holds a run's
/// record, and `--overwrite` removes these (and their staged `.tmp`) before the run.
pub const OUTPUT_FILES: [&str; 24] = [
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
    "driver_frame.hgrm",
    "driver_step.hgrm",
    "driver_wake.hgrm",
    "estimator_process.hgrm",
    "estimator_after.hgrm",
    "estimator_wait.hgrm",
    "controller_process.hgrm",
    "controller_after.hgrm",
    "controller_wait.hgrm",
    "plant_timing.json",
    "estimator_timing.json",
    "controller_timing.json",
    "link_timing.json",
    "ros_timing.json",
];

/// What marks a folder as holding a run's record: a finished run's summary, or the record a
/// failed or killed run leaves.
pub const RECORD_FILES: [&str; 2] = ["summary.json", "run.mcap"];

/// The output folder, locked: no other `rodloop run` writes into it while this one goes. The
/// lock is an exclusive `flock(2)` on [`LOCK_FILE`] inside the folder, which the kernel releases
/// when the process ends however it ends; a run killed leaves the file, and the next run takes
/// its lock. A three-process run's roles write their reports (`*_timing.json`) into the folder
/// too; the launcher holds the lock until they have ended.
pub struct OutputLock(LockFile);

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

    /// The lock on `path`, taken without waiting; refused naming the run that holds it.
    fn acquire(out: &Path, path: &Path) -> Result<OutputLock, RunError> {
        match LockFile::take(path) {
            Ok(Taken::Held(lock)) => Ok(OutputLock(lock)),
            Ok(Taken::Busy(text)) => {
                let holder = match text.trim().parse::<u32>() {
                    Ok(pid) => format!("process {pid}"),
                    Err(_) => "a process starting".to_string(),
                };
                Err(output_error(
                    out,
                    format!(
                        "is in use: another run ({holder}) holds its lock {LOCK_FILE} and writes there; accepted: a folder no run is writing"
                    ),
                ))
            }
            Err(e) => Err(output_error(out, format!("cannot lock {LOCK_FILE}: {e}"))),
        }
    }

    fn write_pid(&mut self) -> std::io::Result<()> {
        self.0.write(&format!("{}\n", std::process::id()))
    }

    /// Removes the lock file, then unlocks: a run waiting to open it opens the new one another
    /// run makes, never this one unlocked.
    pub fn release(self) {
        self.0.release();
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
