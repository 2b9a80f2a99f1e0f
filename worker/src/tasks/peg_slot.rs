//! `peg-slot`, the built-in task: its MJCF is embedded in the binary.
//!
//! A gantry gripper picks a 2 cm square peg off the table and inserts it 3 cm deep
//! into a slot with 4 mm clearance per side. Action and joint coordinates:
//! `x, y, z` of the hand (metres) and `gripper` (0 closed, 1 open: 6 cm between the
//! fingers). Reward stages, after the ALOHA insertion task: 1 both fingers touch the
//! peg, 2 the peg is held off the table, 3 the held peg touches the slot, 4 the peg
//! is inserted (success).

use flywheel_core::rng::Rng;

use super::touching;
use crate::Result;
use crate::sim::Scene;
use crate::task::{Task, TaskSpec, joint_obs_names};

pub const NAME: &str = "peg-slot";
pub const MJCF: &str = include_str!("peg_slot.xml");

/// Finger travel: gripper 1.0 opens each finger 3 cm from the centre line.
pub const FINGER_TRAVEL: f64 = 0.03;
/// Where the hand starts: centred, 15 cm up, open.
pub const HOME: [f64; 4] = [0.0, 0.0, 0.15, 1.0];
/// Peg half extents.
pub const PEG_HALF_WIDTH: f64 = 0.01;
pub const PEG_HALF_HEIGHT: f64 = 0.03;
/// Half width of the square hole and height of its walls.
pub const HOLE_HALF_WIDTH: f64 = 0.014;
pub const WALL_HEIGHT: f64 = 0.04;
/// The peg counts as inserted when its bottom is this close to the table inside the hole.
pub const INSERTED_BOTTOM: f64 = 0.012;
/// Idle threshold of the chunk measure: 1 cm of hand travel across 20 steps (2.5 cm/s).
/// In the expert's teleop-paused demos, 46% of the 20-step windows that end inside a
/// pause move less than this, against 16% of the windows that end while it moves.
pub const IDLE_EPSILON: f64 = 0.01;
/// Initial peg and slot positions are uniform in these x and y ranges.
pub const PEG_X: [f64; 2] = [-0.2, -0.05];
pub const SLOT_X: [f64; 2] = [0.05, 0.2];
pub const Y_RANGE: [f64; 2] = [-0.15, 0.15];

#[derive(Debug)]
pub struct PegSlot {
    scene: Scene,
    spec: TaskSpec,
    /// qpos addresses of x, y, z, finger_left, finger_right, and the peg's free joint.
    qpos: [usize; 6],
    qvel: [usize; 4],
    peg_geom: usize,
    /// finger_left, finger_right, table, then the four slot walls.
    contact_geoms: [usize; 7],
}

impl PegSlot {
    pub fn new() -> Result<PegSlot> {
        let scene = Scene::from_xml_str("built-in peg-slot MJCF", MJCF)?;
        let qpos = [
            scene.joint_qpos("x")?,
            scene.joint_qpos("y")?,
            scene.joint_qpos("z")?,
            scene.joint_qpos("finger_left")?,
            scene.joint_qpos("finger_right")?,
            scene.joint_qpos("peg")?,
        ];
        let qvel = [
            scene.joint_qvel("x")?,
            scene.joint_qvel("y")?,
            scene.joint_qvel("z")?,
            scene.joint_qvel("finger_left")?,
        ];
        let peg_geom = scene.geom_id("peg")?;
        let mut contact_geoms = [0; 7];
        for (slot, name) in contact_geoms.iter_mut().zip([
            "finger_left",
            "finger_right",
            "table",
            "slot_px",
            "slot_nx",
            "slot_py",
            "slot_ny",
        ]) {
            *slot = scene.geom_id(name)?;
        }
        let joint_names = vec!["x", "y", "z", "gripper"];
        let mut obs_names = joint_obs_names(&joint_names);
        obs_names.extend(
            ["peg.x", "peg.y", "peg.z", "peg.qw", "peg.qx", "peg.qy", "peg.qz", "slot.x", "slot.y"]
                .map(String::from),
        );
        let spec = TaskSpec {
            name: NAME,
            obs_dim: obs_names.len(),
            act_dim: 4,
            joint_names,
            obs_names,
            action_low: vec![-0.25, -0.25, 0.0, 0.0],
            action_high: vec![0.25, 0.25, 0.3, 1.0],
            control_hz: 50.0,
            substeps: 10,
            max_steps: 400,
            max_reward: 4,
            camera: "overview",
            idle_epsilon: IDLE_EPSILON,
        };
        Ok(PegSlot { scene, spec, qpos, qvel, peg_geom, contact_geoms })
    }

