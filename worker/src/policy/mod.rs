//! Policies: TorchScript modules with a Laplace action-chunk head, stored as
//! content-addressed artifacts, run one query at a time on a simulation thread; or
//! policies served over the policy service ([`crate::remote::served`], `proto/policy.proto`), whose
//! queries from many threads go to their server in batches.
//!
//! # The policy contract
//!
//! A policy artifact is a directory:
//!
//! | file | what |
//! | --- | --- |
//! | `policy.pt` | TorchScript module. `forward(obs: float32[B, obs_dim]) -> float32[B, 2, chunk, act_dim]`: input the normalised observation, output `[:, 0]` the Laplace location and `[:, 1]` the log scale of each action of the chunk, in normalised action units. A module may instead return actions only, `float32[B, chunk, act_dim]` (a deterministic policy): base, noise and PIP run it; RND, sampling, the variance columns and fine-tuning need the scale and say so. |
//! | `policy.json` | [`PolicyMeta`]: task, `obs_dim`, `act_dim`, `chunk`, the observation and action normalisers (mean, std per dimension), where the weights came from, parent policy, training recipe and data. |
//! | `weights.safetensors` | for policies built by flywheel (`tch::nn`): the trainable weights, because a traced module stores its weights as constants. |
//!
//! Normalisation: `obs_n = (obs - obs_mean) / obs_std`; an action is
//! `loc * act_std + act_mean`, its scale `exp(log_scale) * act_std`.
//! [`Policy::load`] checks the output shape with a dummy query, and
//! [`Policy::check_task`] refuses a task whose dimensions differ, naming both shapes.
//! The artifact's id is the SHA-256 of its bundle ([`bundle`]: `policy.json`,
//! `policy.pt` and the weights when present, packed by `flywheel_core::bundle`), which
//! is also what a coordinator stores and serves.

pub mod act;
mod artifact;
pub mod finetune;
mod model;
pub mod select;
pub mod train;

pub use artifact::{
    CameraImage, META_FILE, Policy, PolicyMeta, Prediction, Source, artifact_dir, bundle, cache_bundle,
    unbundle,
};
pub use model::{Arch, Mlp, MlpShape, Network, ScaleHead};

/// A policy to run on many threads: a directory each thread loads its own module
/// from, or one connection to a server that every thread's queries share (and batch).
#[derive(Debug, Clone)]
pub enum Handle {
    Dir(std::path::PathBuf),
    Served(crate::remote::served::Served),
}

impl Handle {
    /// The policy for one thread.
    pub fn load(&self) -> crate::Result<Policy> {
        match self {
            Handle::Dir(dir) => Policy::load(dir),
            Handle::Served(served) => Ok(Policy::served(served.clone())),
        }
    }
}
