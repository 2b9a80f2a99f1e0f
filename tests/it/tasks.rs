//! The tasks: seeded resets, success detection on hand-made states, determinism.

use flywheel_core::script::PauseConfig;
use worker::demos::record_demo;
use worker::expert::{expert_for, reset_seed};
use worker::task::Task;
use worker::tasks::make_task;
use worker::tasks::peg_slot::{HOME, PEG_HALF_HEIGHT, PegSlot};

use crate::support::assets;

/// Every task builds, with observation and action sizes that match its spec.
#[test]
fn tasks_build_with_consistent_specs() {
    for (name, obs, act) in
        [("peg-slot", 17, 4), ("aloha-insertion", 42, 14), ("aloha-transfer-cube", 35, 14)]
    {
        let task = make_task(name, Some(&assets())).unwrap();
        let spec = task.spec();
        assert_eq!((spec.obs_dim, spec.act_dim), (obs, act), "{name}");
        assert_eq!(spec.obs_names.len(), obs, "{name}");
        assert_eq!(spec.joint_names.len(), act, "{name}");
        assert_eq!((spec.action_low.len(), spec.action_high.len()), (act, act), "{name}");
        assert_eq!(spec.control_hz, 50.0, "{name}");
    }
}

/// An unknown task name lists the ones that exist.
#[test]
fn unknown_task_names_the_choices() {
    let err = make_task("peg-hole", None).unwrap_err().to_string();
    assert_eq!(
        err,
        r#"unknown task "peg-hole" (expected one of peg-slot, aloha-insertion, aloha-transfer-cube)"#
    );
}

/// peg-slot by hand: a peg standing on the table is stage 0; held between the fingers
/// above the table, stage 2; resting in the slot, stage 4 (success); and resting just
/// beside the slot, not a success.
#[test]
fn peg_slot_stages_on_hand_made_states() {
    let mut task = PegSlot::new().unwrap();
    let slot = [0.1, 0.05];

    task.set_state(HOME, [-0.1, 0.0, PEG_HALF_HEIGHT], slot);
    task.scene_mut().step(1);
    assert_eq!(task.reward_stage(), 0);

    // Fingers closed on the peg (gripper at 1/3: fingers at the peg's faces, 1 cm), lifted.
    task.set_state([-0.1, 0.0, 0.1, 0.3], [-0.1, 0.0, 0.1 + 0.02], slot);
    task.scene_mut().step(5);
    assert_eq!(task.reward_stage(), 2, "peg held in the air");

    task.set_state(HOME, [slot[0], slot[1], PEG_HALF_HEIGHT], slot);
    task.scene_mut().step(1);
    assert_eq!(task.reward_stage(), 4);
    assert!(task.is_success());

    task.set_state(HOME, [slot[0] + 0.05, slot[1], PEG_HALF_HEIGHT], slot);
    task.scene_mut().step(1);
    assert_eq!(task.reward_stage(), 0);
    assert!(!task.is_success());
}

/// ALOHA by hand: the state at which a scripted demo first reaches stage 4 is a
/// success when restored into a fresh task; the same state with the object moved onto
/// the table far from both grippers is not (stage 0).
#[test]
fn aloha_success_detection_on_restored_states() {
    for name in ["aloha-transfer-cube", "aloha-insertion"] {
        let mut task = make_task(name, Some(&assets())).unwrap();
        let mut expert = expert_for(task.as_ref(), Some(&assets())).unwrap();
        let demo = expert.demo(task.as_mut(), 3, &PauseConfig::off()).unwrap();
        task.reset(reset_seed(3));
        let mut success_state = None;
        for action in &demo.actions {
            if task.step(action).unwrap() == 4 {
                success_state =
                    Some((task.scene().data().qpos().to_vec(), task.scene().data().qvel().to_vec()));
                break;
            }
        }
        let (qpos, qvel) = success_state.unwrap_or_else(|| panic!("{name}: demo for seed 3 never succeeded"));

        let mut fresh = make_task(name, Some(&assets())).unwrap();
        fresh.reset(0);
        let restore = |task: &mut Box<dyn Task>, qpos: &[f64]| {
            let data = task.scene_mut().data_mut();
            data.qpos_mut().copy_from_slice(qpos);
            data.qvel_mut().copy_from_slice(&qvel);
            task.scene_mut().forward();
        };
        restore(&mut fresh, &qpos);
        assert_eq!(fresh.reward_stage(), 4, "{name}: restored success state");

        // The first object's free joint follows the 16 arm joints: put it on the table
        // at the far edge, away from the grippers and the other object.
        let mut moved = qpos.clone();
        moved[16..23].copy_from_slice(&[0.0, 0.9, 0.05, 1.0, 0.0, 0.0, 0.0]);
        restore(&mut fresh, &moved);
        assert_eq!(fresh.reward_stage(), 0, "{name}: object moved away");
    }
}

