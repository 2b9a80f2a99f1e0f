//! `flywheel export` end to end: real demonstrations and real PIP rollouts of the
//! shipped policy (MuJoCo, libtorch) written as LeRobot v3.0 datasets and read back by
//! pyarrow alone (`tests/peers/lerobot_parquet.py`, the setup's venv), which checks the
//! files against LeRobot's loading rules; every frame it reads is the episode's step.
//! LeRobot's own loader is `scripts/lerobot-check.sh`'s (it needs torch).

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use worker::episode_file::read_episode;

use crate::support::{flywheel_bin, venv_python};

#[track_caller]
fn flywheel(args: &[&str]) -> String {
    let out = Command::new(flywheel_bin()).args(args).output().unwrap();
    assert!(out.status.success(), "flywheel {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// `flywheel train` on the episodes in `demos` with a tiny BC recipe (the one
/// `a_spec_trains_on_recorded_demonstrations` writes as `[train.base]`) into `out`.
fn train_tiny(demos: &Path, out: &Path) -> String {
    let mut args = vec!["train", "--demos", demos.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend([
        "--epochs",
        "2",
        "--hidden",
        "32,32",
        "--batch",
        "64",
        "--select-trials",
        "0",
        "--warmup-steps",
        "5",
    ]);
    flywheel(&args)
}

/// What pyarrow read of the dataset at `root`, after its checks passed.
fn read_back(root: &Path) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/lerobot_parquet.py");
    let out = Command::new(venv_python()).arg(&script).arg(root).output().unwrap();
    assert!(out.status.success(), "{}: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The f32 a float became in the dataset, as pyarrow gives it back (null for NaN).
fn f32_json(x: f64) -> Value {
    let x = x as f32;
    if x.is_nan() { Value::Null } else { serde_json::json!(f64::from(x)) }
}

fn list(v: &[f64]) -> Value {
    Value::Array(v.iter().map(|&x| f32_json(x)).collect())
}

/// Every frame of the dataset is its episode's step, in order, with the episode's
/// labels; the files hold the episodes of `dir` in file-name order.
fn check_frames(dir: &Path, read: &Value, task: &str) {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    let frames = &read["frames"];
    let column = |key: &str, row: usize| frames[key][row].clone();
    let mut row = 0;
    for (e_index, path) in names.iter().enumerate() {
        let episode = read_episode(path).unwrap();
        let last = episode.steps.len() - 1;
        assert_eq!(read["episodes"]["length"][e_index], episode.steps.len());
        assert_eq!(read["episodes"]["flywheel/success"][e_index], episode.meta.success);
        assert_eq!(read["episodes"]["flywheel/strategy"][e_index], episode.meta.strategy.as_str());
        assert_eq!(read["episodes"]["flywheel/seed"][e_index], episode.meta.seed);
        assert_eq!(read["episodes"]["flywheel/source"][e_index], path.file_name().unwrap().to_str().unwrap());
        for (k, s) in episode.steps.iter().enumerate() {
            let at = format!("{} step {k}", path.display());
            assert_eq!(column("observation.state", row), list(&s.observation), "{at}");
            assert_eq!(column("action", row), list(&s.action), "{at}");
            assert_eq!(column("flywheel.joints", row), list(&s.joints), "{at}");
            assert_eq!(column("next.reward", row), f32_json(f64::from(s.reward_stage)), "{at}");
            assert_eq!(column("flywheel.reward_stage", row), s.reward_stage, "{at}");
            assert_eq!(column("flywheel.idle", row), s.idle, "{at}");
            assert_eq!(column("flywheel.perturbed", row), s.perturbed, "{at}");
            assert_eq!(column("flywheel.paused", row), s.paused, "{at}");
            assert_eq!(column("next.done", row), k == last, "{at}");
            assert_eq!(column("next.success", row), k == last && episode.meta.success, "{at}");
            if frames.get("flywheel.predicted_action").is_some() {
                let predicted = s.predicted_action.clone().unwrap_or_else(|| vec![f64::NAN; s.action.len()]);
                assert_eq!(column("flywheel.predicted_action", row), list(&predicted), "{at}");
                let std: Vec<f64> = if s.coordinate_variance.is_empty() {
                    vec![f64::NAN; s.action.len()]
                } else {
                    s.coordinate_variance.iter().map(|v| v.sqrt()).collect()
                };
                assert_eq!(column("flywheel.action_std", row), list(&std), "{at}");
            }
            assert_eq!(
                (column("frame_index", row), column("episode_index", row)),
                (k.into(), e_index.into())
            );
            row += 1;
        }
    }
    assert_eq!(read["info"]["total_frames"], row);
    assert_eq!(read["tasks"], serde_json::json!([task]));
}

/// Demonstrations (scripted, paused) and PIP rollouts of the shipped policy, each
/// exported and read back whole; the rollouts carry the policy's predictions and
/// scales, the demos do not declare them; an existing dataset is not overwritten, and
/// `--outcome` keeps only the episodes asked for.
#[test]
fn demos_and_rollouts_export_as_lerobot_datasets() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    flywheel(&["demos", "--episodes", "3", "--seed", "4", "--out", &path("demos")]);
    let policy = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policies/peg-slot-bc");
    flywheel(&[
        "rollout",
        "--policy",
        policy.to_str().unwrap(),
        "--strategy",
        "pip",
        "--episodes",
        "4",
        "--seed",
        "3",
        "--out",
        &path("rollouts"),
    ]);
    let said =
        flywheel(&["export", &path("demos"), "--out", &path("demos-lerobot"), "--task", "insert the peg"]);
    assert!(said.starts_with("exported 3 episodes ("), "{said}");
    let demos = read_back(&dir.path().join("demos-lerobot"));
    check_frames(&dir.path().join("demos"), &demos, "insert the peg");
    assert!(demos["info"]["features"].get("flywheel.predicted_action").is_none(), "{}", demos["info"]);
    assert!(
        demos["frames"]["flywheel.paused"].as_array().unwrap().contains(&Value::Bool(true)),
        "the demos pause"
    );

    flywheel(&["export", &path("rollouts"), "--out", &path("rollouts-lerobot")]);
    let rollouts = read_back(&dir.path().join("rollouts-lerobot"));
    check_frames(&dir.path().join("rollouts"), &rollouts, "peg-slot");
    assert_eq!(rollouts["info"]["fps"], 50);
    assert_eq!(
        rollouts["info"]["features"]["action"]["names"],
        serde_json::json!(["x", "y", "z", "gripper"])
    );

    let out = Command::new(flywheel_bin())
        .args(["export", &path("rollouts"), "--out", &path("rollouts-lerobot")])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("exists and is not empty"), "{stderr}");
    // The outcome of the first rollout, whichever it is, so that some episode matches.
    let outcomes: Vec<bool> = rollouts["episodes"]["flywheel/success"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_bool().unwrap())
        .collect();
    let outcome = if outcomes[0] { "success" } else { "failure" };
    let kept = outcomes.iter().filter(|&&s| s == outcomes[0]).count();
    let said = flywheel(&["export", &path("rollouts"), "--out", &path("some"), "--outcome", outcome]);
    assert!(said.starts_with(&format!("exported {kept} episodes")), "{said}");
    let some = read_back(&dir.path().join("some"));
    assert!(some["episodes"]["flywheel/success"].as_array().unwrap().iter().all(|s| *s == outcomes[0]));
}

/// An experiment's kept episodes, through the embedded coordinator: a spec keeping all
/// of 6 trials per arm exports the arm and round asked for, named by arm, round and
/// trial, in trial order, and an arm it lacks is named with the arms it has.
#[test]
fn an_experiments_kept_episodes_export_by_arm() {
    let dir = tempfile::tempdir().unwrap();
    let policy = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policies/peg-slot-bc");
    let spec = dir.path().join("keep.toml");
    std::fs::write(
        &spec,
        format!(
            "name = \"keep\"\ntask = \"peg-slot\"\nseed = 8\ntrials = 6\nbatch = 3\nkeep = \"all\"\n\
             [policies]\nbc = \"{}\"\n\
             [[arms]]\nname = \"base\"\npolicy = \"bc\"\nstrategy = {{ name = \"base\" }}\n\
             [[arms]]\nname = \"pip\"\npolicy = \"bc\"\nstrategy = {{ name = \"pip\" }}\n",
            policy.display()
        ),
    )
    .unwrap();
    let data = dir.path().join("data");
    let out = crate::pipeline::run(&data, &spec, &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let dataset = dir.path().join("pip-lerobot");
    let data_arg = data.to_str().unwrap();
    let dataset_arg = dataset.to_str().unwrap();
    let said = flywheel(&[
        "--data-dir",
        data_arg,
        "export",
        "--experiment",
        "keep",
        "--arm",
        "pip",
        "--out",
        dataset_arg,
    ]);
    assert!(said.starts_with("exported 6 episodes"), "{said}");
    let read = read_back(&dataset);
    let sources: Vec<String> = (0..6).map(|t| format!("pip-r0-t{t:05}.mcap")).collect();
    assert_eq!(read["episodes"]["flywheel/source"], serde_json::json!(sources));
    assert!(read["episodes"]["flywheel/strategy"].as_array().unwrap().iter().all(|s| s == "pip"));
    let out = Command::new(flywheel_bin())
        .args(["--data-dir", data_arg, "export", "--experiment", "keep", "--arm", "rnd", "--out"])
        .arg(dir.path().join("none"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("no arm \"rnd\" (its arms: base, pip)"), "{stderr}");
}

/// Demonstrations exported (float64) and imported back train the same policy, bit for
/// bit and by id, as the originals; a float32 export imports and trains too; a dataset
/// that does not fit the task is refused naming the file, the feature and the value.
#[test]
fn exported_demos_imported_back_train_the_same_policy() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    flywheel(&["demos", "--episodes", "6", "--seed", "2", "--out", &path("demos")]);
    flywheel(&["export", &path("demos"), "--out", &path("ds64"), "--float64"]);
    let said = flywheel(&["import", &path("ds64"), "--out", &path("back")]);
    assert!(said.starts_with("imported 6 episodes (6 successful, "), "{said}");
    let train = |demos: &str, out: &str| train_tiny(&dir.path().join(demos), &dir.path().join(out));
    let (original, back) = (train("demos", "p-original"), train("back", "p-back"));
    let id = |said: &str| said.split_whitespace().nth(1).unwrap().to_owned();
    assert_eq!(id(&original), id(&back), "{original}\n{back}");
    for file in ["weights.safetensors", "policy.json"] {
        let bytes = |p: &str| std::fs::read(dir.path().join(p).join(file)).unwrap();
        assert!(bytes("p-original") == bytes("p-back"), "{file} differs");
    }
    flywheel(&["export", &path("demos"), "--out", &path("ds32")]);
    flywheel(&["import", &path("ds32"), "--out", &path("back32")]);
    assert!(train("back32", "p-back32").starts_with("policy "));

    // A state split over two features (joints, then the rest, as LeRobot datasets keep
    // `observation.environment_state` apart) composes back with --state A,B.
    let split = r#"
import json, sys
from pathlib import Path
import pyarrow as pa, pyarrow.parquet as pq
root = Path(sys.argv[1])
info = json.loads((root / "meta/info.json").read_text())
n = info["features"]["observation.state"]["shape"][0]
for path in (root / "data").glob("chunk-*/file-*.parquet"):
    t = pq.read_table(path)
    rows = t.column("observation.state").to_pylist()
    head = pa.array([r[:4] for r in rows], pa.list_(pa.float64(), 4))
    tail = pa.array([r[4:] for r in rows], pa.list_(pa.float64(), n - 4))
    i = t.schema.get_field_index("observation.state")
    t = t.set_column(i, "observation.state", head).append_column("observation.environment_state", tail)
    pq.write_table(t, path)
info["features"]["observation.state"]["shape"] = [4]
info["features"]["observation.environment_state"] = {"dtype": "float64", "shape": [n - 4], "names": None}
(root / "meta/info.json").write_text(json.dumps(info))
"#;
    flywheel(&["export", &path("demos"), "--out", &path("split"), "--float64"]);
    let out = Command::new(venv_python()).args(["-c", split, &path("split")]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let state = "observation.state,observation.environment_state";
    flywheel(&["import", &path("split"), "--out", &path("composed"), "--state", state]);
    for file in std::fs::read_dir(dir.path().join("back")).unwrap() {
        let name = file.unwrap().file_name();
        let (a, b) = (dir.path().join("back").join(&name), dir.path().join("composed").join(&name));
        assert_eq!(read_episode(&a).unwrap().steps, read_episode(&b).unwrap().steps, "{name:?}");
    }

    let refused = |args: &[&str]| {
        let out = Command::new(flywheel_bin()).args(args).output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let info = dir.path().join("ds32/meta/info.json");
    let e = refused(&[
        "import",
        &path("ds32"),
        "--out",
        &path("x"),
        "--action",
        "flywheel.joints",
        "--state",
        "action",
    ]);
    assert!(
        e.contains("meta/info.json: action: float32 of shape [4], but task peg-slot observes 17 floats"),
        "{e}"
    );
    let e = refused(&["import", &path("split"), "--out", &path("z"), "--state", "observation.state"]);
    assert!(
        e.contains("observation.state: float64 of shape [4], but task peg-slot observes 17 floats"),
        "{e}"
    );
    let e = refused(&[
        "import",
        &path("split"),
        "--out",
        &path("z"),
        "--state",
        &format!("{state},observation.state"),
    ]);
    assert!(
        e.contains(
            "observation.state + observation.environment_state + observation.state: 4 + 13 + 4 = 21 floats, but \
             task peg-slot observes 17 floats"
        ),
        "{e}"
    );
    let text = std::fs::read_to_string(&info).unwrap().replace("\"fps\": 50", "\"fps\": 30");
    std::fs::write(&info, text).unwrap();
    let e = refused(&["import", &path("ds32"), "--out", &path("y")]);
    assert!(e.contains("meta/info.json: fps 30, but task peg-slot runs at 50 Hz"), "{e}");
}

/// `[demos] from`: a spec trains on recorded demonstrations, a directory of MCAP
/// episodes or a LeRobot dataset, with no demo stage; both train the weights
/// `flywheel train --demos` trains on the same episodes, bit for bit; a source that is
/// missing or holds nothing to learn from is refused naming the spec's line, before a
/// database exists.
#[test]
fn a_spec_trains_on_recorded_demonstrations() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    flywheel(&["demos", "--episodes", "6", "--seed", "2", "--out", &path("demos")]);
    flywheel(&["export", &path("demos"), "--out", &path("ds64"), "--float64"]);
    let spec_of = |from: &str| {
        format!(
            "name = \"recorded\"\ntask = \"peg-slot\"\nseed = 8\ntrials = 2\nbatch = 2\nmax_steps = 60\n\
             [demos]\nfrom = \"{from}\"\n\
             [train.base]\nepochs = 2\nhidden = [32, 32]\nbatch = 64\nselect_trials = 0\nwarmup_steps = 5\n\
             [[arms]]\nname = \"base\"\npolicy = \"base\"\nstrategy = {{ name = \"base\" }}\n"
        )
    };
    let weights = |bundle: &[u8]| {
        let files = flywheel_core::bundle::unpack(bundle).unwrap();
        files.into_iter().find(|(name, _)| name == "weights.safetensors").unwrap().1
    };
    let mut trained = Vec::new();
    for from in ["demos", "ds64"] {
        let spec = dir.path().join(format!("{from}.toml"));
        std::fs::write(&spec, spec_of(from)).unwrap();
        let data = dir.path().join(format!("data-{from}"));
        let out = crate::pipeline::run(&data, &spec, &[]);
        let results = crate::pipeline::results_of(&out);
        assert_eq!(results.state, "done");
        let stages: Vec<&str> = results.policies.iter().map(|(stage, _)| stage.as_str()).collect();
        assert_eq!(stages, ["train base"], "{from}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!stderr.contains("demos 0"), "no demo stage ran: {stderr}");
        let hash = &results.policies[0].1;
        trained.push(weights(&std::fs::read(data.join("artifacts").join(hash)).unwrap()));
    }
    assert!(trained[0] == trained[1], "a LeRobot dataset trains as its MCAP episodes do");
    train_tiny(&dir.path().join("demos"), &dir.path().join("by-hand"));
    let by_hand = std::fs::read(dir.path().join("by-hand/weights.safetensors")).unwrap();
    assert!(trained[0] == by_hand, "the spec's training is flywheel train's");

    std::fs::create_dir(dir.path().join("empty")).unwrap();
    for (from, says) in [
        ("missing", "missing: cannot list episodes"),
        ("empty", "empty: no successful demonstrations among 0 episodes"),
    ] {
        let spec = dir.path().join(format!("{from}.toml"));
        std::fs::write(&spec, spec_of(from)).unwrap();
        let data = dir.path().join(format!("data-{from}"));
        let out = crate::pipeline::run(&data, &spec, &[]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{from}");
        assert!(stderr.contains(&format!("{from}.toml:8:8: demos.from = \"{from}\"")), "{stderr}");
        assert!(stderr.contains(says), "{stderr}");
        assert!(!data.join("flywheel.db").exists(), "{from}: a refused spec made a database");
    }
}

/// Camera frames: demos rendered at every step export with an `image` feature whose
/// every frame (read back by pyarrow, its PNG checked for size) is the episode's frame
/// of that step, and whose stats are per channel; imported back, the episodes have
/// the same frames, so exporting them again writes the same data file. Demos rendered
/// every 5 steps are refused by name, and export with `--no-images`.
#[test]
fn rendered_demos_export_their_frames_as_images_and_import_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    let render = ["--render", "--render-size", "32x24"];
    flywheel(
        &[
            &["demos", "--episodes", "2", "--seed", "5", "--out", &path("demos"), "--render-every", "1"],
            &render[..],
        ]
        .concat(),
    );
    flywheel(&["export", &path("demos"), "--out", &path("ds"), "--float64"]);
    let read = read_back(&dir.path().join("ds"));
    let key = "observation.images.overview";
    assert_eq!(
        read["info"]["features"][key],
        serde_json::json!({"dtype": "image", "shape": [24, 32, 3], "names": ["height", "width", "channels"]})
    );
    let mut names: Vec<PathBuf> =
        std::fs::read_dir(dir.path().join("demos")).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    let mut want = Vec::new();
    for name in &names {
        let episode = read_episode(name).unwrap();
        assert_eq!(episode.frames.len(), episode.steps.len(), "a frame with every step's observation");
        for (k, frame) in episode.frames.iter().enumerate() {
            assert_eq!(frame.step as usize, k);
            want.push(Value::String(flywheel_core::bundle::sha256_hex(&frame.data)));
        }
    }
    assert_eq!(read["frames"][key], Value::Array(want));
    let stats = &read_json(&dir.path().join("ds/meta/stats.json"))[key];
    assert_eq!(stats["count"], serde_json::json!([read["info"]["total_frames"]]));

    flywheel(&["import", &path("ds"), "--out", &path("back")]);
    for name in &names {
        let (a, b) = (
            read_episode(name).unwrap(),
            read_episode(&dir.path().join("back").join(name.file_name().unwrap())).unwrap(),
        );
        assert_eq!((a.steps, a.frames), (b.steps, b.frames), "{}", name.display());
    }
    flywheel(&["export", &path("back"), "--out", &path("again"), "--float64"]);
    let data =
        |root: &str| std::fs::read(dir.path().join(root).join("data/chunk-000/file-000.parquet")).unwrap();
    assert!(data("ds") == data("again"), "the imported episodes export as the originals did");

    flywheel(
        &[
            &["demos", "--episodes", "1", "--seed", "5", "--out", &path("sparse"), "--render-every", "5"],
            &render[..],
        ]
        .concat(),
    );
    let out =
        Command::new(flywheel_bin()).args(["export", &path("sparse"), "--out", &path("s")]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("camera \"overview\" has frames at "), "{stderr}");
    assert!(stderr.contains("--render-every 1, or export with --no-images"), "{stderr}");
    flywheel(&["export", &path("sparse"), "--out", &path("s"), "--no-images"]);
    assert!(read_back(&dir.path().join("s"))["info"]["features"].get(key).is_none());
}
