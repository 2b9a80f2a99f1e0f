//! Checkpoint selection by rollouts from held-out start states, shared by BC training
//! and fine-tuning (robomimic `save.on_best_rollout_success_rate`, diffusion_policy
//! `checkpoint.topk` on `test_mean_score`).
//!
//! The start states come from their own seed stream ([`SELECT_STREAM`]), never an
//! experiment's trial seeds (`trial_seed(seed, i)`), so no policy is chosen on a state
//! it is evaluated on. Every candidate of one run is rolled out from the same states,
//! so candidates are compared on paired trials.

use std::path::{Path, PathBuf};
use std::time::Instant;

use flywheel_core::optim::Checkpoint;
use flywheel_core::rng::derive_seed;
use tch::nn;

use super::artifact::{self, Policy, PolicyMeta};
use super::model::Snapshot;
use crate::rollout::{RolloutConfig, rollout};
use crate::task::Task;
use crate::{Error, Result};

pub use flywheel_core::job::SELECT_STREAM;

/// The episode seed of selection trial `i`.
pub fn select_seed(i: u32) -> u64 {
    derive_seed(SELECT_STREAM, u64::from(i))
}

/// Which evaluated checkpoint is the best, from the checkpoints and each one's
/// outcomes (success per start state, in order).
pub(crate) type Rule = fn(&[Checkpoint], &[Vec<bool>]) -> Option<usize>;

/// Rolls candidate weights out from the held-out start states and keeps the best one's
/// weights, in memory, until the end; its [`Rule`] says which is the best
/// ([`flywheel_core::optim::best_checkpoint`] for training,
/// [`flywheel_core::optim::kept_over_parent`] for a fine-tune, whose parent is its
/// first candidate).
pub(crate) struct Selector {
    /// Where candidate artifacts are written to be loaded as policies.
    scratch: PathBuf,
    trials: u32,
    rule: Rule,
    pub checkpoints: Vec<Checkpoint>,
    outcomes: Vec<Vec<bool>>,
    best: Option<(usize, Snapshot)>,
    pub seconds: f64,
}

impl Selector {
    pub fn new(out: &Path, trials: u32, rule: Rule) -> Selector {
        Selector {
            scratch: out.join(".candidate"),
            trials,
            rule,
            checkpoints: Vec::new(),
            outcomes: Vec::new(),
            best: None,
            seconds: 0.0,
        }
    }

    /// Rolls out the weights in `weights`, which `save` writes into a directory as the
    /// policy's files (`meta` is written beside them), as checkpoint `epoch`.
    #[allow(clippy::too_many_arguments)]
    pub fn evaluate(
        &mut self,
        task: &mut dyn Task,
        meta: &PolicyMeta,
        save: &dyn Fn(&Path) -> Result<()>,
        weights: &nn::VarStore,
        epoch: u32,
        val_loss: Option<f64>,
        config: &RolloutConfig,
    ) -> Result<Checkpoint> {
        let started = Instant::now();
        let io = |source| Error::Io { path: self.scratch.clone(), source };
        let _ = std::fs::remove_dir_all(&self.scratch);
        std::fs::create_dir_all(&self.scratch).map_err(io)?;
        save(&self.scratch)?;
        artifact::write_meta(&self.scratch, meta)?;
        let policy = Policy::load(&self.scratch)?;
        let outcomes = (0..self.trials)
            .map(|i| Ok(rollout(task, &policy, select_seed(i), config)?.meta.success))
            .collect::<Result<Vec<bool>>>()?;
        drop(policy);
        std::fs::remove_dir_all(&self.scratch).map_err(io)?;
        let successes = outcomes.iter().filter(|&&s| s).count() as u32;
        let checkpoint = Checkpoint { epoch, successes, trials: self.trials, val_loss };
        self.checkpoints.push(checkpoint);
        self.outcomes.push(outcomes);
        let best = (self.rule)(&self.checkpoints, &self.outcomes).expect("one checkpoint at least");
        if self.best.as_ref().is_none_or(|(b, _)| *b != best) {
            self.best = Some((best, Snapshot::of(weights)));
        }
        self.seconds += started.elapsed().as_secs_f64();
        Ok(checkpoint)
    }

    /// Evaluations since the best one (0 when the last was the best).
    pub fn since_best(&self) -> usize {
        self.best.as_ref().map_or(0, |(b, _)| self.checkpoints.len() - 1 - b)
    }

    /// Writes the kept weights into `store`, the store they were taken from, and says
    /// which checkpoint they are (`None`, leaving `store` as it is, when nothing was
    /// evaluated).
    pub fn restore(&self, store: &nn::VarStore) -> Result<Option<Checkpoint>> {
        match &self.best {
            Some((index, weights)) => {
                weights.restore(store)?;
                Ok(Some(self.checkpoints[*index]))
            }
            None => Ok(None),
        }
    }

    /// What `policy.json` records of the selection: the start states, how they were
    /// rolled out, every evaluated checkpoint and the one kept.
    pub fn record(&self, config: &RolloutConfig, task_max_steps: usize) -> serde_json::Value {
        serde_json::json!({
            "trials": self.trials,
            "seeds": format!("derive_seed({SELECT_STREAM:#x}, i) for i < {}", self.trials),
            "rollout": config.params_json(config.max_steps.unwrap_or(task_max_steps)),
            "checkpoints": self.checkpoints,
            "selected": self.best.as_ref().map(|(i, _)| self.checkpoints[*i]),
        })
    }
}
