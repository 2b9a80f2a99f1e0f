//! Policies end to end: behaviour cloning on real demos, the artifact on disk, and
//! chunked rollouts in the real simulator.

use std::ops::ControlFlow;
use std::path::Path;

use flywheel_core::episode::Episode;
use flywheel_core::job::{ActConfig, Model};
use flywheel_core::script::PauseConfig;
use tch::nn;
use worker::demos::{DemoRun, generate};
use worker::episode_file::read_episode;
use worker::policy::finetune::{
    FineTuneConfig, FineTuneReport, Init, Recipe, Redetect, RoundData, fine_tune,
};
use worker::policy::train::{TrainConfig, TrainReport, train_bc};
use worker::policy::{Arch, Network, Policy};
use worker::rollout::{RolloutConfig, rollout};
use worker::tasks::make_task;

use crate::support::assert_same_episode;

/// `episodes` peg-slot demos and a small BC policy trained on them.
fn demos_and_policy(
    dir: &Path,
    episodes: usize,
    pauses: &PauseConfig,
    config: &TrainConfig,
) -> (Named, TrainReport) {
    let demos = dir.join("demos");
    let job = DemoRun {
        task: "peg-slot",
        episodes,
        seed: 5,
        pauses,
        out: &demos,
        threads: 2,
        assets: None,
        render: None,
    };
    let summary = generate(&job, &|_| {}).unwrap();
    let episodes: Vec<(String, Episode)> = summary
        .files
        .iter()
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), read_episode(p).unwrap()))
        .collect();
    let mut task = make_task("peg-slot", None).unwrap();
    let select = RolloutConfig::open_loop(5);
    let report = train_bc(task.as_mut(), &episodes, config, &select, &dir.join("policy"), &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    (episodes, report)
}

/// A small, fast recipe: no selection rollouts, a short warmup.
fn small_config() -> TrainConfig {
    TrainConfig {
        chunk: 10,
        hidden: vec![128, 128],
        epochs: 25,
        batch: 128,
        lr: 2e-3,
        warmup_steps: 20,
        select_trials: 0,
        ..TrainConfig::default()
    }
}

