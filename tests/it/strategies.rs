//! Rollout strategies in the real simulator with real policies: the idle detector in
//! the loop, PIP (home and retreat), noise, RND, pause-filtered; determinism; the
//! recorded flags and metrics; bad episodes; the `flywheel rollout` summary.

use std::path::{Path, PathBuf};
use std::process::Command;

use flywheel_core::episode::{EndReason, Episode};
use flywheel_core::metrics::{EpisodeMetrics, Summary};
use flywheel_core::strategy::{IdleConfig, MeasureName, Strategy, parse};
use worker::episode_file::read_episode;
use worker::policy::Policy;
use worker::rollout::{RolloutConfig, rollout};
use worker::tasks::make_task;

use crate::support::{assert_close, assert_same_episode, assets, flywheel_bin};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/scripted-policy")
}

/// A detector that fires on purpose: every step is still (epsilon huge), idle after
/// T = 3 still steps.
fn always_idle() -> IdleConfig {
    IdleConfig { measure: MeasureName::Step, chunk: 20, epsilon: 1e9, t: 3 }
}

fn config(strategy: &str, idle: IdleConfig, max_steps: usize) -> RolloutConfig {
    RolloutConfig {
        idle,
        max_steps: Some(max_steps),
        strategy: parse(strategy).unwrap(),
        ..RolloutConfig::open_loop(5)
    }
}

fn run(task: &str, policy: &Policy, seed: u64, config: &RolloutConfig) -> Episode {
    let mut task = make_task(task, Some(&assets())).unwrap();
    rollout(task.as_mut(), policy, seed, config).unwrap()
}

fn perturbed_steps(e: &Episode) -> Vec<u32> {
    e.steps.iter().filter(|s| s.perturbed).map(|s| s.step).collect()
}

/// With every step still, the step measure is defined from step 1, so the detector
/// fires at step 4 (T = 3); PIP perturbs steps 4..14, re-arms with 10 + 20 steps of
/// cooldown (still again from step 35), fires at 38 and perturbs 38..48. Each
/// perturbed action is exactly 0.6 s_t + 0.4 s_0, and the policy runs again after.
#[test]
fn pip_home_fires_where_the_detector_says_and_moves_towards_the_start() {
    let policy = Policy::load(&fixture()).unwrap();
    let episode = run("peg-slot", &policy, 3, &config("pip", always_idle(), 60));
    let want: Vec<u32> = (4..14).chain(38..48).collect();
    assert_eq!(perturbed_steps(&episode), want);
    let s0 = &episode.meta.initial_joints;
    for s in episode.steps.iter().filter(|s| s.perturbed) {
        for ((a, q), q0) in s.action.iter().zip(&s.joints).zip(s0) {
            assert_close(&format!("step {} action", s.step), *a, 0.6 * q + 0.4 * q0, 1e-12);
        }
        // The policy ran at the step the detector fired (its action was replaced), not
        // while the perturbation went on.
        let fired = s.step == 4 || s.step == 38;
        assert_eq!(s.predicted_action.is_some(), fired, "step {}", s.step);
    }
    assert!(episode.steps[14].predicted_action.is_some() && episode.steps[14].action_variance.is_some());
    assert!(episode.steps[4].idle && !episode.steps[3].idle);
    let m = EpisodeMetrics::of(&episode);
    assert_eq!((m.perturbations, m.perturbed_steps), (2, 20));
    assert_eq!(m.first_idle, Some(1));
}

