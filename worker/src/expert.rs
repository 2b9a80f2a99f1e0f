//! Scripted experts that pause like human teleoperators.
//!
//! `peg-slot` has a joint-space waypoint controller. The ALOHA experts are ACT's
//! scripted policies (`scripted_policy.py`): end-effector waypoints drive the mocap
//! bodies of the end-effector twin scene, the joint trajectory that results is
//! recorded, and that trajectory is what gets replayed in the joint-position scene.
//!
//! Seeds: episode seed `s` resets the task with `derive_seed(s, 0)` (so the same `s`
//! gives the same objects with or without pauses), draws the pause plan from
//! `derive_seed(s, 1)`, the jitter from `derive_seed(s, 2)`, the operator noise from
//! `derive_seed(s, 3)` and the random pause sites from `derive_seed(s, 4)`.

use flywheel_core::rng::{Rng, derive_seed};
use flywheel_core::script::{
    Hand, Pause, PauseConfig, PauseSite, Script, Timeline, Waypoint, plan_pauses, random_sites,
};

use mujoco_rs::wrappers::mj_model::{MjModel, MjtEq};

use crate::native::AssetsDir;
use crate::sim::Scene;
use crate::task::Task;
use crate::tasks::aloha::{self, Layout, Stages, Variant, gripper_unnormalize};
use crate::tasks::peg_slot::{self, HOME};
use crate::{Error, Result};

/// The seed a task is reset with for episode seed `seed`.
pub fn reset_seed(seed: u64) -> u64 {
    derive_seed(seed, 0)
}

/// A demonstration before it is executed: one action per control step.
#[derive(Debug, Clone, PartialEq)]
pub struct Demo {
    pub actions: Vec<Vec<f64>>,
    /// Whether the expert was pausing at each step.
    pub paused: Vec<bool>,
    pub pauses: Vec<Pause>,
    /// The highest reward stage the expert reached where it acted, when that is not
    /// the task itself (the ALOHA experts act on a mocap twin).
    pub twin_max_reward: Option<u8>,
}

/// Builds the expert of a task. `assets` is needed by the ALOHA experts' twin scenes.
pub fn expert_for(task: &dyn Task, assets: Option<&AssetsDir>) -> Result<Box<dyn Expert>> {
    let name = task.spec().name;
    if name == peg_slot::NAME {
        return Ok(Box::new(PegSlotExpert));
    }
    let variant = Variant::from_name(name).ok_or_else(|| Error::UnknownTask { name: name.to_owned() })?;
    Ok(Box::new(AlohaExpert::new(variant, &AssetsDir::given_or_resolved(assets)?)?))
}

/// Produces the demonstration for an episode seed.
pub trait Expert: Send + std::fmt::Debug {
    /// `task` is reset with [`reset_seed`]`(seed)` first; the returned actions are
    /// meant to be executed on it from that state.
    fn demo(&mut self, task: &mut dyn Task, seed: u64, pauses: &PauseConfig) -> Result<Demo>;
}

/// Plays scripts through a pause timeline: `emit(script_step, paused, hand)` is
/// called once per episode step, and moves its position targets with the hand.
fn play(
    duration: u32,
    sites: &[PauseSite],
    seed: u64,
    config: &PauseConfig,
    mut emit: impl FnMut(u32, bool, &mut Hand) -> Result<()>,
) -> Result<Vec<Pause>> {
    // The named sites first, so that their draws are what they were without random ones.
    let mut all = sites.to_vec();
    all.extend(random_sites(config, duration, &mut Rng::new(derive_seed(seed, 4))));
    let timeline = Timeline::new(plan_pauses(config, &all, &mut Rng::new(derive_seed(seed, 1))));
    let mut hand = Hand::new(config, Rng::new(derive_seed(seed, 2)), Rng::new(derive_seed(seed, 3)));
    for k in 0..=timeline.episode_len(duration) {
        let (t, paused) = timeline.script_time(k);
        emit(t, paused, &mut hand)?;
    }
    Ok(timeline.pauses().to_vec())
}

/// The `peg-slot` expert: hand waypoints over the peg, down, close, lift, over the
/// slot, down to 5 mm above the rim, insert, release, retreat. It may pause before
/// the grasp and before the insertion.
#[derive(Debug, Clone, Copy)]
pub struct PegSlotExpert;

/// Script steps of the `peg-slot` expert's pause sites.
pub const PEG_SLOT_SITES: [PauseSite; 2] =
    [PauseSite { name: "grasp", t: 70 }, PauseSite { name: "insertion", t: 210 }];