/// BC on 100 demos lowers the held-out loss; every 10 epochs the EMA weights are rolled
/// out from held-out start states and the kept checkpoint is the best of those, as
/// recorded in policy.json; the saved artifact reloads with the same id and gives the
/// same outputs; rolled out deterministically from a training demo's seed, the policy
/// stays closer to that demo over its first 40 steps than other demos are to it; and
/// two rollouts with one seed are identical. No bound depends on one policy's skill:
/// each holds for any policy that fits its data.
#[test]
fn bc_policy_learns_reloads_and_retraces_a_demo() {
    let dir = tempfile::tempdir().unwrap();
    let config = TrainConfig {
        epochs: 30,
        hidden: vec![256, 256],
        lr: 1e-3,
        select_trials: 4,
        select_every: 10,
        ..small_config()
    };
    let (episodes, report) = demos_and_policy(dir.path(), 100, &PauseConfig::off(), &config);
    let first = report.epochs.first().unwrap().val_loss.unwrap();
    let last = report.epochs.last().unwrap().val_loss.unwrap();
    assert!(last < first - 1.0, "validation loss {first} -> {last}");
    assert_eq!((report.train_episodes, report.val_episodes), (90, 10));
    let evaluated: Vec<u32> = report.checkpoints.iter().map(|c| c.epoch).collect();
    assert_eq!(evaluated, [10, 20, 30]);
    let selected = report.selected.unwrap();
    assert!(report.checkpoints.iter().all(|c| c.trials == 4 && c.successes <= selected.successes));
    let logged: Vec<_> = report.epochs.iter().filter_map(|l| l.select).collect();
    assert_eq!(logged.len(), 3);
    let recorded: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("policy/policy.json")).unwrap())
            .unwrap();
    let selection = &recorded["recipe"]["selection"];
    assert_eq!(selection["selected"]["epoch"], selected.epoch);
    assert_eq!(selection["checkpoints"].as_array().unwrap().len(), 3);
    assert_eq!(recorded["recipe"]["kernels"]["mode"], "avx2");
    assert!(!dir.path().join("policy/.candidate").exists(), "the candidate scratch is removed");

    let policy = Policy::load(&dir.path().join("policy")).unwrap();
    assert_eq!(policy.id(), report.id);
    let again = Policy::load(&dir.path().join("policy")).unwrap();
    let obs = &episodes[0].1.steps[0].observation;
    assert_eq!(policy.predict(obs).unwrap(), again.predict(obs).unwrap());

    let mut task = make_task("peg-slot", None).unwrap();
    let config = RolloutConfig::open_loop(5);
    // A demo of the training split: the held-out ones are not in the policy's data.
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("policy/policy.json")).unwrap())
            .unwrap();
    let (name, demo) =
        episodes.iter().find(|(name, _)| meta["data"].as_array().unwrap().iter().any(|d| d == name)).unwrap();
    let episode = rollout(task.as_mut(), &policy, demo.meta.seed, &config).unwrap();
    assert_eq!(episode.meta.initial_objects, demo.meta.initial_objects, "{name}: same initial state");
    // Largest hand-position gap over the first 40 steps (0.8 s, about 15 cm of travel).
    let gap = |a: &Episode, b: &Episode| {
        (0..40)
            .map(|k| (0..3).map(|i| (a.steps[k].joints[i] - b.steps[k].joints[i]).abs()).fold(0.0, f64::max))
            .fold(0.0, f64::max)
    };
    let worst = gap(&episode, demo);
    // What "close" means here: a typical other demo starts much further from this one.
    let mut others: Vec<f64> =
        episodes.iter().filter(|(n, _)| n != name).map(|(_, e)| gap(e, demo)).collect();
    others.sort_by(f64::total_cmp);
    let median_other = others[others.len() / 2];
    eprintln!("policy vs its demo {worst} m, median other demo {median_other} m");
    assert!(
        worst < median_other / 3.0,
        "{name}: the rollout left the demo's path by {worst} m in the first 40 steps (median other demo: {median_other} m)"
    );

    let twice = rollout(task.as_mut(), &policy, demo.meta.seed, &config).unwrap();
    assert_same_episode(&twice, &episode);
}

/// The pause-filtered recipe drops the demos' pause steps before training.
#[test]
fn filtering_small_actions_drops_the_pauses() {
    let dir = tempfile::tempdir().unwrap();
    let config = TrainConfig { epochs: 1, filter_small_actions: Some(0.0015), ..small_config() };
    let (episodes, report) = demos_and_policy(dir.path(), 12, &PauseConfig::teleop(), &config);
    let paused: usize = episodes.iter().map(|(_, e)| e.steps.iter().filter(|s| s.paused).count()).sum();
    assert!(paused > 100, "the demos should pause: {paused} paused steps");
    // Every paused step moves by jitter (~0.3 mm) only, and so do the steps where the
    // script itself holds still (closing the gripper): at least the pauses go.
    assert!(report.filtered_steps >= paused, "{} filtered < {paused} paused", report.filtered_steps);
}

/// A policy for another task is refused with both shapes named; a damaged artifact
/// names its file.
#[test]
fn mismatched_or_damaged_policies_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let config = TrainConfig { epochs: 1, ..small_config() };
    demos_and_policy(dir.path(), 4, &PauseConfig::off(), &config);
    let policy = Policy::load(&dir.path().join("policy")).unwrap();
    let aloha = make_task("aloha-transfer-cube", None).unwrap();
    let err = policy.check_task(aloha.spec()).unwrap_err().to_string();
    assert!(
        err.ends_with("the policy is peg-slot obs [17] -> action [4] but the task is aloha-transfer-cube obs [35] -> action [14]"),
        "{err}"
    );

    let meta = dir.path().join("policy/policy.json");
    let text = std::fs::read_to_string(&meta).unwrap().replace("\"chunk\": 10", "\"chunk\": 11");
    std::fs::write(&meta, text).unwrap();
    let err = Policy::load(&dir.path().join("policy")).unwrap_err().to_string();
    assert!(
        err.contains(
            "policy.pt: forward gives shape [1, 2, 10, 4]; the contract (policy.json) says [1, 2, 11, 4] (Laplace \
             location and log scale) or [1, 11, 4] (actions only)"
        ),
        "{err}"
    );
}