/// The retreat moves the gantry's grip site 5 cm up over 10 steps from the last
/// executed action: the gantry Jacobian is [I 0], so z ramps by 5 mm a step while x,
/// y and the gripper hold.
#[test]
fn retreat_lifts_the_end_effector_through_its_jacobian() {
    let policy = Policy::load(&fixture()).unwrap();
    let episode = run("peg-slot", &policy, 3, &config("pip:perturbation=retreat", always_idle(), 20));
    assert_eq!(perturbed_steps(&episode), (4..14).collect::<Vec<_>>());
    let before = &episode.steps[3].action;
    for (i, s) in episode.steps[4..14].iter().enumerate() {
        let lift = 0.05 * (i + 1) as f64 / 10.0;
        for c in [0, 1, 3] {
            assert_close(&format!("step {} coordinate {c}", s.step), s.action[c], before[c], 1e-12);
        }
        assert_close(&format!("step {} z", s.step), s.action[2], before[2] + lift, 1e-7);
    }
}

/// Site Jacobians in action coordinates agree with finite differences of the site
/// position on both arms of an ALOHA scene; the gripper columns are zero.
#[test]
fn aloha_site_jacobians_match_finite_differences() {
    let mut task = make_task("aloha-insertion", Some(&assets())).unwrap();
    task.reset(1);
    let dofs = task.action_dofs();
    for site in task.end_effector_sites() {
        let jac = task.site_jacobian(site).unwrap();
        let id = task.scene().site_id(site).unwrap();
        for (c, dof) in dofs.iter().enumerate() {
            let Some(dof) = *dof else {
                assert!((0..3).all(|r| jac[r * 14 + c] == 0.0), "{site}: gripper column {c}");
                continue;
            };
            let qpos =
                task.scene().model().jnt_qposadr()[task.scene().model().dof_jntid()[dof] as usize] as usize;
            let h = 1e-6;
            let mut shifted = |delta: f64| {
                let scene = task.scene_mut();
                scene.data_mut().qpos_mut()[qpos] += delta;
                scene.forward();
                let p = scene.data().site_xpos()[id];
                scene.data_mut().qpos_mut()[qpos] -= delta;
                scene.forward();
                p
            };
            let (plus, minus) = (shifted(h), shifted(-h));
            for r in 0..3 {
                let numeric = (plus[r] - minus[r]) / (2.0 * h);
                assert_close(&format!("{site} d x{r} / d q{c}"), jac[r * 14 + c], numeric, 1e-6);
            }
        }
    }
}

/// Noise perturbs about `probability` of the steps and only those; RND executes one
/// of its samples, so it differs from the deterministic base; every strategy gives
/// the same episode twice from one seed, and records the action variance at its
/// queries (every 5 steps with open loop 5).
#[test]
fn every_strategy_is_deterministic_and_records_its_flags() {
    let policy = Policy::load(&fixture()).unwrap();
    let idle = IdleConfig::default();
    let base = run("peg-slot", &policy, 9, &config("base", idle, 80));
    for name in ["base", "pip", "pip:perturbation=retreat", "noise:probability=0.3", "rnd:samples=4"] {
        let c = config(name, idle, 80);
        let a = run("peg-slot", &policy, 9, &c);
        assert_same_episode(&run("peg-slot", &policy, 9, &c), &a);
        let queries: Vec<u32> =
            a.steps.iter().filter(|s| s.action_variance.is_some()).map(|s| s.step).collect();
        if perturbed_steps(&a).is_empty() {
            assert_eq!(queries, (0..80).step_by(5).collect::<Vec<u32>>(), "{name}");
        }
        assert_eq!(a.meta.strategy, c.strategy.name());
        let params: serde_json::Value = serde_json::from_str(&a.meta.params).unwrap();
        assert_eq!(params["strategy"]["name"], c.strategy.name());
        match c.strategy {
            Strategy::Noise { .. } => {
                let noisy = perturbed_steps(&a);
                assert!((10..=40).contains(&noisy.len()), "{} noisy steps of 80", noisy.len());
                for s in &a.steps {
                    let predicted = s.predicted_action.as_ref().unwrap();
                    assert_eq!(&s.action != predicted, s.perturbed, "step {}", s.step);
                }
            }
            Strategy::Rnd { .. } => {
                assert!(perturbed_steps(&a).is_empty());
                assert_ne!(a.steps[1].action, base.steps[1].action, "RND executes a sampled chunk");
            }
            _ => {}
        }
    }
}

