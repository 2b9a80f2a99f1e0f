//! The `Task` abstraction: a MuJoCo scene plus what makes it a task (seeded
//! randomisation, observation, action space, reward stages, success).

use crate::Result;
use crate::sim::{Scene, Unstable};

/// What a policy or a scheduler needs to know about a task without running it.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskSpec {
    pub name: &'static str,
    /// Length of the observation vector.
    pub obs_dim: usize,
    /// Length of the action vector: absolute joint position targets, grippers included.
    pub act_dim: usize,
    /// One name per action coordinate; `joint_positions` reports the same coordinates.
    pub joint_names: Vec<&'static str>,
    /// One name per observation entry.
    pub obs_names: Vec<String>,
    /// Lower and upper bound of each action coordinate.
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    /// Control steps per second.
    pub control_hz: f64,
    /// Physics steps per control step.
    pub substeps: usize,
    /// Default episode length in control steps.
    pub max_steps: usize,
    /// The reward stage that means success.
    pub max_reward: u8,
    /// The scene camera that `--render` records by default.
    pub camera: &'static str,
    /// The idle detector's epsilon for the chunk measure in this task's joint units:
    /// the paper's 0.06 for the ALOHA arms (radians); the gantry moves in metres.
    pub idle_epsilon: f64,
}

/// Observation names of a task's joint positions and velocities: `<joint>.pos`, then
/// `<joint>.vel`.
pub(crate) fn joint_obs_names(joint_names: &[&str]) -> Vec<String> {
    let pos = joint_names.iter().map(|n| format!("{n}.pos"));
    pos.chain(joint_names.iter().map(|n| format!("{n}.vel"))).collect()
}

/// A task instance owns its simulation; one per simulation slot (it is `Send`).
pub trait Task: Send + std::fmt::Debug {
    fn spec(&self) -> &TaskSpec;
    fn scene(&self) -> &Scene;
    fn scene_mut(&mut self) -> &mut Scene;

    /// Resets the robot to its start pose and samples the object poses from `seed`.
    /// The same seed gives the same initial state, bit for bit.
    fn reset(&mut self, seed: u64);

    /// The observation vector (`spec().obs_dim` entries).
    fn observe(&self, out: &mut [f64]);

    /// The robot's joint positions in action coordinates (`spec().act_dim` entries).
    fn joint_positions(&self, out: &mut [f64]);

    /// Sets the actuator controls for an action (`spec().act_dim` entries).
    fn set_action(&mut self, action: &[f64]);

    /// The reward stage of the current state, `0..=spec().max_reward`.
    fn reward_stage(&self) -> u8;

    /// Poses (position and quaternion) of the task's free objects, concatenated.
    fn object_state(&self) -> Vec<f64>;

    /// For each action coordinate, the `qvel` (dof) address of the joint it sets, or
    /// `None` for a coordinate that drives no single joint (a gripper).
    fn action_dofs(&self) -> Vec<Option<usize>>;

    /// The sites a scripted retreat moves unless told otherwise: the end effectors.
    fn end_effector_sites(&self) -> &'static [&'static str];

    /// The position Jacobian of a named site in action coordinates: 3 rows (world x,
    /// y, z) by `act_dim` columns, row-major; gripper columns are zero. Uses the
    /// kinematics of the last physics step.
    fn site_jacobian(&self, site: &str) -> Result<Vec<f64>> {
        let scene = self.scene();
        let (jacp, _) = scene.data().jac_site(true, false, scene.site_id(site)?);
        let nv = jacp.len() / 3;
        let dofs = self.action_dofs();
        let mut out = vec![0.0; 3 * dofs.len()];
        for (c, dof) in dofs.iter().enumerate() {
            if let Some(dof) = *dof {
                for r in 0..3 {
                    out[r * dofs.len() + c] = jacp[r * nv + dof];
                }
            }
        }
        Ok(out)
    }

    /// Applies `action` for one control period and returns the reward stage after it.
    /// The stage is computed on the state reached: `mj_step` leaves poses and contacts
    /// computed before its last integration, one substep stale, so they are recomputed
    /// first (as dm_control's step leaves them after its `mj_forward`, and so gym-aloha
    /// and ACT), by the `mj_step1` that the next period starts from ([`Scene::advance`]).
    fn step(&mut self, action: &[f64]) -> Result<u8, Unstable> {
        self.set_action(action);
        let substeps = self.spec().substeps;
        let scene = self.scene_mut();
        scene.advance(substeps)?;
        Ok(self.reward_stage())
    }

    fn is_success(&self) -> bool {
        self.reward_stage() >= self.spec().max_reward
    }
}
