//! A run's outcome, in the words every part of rodloop uses for it: the error that ended a run
//! (naming the role at fault), the report of one that finished, and the output files, staged
//! under a temporary name and renamed into place when complete, so a failed run leaves no
//! half-written result under the final names.

use rodloop_shared::config::ConfigError;
use rodloop_shared::driver::DriverError;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

pub mod summary;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Bad input: a key, its value, what is accepted.
    #[error("{0}")]
    Config(#[from] ConfigError),
    /// The output folder or a file in it cannot be created or written at the start: bad input.
    #[error("output folder `{path}`: {reason}")]
    Output { path: PathBuf, reason: String },
    /// Bad input other than a key's value: a command-line option (`--prefix`), the record a
    /// replay plays (unreadable, corrupted, too short), or a replay that would write over it.
    #[error("{0}")]
    Input(String),
    /// A file of the run could not be written as the run went (a full disk): the run failed,
    /// not its input. `path` is the file's full path.
    #[error("{}: {reason}", path.display())]
    Write { path: PathBuf, reason: String },
    /// The driver of a single-process run failed (the simulation diverged, say).
    #[error(transparent)]
    Driver(#[from] DriverError),
    /// A role's step refused its input or failed.
    #[error("{role} failed at tick {tick}: {reason}")]
    Role {
        role: rodloop_shared::config::Role,
        tick: u64,
        #[source]
        reason: rodloop_shared::role::RoleError,
    },
    /// A multi-process run could not start, or a peer process failed or went silent.
    #[error("{0}")]
    Process(String),
}

impl RunError {
    /// 2 for bad input (configuration, output folder, the record to replay), 1 for a run that
    /// failed (a full disk included).
    pub fn exit_code(&self) -> i32 {
        match self {
            RunError::Config(_) | RunError::Output { .. } | RunError::Input(_) => 2,
            RunError::Driver(_)
            | RunError::Role { .. }
            | RunError::Process(_)
            | RunError::Write { .. } => 1,
        }
    }
}

/// An I/O error as one line: the system's words with the errno's name where it has one
/// (`No space left on device (os error 28, ENOSPC)`), so the cause reads at a glance and greps.
pub fn io_reason(e: &std::io::Error) -> String {
    let name = match e.raw_os_error() {
        Some(libc_errno::ENOSPC) => "ENOSPC",
        Some(libc_errno::EDQUOT) => "EDQUOT",
        Some(libc_errno::EFBIG) => "EFBIG",
        Some(libc_errno::EIO) => "EIO",
        Some(libc_errno::EROFS) => "EROFS",
        _ => return e.to_string(),
    };
    let text = e.to_string();
    match text.strip_suffix(')') {
        Some(head) if text.contains("(os error") => format!("{head}, {name})"),
        _ => format!("{text} ({name})"),
    }
}

/// The Linux errno values [`io_reason`] names.
mod libc_errno {
    pub const EIO: i32 = 5;
    pub const EFBIG: i32 = 27;
    pub const ENOSPC: i32 = 28;
    pub const EROFS: i32 = 30;
    pub const EDQUOT: i32 = 122;
}

/// What a finished run produced.
#[derive(Debug, Clone)]
pub struct RunReport {
    pub out_dir: PathBuf,
    /// The files written to `out_dir`.
    pub files: Vec<&'static str>,
    pub ticks: u64,
    pub wall_time_s: f64,
    pub final_tip: [f64; 3],
    /// `final_tip` is the estimate's: the driver has no Truth (`services.truth = false`).
    pub tip_is_estimate: bool,
}

/// A file written under a temporary name and renamed into place by [`Staged::commit`].
pub struct Staged {
    tmp: PathBuf,
    path: PathBuf,
    pub writer: BufWriter<File>,
}

impl Staged {
    pub fn create(dir: &Path, name: &str) -> Result<Staged, RunError> {
        let path = dir.join(name);
        let tmp = dir.join(format!("{name}.tmp"));
        let file = File::create(&tmp).map_err(|e| RunError::Output {
            path: dir.to_path_buf(),
            reason: format!("cannot write {name}: {e}"),
        })?;
        Ok(Staged {
            tmp,
            path,
            writer: BufWriter::new(file),
        })
    }

    /// One CSV row of `values`, each the shortest decimal that reads back to the same f64
    /// (as std's `{}`, but in exponent form for very small and large magnitudes; NaN as
    /// "NaN"), comma-separated.
    pub fn row(&mut self, values: &[f64]) -> Result<(), RunError> {
        let mut digits = zmij::Buffer::new();
        let written = (|| {
            for (i, x) in values.iter().enumerate() {
                if i > 0 {
                    self.writer.write_all(b",")?;
                }
                self.writer.write_all(digits.format(*x).as_bytes())?;
            }
            self.writer.write_all(b"\n")
        })();
        written.map_err(|e| self.io_error(e))
    }

    /// A write that failed once the file was created (a full disk): the run's failure, named
    /// by the file's full path ([`RunError::Write`]).
    pub fn io_error(&self, e: std::io::Error) -> RunError {
        RunError::Write {
            path: std::path::absolute(&self.path).unwrap_or_else(|_| self.path.clone()),
            reason: format!("cannot write it: {}", io_reason(&e)),
        }
    }

    /// Renames the file into place; a file that cannot be flushed is removed (nothing
    /// half-written stays under either name).
    pub fn commit(mut self) -> Result<(), RunError> {
        if let Err(e) = self.writer.flush() {
            let err = self.io_error(e);
            self.discard();
            return Err(err);
        }
        fs::rename(&self.tmp, &self.path).map_err(|e| self.io_error(e))
    }

    pub fn discard(self) {
        drop(self.writer);
        let _ = fs::remove_file(&self.tmp);
    }
}

/// Write `value` as pretty JSON to `dir/name`, staged and renamed into place.
pub fn write_json<T: serde::Serialize + ?Sized>(
    dir: &Path,
    name: &str,
    value: &T,
) -> Result<(), RunError> {
    let mut file = Staged::create(dir, name)?;
    let text = match serde_json::to_string_pretty(value) {
        Ok(t) => t,
        Err(e) => {
            file.discard();
            return Err(RunError::Output {
                path: dir.join(name),
                reason: e.to_string(),
            });
        }
    };
    if let Err(e) = writeln!(file.writer, "{text}") {
        let err = file.io_error(e);
        file.discard();
        return Err(err);
    }
    file.commit()
}

/// `runs/<UTC time>` under the current folder: a new folder per run, never overwriting one.
pub fn default_out_dir() -> PathBuf {
    let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now())
        .to_string()
        .replace(':', "-");
    let base = PathBuf::from("runs").join(stamp.trim_end_matches('Z'));
    let mut candidate = base.clone();
    let mut k = 1;
    while candidate.exists() {
        k += 1;
        candidate = PathBuf::from(format!("{}-{k}", base.display()));
    }
    candidate
}