impl PegSlotExpert {
    pub fn script(peg: [f64; 2], slot: [f64; 2]) -> Script {
        let (px, py, sx, sy) = (peg[0], peg[1], slot[0], slot[1]);
        // Hand z of a grasp 1 cm above the peg's bottom, and of a peg bottom 5 mm above the rim.
        let grasp_z = 0.01;
        let above_rim = peg_slot::WALL_HEIGHT + 0.005 + grasp_z;
        let inserted = 0.003 + grasp_z;
        let carry = 0.12;
        let w = |t, x, y, z, g| Waypoint { t, values: vec![x, y, z, g] };
        Script::new(vec![
            w(0, HOME[0], HOME[1], HOME[2], HOME[3]),
            w(40, px, py, carry, 1.0),
            w(70, px, py, grasp_z, 1.0),
            w(90, px, py, grasp_z, 0.0),
            w(100, px, py, grasp_z, 0.0),
            w(130, px, py, carry, 0.0),
            w(180, sx, sy, carry, 0.0),
            w(210, sx, sy, above_rim, 0.0),
            w(250, sx, sy, inserted, 0.0),
            w(265, sx, sy, inserted, 1.0),
            w(290, sx, sy, carry, 1.0),
        ])
        .expect("the peg-slot script is well formed")
    }
}

impl Expert for PegSlotExpert {
    fn demo(&mut self, task: &mut dyn Task, seed: u64, pauses: &PauseConfig) -> Result<Demo> {
        task.reset(reset_seed(seed));
        let objects = task.object_state();
        let script = PegSlotExpert::script([objects[0], objects[1]], [objects[7], objects[8]]);
        let mut demo =
            Demo { actions: Vec::new(), paused: Vec::new(), pauses: Vec::new(), twin_max_reward: None };
        let mut target = [0.0; 4];
        demo.pauses = play(script.duration(), &PEG_SLOT_SITES, seed, pauses, |t, paused, hand| {
            script.at(t, &mut target);
            hand.apply(paused, &mut target[..3]);
            demo.actions.push(target.to_vec());
            demo.paused.push(paused);
            Ok(())
        })?;
        Ok(demo)
    }
}

/// ACT's scripted policies on the mocap end-effector twin of an ALOHA scene.
#[derive(Debug)]
pub struct AlohaExpert {
    variant: Variant,
    scene: Scene,
    layout: Layout,
    stages: Stages,
    /// Mocap indices of `mocap_left` and `mocap_right`.
    mocap: [usize; 2],
}

/// Solver impedance of the mocap welds in the twin scene.
///
/// gym-aloha's welds have `solimp=".25 .25 0.001"`. Since MuJoCo 3.0 changed how the
/// constraint solver's diagonal approximation treats welds, such soft welds no longer
/// overcome the arms' joint friction (frictionloss 30-60): measured on MuJoCo 3.17, the
/// grippers trail the mocap targets by 5-10 cm and none of 6 scripted transfer-cube
/// episodes touched the box. With this impedance the grippers track within ~1 cm and
/// all 6 succeed. Only the expert's twin is changed; policies run on the unmodified
/// joint-position scene.
pub const WELD_SOLIMP: [f64; 5] = [0.95, 0.99, 0.001, 0.5, 2.0];

fn stiffen_welds(model: &mut MjModel) {
    let welds: Vec<bool> = model.eq_type().iter().map(|t| *t == MjtEq::mjEQ_WELD).collect();
    for (solimp, weld) in model.eq_solimp_mut().iter_mut().zip(welds) {
        if weld {
            *solimp = WELD_SOLIMP;
        }
    }
}

/// Initial mocap poses (ACT `ee_sim_env.py`, `initialize_robots`).
const MOCAP_LEFT_START: [f64; 3] = [-0.31718881 + 0.1, 0.5, 0.29525084];
const MOCAP_RIGHT_START: [f64; 3] = [0.31718881 - 0.1, 0.49999888, 0.29525084];

impl AlohaExpert {
    pub fn new(variant: Variant, assets: &AssetsDir) -> Result<AlohaExpert> {
        let scene = Scene::from_file_edited(&assets.scene(variant.ee_scene_file())?, stiffen_welds)?;
        let layout = Layout::new(&scene, variant)?;
        let mocap_of = |name| -> Result<usize> {
            let body = scene.body_id(name)?;
            usize::try_from(scene.model().body_mocapid()[body])
                .map_err(|_| Error::MissingElement { what: "mocap body", name: String::from(name) })
        };
        let mocap = [mocap_of("mocap_left")?, mocap_of("mocap_right")?];
        let stages = Stages::new(&scene, variant)?;
        Ok(AlohaExpert { variant, scene, layout, stages, mocap })
    }