/// pause-filtered needs a policy trained with small actions filtered out; the
/// fixture was not, and the refusal says what to do.
#[test]
fn pause_filtered_refuses_an_unfiltered_policy() {
    let policy = Policy::load(&fixture()).unwrap();
    let mut task = make_task("peg-slot", None).unwrap();
    let err = rollout(task.as_mut(), &policy, 1, &config("pause-filtered", IdleConfig::default(), 10))
        .unwrap_err()
        .to_string();
    assert!(err.contains("flywheel train --filter-small-actions"), "{err}");
}

/// A copy of the fixture whose observation normaliser overflows: every prediction is
/// NaN or infinite.
fn broken_policy(dir: &Path) -> PathBuf {
    let out = dir.join("broken");
    std::fs::create_dir_all(&out).unwrap();
    for file in ["policy.pt", "policy.json"] {
        std::fs::copy(fixture().join(file), out.join(file)).unwrap();
    }
    let mut meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("policy.json")).unwrap()).unwrap();
    meta["obs_norm"]["mean"][0] = serde_json::json!(1e308);
    meta["obs_norm"]["mean"][1] = serde_json::json!(-1e308);
    std::fs::write(out.join("policy.json"), meta.to_string()).unwrap();
    out
}

/// `flywheel rollout` with three strategies: one MCAP per episode with the flags, a
/// JSON summary whose numbers equal the ones recomputed from those files, and a
/// table on stdout. A policy with non-finite outputs ends its episodes as failures
/// with the reason, and the run goes on.
#[test]
fn rollout_command_summarises_strategies_and_survives_bad_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("episodes");
    let summary = dir.path().join("summary.json");
    let output = Command::new(flywheel_bin())
        .args(["rollout", "--task", "peg-slot", "--episodes", "4", "--max-steps", "60", "--threads", "2"])
        .args(["--open-loop", "5"])
        .args(["--strategy", "base", "--strategy", "pip:sigma=0.8", "--strategy", "noise"])
        .args(["--idle-measure", "step", "--idle-epsilon", "0.002", "--idle-t", "5"])
        .args(["--strategy", "pip:sigma=0.6"])
        .arg("--policy")
        .arg(fixture())
        .arg("--out")
        .arg(&out)
        .arg("--summary-json")
        .arg(&summary)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{}\n{stdout}", String::from_utf8_lossy(&output.stderr));
    for want in ["arm", "90% CI", "fail idle", "pip(home, sigma 0.8, 10 steps)", "noise(p 0.2, std 0.1)"] {
        assert!(stdout.contains(want), "missing {want:?} in:\n{stdout}");
    }
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    for (s, name) in ["base", "pip", "noise"].iter().enumerate() {
        let episodes: Vec<Episode> = (0..4)
            .map(|i| read_episode(&out.join(format!("peg-slot-{s}-{name}-{i:05}.mcap"))).unwrap())
            .collect();
        let metrics: Vec<EpisodeMetrics> = episodes.iter().map(EpisodeMetrics::of).collect();
        let recomputed = serde_json::to_value(Summary::of(&metrics, 0.9)).unwrap();
        assert_eq!(results["rows"][s]["summary"], recomputed, "{name}");
        // Shared seeds: episode i starts from the same state in every strategy.
        let first = read_episode(&out.join(format!("peg-slot-0-base-{:05}.mcap", 2))).unwrap();
        assert_eq!(episodes[2].meta.initial_objects, first.meta.initial_objects);
    }
    // Two arms of one strategy keep their own files (they overwrote each other's).
    let files = std::fs::read_dir(&out).unwrap().count();
    assert_eq!(files, 4 * 4, "one file per arm and episode");
    assert!(
        out.join("peg-slot-1-pip-00000.mcap").is_file() && out.join("peg-slot-3-pip-00000.mcap").is_file()
    );
    assert!(results["rows"][1]["vs_first"]["p_value"].is_number());

    let broken = broken_policy(dir.path());
    let output = Command::new(flywheel_bin())
        .args(["rollout", "--task", "peg-slot", "--episodes", "3", "--threads", "1", "--strategy", "pip"])
        .args(["--open-loop", "5"])
        .arg("--policy")
        .arg(&broken)
        .arg("--summary-json")
        .arg(&summary)
        .arg("--out")
        .arg(dir.path().join("broken-episodes"))
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(results["rows"][0]["summary"]["bad_action"], 3);
    let end = read_episode(&dir.path().join("broken-episodes/peg-slot-0-pip-00000.mcap")).unwrap().meta.end;
    assert!(matches!(&end, EndReason::BadAction(m) if m.contains("step 0")), "{end:?}");
}

