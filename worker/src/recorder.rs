//! The one episode loop's bookkeeping: reset, observe, step, record, summarise.
//! Demonstrations and policy rollouts both record through a [`Recorder`].

use flywheel_core::episode::{EndReason, Episode, EpisodeMeta, Frame, Step};
use flywheel_core::idle::Segment;

use crate::expert::reset_seed;
use crate::task::{Task, TaskSpec};

/// Per-step flags set by whoever chose the action.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepFlags {
    pub idle: bool,
    pub perturbed: bool,
    pub paused: bool,
    /// The policy's action variance when it was queried at this step: per action
    /// coordinate (empty when it was not queried), and their mean.
    pub coordinate_variance: Vec<f64>,
    pub action_variance: Option<f64>,
}

/// Records one episode of a task.
#[derive(Debug)]
pub struct Recorder {
    spec: TaskSpec,
    seed: u64,
    initial_joints: Vec<f64>,
    initial_objects: Vec<f64>,
    observation: Vec<f64>,
    joints: Vec<f64>,
    steps: Vec<Step>,
    frames: Vec<Frame>,
    max_reward: u8,
}

impl Recorder {
    /// Resets `task` to the initial state of episode seed `seed` and starts recording.
    pub fn start(task: &mut dyn Task, seed: u64) -> Recorder {
        task.reset(reset_seed(seed));
        let spec = task.spec().clone();
        let mut joints = vec![0.0; spec.act_dim];
        task.joint_positions(&mut joints);
        Recorder {
            initial_joints: joints.clone(),
            initial_objects: task.object_state(),
            observation: vec![0.0; spec.obs_dim],
            joints,
            steps: Vec::with_capacity(spec.max_steps),
            frames: Vec::new(),
            max_reward: 0,
            seed,
            spec,
        }
    }

    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    /// The index of the next step.
    pub fn next_step(&self) -> u32 {
        self.steps.len() as u32
    }

    /// The joints at reset, in action coordinates.
    pub fn initial_joints(&self) -> &[f64] {
        &self.initial_joints
    }

    /// The joints read by the last `observe`.
    pub fn joints(&self) -> &[f64] {
        &self.joints
    }

    /// Reads the observation (and the joints) the next action is chosen from.
    pub fn observe(&mut self, task: &dyn Task) -> &[f64] {
        task.observe(&mut self.observation);
        task.joint_positions(&mut self.joints);
        &self.observation
    }

    /// Executes `action` for one control period and records the step (with the
    /// observation of the last `observe`). Returns the reward stage, or why the
    /// episode cannot go on: a non-finite action or an unstable simulation.
    pub fn step(
        &mut self,
        task: &mut dyn Task,
        action: &[f64],
        predicted: Option<&[f64]>,
        flags: StepFlags,
    ) -> Result<u8, EndReason> {
        let k = self.next_step();
        if let Some(bad) = action.iter().find(|a| !a.is_finite()) {
            return Err(EndReason::BadAction(format!("action value {bad} at step {k}")));
        }
        let reward_stage = task.step(action).map_err(|unstable| EndReason::Unstable(unstable.to_string()))?;
        self.max_reward = self.max_reward.max(reward_stage);
        self.steps.push(Step {
            step: k,
            observation: self.observation.clone(),
            action: action.to_vec(),
            predicted_action: predicted.map(<[f64]>::to_vec),
            joints: self.joints.clone(),
            reward_stage,
            idle: flags.idle,
            perturbed: flags.perturbed,
            paused: flags.paused,
            action_variance: flags.action_variance,
            coordinate_variance: flags.coordinate_variance,
        });
        Ok(reward_stage)
    }

    pub fn push_frame(&mut self, frame: Frame) {
        self.frames.push(frame);
    }

    /// Whether the reward has reached the task's maximum at some step.
    pub fn succeeded(&self) -> bool {
        self.max_reward >= self.spec.max_reward
    }

    /// Ends the episode. Success (the maximum stage reached at any step) overrides
    /// `end`; otherwise `end` says why it stopped.
    pub fn finish(self, policy: &str, strategy: &str, params: String, end: EndReason) -> Episode {
        self.finish_with_idle(policy, strategy, params, end, Vec::new())
    }

    /// [`Recorder::finish`] for a rollout whose idle detector found `idle_segments`.
    pub fn finish_with_idle(
        self,
        policy: &str,
        strategy: &str,
        params: String,
        end: EndReason,
        idle_segments: Vec<Segment>,
    ) -> Episode {
        let success = self.succeeded();
        let meta = EpisodeMeta {
            task: self.spec.name.to_owned(),
            seed: self.seed,
            initial_joints: self.initial_joints,
            initial_objects: self.initial_objects,
            policy: policy.to_owned(),
            strategy: strategy.to_owned(),
            params,
            joint_names: self.spec.joint_names.iter().map(|s| (*s).to_owned()).collect(),
            control_hz: self.spec.control_hz,
            success,
            max_reward: self.max_reward,
            end: if success { EndReason::Success } else { end },
            steps: self.steps.len() as u32,
            idle_segments,
        };
        Episode { meta, steps: self.steps, frames: self.frames }
    }
}