/// Training on nothing, or on episodes of another task, is a clear error.
#[test]
fn bad_training_data_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut task = make_task("peg-slot", None).unwrap();
    let select = RolloutConfig::open_loop(20);
    let err = train_bc(task.as_mut(), &[], &TrainConfig::default(), &select, dir.path(), &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap_err();
    assert_eq!(err.to_string(), "training: no episodes to train on");
}

/// Episodes with the names they are recorded under.
type Named = Vec<(String, Episode)>;

/// 12 paused demos and a policy trained on them, with the demos split into
/// successes and "failures": the last 6 demos with their outcome flipped, real
/// episodes whose pauses are idle segments, standing in for failed rollouts that idle.
fn preference_fixture(dir: &Path) -> (Named, Named) {
    let config = TrainConfig { epochs: 3, ..small_config() };
    let (episodes, _) =
        demos_and_policy(dir, 12, &PauseConfig { probability: 1.0, ..PauseConfig::teleop() }, &config);
    let (good, bad) = episodes.split_at(6);
    let failed = bad
        .iter()
        .map(|(name, e)| {
            let mut e = e.clone();
            e.meta.success = false;
            (format!("failed-{name}"), e)
        })
        .collect();
    (good.to_vec(), failed)
}

/// Pauses jitter by ~0.3 mm a step: idle under 2 mm for more than 8 steps.
fn pmpo(alpha: f64, beta: f64) -> Recipe {
    Recipe::Pmpo {
        alpha,
        beta,
        window: 20,
        reject_cap: 5.0,
        redetect: Some(Redetect { epsilon: 2e-3, t: 8 }),
    }
}

/// A fine-tune on the rollouts alone, every epoch run (no held-out set).
pub(crate) fn config(recipe: Recipe) -> FineTuneConfig {
    FineTuneConfig {
        recipe,
        epochs: 2,
        batch: 64,
        lr: 1e-3,
        seed: 3,
        data: RoundData::Rollouts,
        demo_share: 0.5,
        init: Init::Parent,
        kl: 0.0,
        val_fraction: 0.0,
        patience: 2,
        select_trials: 0,
        select_every: 1,
    }
}

/// A fine-tune of `parent` on `data` alone (no demos, no selection rollouts) into `out`.
fn tune(
    parent: &Path,
    data: &[(String, Episode)],
    config: &FineTuneConfig,
    out: &Path,
) -> worker::Result<FineTuneReport> {
    fine_tune(parent, data, &[], config, None, out, &mut |_, _| ControlFlow::Continue(()))
}

/// PMPO with alpha = 1 and beta = 0 is BC on the successes: the same weights, bit for
/// bit, from the same data, even though PMPO also sees rejected samples.
#[test]
fn pmpo_with_alpha_one_and_beta_zero_is_bc_on_successes() {
    let dir = tempfile::tempdir().unwrap();
    let (good, failed) = preference_fixture(dir.path());
    let data: Vec<(String, Episode)> = good.into_iter().chain(failed).collect();
    let parent = dir.path().join("policy");
    let bc = tune(&parent, &data, &config(Recipe::Bc), &dir.path().join("bc")).unwrap();
    let pm = tune(&parent, &data, &config(pmpo(1.0, 0.0)), &dir.path().join("pmpo")).unwrap();
    assert!(pm.rejected > 0, "the failed episodes should contain idling");
    assert_eq!(bc.accepted, pm.accepted);
    let weights = |d: &str| std::fs::read(dir.path().join(d).join("weights.safetensors")).unwrap();
    assert!(weights("bc") == weights("pmpo"), "alpha 1, beta 0 must train exactly like BC on successes");
    let meta = Policy::load(&dir.path().join("pmpo")).unwrap().meta;
    assert_eq!(meta.parent.as_deref(), Some(Policy::load(&parent).unwrap().id()));
}

