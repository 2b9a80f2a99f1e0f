use std::path::PathBuf;

/// Everything that can go wrong in the worker crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{origin}: MuJoCo could not load the model: {message}")]
    ModelLoad { origin: String, message: String },
    #[error(
        "assets directory {path} ({source_of_path}) does not exist: run scripts/setup.sh from the repository root, or point FLYWHEEL_ASSETS at gym-aloha's assets"
    )]
    AssetsMissing { path: PathBuf, source_of_path: &'static str },
    #[error("{path}: no such scene in the assets directory: run scripts/setup.sh again")]
    SceneMissing { path: PathBuf },
    #[error("the model has no {what} named {name:?}")]
    MissingElement { what: &'static str, name: String },
    #[error("unknown task {name:?} (expected one of {})", crate::tasks::TASK_NAMES.join(", "))]
    UnknownTask { name: String },
    #[error("scripted expert, episode seed {seed}: {message}")]
    ExpertUnstable { seed: u64, message: String },
    #[error(transparent)]
    Record(crate::episode_file::RecordError),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("rendering: {0} (offscreen rendering needs EGL: Debian's libegl1 and libegl-mesa0)")]
    Render(String),
    #[error("{path}: {message}")]
    Policy { path: PathBuf, message: String },
    /// A policy server failed a query (its message names the server).
    #[error("{message}")]
    Served { message: String },
    #[error("{path}: the policy is {policy} but the task is {task}")]
    PolicyMismatch { path: PathBuf, policy: String, task: String },
    #[error("training: {0}")]
    Training(String),
    /// The episodes hold nothing the recipe learns from (no success, no idling).
    #[error("training: nothing to fine-tune on: {0}")]
    NothingToLearn(String),
    #[error("libtorch: {0}")]
    Libtorch(String),
    /// The progress callback asked to stop (a draining worker): nothing was saved.
    #[error("training stopped before its last epoch")]
    Stopped,
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
