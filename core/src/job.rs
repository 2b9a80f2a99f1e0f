//! What a worker is asked to run: the rollout of a job, as plain data shared by the
//! coordinator (which builds it from a spec) and the worker (which runs it).

use serde::{Deserialize, Serialize};

use crate::rng::derive_seed;
use crate::spec::{ExecutionSpec, Keep};
use crate::strategy::{IdleConfig, Strategy};

/// The rollout every trial of a job runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutJob {
    pub task: String,
    /// Content hash of the policy bundle.
    pub policy: String,
    pub strategy: Strategy,
    pub execution: ExecutionSpec,
    /// `None`: the PAC measure with the task's threshold.
    pub idle: Option<IdleConfig>,
    pub max_steps: Option<u32>,
    /// The experiment seed: trial i runs episode seed `trial_seed(seed, i)`.
    pub seed: u64,
    pub keep: Keep,
}

/// The episode seed of trial `trial`: the same in every arm (common random numbers).
pub fn trial_seed(seed: u64, trial: u32) -> u64 {
    derive_seed(seed, u64::from(trial))
}