/// On rejected samples alone PMPO lowers their likelihood, and a larger beta keeps
/// the fine-tuned policy closer (in KL) to the one it started from.
#[test]
fn pmpo_pushes_rejected_samples_down_and_beta_holds_it_back() {
    let dir = tempfile::tempdir().unwrap();
    let (_, data) = preference_fixture(dir.path());
    let parent = dir.path().join("policy");
    let free = tune(&parent, &data, &config(pmpo(0.9, 0.0)), &dir.path().join("free")).unwrap();
    assert_eq!(free.accepted, 0);
    let (before, after) = free.rejected_nll.unwrap();
    assert!(after > before, "rejected NLL {before} -> {after}: their likelihood should fall");
    let held = tune(&parent, &data, &config(pmpo(0.9, 3.0)), &dir.path().join("held")).unwrap();
    assert!(
        held.kl_to_reference < free.kl_to_reference,
        "KL to the reference: beta 3 {} vs beta 0 {}",
        held.kl_to_reference,
        free.kl_to_reference
    );
}

/// With selection rollouts a fine-tune rolls the parent out first (epoch 0), then each
/// epoch's weights, from the same held-out start states; it keeps the parent unless a
/// checkpoint did significantly better (the rule is unit-tested in core), and the
/// saved policy, rolled out again from
/// those states, has exactly the successes recorded for it. It stops after `patience`
/// evaluations without a better one. Nothing here depends on how good the policy is.
#[test]
fn a_fine_tune_keeps_what_its_selection_rollouts_measured() {
    let dir = tempfile::tempdir().unwrap();
    let (good, _) = preference_fixture(dir.path());
    let parent = dir.path().join("policy");
    let mut task = make_task("peg-slot", None).unwrap();
    let rollout_config = RolloutConfig { max_steps: Some(80), ..RolloutConfig::open_loop(5) };
    for patience in [0, 1] {
        let config = FineTuneConfig { epochs: 3, select_trials: 5, patience, ..config(Recipe::Bc) };
        let out = dir.path().join(format!("tuned-{patience}"));
        let report = fine_tune(
            &parent,
            &good,
            &[],
            &config,
            Some((task.as_mut(), &rollout_config)),
            &out,
            &mut |_, _| ControlFlow::Continue(()),
        )
        .unwrap();
        let epochs: Vec<u32> = report.checkpoints.iter().map(|c| c.epoch).collect();
        let kept = epochs.iter().position(|&e| e as usize == report.kept_epoch).unwrap();
        assert_eq!(report.kept_epoch, epochs[kept] as usize, "{:?}", report.checkpoints);
        match patience {
            0 => assert_eq!(epochs, [0, 1, 2, 3], "patience 0 runs every epoch"),
            _ => assert!(
                epochs.len() == 4 || epochs.len() - 1 - kept == 1,
                "stops one evaluation after the best: {:?}",
                report.checkpoints
            ),
        }
        assert_eq!(report.losses.len(), epochs.len() - 1);
        let tuned = Policy::load(&out).unwrap();
        let again = (0..5)
            .filter(|&i| {
                let seed = worker::policy::select::select_seed(i);
                rollout(task.as_mut(), &tuned, seed, &rollout_config).unwrap().meta.success
            })
            .count();
        assert_eq!(
            again as u32, report.checkpoints[kept].successes,
            "the kept weights are the measured ones"
        );
        let selection = &tuned.meta.recipe["selection"];
        assert_eq!(selection["selected"]["epoch"], epochs[kept], "{selection}");
        assert_eq!(selection["checkpoints"].as_array().unwrap().len(), epochs.len());
        assert!(!out.join(".candidate").exists(), "the candidate scratch is removed");
    }
}

