//! Policy rollouts: one episode of a policy on a task, chunked, recorded step by step.

use flywheel_core::chunking::{ChunkExecutor, Execution};
use flywheel_core::episode::{EndReason, Episode, EpisodeMeta, Step};
use flywheel_core::rng::{Rng, derive_seed};
use serde::Serialize;

use crate::expert::reset_seed;
use crate::policy::Policy;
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
    task.reset(reset_seed(seed));
    let mut joints = vec![0.0; spec.act_dim];
    task.joint_positions(&mut joints);
    let initial_joints = joints.clone();
    let initial_objects = task.object_state();
    let mut observation = vec![0.0; spec.obs_dim];
    let mut action = vec![0.0; spec.act_dim];
    let mut steps = Vec::with_capacity(max_steps);
    let mut max_reward = 0;
    let mut end = EndReason::MaxSteps;
    for k in 0..max_steps as u32 {
        task.observe(&mut observation);
        task.joint_positions(&mut joints);
        if executor.needs_query(k) {
            let prediction = policy.predict(&observation)?;
            let chunk = if config.sample { prediction.sample(&mut sampler) } else { prediction.loc };
            executor.push(k, chunk);
        }
        executor.action(k, &mut action);
        if let Some(bad) = action.iter().find(|a| !a.is_finite()) {
            end = EndReason::BadAction(format!("the policy produced {bad} at step {k}"));
            break;
        }
        let reward_stage = match task.step(&action) {
            Ok(stage) => stage,
            Err(unstable) => {
                end = EndReason::Unstable(unstable.to_string());
                break;
            }
        };
        max_reward = max_reward.max(reward_stage);
        steps.push(Step {
            step: k,
            observation: observation.clone(),
            action: action.clone(),
            predicted_action: Some(action.clone()),
            joints: joints.clone(),
            reward_stage,
            idle: false,
            perturbed: false,
            paused: false,
        });
        if reward_stage >= spec.max_reward {
            end = EndReason::Success;
            break;
        }
    }
    let execution = match config.execution {
        Execution::OpenLoop { open_loop } => serde_json::json!({ "open_loop": open_loop }),
        Execution::Ensemble { m } => serde_json::json!({ "ensemble": m }),
    };
    let meta = EpisodeMeta {
        task: spec.name.to_owned(),
        seed,
        initial_joints,
        initial_objects,
        policy: policy.id().to_owned(),
        strategy: "base".to_owned(),
        params:
            serde_json::json!({ "execution": execution, "sample": config.sample, "max_steps": max_steps })
                .to_string(),
        joint_names: spec.joint_names.iter().map(|s| (*s).to_owned()).collect(),
        control_hz: spec.control_hz,
        success: end == EndReason::Success,
        max_reward,
        steps: steps.len() as u32,
        end,
    };
    Ok(Episode { meta, steps, frames: Vec::new() })
}
