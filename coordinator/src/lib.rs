//! flywheel's coordinator: the single owner of the database.
//!
//! - [`db`] opens (or creates) the SQLite file, applies `migrations/` and runs the
//!   queries;
//! - [`server`] is the gRPC service: the scheduler in memory, the database behind a
//!   group-commit writer, bearer-token checks;
//! - [`results`] computes and renders the result tables.

pub mod db;
pub mod results;
pub mod server;

mod error;

pub use error::{Error, Result};

/// Where `flywheel` keeps its database and artifacts unless told otherwise.
pub const DEFAULT_DATA_DIR: &str = "flywheel-data";
/// The database file inside the data directory.
pub const DB_FILE_NAME: &str = "flywheel.db";
