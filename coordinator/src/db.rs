//! The SQLite database: opening, migrating, and the queries on it.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Row, SqlitePool};

use crate::{Error, Result};

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// A handle to the database; cheap to clone.
#[derive(Debug, Clone)]
pub struct Db {
    pool: SqlitePool,
    path: PathBuf,
}

/// One row of the `events` log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Event {
    pub at_unix_ms: i64,
    pub kind: String,
    pub detail: String,
}

impl Db {
    /// Opens the database at `path`, creating it and its parent directory if missing,
    /// in WAL mode, and applies every pending migration.
    pub async fn open(path: &Path) -> Result<Db> {
        let open_err = |source| Error::Open { path: path.to_path_buf(), source };
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|err| open_err(sqlx::Error::Io(err)))?;
        }
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(5));
        let pool =
            SqlitePoolOptions::new().max_connections(4).connect_with(options).await.map_err(open_err)?;
        MIGRATOR.run(&pool).await.map_err(|source| Error::Migrate { path: path.to_path_buf(), source })?;
        Ok(Db { pool, path: path.to_path_buf() })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends an event to the log, stamped with the current wall-clock time.
    pub async fn record_event(&self, kind: &str, detail: &str) -> Result<()> {
        let now = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default();
        sqlx::query("INSERT INTO events (at_unix_ms, kind, detail) VALUES (?, ?, ?)")
            .bind(i64::try_from(now.as_millis()).unwrap_or(i64::MAX))
            .bind(kind)
            .bind(detail)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The event log, oldest first.
    pub async fn events(&self) -> Result<Vec<Event>> {
        let rows = sqlx::query("SELECT at_unix_ms, kind, detail FROM events ORDER BY id")
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|row| {
                Ok(Event { at_unix_ms: row.try_get(0)?, kind: row.try_get(1)?, detail: row.try_get(2)? })
            })
            .collect()
    }

    /// Waits for pending writes and closes every connection.
    pub async fn close(self) {
        self.pool.close().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh file is created with its parent directory, migrated, written and read
    /// back, and reopening it keeps what was written.
    #[tokio::test]
    async fn open_migrate_write_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nested").join("flywheel.db");
        let db = Db::open(&path).await.unwrap();
        db.record_event("started", "first").await.unwrap();
        db.record_event("stopped", "second").await.unwrap();
        db.close().await;

        let db = Db::open(&path).await.unwrap();
        let events = db.events().await.unwrap();
        let kinds: Vec<_> = events.iter().map(|e| (e.kind.as_str(), e.detail.as_str())).collect();
        assert_eq!(kinds, [("started", "first"), ("stopped", "second")]);
        assert!(events[0].at_unix_ms > 1_600_000_000_000, "timestamp {}", events[0].at_unix_ms);
        let mode: String = sqlx::query_scalar("PRAGMA journal_mode").fetch_one(&db.pool).await.unwrap();
        assert_eq!(mode, "wal");
    }

    /// A path that cannot be a database names the path in the error.
    #[tokio::test]
    async fn unopenable_path_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let err = Db::open(dir.path()).await.unwrap_err().to_string();
        assert!(err.starts_with(&format!("{}: cannot open the database", dir.path().display())), "{err}");
    }
}
