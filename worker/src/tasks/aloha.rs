//! The ALOHA bimanual ViperX tasks on gym-aloha's joint-position scenes, defined as
//! the ACT simulation (`sim_env.py`) defines them.
//!
//! Action and joint coordinates (14): per arm (left, then right) waist, shoulder,
//! elbow, forearm_roll, wrist_angle, wrist_rotate in radians and the gripper
//! normalised to 0 (closed, finger at 0.01844 m) .. 1 (open, 0.058 m); the gripper
//! value drives both finger actuators, mirrored. 50 Hz control, 10 physics steps.
//!
//! Reward stages from contacts (success = 4):
//! - transfer cube: 1 right gripper touches the box, 2 box lifted (right touching, box
//!   off the table), 3 left gripper touches, 4 left touching and box off the table;
//! - insertion: 1 both grippers touch (left the socket, right the peg), 2 both lifted,
//!   3 peg touches socket while neither is on the table, 4 peg touches the pin.
//!
//! ACT matches contact pairs as ordered `(geom1, geom2)` tuples; here a pair matches
//! in either order, which is the same contact.

use flywheel_core::rng::Rng;

use super::touching;
use crate::Result;
use crate::native::AssetsDir;
use crate::sim::Scene;
use crate::task::{Task, TaskSpec, joint_obs_names};

pub const INSERTION: &str = "aloha-insertion";
pub const TRANSFER_CUBE: &str = "aloha-transfer-cube";

/// Finger joint positions of a fully open and a closed gripper (ACT `constants.py`).
pub const GRIPPER_OPEN: f64 = 0.058;
pub const GRIPPER_CLOSE: f64 = 0.01844;

/// ACT's START_ARM_POSE: per arm 6 joints and the two finger positions.
pub const START_ARM_POSE: [f64; 16] = [
    0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.02239, -0.02239, 0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.02239, -0.02239,
];

pub const ARM_JOINTS: [&str; 6] =
    ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"];
pub const ARMS: [&str; 2] = ["vx300s_left", "vx300s_right"];

pub fn gripper_normalize(finger: f64) -> f64 {
    (finger - GRIPPER_CLOSE) / (GRIPPER_OPEN - GRIPPER_CLOSE)
}

pub fn gripper_unnormalize(g: f64) -> f64 {
    GRIPPER_CLOSE + g * (GRIPPER_OPEN - GRIPPER_CLOSE)
}

/// The two ALOHA tasks, with the scene files that define them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    Insertion,
    TransferCube,
}

impl Variant {
    pub fn from_name(name: &str) -> Option<Variant> {
        match name {
            INSERTION => Some(Variant::Insertion),
            TRANSFER_CUBE => Some(Variant::TransferCube),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Variant::Insertion => INSERTION,
            Variant::TransferCube => TRANSFER_CUBE,
        }
    }

    /// The joint-position scene.
    pub fn scene_file(self) -> &'static str {
        match self {
            Variant::Insertion => "bimanual_viperx_insertion.xml",
            Variant::TransferCube => "bimanual_viperx_transfer_cube.xml",
        }
    }

    /// The mocap end-effector twin that the scripted expert drives.
    pub fn ee_scene_file(self) -> &'static str {
        match self {
            Variant::Insertion => "bimanual_viperx_end_effector_insertion.xml",
            Variant::TransferCube => "bimanual_viperx_end_effector_transfer_cube.xml",
        }
    }

    /// The free joints of the task objects, in `object_state` order.
    pub fn object_joints(self) -> &'static [&'static str] {
        match self {
            Variant::Insertion => &["red_peg_joint", "blue_socket_joint"],
            Variant::TransferCube => &["red_box_joint"],
        }
    }

    /// Initial object poses as ACT samples them (`sample_box_pose`,
    /// `sample_insertion_pose`): positions uniform in boxes, identity orientation.
    pub fn sample_objects(self, seed: u64) -> Vec<f64> {
        let mut rng = Rng::new(seed);
        let ranges: &[[[f64; 2]; 2]] = match self {
            Variant::TransferCube => &[[[0.0, 0.2], [0.4, 0.6]]],
            Variant::Insertion => &[[[0.1, 0.2], [0.4, 0.6]], [[-0.2, -0.1], [0.4, 0.6]]],
        };
        let mut state = Vec::with_capacity(7 * ranges.len());
        for [x, y] in ranges {
            let pos = [rng.uniform(x[0], x[1]), rng.uniform(y[0], y[1]), 0.05];
            state.extend(pos);
            state.extend([1.0, 0.0, 0.0, 0.0]);
        }
        state
    }
}

/// The qpos and qvel addresses of the robot joints of either ALOHA scene, in
/// `START_ARM_POSE` order, and of the object free joints.
#[derive(Debug, Clone)]
pub struct Layout {
    pub robot_qpos: [usize; 16],
    pub robot_qvel: [usize; 16],
    pub objects: Vec<usize>,
}