    /// The pause sites of each task's script.
    pub fn sites(variant: Variant) -> [PauseSite; 2] {
        match variant {
            Variant::TransferCube => {
                [PauseSite { name: "grasp", t: 130 }, PauseSite { name: "transfer", t: 260 }]
            }
            Variant::Insertion => {
                [PauseSite { name: "grasp", t: 170 }, PauseSite { name: "insertion", t: 285 }]
            }
        }
    }

    /// ACT's waypoints for (left, right): `[x, y, z, qw, qx, qy, qz, gripper]` with the
    /// gripper normalised (0 closed, 1 open).
    pub fn scripts(variant: Variant, objects: &[f64]) -> (Script, Script) {
        let id = [1.0, 0.0, 0.0, 0.0];
        let wp = |t, xyz: [f64; 3], q: [f64; 4], g: f64| Waypoint {
            t,
            values: vec![xyz[0], xyz[1], xyz[2], q[0], q[1], q[2], q[3], g],
        };
        let add = |a: [f64; 3], b: [f64; 3]| [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
        let (l0, r0) = (MOCAP_LEFT_START, MOCAP_RIGHT_START);
        let (left, right) = match variant {
            Variant::TransferCube => {
                let bx = [objects[0], objects[1], objects[2]];
                let pick = quat_mul(id, axis_angle([0.0, 1.0, 0.0], -60f64.to_radians()));
                let meet_q = axis_angle([1.0, 0.0, 0.0], 90f64.to_radians());
                let meet = [0.0, 0.5, 0.25];
                let left = vec![
                    wp(0, l0, id, 0.0),
                    wp(100, add(meet, [-0.1, 0.0, -0.02]), meet_q, 1.0),
                    wp(260, add(meet, [0.02, 0.0, -0.02]), meet_q, 1.0),
                    wp(310, add(meet, [0.02, 0.0, -0.02]), meet_q, 0.0),
                    wp(360, add(meet, [-0.1, 0.0, -0.02]), id, 0.0),
                    wp(400, add(meet, [-0.1, 0.0, -0.02]), id, 0.0),
                ];
                let right = vec![
                    wp(0, r0, id, 0.0),
                    wp(90, add(bx, [0.0, 0.0, 0.08]), pick, 1.0),
                    wp(130, add(bx, [0.0, 0.0, -0.015]), pick, 1.0),
                    wp(170, add(bx, [0.0, 0.0, -0.015]), pick, 0.0),
                    wp(200, add(meet, [0.05, 0.0, 0.0]), pick, 0.0),
                    wp(220, meet, pick, 0.0),
                    wp(310, meet, pick, 1.0),
                    wp(360, add(meet, [0.1, 0.0, 0.0]), pick, 1.0),
                    wp(400, add(meet, [0.1, 0.0, 0.0]), pick, 1.0),
                ];
                (left, right)
            }
            Variant::Insertion => {
                let peg = [objects[0], objects[1], objects[2]];
                let socket = [objects[7], objects[8], objects[9]];
                let pick_right = quat_mul(id, axis_angle([0.0, 1.0, 0.0], -60f64.to_radians()));
                let pick_left = quat_mul(id, axis_angle([0.0, 1.0, 0.0], 60f64.to_radians()));
                let meet = [0.0, 0.5, 0.15];
                let lift_right = 0.00715;
                let left = vec![
                    wp(0, l0, id, 0.0),
                    wp(120, add(socket, [0.0, 0.0, 0.08]), pick_left, 1.0),
                    wp(170, add(socket, [0.0, 0.0, -0.03]), pick_left, 1.0),
                    wp(220, add(socket, [0.0, 0.0, -0.03]), pick_left, 0.0),
                    wp(285, add(meet, [-0.1, 0.0, 0.0]), pick_left, 0.0),
                    wp(340, add(meet, [-0.05, 0.0, 0.0]), pick_left, 0.0),
                    wp(400, add(meet, [-0.05, 0.0, 0.0]), pick_left, 0.0),
                ];
                let right = vec![
                    wp(0, r0, id, 0.0),
                    wp(120, add(peg, [0.0, 0.0, 0.08]), pick_right, 1.0),
                    wp(170, add(peg, [0.0, 0.0, -0.03]), pick_right, 1.0),
                    wp(220, add(peg, [0.0, 0.0, -0.03]), pick_right, 0.0),
                    wp(285, add(meet, [0.1, 0.0, lift_right]), pick_right, 0.0),
                    wp(340, add(meet, [0.05, 0.0, lift_right]), pick_right, 0.0),
                    wp(400, add(meet, [0.05, 0.0, lift_right]), pick_right, 0.0),
                ];
                (left, right)
            }
        };
        let ok = "ACT's scripts are well formed";
        (Script::new(left).expect(ok), Script::new(right).expect(ok))
    }
}

impl Expert for AlohaExpert {
    fn demo(&mut self, task: &mut dyn Task, seed: u64, pauses: &PauseConfig) -> Result<Demo> {
        task.reset(reset_seed(seed));
        let objects = task.object_state();
        let (left, right) = AlohaExpert::scripts(self.variant, &objects);

        // ACT's initialize_robots on the twin: start pose, mocap at the grippers, grippers closed.
        self.scene.reset();
        self.layout.place(&mut self.scene, &objects);
        let data = self.scene.data_mut();
        data.mocap_pos_mut()[self.mocap[0]] = MOCAP_LEFT_START;
        data.mocap_pos_mut()[self.mocap[1]] = MOCAP_RIGHT_START;
        data.mocap_quat_mut()[self.mocap[0]] = [1.0, 0.0, 0.0, 0.0];
        data.mocap_quat_mut()[self.mocap[1]] = [1.0, 0.0, 0.0, 0.0];
        let closed = aloha::GRIPPER_CLOSE;
        data.ctrl_mut().copy_from_slice(&[closed, -closed, closed, -closed]);
        self.scene.forward();

        let mut demo =
            Demo { actions: Vec::new(), paused: Vec::new(), pauses: Vec::new(), twin_max_reward: Some(0) };
        let (mut l, mut r) = ([0.0; 8], [0.0; 8]);
        let mut joints = [0.0; 14];
        let (scene, layout, stages, mocap) = (&mut self.scene, &self.layout, &self.stages, self.mocap);
        let mut twin_max = 0;
        demo.pauses =
            play(left.duration(), &AlohaExpert::sites(self.variant), seed, pauses, |t, paused, hand| {
                left.at(t, &mut l);
                right.at(t, &mut r);
                hand.apply(paused, l[..3].iter_mut().chain(&mut r[..3]));
                let data = scene.data_mut();
                for (arm, target) in [&l, &r].into_iter().enumerate() {
                    data.mocap_pos_mut()[mocap[arm]] = [target[0], target[1], target[2]];
                    data.mocap_quat_mut()[mocap[arm]] =
                        normalized([target[3], target[4], target[5], target[6]]);
                    let finger = gripper_unnormalize(target[7]);
                    data.ctrl_mut()[2 * arm] = finger;
                    data.ctrl_mut()[2 * arm + 1] = -finger;
                }
                scene
                    .step_checked(10)
                    .map_err(|err| Error::ExpertUnstable { seed, message: err.to_string() })?;
                // The action of this step is where the twin's joints went, with the grippers
                // as commanded. ACT records the joints before the step, so its replay trails
                // the twin by one control step; on 200 seeds of each task both choices kept
                // the same episodes, this one has no lag to explain.
                layout.joint_positions(scene, &mut joints);
                joints[6] = l[7];
                joints[13] = r[7];
                demo.actions.push(joints.to_vec());
                demo.paused.push(paused);
                twin_max = twin_max.max(stages.stage(scene));
                Ok(())
            })?;
        demo.twin_max_reward = Some(twin_max);
        Ok(demo)
    }
}

/// The unit quaternion (w, x, y, z) rotating by `angle` radians about `axis`.
fn axis_angle(axis: [f64; 3], angle: f64) -> [f64; 4] {
    let (s, c) = (angle / 2.0).sin_cos();
    [c, axis[0] * s, axis[1] * s, axis[2] * s]
}

/// The Hamilton product `a * b`.
fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

fn normalized(q: [f64; 4]) -> [f64; 4] {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    q.map(|x| x / n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternions_compose_like_pyquaternion() {
        let q = quat_mul([1.0, 0.0, 0.0, 0.0], axis_angle([0.0, 1.0, 0.0], -60f64.to_radians()));
        let want = [30f64.to_radians().cos(), 0.0, -0.5, 0.0];
        for (a, b) in q.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{q:?} vs {want:?}");
        }
        // 90 degrees about x twice is 180 degrees about x.
        let x90 = axis_angle([1.0, 0.0, 0.0], 90f64.to_radians());
        let x180 = quat_mul(x90, x90);
        assert!((x180[0]).abs() < 1e-12 && (x180[1] - 1.0).abs() < 1e-12, "{x180:?}");
    }
}
