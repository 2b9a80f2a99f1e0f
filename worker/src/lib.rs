//! flywheel's worker: the part that touches MuJoCo and libtorch.
//!
//! - [`native`] reports which native libraries this process loaded and where the
//!   task assets are, for `flywheel doctor`.
//! - [`sim`] wraps a MuJoCo model and its data as a steppable [`sim::Scene`].

pub mod native;
pub mod sim;

mod error;

pub use error::{Error, Result};
