//! The one-coordinator-per-data-folder rule: an exclusive lock on `DATA/coordinator.lock`, taken
//! before anything in the folder is touched and held for the hub's life.
//!
//! A coordinator empties `frames/` and `blobs/tmp/` at start and evicts blobs as it pleases, so two
//! on one folder would destroy each other's jobs and uploads. The lock is the operating system's
//! advisory file lock ([`File::try_lock`]), released when the file is closed, including when the
//! process dies, so a crashed coordinator never leaves a folder locked. The holder writes its
//! process id into the file, so that the one refused can name it; the file itself stays (removing
//! a lock file races with the next coordinator opening it) and is emptied at release.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read as _, Seek as _, SeekFrom, Write as _};
use std::path::{Path, PathBuf};

use crate::error::CoordinatorError;

/// The lock file's name inside the data folder.
pub const LOCK_FILE_NAME: &str = "coordinator.lock";

/// An exclusive hold on a data folder; released when dropped.
#[derive(Debug)]
pub struct DataDirLock {
    /// The open, locked lock file.
    file: File,
    /// Its path, for messages.
    path: PathBuf,
    /// Dropped after `file` (fields drop in order), so that its receivers ([`Self::released`])
    /// learn of the release once the lock is gone.
    released: tokio::sync::watch::Sender<()>,
}

impl DataDirLock {
    /// Creates `dir` if needed and locks it for this process. Fails with
    /// [`CoordinatorError::DataDirInUse`] (naming the folder and, when it wrote it, the holder's
    /// process id) if another coordinator holds it, or with [`CoordinatorError::Storage`] if the
    /// lock file cannot be made.
    pub fn acquire(dir: &Path) -> Result<Self, CoordinatorError> {
        let storage =
            |what: String| move |source: std::io::Error| CoordinatorError::Storage { what, source };
        std::fs::create_dir_all(dir).map_err(storage(format!(
            "creating the data folder {}",
            dir.display()
        )))?;
        let path = dir.join(LOCK_FILE_NAME);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(storage(format!("opening the lock file {}", path.display())))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                return Err(CoordinatorError::DataDirInUse {
                    dir: dir.to_path_buf(),
                    holder_pid: holder_pid(&mut file),
                })
            }
            Err(TryLockError::Error(source)) => {
                return Err(storage(format!("locking {}", path.display()))(source))
            }
        }
        let record = format!("{}\n", std::process::id());
        file.set_len(0)
            .and_then(|()| file.seek(SeekFrom::Start(0)))
            .and_then(|_| file.write_all(record.as_bytes()))
            .and_then(|()| file.flush())
            .map_err(storage(format!("writing the lock file {}", path.display())))?;
        Ok(Self {
            file,
            path,
            released: tokio::sync::watch::Sender::new(()),
        })
    }

    /// A receiver whose `changed()` fails once this lock is released (dropped, the file
    /// closed): what a caller that stops a coordinator waits on before starting another on the
    /// same folder in the same process.
    pub fn released(&self) -> tokio::sync::watch::Receiver<()> {
        self.released.subscribe()
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for DataDirLock {
    fn drop(&mut self) {
        // Emptied while still held, so that no later reader takes this process for the holder;
        // closing the file (dropping it next) releases the lock.
        if let Err(e) = self.file.set_len(0) {
            tracing::warn!(path = %self.path.display(), "cannot empty the lock file: {e}");
        }
    }
}

/// The process id the holder wrote into the lock file, if it can be read (a platform whose locks
/// are mandatory refuses the read; a holder between locking and writing has written nothing yet).
fn holder_pid(file: &mut File) -> Option<u32> {
    let mut text = String::new();
    file.read_to_string(&mut text).ok()?;
    text.trim().parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_one_folder_is_refused_naming_the_folder_and_holder_until_the_first_is_dropped(
    ) {
        let temp = tempfile::tempdir().expect("temp dir");
        let dir = temp.path().join("data");
        let first = DataDirLock::acquire(&dir).expect("first lock");
        let written = std::fs::read_to_string(first.path()).expect("lock file readable");
        assert_eq!(written.trim(), std::process::id().to_string());

        let e = DataDirLock::acquire(&dir).expect_err("a second lock on the same folder");
        match &e {
            CoordinatorError::DataDirInUse { dir: d, holder_pid } => {
                assert_eq!(d, &dir);
                assert_eq!(*holder_pid, Some(std::process::id()));
            }
            other => panic!("expected DataDirInUse, got {other:?}"),
        }
        let message = e.to_string();
        assert!(message.contains(&dir.display().to_string()), "{message}");
        assert!(
            message.contains(&format!("pid {}", std::process::id())),
            "{message}"
        );

        // Another folder is not affected.
        let other = DataDirLock::acquire(&temp.path().join("other")).expect("another folder");
        drop(other);

        drop(first);
        let empty = std::fs::read_to_string(dir.join(LOCK_FILE_NAME)).expect("lock file kept");
        assert_eq!(empty, "", "a released lock names no holder");
        DataDirLock::acquire(&dir).expect("the folder is free once the first lock is dropped");
    }

    #[test]
    fn the_release_signal_comes_only_once_the_folder_can_be_locked_again() {
        let temp = tempfile::tempdir().expect("temp dir");
        let dir = temp.path().join("data");
        let lock = DataDirLock::acquire(&dir).expect("first lock");
        let released = lock.released();
        assert!(
            released.has_changed().is_ok(),
            "no release signal while the lock is held"
        );
        drop(lock);
        assert!(
            released.has_changed().is_err(),
            "the signal comes with the drop"
        );
        DataDirLock::acquire(&dir).expect("the folder is free once the signal came");
    }
}
