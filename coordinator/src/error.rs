use std::path::PathBuf;

/// Everything that can go wrong in the coordinator crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: cannot open the database: {source}")]
    Open { path: PathBuf, source: sqlx::Error },
    #[error("{path}: cannot apply migrations: {source}")]
    Migrate { path: PathBuf, source: sqlx::migrate::MigrateError },
    #[error("database: {0}")]
    Sqlx(#[from] sqlx::Error),
    #[error(
        "{path}: another coordinator (a `flywheel coordinator` or `flywheel run`) is using this database; stop it, or read it through that one with --coordinator"
    )]
    InUse { path: PathBuf },
    #[error("{0}")]
    Tokens(String),
    /// A file-system error outside the database (the artifact store), with the path
    /// and what was being done to it.
    #[error("{path}: {action}: {source}")]
    Io { path: PathBuf, action: &'static str, source: std::io::Error },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
