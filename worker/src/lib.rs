//! flywheel's worker: the part that touches MuJoCo and libtorch.
//!
//! - [`native`] reports which native libraries this process loaded and where the
//!   task assets are, for `flywheel doctor`.
//! - [`sim`] wraps a MuJoCo model and its data as a steppable [`sim::Scene`].
//! - [`task`] is the `Task` abstraction; [`tasks`] holds `peg-slot` and the ALOHA tasks.

pub mod demos;
pub mod episode_file;
pub mod expert;
pub mod kernels;
pub mod native;
pub mod policy;
pub mod pool;
pub mod recorder;
pub mod remote;
pub mod render;
pub mod rollout;
pub mod sim;
pub mod task;
pub mod tasks;

mod error;

pub use error::{Error, Result};
