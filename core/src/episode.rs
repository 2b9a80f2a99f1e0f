//! Episodes as plain data: what a worker records at every control step and what it
//! reports about the whole episode.

use serde::{Deserialize, Serialize};

/// One control step: the state seen, the action executed, what followed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// Control step index from 0.
    pub step: u32,
    /// The observation the action was chosen from.
    pub observation: Vec<f64>,
    /// The action executed (absolute joint position targets).
    pub action: Vec<f64>,
    /// The policy's own prediction when a policy ran and a strategy replaced it.
    pub predicted_action: Option<Vec<f64>>,
    /// Joint positions in action coordinates when the observation was taken.
    pub joints: Vec<f64>,
    /// Reward stage after the action.
    pub reward_stage: u8,
    /// The idle detector flagged this step.
    pub idle: bool,
    /// A perturbation replaced the policy's action at this step.
    pub perturbed: bool,
    /// A scripted expert was pausing at this step.
    pub paused: bool,
    /// At steps where the policy was queried: the variance of its action distribution
    /// for this step, averaged over the action coordinates (paper, Table II).
    #[serde(default)]
    pub action_variance: Option<f64>,
    /// The same variance per action coordinate, in the action's order (empty where the
    /// policy was not queried, and in episodes recorded before it was kept).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub coordinate_variance: Vec<f64>,
}

/// Why an episode ended.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// The task's success test passed.
    Success,
    /// The step budget ran out.
    MaxSteps,
    /// A scripted action list ran out before success.
    ScriptEnded,
    /// MuJoCo reported divergence, with its warning.
    Unstable(String),
    /// The policy produced NaN or infinite actions.
    BadAction(String),
}

/// Everything about an episode except its steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub task: String,
    /// The episode seed (see the expert and strategy docs for how it is split).
    pub seed: u64,
    /// Joint positions at reset, in action coordinates.
    pub initial_joints: Vec<f64>,
    /// Task object poses at reset (positions and quaternions, concatenated).
    pub initial_objects: Vec<f64>,
    /// `scripted-expert`, or the content hash of the policy that ran.
    pub policy: String,
    /// Strategy name, e.g. `demo`, `base`, `pip`.
    pub strategy: String,
    /// The strategy's or expert's parameters as JSON.
    pub params: String,
    pub joint_names: Vec<String>,
    pub control_hz: f64,
    pub success: bool,
    pub max_reward: u8,
    pub end: EndReason,
    pub steps: u32,
    /// The idle detector's segments over the whole episode (empty for demos).
    #[serde(default)]
    pub idle_segments: Vec<crate::idle::Segment>,
}

/// A camera image taken with control step `step`'s observation (before its action),
/// compressed (`format` "png"). Files recorded before Dec 23, 2026 took it after the
/// step's action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub step: u32,
    pub camera: String,
    pub format: String,
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub meta: EpisodeMeta,
    pub steps: Vec<Step>,
    /// Camera frames, when the episode was rendered (empty otherwise).
    #[serde(default)]
    pub frames: Vec<Frame>,
}

impl Episode {
    /// Share of steps flagged as expert pauses.
    pub fn paused_share(&self) -> f64 {
        if self.steps.is_empty() {
            return 0.0;
        }
        self.steps.iter().filter(|s| s.paused).count() as f64 / self.steps.len() as f64
    }
}