/// Fine-tuning on nothing usable, or on data with NaN, is a clear error.
#[test]
fn fine_tuning_refuses_empty_and_nan_data() {
    let dir = tempfile::tempdir().unwrap();
    let (mut data, _) = preference_fixture(dir.path());
    let parent = dir.path().join("policy");
    let err = tune(&parent, &[], &config(pmpo(0.9, 0.3)), &dir.path().join("x")).unwrap_err();
    assert_eq!(
        err.to_string(),
        "training: nothing to fine-tune on: 0 episodes, none successful and no idle segment in the failed ones"
    );
    data[0].1.steps[3].observation[0] = f64::NAN;
    let err = tune(&parent, &data, &config(Recipe::Bc), &dir.path().join("y")).unwrap_err();
    let name = data[0].0.clone();
    assert_eq!(err.to_string(), format!("training: {name}: step 3 has a NaN or infinite value"));
}

/// The Python-scripted fixture (tests/fixtures/scripted-policy, made by its
/// make_policy.py) loads under the contract, rolls out with chunking, and fine-tunes
/// through TrainableCModule: BC on demos lowers its NLL on them, and the new artifact
/// reloads, records its parent and predicts differently.
#[test]
fn python_scripted_policy_runs_and_fine_tunes() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/scripted-policy");
    let policy = Policy::load(&fixture).unwrap();
    let mut task = make_task("peg-slot", None).unwrap();
    let rollout_config = RolloutConfig { max_steps: Some(60), ..RolloutConfig::open_loop(5) };
    let episode = rollout(task.as_mut(), &policy, 1, &rollout_config).unwrap();
    assert_eq!(episode.steps.len(), 60);
    assert_eq!(episode.meta.policy, policy.id());

    let dir = tempfile::tempdir().unwrap();
    let (demos, _) =
        demos_and_policy(dir.path(), 4, &PauseConfig::off(), &TrainConfig { epochs: 1, ..small_config() });
    let out = dir.path().join("tuned");
    let config = FineTuneConfig { epochs: 3, seed: 0, ..config(Recipe::Bc) };
    let report = tune(&fixture, &demos, &config, &out).unwrap();
    assert!(report.losses.last().unwrap() < report.losses.first().unwrap(), "{:?}", report.losses);
    let tuned = Policy::load(&out).unwrap();
    assert_eq!(tuned.meta.parent.as_deref(), Some(policy.id()));
    let obs = &demos[0].1.steps[0].observation;
    assert_ne!(tuned.predict(obs).unwrap(), policy.predict(obs).unwrap());
}

/// Crafted episodes are errors that name the file, not aborts: metadata claiming
/// 4294967295 steps (the count was an allocation size, and aborted `train`,
/// `finetune` and `report`), and a fine-tune on episodes whose observations have
/// other dimensions than the policy's (it panicked; training checked, fine-tuning not).
#[test]
fn crafted_episodes_are_errors_not_aborts() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/scripted-policy");
    let policy = Policy::load(&fixture).unwrap();
    let mut task = make_task("peg-slot", None).unwrap();
    let rollout_config = RolloutConfig { max_steps: Some(20), ..RolloutConfig::open_loop(5) };
    let mut episode = rollout(task.as_mut(), &policy, 1, &rollout_config).unwrap();

    let mut lying = episode.clone();
    lying.meta.steps = u32::MAX;
    let mut bytes = std::io::Cursor::new(Vec::new());
    worker::episode_file::write_to(&mut bytes, Path::new("lying.mcap"), &lying).unwrap();
    let err = worker::episode_file::read_from(&bytes.into_inner(), Path::new("lying.mcap"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("lying.mcap") && err.contains("metadata says 4294967295 steps, the file has 20"),
        "{err}"
    );

    episode.meta.success = true;
    for step in &mut episode.steps {
        step.observation.truncate(3);
    }
    let dir = tempfile::tempdir().unwrap();
    let err = tune(&fixture, &[("short.mcap".into(), episode)], &config(Recipe::Bc), &dir.path().join("out"))
        .unwrap_err()
        .to_string();
    assert_eq!(
        err,
        "training: short.mcap: step 0 has observation [3] and action [4], the policy has [17] and [4]"
    );
}

