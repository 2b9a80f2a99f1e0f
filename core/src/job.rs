//! What a worker is asked to run: the rollout of a job, as plain data shared by the
//! coordinator (which builds it from a spec) and the worker (which runs it).

use serde::{Deserialize, Serialize};

use crate::rng::derive_seed;
use crate::script::PauseConfig;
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
    /// PMPO (paper: alpha 0.9, beta 0.3). The rejected transitions are the `window`
    /// steps before each idle onset of a failed episode.
    Pmpo {
        alpha: f64,
        beta: f64,
        window: u32,
        reject_cap: f64,
        /// `None`: the idle segments the rollout's own detector recorded in each
        /// episode; else segments found again with a per-step detector on the joints.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        redetect: Option<Redetect>,
    },
}

/// A per-step idle detector run again on recorded joints: motion under `epsilon` per
/// step for more than `t` steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Redetect {
    pub epsilon: f64,
    pub t: u32,
}

impl Recipe {
    /// The paper's PMPO parameters on the recorded idle segments.
    pub fn pmpo_paper() -> Recipe {
        Recipe::Pmpo { alpha: 0.9, beta: 0.3, window: 20, reject_cap: 5.0, redetect: None }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Recipe::Bc => "bc",
            Recipe::Pmpo { .. } => "pmpo",
        }
    }

    /// Range checks, with the field and value named.
    pub fn validate(&self) -> Result<(), String> {
        if let Recipe::Pmpo { alpha, beta, window, reject_cap, redetect } = *self {
            if !(0.0..=1.0).contains(&alpha) {
                return Err(format!("pmpo: alpha = {alpha}: expected a weight in [0, 1]"));
            }
            if !(beta.is_finite() && beta >= 0.0) {
                return Err(format!("pmpo: beta = {beta}: expected a weight >= 0"));
            }
            if window == 0 {
                return Err("pmpo: window = 0: expected at least 1 step before each idle onset".into());
            }
            if !(reject_cap.is_finite() && reject_cap > 0.0) {
                return Err(format!("pmpo: reject_cap = {reject_cap}: expected a positive number of nats"));
            }
            if let Some(Redetect { epsilon, t }) = redetect
                && !(epsilon.is_finite() && epsilon > 0.0 && t > 0)
            {
                return Err(format!(
                    "pmpo: redetect = {{ epsilon = {epsilon}, t = {t} }}: expected epsilon > 0 and t >= 1"
                ));
            }
        }
        Ok(())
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

/// Behaviour cloning settings (the worker's `BcConfig` without its validation split).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Actions predicted per query (paper: 50).
    #[serde(default = "default_chunk")]
    pub chunk: u32,
    #[serde(default = "default_hidden")]
    pub hidden: Vec<u32>,
    #[serde(default = "default_epochs")]
    pub epochs: u32,
    #[serde(default = "default_train_batch")]
    pub batch: u32,
    #[serde(default = "default_lr")]
    pub lr: f64,
    #[serde(default)]
    pub seed: u64,
    /// The pause-filtered baseline: drop steps whose action moved less than this (l2)
    /// from the previous kept one (paper: 0.0015).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filter_small_actions: Option<f64>,
}

fn default_chunk() -> u32 {
    50
}
fn default_hidden() -> Vec<u32> {
    vec![256, 256]
}
fn default_epochs() -> u32 {
    30
}
fn default_train_batch() -> u32 {
    256
}
fn default_lr() -> f64 {
    1e-3
}

impl Default for TrainConfig {
    fn default() -> TrainConfig {
        TrainConfig {
            chunk: default_chunk(),
            hidden: default_hidden(),
            epochs: default_epochs(),
            batch: default_train_batch(),
            lr: default_lr(),
            seed: 0,
            filter_small_actions: None,
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (key, value) in [("chunk", self.chunk), ("epochs", self.epochs), ("batch", self.batch)] {
            if value == 0 {
                return Err(format!("{key} = 0: expected at least 1"));
            }
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(format!("hidden = {:?}: expected one or more positive layer widths", self.hidden));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(format!("lr = {}: expected a positive learning rate", self.lr));
        }
        if let Some(eps) = self.filter_small_actions
            && !(eps.is_finite() && eps > 0.0)
        {
            return Err(format!("filter_small_actions = {eps}: expected a positive l2 threshold"));
        }
        Ok(())
    }
}

/// Scripted demonstrations a worker records: episodes `first..end`, episode `i` with
/// seed `derive_seed(seed, i)`; the successful ones come back as one bundle of MCAP
/// files named `<task>-<i>.mcap`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemosJob {
    pub task: String,
    pub seed: u64,
    pub first: u32,
    pub end: u32,
    pub pauses: PauseConfig,
}

/// A policy a worker trains by BC on demo bundles (artifact hashes, in order); the
/// result is a policy artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainJob {
    pub task: String,
    pub demos: Vec<String>,
    pub config: TrainConfig,
}
