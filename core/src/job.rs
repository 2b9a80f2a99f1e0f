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

/// Which objective a fine-tune optimises.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "recipe", rename_all = "snake_case", deny_unknown_fields)]
pub enum Recipe {
    /// BC on the successful episodes.
    Bc,
    /// PMPO (paper: alpha 0.9, beta 0.3).
    Pmpo { alpha: f64, beta: f64, window: u32, idle_epsilon: f64, idle_t: u32, reject_cap: f64 },
}

impl Recipe {
    /// The paper's PMPO parameters, with a per-step idle detector on the joints.
    pub fn pmpo_paper(idle_epsilon: f64, idle_t: u32) -> Recipe {
        Recipe::Pmpo { alpha: 0.9, beta: 0.3, window: 20, idle_epsilon, idle_t, reject_cap: 5.0 }
    }
}

/// A fine-tune's recipe and optimiser settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FineTuneConfig {
    pub recipe: Recipe,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
}

/// A fine-tune a worker is asked to run: the parent policy and the recorded episodes,
/// all by artifact hash; the result is a new policy artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FineTuneJob {
    pub parent: String,
    /// MCAP episode artifacts (successes and failures; the recipe picks).
    pub episodes: Vec<String>,
    pub config: FineTuneConfig,
}
