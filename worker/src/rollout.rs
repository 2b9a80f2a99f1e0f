//! Policy rollouts: one episode of a policy on a task, chunked, recorded step by step.

use flywheel_core::chunking::{ChunkExecutor, Execution};
use flywheel_core::episode::{EndReason, Episode};
use flywheel_core::rng::{Rng, derive_seed};
use serde::Serialize;

use crate::policy::Policy;
use crate::recorder::{Recorder, StepFlags};
use crate::task::Task;
use crate::{Error, Result};

/// How a policy is executed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RolloutConfig {
    #[serde(skip)]
    pub execution: Execution,
    /// Sample actions from the Laplace head (seeded) instead of taking its location.
    pub sample: bool,
    /// Step budget; the task's default when `None`.
    pub max_steps: Option<usize>,
}

impl RolloutConfig {
    /// The paper's PAC setting: chunks of the policy, 20 actions open loop, deterministic.
    pub fn open_loop(open_loop: usize) -> RolloutConfig {
        RolloutConfig { execution: Execution::OpenLoop { open_loop }, sample: false, max_steps: None }
    }
}

/// Runs `policy` on `task` from the initial state of episode seed `seed` until success
/// or the step budget. Non-finite actions end the episode as a failure with a reason.
pub fn rollout(task: &mut dyn Task, policy: &Policy, seed: u64, config: &RolloutConfig) -> Result<Episode> {
    policy.check_task(task.spec())?;
    let spec = task.spec().clone();
    let max_steps = config.max_steps.unwrap_or(spec.max_steps);
    let mut executor = ChunkExecutor::new(config.execution, policy.meta.chunk, spec.act_dim)
        .map_err(|e| Error::Policy { path: policy.dir().to_path_buf(), message: e.to_string() })?;
    let mut sampler = Rng::new(derive_seed(seed, 3));
    let mut recorder = Recorder::start(task, seed);
    let mut action = vec![0.0; spec.act_dim];
    let mut end = EndReason::MaxSteps;
    for k in 0..max_steps as u32 {
        let observation = recorder.observe(task);
        if executor.needs_query(k) {
            let prediction = policy.predict(observation)?;
            let chunk = if config.sample { prediction.sample(&mut sampler) } else { prediction.loc };
            executor.push(k, chunk);
        }
        executor.action(k, &mut action);
        if let Err(reason) = recorder.step(task, &action, Some(&action), StepFlags::default()) {
            end = reason;
            break;
        }
        if recorder.succeeded() {
            break;
        }
    }
    let execution = match config.execution {
        Execution::OpenLoop { open_loop } => serde_json::json!({ "open_loop": open_loop }),
        Execution::Ensemble { m } => serde_json::json!({ "ensemble": m }),
    };
    let params =
        serde_json::json!({ "execution": execution, "sample": config.sample, "max_steps": max_steps });
    Ok(recorder.finish(policy.id(), "base", params.to_string(), end))
}
