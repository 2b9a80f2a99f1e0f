//! flywheel's coordinator: the single owner of the database.
//!
//! - [`db`] opens (or creates) the SQLite file and applies `migrations/`.

pub mod db;

mod error;

pub use error::{Error, Result};

/// Where `flywheel` keeps its database and artifacts unless told otherwise.
pub const DEFAULT_DATA_DIR: &str = "flywheel-data";
/// The database file inside the data directory.
pub const DB_FILE_NAME: &str = "flywheel.db";