    fn peg_pos(&self) -> [f64; 3] {
        let q = self.scene.data().qpos();
        let a = self.qpos[5];
        [q[a], q[a + 1], q[a + 2]]
    }

    /// The slot's centre on the table.
    pub fn slot_xy(&self) -> [f64; 2] {
        let pos = self.scene.data().mocap_pos()[0];
        [pos[0], pos[1]]
    }

    /// Places the hand, fingers, peg and slot directly (for tests and hand-made states)
    /// and recomputes contacts.
    pub fn set_state(&mut self, hand: [f64; 4], peg: [f64; 3], slot: [f64; 2]) {
        let data = self.scene.data_mut();
        let qpos = data.qpos_mut();
        qpos[self.qpos[0]] = hand[0];
        qpos[self.qpos[1]] = hand[1];
        qpos[self.qpos[2]] = hand[2];
        qpos[self.qpos[3]] = hand[3] * FINGER_TRAVEL;
        qpos[self.qpos[4]] = hand[3] * FINGER_TRAVEL;
        let a = self.qpos[5];
        qpos[a..a + 7].copy_from_slice(&[peg[0], peg[1], peg[2], 1.0, 0.0, 0.0, 0.0]);
        data.mocap_pos_mut()[0] = [slot[0], slot[1], 0.0];
        self.set_action(&hand);
        self.scene.forward();
    }
}

impl Task for PegSlot {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    fn scene(&self) -> &Scene {
        &self.scene
    }

    fn scene_mut(&mut self) -> &mut Scene {
        &mut self.scene
    }

    fn reset(&mut self, seed: u64) {
        let mut rng = Rng::new(seed);
        let peg = [rng.uniform(PEG_X[0], PEG_X[1]), rng.uniform(Y_RANGE[0], Y_RANGE[1]), PEG_HALF_HEIGHT];
        let slot = [rng.uniform(SLOT_X[0], SLOT_X[1]), rng.uniform(Y_RANGE[0], Y_RANGE[1])];
        self.scene.reset();
        self.set_state(HOME, peg, slot);
    }

    fn observe(&self, out: &mut [f64]) {
        self.joint_positions(&mut out[..4]);
        let qvel = self.scene.data().qvel();
        for (o, &adr) in out[4..8].iter_mut().zip(&self.qvel) {
            *o = qvel[adr];
        }
        out[7] /= FINGER_TRAVEL;
        let a = self.qpos[5];
        out[8..15].copy_from_slice(&self.scene.data().qpos()[a..a + 7]);
        out[15..17].copy_from_slice(&self.slot_xy());
    }

    fn joint_positions(&self, out: &mut [f64]) {
        let qpos = self.scene.data().qpos();
        out[0] = qpos[self.qpos[0]];
        out[1] = qpos[self.qpos[1]];
        out[2] = qpos[self.qpos[2]];
        out[3] = qpos[self.qpos[3]] / FINGER_TRAVEL;
    }

    fn set_action(&mut self, action: &[f64]) {
        let finger = action[3] * FINGER_TRAVEL;
        self.scene.ctrl_mut().copy_from_slice(&[action[0], action[1], action[2], finger, finger]);
    }

    fn reward_stage(&self) -> u8 {
        let t = touching(self.scene.contact_pairs(), self.peg_geom, &self.contact_geoms);
        let (left, right, table) = (t[0], t[1], t[2]);
        let wall = t[3..].iter().any(|&w| w);
        let peg = self.peg_pos();
        let slot = self.slot_xy();
        let inside = (peg[0] - slot[0]).abs() < HOLE_HALF_WIDTH && (peg[1] - slot[1]).abs() < HOLE_HALF_WIDTH;
        let mut stage = 0;
        if left && right {
            stage = 1;
        }
        if left && right && !table {
            stage = 2;
        }
        if wall && !table {
            stage = 3;
        }
        if inside && peg[2] - PEG_HALF_HEIGHT < INSERTED_BOTTOM {
            stage = 4;
        }
        stage
    }

    fn action_dofs(&self) -> Vec<Option<usize>> {
        vec![Some(self.qvel[0]), Some(self.qvel[1]), Some(self.qvel[2]), None]
    }

    fn end_effector_sites(&self) -> &'static [&'static str] {
        &["grip"]
    }

    fn object_state(&self) -> Vec<f64> {
        let a = self.qpos[5];
        let mut state = self.scene.data().qpos()[a..a + 7].to_vec();
        state.extend(self.slot_xy());
        state
    }
}
