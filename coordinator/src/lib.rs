//! flywheel's coordinator: the single owner of the database.
//!
//! - [`db`] opens (or creates) the SQLite file, applies `migrations/` and runs the
//!   queries;
//! - [`server`] is the gRPC service: the scheduler in memory, the database behind a
//!   group-commit writer, bearer-token checks.
//!
//! The result tables are `flywheel_core::results`, over rows this crate reads.

pub mod db;
pub mod server;

mod error;

pub use error::{Error, Result};

/// Where `flywheel` keeps its database and artifacts unless told otherwise.
pub const DEFAULT_DATA_DIR: &str = "flywheel-data";
/// The database file inside the data directory.
pub const DB_FILE_NAME: &str = "flywheel.db";
