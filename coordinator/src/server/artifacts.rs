//! The content-addressed artifact store (files named by their SHA-256, placed by
//! rename once complete) and the lock that makes one coordinator the writer of a
//! database file.

use std::path::Path;
use std::path::PathBuf;

use flywheel_core::bundle::sha256_hex;

use super::Coordinator;

/// An upload's temporary file, removed unless it was renamed into place.
pub(super) struct Partial(pub(super) PathBuf);

impl Drop for Partial {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Takes the exclusive lock of a database for this process: an OS lock (`flock`) on
/// the database file itself, so that a symlink, a hard link or a deleted side file
/// cannot let a second coordinator in (SQLite's own locks are `fcntl` locks, which
/// `flock` does not touch on local file systems).
pub(super) fn lock(db: &Path) -> crate::Result<std::fs::File> {
    let open_err =
        |path: &Path, e| crate::Error::Open { path: path.to_path_buf(), source: sqlx::Error::Io(e) };
    if let Some(parent) = db.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| open_err(db, e))?;
    }
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(db)
        .map_err(|e| open_err(db, e))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(crate::Error::InUse { path: db.to_path_buf() }),
        Err(std::fs::TryLockError::Error(e)) => Err(open_err(db, e)),
    }
}

/// Why the database under a running coordinator is no longer the one it opened (its
/// file deleted, or replaced by another), if it is not.
pub(super) fn database_gone(db: &Path, locked: &std::fs::File) -> Option<String> {
    use std::os::unix::fs::MetadataExt;
    let open = locked.metadata().ok()?;
    if open.nlink() == 0 {
        return Some(format!("{}: the database file was deleted under the coordinator", db.display()));
    }
    match std::fs::metadata(db) {
        Ok(now) if (now.dev(), now.ino()) == (open.dev(), open.ino()) => None,
        Ok(_) => Some(format!("{}: the database file was replaced under the coordinator", db.display())),
        Err(e) => Some(format!("{}: the database file is gone ({e})", db.display())),
    }
}

impl Coordinator {
    pub(super) fn artifact_path(&self, hash: &str) -> PathBuf {
        self.inner.config.artifacts_dir.join(hash)
    }

    /// Stores an artifact given whole (for `flywheel run` and tests); returns its hash.
    pub async fn put_artifact(&self, bytes: &[u8]) -> crate::Result<String> {
        let hash = sha256_hex(bytes);
        let tmp = self.artifact_path(&hash).with_extension("partial");
        if !self.artifact_path(&hash).exists() {
            std::fs::write(&tmp, bytes).map_err(|source| crate::Error::Io {
                path: tmp.clone(),
                action: "cannot write the artifact",
                source,
            })?;
        }
        self.place_artifact(&tmp, &hash, bytes.len() as u64).await?;
        Ok(hash)
    }

    /// Moves the complete file `tmp` (content `hash`, `size` bytes) into the store,
    /// unless the artifact is there already, and records it.
    pub(super) async fn place_artifact(&self, tmp: &Path, hash: &str, size: u64) -> crate::Result<()> {
        let path = self.artifact_path(hash);
        if !path.exists() {
            std::fs::rename(tmp, &path).map_err(|source| crate::Error::Io {
                path: path.clone(),
                action: "cannot move the artifact into the store",
                source,
            })?;
        }
        self.inner.db.insert_artifact(hash, size).await?;
        Ok(())
    }
}