/// The same task, seed and actions give bit-identical observations, and different
/// seeds give different initial object poses.
#[test]
fn same_seed_and_actions_give_identical_observations() {
    for name in ["peg-slot", "aloha-transfer-cube"] {
        let run = |seed: u64| -> Vec<u64> {
            let mut task = make_task(name, Some(&assets())).unwrap();
            let mut expert = expert_for(task.as_ref(), Some(&assets())).unwrap();
            let episode = record_demo(task.as_mut(), expert.as_mut(), seed, &PauseConfig::teleop()).unwrap();
            episode.steps.iter().flat_map(|s| s.observation.iter().map(|x| x.to_bits())).collect()
        };
        let a = run(11);
        assert!(!a.is_empty());
        assert_eq!(a, run(11), "{name}: same seed, different observations");
        assert_ne!(a, run(12), "{name}: different seeds, same observations");
    }
}

/// The reward stage a step returns is the one of the state it reached: recomputing
/// every derived quantity (contacts included) on that state changes nothing. Before,
/// stages came from the contacts `mj_step` leaves, one substep stale: on scripted
/// ALOHA demos some steps disagreed (1.6% of 4,558 steps in an outside replay, most
/// of them around grasps and insertions).
#[test]
fn reward_stages_use_the_contacts_of_the_current_state() {
    for name in ["aloha-transfer-cube", "aloha-insertion", "peg-slot"] {
        let mut task = make_task(name, Some(&assets())).unwrap();
        let mut expert = expert_for(task.as_ref(), Some(&assets())).unwrap();
        let mut stale = 0;
        for seed in [3, 4] {
            let demo = expert.demo(task.as_mut(), seed, &PauseConfig::off()).unwrap();
            task.reset(reset_seed(seed));
            for (k, action) in demo.actions.iter().enumerate() {
                let stage = task.step(action).unwrap();
                task.scene_mut().forward();
                if task.reward_stage() != stage {
                    stale += 1;
                    eprintln!(
                        "{name} seed {seed} step {k}: stage {stage}, {} on the current state",
                        task.reward_stage()
                    );
                }
            }
        }
        assert_eq!(stale, 0, "{name}: steps whose stage was not the current state's");
    }
}

/// A control period that starts at `mj_step2` from the `mj_step1` the previous one
/// ended with (`Scene::advance`, what `Task::step` runs) reaches the same state, bit for
/// bit, as `substeps` plain `mj_step`s, and the same stage as a full `mj_forward` on it:
/// on every task, along scripted demonstrations (grasps, lifts, contacts).
#[test]
fn split_steps_are_mj_steps_bit_for_bit() {
    for name in ["aloha-transfer-cube", "aloha-insertion", "peg-slot"] {
        let mut split = make_task(name, Some(&assets())).unwrap();
        let mut plain = make_task(name, Some(&assets())).unwrap();
        let mut expert = expert_for(split.as_ref(), Some(&assets())).unwrap();
        let demo = expert.demo(split.as_mut(), 5, &PauseConfig::off()).unwrap();
        split.reset(reset_seed(5));
        plain.reset(reset_seed(5));
        let bits = |task: &dyn Task| -> Vec<u64> {
            let data = task.scene().data();
            data.qpos().iter().chain(data.qvel()).chain(data.qacc_warmstart()).map(|x| x.to_bits()).collect()
        };
        let substeps = plain.spec().substeps;
        for (k, action) in demo.actions.iter().enumerate() {
            let stage = split.step(action).unwrap();
            plain.set_action(action);
            plain.scene_mut().step(substeps);
            plain.scene_mut().forward();
            assert_eq!(bits(split.as_ref()), bits(plain.as_ref()), "{name} step {k}: states differ");
            assert_eq!(stage, plain.reward_stage(), "{name} step {k}: stages differ");
        }
    }
}