/// A module libtorch cannot load is an error of one line that names the file (it
/// carried libtorch's ~20-line C++ backtrace).
#[test]
fn an_unloadable_module_is_a_one_line_error() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/scripted-policy");
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(fixture.join("policy.json"), dir.path().join("policy.json")).unwrap();
    std::fs::write(dir.path().join("policy.pt"), b"not a TorchScript archive").unwrap();
    let err = Policy::load(dir.path()).unwrap_err().to_string();
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.starts_with(&format!("{}: ", dir.path().join("policy.pt").display())), "{err}");
}

/// Trainings running side by side in one process (a worker's slots) give the same
/// policies as each alone: libtorch's initialisers share one global generator, and a
/// training's seeding and first draws used to interleave with the other's (a resumed
/// pipeline then trained a different pause-filtered policy than the uninterrupted one).
#[test]
fn concurrent_trainings_give_the_same_policies_as_alone() {
    let dir = tempfile::tempdir().unwrap();
    let config = TrainConfig { epochs: 1, hidden: vec![32], ..small_config() };
    let (episodes, _) = demos_and_policy(dir.path(), 6, &PauseConfig::off(), &config);
    let train = |seed: u64, out: &Path, start: Option<&std::sync::Barrier>| {
        let mut task = make_task("peg-slot", None).unwrap();
        let config = TrainConfig { seed, ..config.clone() };
        let select = RolloutConfig::open_loop(5);
        // Released together, so that the trainings' first steps (seeding, the network
        // and its average built) overlap, as two jobs leased at once do.
        if let Some(start) = start {
            start.wait();
        }
        train_bc(task.as_mut(), &episodes, &config, &select, out, &mut |_| ControlFlow::Continue(()))
            .unwrap()
            .id
    };
    let n = 4;
    let alone: Vec<String> = (0..n).map(|s| train(s, &dir.path().join(format!("alone-{s}")), None)).collect();
    for round in 0..5 {
        let start = std::sync::Barrier::new(n as usize);
        let together: Vec<String> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..n)
                .map(|s| {
                    let out = dir.path().join(format!("together-{round}-{s}"));
                    let (train, start) = (&train, &start);
                    scope.spawn(move || train(s, &out, Some(start)))
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(together, alone, "round {round}");
    }
}

/// A small ACT: the slim network's structure at a test's size.
fn small_act() -> TrainConfig {
    TrainConfig {
        chunk: 10,
        epochs: 3,
        batch: 32,
        lr: 1e-3,
        warmup_steps: 10,
        select_trials: 2,
        select_every: 1,
        act: Some(ActConfig {
            d_model: 32,
            heads: 4,
            ff: 64,
            vae_layers: 1,
            enc_layers: 1,
            dec_layers: 1,
            latent: 8,
            ..ActConfig::default()
        }),
        ..TrainConfig::of(Model::Act)
    }
}

/// ACT end to end on real paused demos: training lowers the held-out NLL and rolls a
/// checkpoint out after every epoch; the artifact is an ordinary policy (a Laplace
/// head, recorded as ACT) whose traced module is the network rebuilt from its weights,
/// at any batch; the same seed trains the same bits (its noise comes from flywheel's
/// rng, not libtorch's generator) and another seed other ones; and BC and PMPO
/// fine-tune it into a policy that names its parent.
#[test]
fn act_trains_reloads_and_fine_tunes() {
    let dir = tempfile::tempdir().unwrap();
    let paused = PauseConfig { probability: 1.0, ..PauseConfig::teleop() };
    let (episodes, report) = demos_and_policy(dir.path(), 12, &paused, &small_act());
    let first = report.epochs.first().unwrap().val_loss.unwrap();
    let last = report.epochs.last().unwrap().val_loss.unwrap();
    assert!(last < first, "validation NLL {first} -> {last}");
    let evaluated: Vec<u32> = report.checkpoints.iter().map(|c| c.epoch).collect();
    assert_eq!(evaluated, [1, 2, 3]);

    let path = dir.path().join("policy");
    let policy = Policy::load(&path).unwrap();
    assert_eq!(policy.id(), report.id);
    assert!(policy.has_distribution());
    let arch = policy.meta.arch().unwrap();
    assert!(matches!(&arch, Arch::Act(shape) if shape.sizes.d_model == 32 && shape.chunk == 10), "{arch:?}");
    let recorded: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path.join("policy.json")).unwrap()).unwrap();
    assert_eq!(recorded["source"]["kind"], "act");
    assert_eq!(recorded["recipe"]["bc"]["act"]["latent"], 8);

    let mut vs = nn::VarStore::new(tch::Device::Cpu);
    let net = Network::new(&vs.root(), &arch);
    vs.load(path.join("weights.safetensors")).unwrap();
    tch::manual_seed(11);
    let obs = tch::Tensor::randn([5, policy.meta.obs_dim as i64], (tch::Kind::Float, tch::Device::Cpu));
    let built = tch::no_grad(|| net.forward(&obs));
    let module = tch::CModule::load(path.join("policy.pt")).unwrap();
    let traced = tch::no_grad(|| module.forward_ts(&[&obs])).unwrap();
    assert_eq!(traced.size(), [5, 2, 10, 4]);
    let gap = (&built - &traced).abs().max().double_value(&[]);
    assert!(gap < 1e-5, "traced module vs rebuilt network: {gap}");

    let retrain = |seed: u64, out: &str| {
        let mut task = make_task("peg-slot", None).unwrap();
        let config = TrainConfig { seed, ..small_act() };
        let select = RolloutConfig::open_loop(5);
        train_bc(task.as_mut(), &episodes, &config, &select, &dir.path().join(out), &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap()
        .id
    };
    assert_eq!(retrain(0, "again"), report.id, "the same seed trains the same bits");
    assert_ne!(retrain(1, "other"), report.id);

    // Rollouts of the policy, and fine-tunes on them: successes are imitated (BC), and
    // PMPO also pushes down the windows into idling of the failed ones.
    let mut task = make_task("peg-slot", None).unwrap();
    let rollout_config = RolloutConfig::open_loop(5);
    let mut data: Named = (0..6)
        .map(|i| (format!("r{i}"), rollout(task.as_mut(), &policy, 100 + i, &rollout_config).unwrap()))
        .collect();
    // Two paused demos as failures that idle, whatever the tiny policy achieved.
    for (name, demo) in episodes.iter().take(2) {
        let mut failed = demo.clone();
        failed.meta.success = false;
        data.push((format!("failed-{name}"), failed));
    }
    data.extend(episodes.iter().skip(2).take(2).cloned());
    for (recipe, out) in [(Recipe::Bc, "bc"), (pmpo(0.9, 0.3), "pmpo")] {
        let tuned = tune(&path, &data, &config(recipe), &dir.path().join(out)).unwrap();
        assert!(tuned.accepted > 0);
        let child = Policy::load(&dir.path().join(out)).unwrap();
        assert_eq!(child.meta.parent.as_deref(), Some(policy.id()));
        assert!(matches!(child.meta.arch(), Some(Arch::Act(_))));
        if out == "pmpo" {
            assert!(tuned.rejected > 0, "the paused failures idle");
        }
    }
}