impl Layout {
    pub fn new(scene: &Scene, variant: Variant) -> Result<Layout> {
        let mut robot_qpos = [0; 16];
        let mut robot_qvel = [0; 16];
        for (a, arm) in ARMS.iter().enumerate() {
            let joints = ARM_JOINTS.iter().copied().chain(["left_finger", "right_finger"]);
            for (j, joint) in joints.enumerate() {
                let name = format!("{arm}/{joint}");
                robot_qpos[8 * a + j] = scene.joint_qpos(&name)?;
                robot_qvel[8 * a + j] = scene.joint_qvel(&name)?;
            }
        }
        let objects = variant.object_joints().iter().map(|j| scene.joint_qpos(j)).collect::<Result<_>>()?;
        Ok(Layout { robot_qpos, robot_qvel, objects })
    }

    /// Puts the arms in `START_ARM_POSE` and the objects at `objects` (7 per object).
    pub fn place(&self, scene: &mut Scene, objects: &[f64]) {
        let qpos = scene.data_mut().qpos_mut();
        for (&adr, &q) in self.robot_qpos.iter().zip(&START_ARM_POSE) {
            qpos[adr] = q;
        }
        for (&adr, pose) in self.objects.iter().zip(objects.chunks_exact(7)) {
            qpos[adr..adr + 7].copy_from_slice(pose);
        }
    }

    /// The 14 joint coordinates (grippers normalised) from a scene's state.
    pub fn joint_positions(&self, scene: &Scene, out: &mut [f64]) {
        let qpos = scene.data().qpos();
        for arm in 0..2 {
            for j in 0..6 {
                out[7 * arm + j] = qpos[self.robot_qpos[8 * arm + j]];
            }
            out[7 * arm + 6] = gripper_normalize(qpos[self.robot_qpos[8 * arm + 6]]);
        }
    }

    pub fn object_state(&self, scene: &Scene) -> Vec<f64> {
        let qpos = scene.data().qpos();
        self.objects.iter().flat_map(|&adr| qpos[adr..adr + 7].iter().copied()).collect()
    }
}

/// The contact-based reward stages of an ALOHA task, for either of its scenes (the
/// geom names are the same in the joint-position scene and its mocap twin).
#[derive(Debug, Clone)]
pub struct Stages {
    variant: Variant,
    /// Left and right gripper finger geoms (ACT: `10_left_gripper_finger` of the left
    /// arm, `10_right_gripper_finger` of the right arm).
    left_finger: usize,
    right_finger: usize,
    table: usize,
    /// Transfer cube: the box. Insertion: the peg, the pin, the four socket walls.
    objects: Vec<usize>,
}

impl Stages {
    pub fn new(scene: &Scene, variant: Variant) -> Result<Stages> {
        let object_names: &[&str] = match variant {
            Variant::TransferCube => &["red_box"],
            Variant::Insertion => &["red_peg", "pin", "socket-1", "socket-2", "socket-3", "socket-4"],
        };
        Ok(Stages {
            variant,
            left_finger: scene.geom_id("vx300s_left/10_left_gripper_finger")?,
            right_finger: scene.geom_id("vx300s_right/10_right_gripper_finger")?,
            table: scene.geom_id("table")?,
            objects: object_names.iter().map(|g| scene.geom_id(g)).collect::<Result<_>>()?,
        })
    }

    /// The reward stage of the scene's current contacts.
    pub fn stage(&self, scene: &Scene) -> u8 {
        let pairs = || scene.contact_pairs();
        let fingers_and_table = [self.left_finger, self.right_finger, self.table];
        match self.variant {
            Variant::TransferCube => {
                let t = touching(pairs(), self.objects[0], &fingers_and_table);
                let (left, right, table) = (t[0], t[1], t[2]);
                let mut stage = 0;
                if right {
                    stage = 1;
                }
                if right && !table {
                    stage = 2;
                }
                if left {
                    stage = 3;
                }
                if left && !table {
                    stage = 4;
                }
                stage
            }
            Variant::Insertion => {
                let (peg, pin, sockets) = (self.objects[0], self.objects[1], &self.objects[2..]);
                let mut others = vec![self.right_finger, self.table, pin];
                others.extend_from_slice(sockets);
                let p = touching(pairs(), peg, &others);
                let (right, peg_table, pin_touched) = (p[0], p[1], p[2]);
                let peg_socket = p[3..].iter().any(|&t| t);
                let mut left = false;
                let mut socket_table = false;
                for &socket in sockets {
                    let s = touching(pairs(), socket, &[self.left_finger, self.table]);
                    left |= s[0];
                    socket_table |= s[1];
                }
                let mut stage = 0;
                if left && right {
                    stage = 1;
                }
                if left && right && !peg_table && !socket_table {
                    stage = 2;
                }
                if peg_socket && !peg_table && !socket_table {
                    stage = 3;
                }
                if pin_touched {
                    stage = 4;
                }
                stage
            }
        }
    }
}