/// Unknown strategies and bad parameters fail before any episode runs, naming the
/// strategy, the key and the allowed values.
#[test]
fn bad_strategies_are_refused_with_the_allowed_values() {
    for (arg, want) in [
        (
            "greedy",
            "unknown variant `greedy`, expected one of `base`, `pip`, `noise`, `rnd`, `pause-filtered`",
        ),
        ("pip:sigma=2", "pip: sigma = 2.0 is invalid: expected 0 <= sigma <= 1 (paper: 0.6)"),
        ("noise:prob=0.1", "unknown field `prob`, expected `probability` or `std`"),
    ] {
        let output = Command::new(flywheel_bin())
            .args(["rollout", "--episodes", "1", "--open-loop", "5", "--strategy", arg])
            .arg("--policy")
            .arg(fixture())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{arg}: {stderr}");
        assert!(stderr.contains(want), "{arg}: missing {want:?} in {stderr}");
    }
}

/// A policy whose scale head outputs NaN (its location is finite) ends each episode at
/// its first query as a failure that says why, and the episode's metrics survive JSON,
/// which is how a worker reports them (before, the NaN variance became `null`, the
/// coordinator refused the report and the worker exited).
#[test]
fn a_policy_predicting_nan_fails_its_episode_with_the_reason() {
    use tch::nn;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("nan-policy");
    std::fs::create_dir_all(&out).unwrap();
    let meta = std::fs::read_to_string(fixture().join("policy.json")).unwrap();
    std::fs::write(out.join("policy.json"), &meta).unwrap();
    let meta: serde_json::Value = serde_json::from_str(&meta).unwrap();
    let dim = |key: &str| meta[key].as_u64().unwrap() as usize;
    let shape = worker::policy::MlpShape {
        obs_dim: dim("obs_dim"),
        hidden: vec![8],
        chunk: dim("chunk"),
        act_dim: dim("act_dim"),
        head: worker::policy::ScaleHead::Softplus { min_scale: 0.01 },
    };
    let store = nn::VarStore::new(tch::Device::Cpu);
    let net = worker::policy::Network::new(&store.root(), &worker::policy::Arch::Mlp(shape.clone()));
    let locations = (shape.chunk * shape.act_dim) as i64;
    tch::no_grad(|| {
        let bias = store.variables().remove("head.bias").unwrap();
        let _ = bias.narrow(0, locations, locations).fill_(f64::NAN);
    });
    net.save(&store, &out).unwrap();
    let policy = Policy::load(&out).unwrap();
    let episode = run("peg-slot", &policy, 3, &config("base", IdleConfig::default(), 100));
    assert!(!episode.meta.success);
    assert!(
        matches!(&episode.meta.end, EndReason::BadAction(why) if why.contains("non-finite chunk at step 0")),
        "{:?}",
        episode.meta.end
    );
    let metrics = EpisodeMetrics::of(&episode);
    let json = serde_json::to_string(&metrics).unwrap();
    assert_eq!(serde_json::from_str::<EpisodeMetrics>(&json).unwrap(), metrics);
}
