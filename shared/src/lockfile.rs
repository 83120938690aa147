//! A lock file: a file whose exclusive `flock(2)` says "a live process holds this", and whose
//! text says who. The kernel drops the lock however its holder ends (and across PID
//! namespaces), so a lock that can be taken is a holder that is gone. It marks a run's domain
//! (`domain::Registration`) and a run's output folder (the launcher's `--out` lock).

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// A lock file this process holds; released by [`LockFile::release`] (or when dropped).
pub struct LockFile {
    file: File,
    path: PathBuf,
}

/// What taking a lock file found.
pub enum Taken {
    Held(LockFile),
    /// Another live process holds it: its text (empty while its holder starts).
    Busy(String),
}

impl LockFile {
    /// Opens `path` (made owner-only if need be, never truncated: a holder's text stays
    /// readable) and takes its lock without waiting. A file its holder removed between the open
    /// and the lock (a release removes, then unlocks) is opened again.
    pub fn take(path: &Path) -> std::io::Result<Taken> {
        for _ in 0..100 {
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .mode(0o600)
                .open(path)?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    let mut text = String::new();
                    let _ = file.read_to_string(&mut text);
                    return Ok(Taken::Busy(text));
                }
                Err(std::fs::TryLockError::Error(e)) => return Err(e),
            }
            if still_at(&file, path) {
                return Ok(Taken::Held(LockFile {
                    file,
                    path: path.to_path_buf(),
                }));
            }
        }
        Err(std::io::Error::other(format!(
            "{}: removed and made again without end",
            path.display()
        )))
    }

    /// Replaces the file's text (who holds it).
    pub fn write(&mut self, text: &str) -> std::io::Result<()> {
        self.file.set_len(0)?;
        self.file.rewind()?;
        self.file.write_all(text.as_bytes())?;
        self.file.flush()
    }

    /// Removes the file, then unlocks it (closes it): a process waiting to open it opens the
    /// new one another makes, never this one unlocked.
    pub fn release(self) {
        let _ = std::fs::remove_file(&self.path);
        drop(self.file);
    }
}

/// Whether `file` is still what `path` names.
fn still_at(file: &File, path: &Path) -> bool {
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
        _ => false,
    }
}

/// Whether a lock file someone opened is held by a live process (its lock cannot be taken).
pub fn held(file: &File) -> bool {
    matches!(file.try_lock(), Err(std::fs::TryLockError::WouldBlock))
}