#[derive(Debug)]
pub struct Aloha {
    variant: Variant,
    scene: Scene,
    spec: TaskSpec,
    layout: Layout,
    stages: Stages,
}

impl Aloha {
    pub fn new(name: &str, assets: &AssetsDir) -> Result<Aloha> {
        let variant =
            Variant::from_name(name).ok_or_else(|| crate::Error::UnknownTask { name: name.to_owned() })?;
        let scene = Scene::from_file(&assets.scene(variant.scene_file())?)?;
        let layout = Layout::new(&scene, variant)?;
        let stages = Stages::new(&scene, variant)?;

        let mut joint_names = Vec::with_capacity(14);
        let mut action_low = Vec::with_capacity(14);
        let mut action_high = Vec::with_capacity(14);
        let ranges = scene.model().actuator_ctrlrange();
        for arm in 0..2 {
            for j in 0..6 {
                joint_names.push(JOINT_NAMES[7 * arm + j]);
                action_low.push(ranges[8 * arm + j][0]);
                action_high.push(ranges[8 * arm + j][1]);
            }
            joint_names.push(JOINT_NAMES[7 * arm + 6]);
            action_low.push(0.0);
            action_high.push(1.0);
        }
        let mut obs_names = joint_obs_names(&joint_names);
        for joint in variant.object_joints() {
            let object = joint.trim_end_matches("_joint");
            obs_names.extend(["x", "y", "z", "qw", "qx", "qy", "qz"].map(|c| format!("{object}.{c}")));
        }
        let spec = TaskSpec {
            name: variant.name(),
            obs_dim: obs_names.len(),
            act_dim: 14,
            joint_names,
            obs_names,
            action_low,
            action_high,
            control_hz: 50.0,
            substeps: 10,
            // 500, as the specs: 9 of 20 paused insertion demos first succeed after
            // step 400 (the latest at 442).
            max_steps: 500,
            max_reward: 4,
            camera: "top",
            idle_epsilon: 0.06,
        };
        Ok(Aloha { variant, scene, spec, layout, stages })
    }

    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// Puts the arms at the start pose and the objects at `objects`, as `reset` does
    /// with sampled poses (for replays and hand-made states).
    pub fn reset_with_objects(&mut self, objects: &[f64]) {
        self.scene.reset();
        self.layout.place(&mut self.scene, objects);
        self.scene.data_mut().ctrl_mut().copy_from_slice(&START_ARM_POSE);
        self.scene.forward();
    }
}

const JOINT_NAMES: [&str; 14] = [
    "left_waist",
    "left_shoulder",
    "left_elbow",
    "left_forearm_roll",
    "left_wrist_angle",
    "left_wrist_rotate",
    "left_gripper",
    "right_waist",
    "right_shoulder",
    "right_elbow",
    "right_forearm_roll",
    "right_wrist_angle",
    "right_wrist_rotate",
    "right_gripper",
];

impl Task for Aloha {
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
        let objects = self.variant.sample_objects(seed);
        self.reset_with_objects(&objects);
    }

    fn observe(&self, out: &mut [f64]) {
        self.layout.joint_positions(&self.scene, &mut out[..14]);
        let qvel = self.scene.data().qvel();
        for arm in 0..2 {
            for j in 0..6 {
                out[14 + 7 * arm + j] = qvel[self.layout.robot_qvel[8 * arm + j]];
            }
            out[14 + 7 * arm + 6] =
                qvel[self.layout.robot_qvel[8 * arm + 6]] / (GRIPPER_OPEN - GRIPPER_CLOSE);
        }
        let objects = self.layout.object_state(&self.scene);
        out[28..28 + objects.len()].copy_from_slice(&objects);
    }

    fn joint_positions(&self, out: &mut [f64]) {
        self.layout.joint_positions(&self.scene, out);
    }

    fn set_action(&mut self, action: &[f64]) {
        let ctrl = self.scene.ctrl_mut();
        for arm in 0..2 {
            ctrl[8 * arm..8 * arm + 6].copy_from_slice(&action[7 * arm..7 * arm + 6]);
            let finger = gripper_unnormalize(action[7 * arm + 6]);
            ctrl[8 * arm + 6] = finger;
            ctrl[8 * arm + 7] = -finger;
        }
    }

    fn reward_stage(&self) -> u8 {
        self.stages.stage(&self.scene)
    }

    fn object_state(&self) -> Vec<f64> {
        self.layout.object_state(&self.scene)
    }

    fn action_dofs(&self) -> Vec<Option<usize>> {
        let arm = |a: usize| (0..6).map(move |j| Some(self.layout.robot_qvel[8 * a + j])).chain([None]);
        arm(0).chain(arm(1)).collect()
    }

    fn end_effector_sites(&self) -> &'static [&'static str] {
        // 15 cm ahead of each gripper link, between the fingertips.
        &["cali_left_site1", "cali_right_site1"]
    }
}
