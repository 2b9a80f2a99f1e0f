//! LeRobot v3.0 datasets as plain data: flywheel's episodes as the frames, features,
//! per-episode records, `meta/info.json` and `meta/stats.json` of a dataset that
//! LeRobot's `LeRobotDataset(repo_id, root=DIR)` loads. The parquet files are written by
//! the shell (`flywheel export`); everything they hold is decided here.
//!
//! The layout and rules are LeRobot's (lerobot v0.4.4, `src/lerobot/datasets/`):
//! features are the dataset's own then `timestamp`, `frame_index`, `episode_index`,
//! `index` and `task_index`; a feature of shape [1] is a scalar column, one of shape [N]
//! a fixed-size list; `index` is the frame's global row; episodes are numbered 0..N-1
//! in order; `stats.json` has, for every feature, per coordinate `min`, `max`, `mean`,
//! `std`, `count` and the quantiles `q01` to `q99`.
//!
//! Per frame (one control step), besides `observation.state` and `action`:
//! `next.reward` (the task's reward stage after the action), `next.done` (the last
//! step), `next.success` (the last step of a successful episode), and flywheel's own
//! `flywheel.joints`, `flywheel.reward_stage`, `flywheel.idle`, `flywheel.perturbed`,
//! `flywheel.paused`, and, for episodes a policy ran, `flywheel.predicted_action` and
//! `flywheel.action_std` (NaN at the steps that have none: where no strategy replaced
//! the action, where the policy was not queried).

use serde_json::{Value, json};

use crate::episode::Episode;

/// The dataset format version LeRobot checks.
pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per chunk folder (LeRobot's default).
pub const CHUNKS_SIZE: u32 = 1000;
/// A data file is closed once it holds about this much (LeRobot's default).
pub const DATA_FILE_MB: u64 = 100;
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

/// A feature's element type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    Float32,
    Float64,
    Int64,
    Bool,
}

impl Dtype {
    pub fn name(self) -> &'static str {
        match self {
            Dtype::Float32 => "float32",
            Dtype::Float64 => "float64",
            Dtype::Int64 => "int64",
            Dtype::Bool => "bool",
        }
    }

    /// Bytes per element in memory (for sizing data files).
    pub fn bytes(self) -> u64 {
        match self {
            Dtype::Float32 => 4,
            Dtype::Float64 | Dtype::Int64 => 8,
            Dtype::Bool => 1,
        }
    }
}

/// One feature of the dataset: shape `[dim]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    pub key: String,
    pub dtype: Dtype,
    pub dim: usize,
    pub names: Option<Vec<String>>,
}

/// A feature's values over every frame, frame-major (`dim` values per frame).
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl Values {
    /// Coordinate `c` of every frame, as f64, NaNs left out.
    fn coordinate(&self, dim: usize, c: usize) -> Vec<f64> {
        fn every<T: Copy>(v: &[T], dim: usize, c: usize, f: impl Fn(T) -> f64) -> Vec<f64> {
            v.iter().skip(c).step_by(dim).map(|&x| f(x)).filter(|x| !x.is_nan()).collect()
        }
        match self {
            Values::F32(v) => every(v, dim, c, f64::from),
            Values::F64(v) => every(v, dim, c, |x| x),
            Values::I64(v) => every(v, dim, c, |x| x as f64),
            Values::Bool(v) => every(v, dim, c, |x| f64::from(u8::from(x))),
        }
    }
}

/// One episode as the dataset lists it (`meta/episodes/...parquet`), with flywheel's
/// labels of it.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    pub index: u32,
    pub length: u32,
    /// Its frames are the global rows `from..to`.
    pub from: u64,
    pub to: u64,
    pub task: String,
    /// Where it came from (the episode file's name).
    pub source: String,
    pub success: bool,
    pub max_reward: u8,
    pub idle_segments: u32,
    pub strategy: String,
    pub policy: String,
    pub seed: u64,
}

/// A whole dataset but its files' placement.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub fps: u32,
    pub features: Vec<Feature>,
    /// Per feature, in `features`' order.
    pub values: Vec<Values>,
    pub frames: usize,
    pub episodes: Vec<EpisodeRecord>,
    /// Task texts by task index.
    pub tasks: Vec<String>,
}

/// Why episodes cannot be one dataset; names the episode.
fn mismatch(name: &str, what: &str, got: impl std::fmt::Debug, first: impl std::fmt::Debug) -> String {
    format!("{name}: {what} {got:?}, but the first episode has {first:?}: a dataset has one shape")
}

/// The dataset of `episodes` (name, episode), in order: episode i is `episode_index`
/// i. `task` gives each episode's task text (LeRobot's natural-language task; tasks are
/// numbered in order of first appearance). Every episode must have the task's
/// dimensions and control rate, a whole number of frames per second. `precision`
/// (float32, LeRobot's usual, or float64, exactly flywheel's values) is the type of the
/// state, action, joints, prediction and scale; rewards and timestamps are float32.
pub fn dataset(
    episodes: &[(String, Episode)],
    task: &dyn Fn(&Episode) -> String,
    precision: Dtype,
) -> Result<Dataset, String> {
    assert!(matches!(precision, Dtype::Float32 | Dtype::Float64), "a float type: {precision:?}");
    let Some((first_name, first)) = episodes.first() else { return Err("no episodes to export".to_owned()) };
    let hz = first.meta.control_hz;
    if !(hz >= 1.0 && hz.fract() == 0.0 && hz <= f64::from(u16::MAX)) {
        return Err(format!(
            "{first_name}: control rate {hz} Hz: LeRobot needs a whole number of frames per second"
        ));
    }
    let fps = hz as u32;
    let dims = |e: &Episode| {
        let s = e.steps.first();
        (
            s.map_or(0, |s| s.observation.len()),
            s.map_or(0, |s| s.action.len()),
            s.map_or(0, |s| s.joints.len()),
        )
    };
    let (obs, act, joints) = dims(first);
    for (name, e) in episodes {
        if e.steps.is_empty() {
            return Err(format!("{name}: no steps: LeRobot has no empty episodes"));
        }
        if e.meta.control_hz != hz {
            return Err(mismatch(name, "control rate", e.meta.control_hz, hz));
        }
        if e.meta.task != first.meta.task {
            return Err(mismatch(name, "task", &e.meta.task, &first.meta.task));
        }
        for (k, s) in e.steps.iter().enumerate() {
            let shape = (s.observation.len(), s.action.len(), s.joints.len());
            if shape != (obs, act, joints) {
                return Err(mismatch(
                    &format!("{name} step {k}"),
                    "(observation, action, joints) sizes",
                    shape,
                    (obs, act, joints),
                ));
            }
            let predicted = s.predicted_action.as_ref().map_or(act, Vec::len);
            let std = if s.coordinate_variance.is_empty() { act } else { s.coordinate_variance.len() };
            if predicted != act || std != act {
                return Err(format!(
                    "{name} step {k}: a predicted action of {predicted} or variances of {std} for an action of {act}"
                ));
            }
        }
    }
    let joint_names = (first.meta.joint_names.len() == joints).then(|| first.meta.joint_names.clone());
    let action_names = joint_names.clone().filter(|_| joints == act);
    let predicted = episodes.iter().any(|(_, e)| e.steps.iter().any(|s| s.predicted_action.is_some()));
    let scaled = episodes.iter().any(|(_, e)| e.steps.iter().any(|s| !s.coordinate_variance.is_empty()));
    let feature = |key: &str, dtype, dim, names: Option<Vec<String>>| Feature {
        key: key.to_owned(),
        dtype,
        dim,
        names,
    };
    let mut features = vec![
        feature("observation.state", precision, obs, None),
        feature("action", precision, act, action_names.clone()),
        feature("next.reward", Dtype::Float32, 1, None),
        feature("next.done", Dtype::Bool, 1, None),
        feature("next.success", Dtype::Bool, 1, None),
    ];
    // Imported episodes may have no joint positions.
    if joints > 0 {
        features.push(feature("flywheel.joints", precision, joints, joint_names));
    }
    features.extend([
        feature("flywheel.reward_stage", Dtype::Int64, 1, None),
        feature("flywheel.idle", Dtype::Bool, 1, None),
        feature("flywheel.perturbed", Dtype::Bool, 1, None),
        feature("flywheel.paused", Dtype::Bool, 1, None),
    ]);
    if predicted {
        features.push(feature("flywheel.predicted_action", precision, act, action_names.clone()));
    }
    if scaled {
        features.push(feature("flywheel.action_std", precision, act, action_names));
    }
    features.push(feature("timestamp", Dtype::Float32, 1, None));
    for key in ["frame_index", "episode_index", "index", "task_index"] {
        features.push(feature(key, Dtype::Int64, 1, None));
    }
    let frames: usize = episodes.iter().map(|(_, e)| e.steps.len()).sum();
    // Floats are kept as f64 and take their feature's type at the end.
    let mut floats: Vec<Vec<f64>> = features.iter().map(|f| Vec::with_capacity(frames * f.dim)).collect();
    let mut i64s: Vec<Vec<i64>> = features.iter().map(|_| Vec::new()).collect();
    let mut bools: Vec<Vec<bool>> = features.iter().map(|_| Vec::new()).collect();
    // Each feature's column, found once: the optional ones may be absent.
    let at = |key: &str| features.iter().position(|f| f.key == key);
    let [state_at, action_at, reward_at, joints_at, predicted_at, std_at, timestamp_at] = [
        "observation.state",
        "action",
        "next.reward",
        "flywheel.joints",
        "flywheel.predicted_action",
        "flywheel.action_std",
        "timestamp",
    ]
    .map(at);
    let bool_at = ["next.done", "next.success", "flywheel.idle", "flywheel.perturbed", "flywheel.paused"]
        .map(|key| at(key).expect("a bool feature"));
    let int_at = ["flywheel.reward_stage", "frame_index", "episode_index", "index", "task_index"]
        .map(|key| at(key).expect("an int feature"));
    let nan = vec![f64::NAN; act];
    let (mut tasks, mut records) = (Vec::<String>::new(), Vec::new());
    let mut row = 0u64;
    for (e_index, (name, e)) in episodes.iter().enumerate() {
        let text = task(e);
        let task_index = tasks.iter().position(|t| *t == text).unwrap_or_else(|| {
            tasks.push(text.clone());
            tasks.len() - 1
        });
        let last = e.steps.len() - 1;
        for (k, s) in e.steps.iter().enumerate() {
            let mut put = |at: Option<usize>, v: &[f64]| {
                if let Some(i) = at {
                    floats[i].extend_from_slice(v);
                }
            };
            put(state_at, &s.observation);
            put(action_at, &s.action);
            put(reward_at, &[f64::from(s.reward_stage)]);
            put(joints_at, &s.joints);
            put(predicted_at, s.predicted_action.as_deref().unwrap_or(&nan));
            let std: Vec<f64> = s.coordinate_variance.iter().map(|v| v.sqrt()).collect();
            put(std_at, if std.is_empty() { &nan } else { &std });
            put(timestamp_at, &[k as f64 / f64::from(fps)]);
            let flags = [k == last, k == last && e.meta.success, s.idle, s.perturbed, s.paused];
            for (&i, value) in bool_at.iter().zip(flags) {
                bools[i].push(value);
            }
            let ints = [
                i64::from(s.reward_stage),
                k as i64,
                e_index as i64,
                (row + k as u64) as i64,
                task_index as i64,
            ];
            for (&i, value) in int_at.iter().zip(ints) {
                i64s[i].push(value);
            }
        }
        let length = e.steps.len() as u32;
        records.push(EpisodeRecord {
            index: e_index as u32,
            length,
            from: row,
            to: row + u64::from(length),
            task: text,
            source: name.clone(),
            success: e.meta.success,
            max_reward: e.meta.max_reward,
            idle_segments: e.meta.idle_segments.len() as u32,
            strategy: e.meta.strategy.clone(),
            policy: e.meta.policy.clone(),
            seed: e.meta.seed,
        });
        row += u64::from(length);
    }
    let values = features
        .iter()
        .enumerate()
        .map(|(i, f)| match f.dtype {
            Dtype::Float32 => Values::F32(floats[i].iter().map(|&x| x as f32).collect()),
            Dtype::Float64 => Values::F64(std::mem::take(&mut floats[i])),
            Dtype::Int64 => Values::I64(std::mem::take(&mut i64s[i])),
            Dtype::Bool => Values::Bool(std::mem::take(&mut bools[i])),
        })
        .collect();
    Ok(Dataset { fps, features, values, frames, episodes: records, tasks })
}

impl Dataset {
    /// Bytes a frame takes in memory, for closing data files at about [`DATA_FILE_MB`].
    pub fn frame_bytes(&self) -> u64 {
        self.features.iter().map(|f| f.dim as u64 * f.dtype.bytes()).sum()
    }

    /// `meta/info.json`, with `robot_type` (LeRobot's null when `None`).
    pub fn info(&self, robot_type: Option<&str>) -> Value {
        let features: serde_json::Map<String, Value> = self
            .features
            .iter()
            .map(|f| (f.key.clone(), json!({"dtype": f.dtype.name(), "shape": [f.dim], "names": f.names})))
            .collect();
        json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": self.episodes.len(),
            "total_frames": self.frames,
            "total_tasks": self.tasks.len(),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": format!("0:{}", self.episodes.len())},
            "data_path": DATA_PATH,
            "video_path": null,
            "features": features,
        })
    }

    /// `meta/stats.json`: per feature and coordinate, over every frame that has a value
    /// (NaNs left out): min, max, mean, standard deviation (population), the count, and
    /// the 1, 10, 50, 90 and 99% quantiles (linear between order statistics). Booleans'
    /// min and max are booleans, integers' integers; a coordinate with no value has
    /// nulls.
    pub fn stats(&self) -> Value {
        let mut out = serde_json::Map::new();
        for (f, values) in self.features.iter().zip(&self.values) {
            let columns: Vec<Vec<f64>> = (0..f.dim).map(|c| values.coordinate(f.dim, c)).collect();
            // Sorted once for the five quantiles (the sums stay in frame order).
            let sorted: Vec<Vec<f64>> = columns
                .iter()
                .map(|c| {
                    let mut c = c.clone();
                    c.sort_by(f64::total_cmp);
                    c
                })
                .collect();
            let per = |g: &dyn Fn(&[f64]) -> Option<f64>| -> Vec<Option<f64>> {
                columns.iter().map(|c| g(c)).collect()
            };
            let extreme = |pick: &dyn Fn(f64, f64) -> f64| -> Vec<Value> {
                columns
                    .iter()
                    .map(|c| match c.iter().copied().reduce(pick) {
                        None => Value::Null,
                        Some(x) => match f.dtype {
                            Dtype::Bool => json!(x > 0.5),
                            Dtype::Int64 => json!(x as i64),
                            Dtype::Float32 | Dtype::Float64 => json!(x),
                        },
                    })
                    .collect()
            };
            let mean = |c: &[f64]| (!c.is_empty()).then(|| c.iter().sum::<f64>() / c.len() as f64);
            let std = |c: &[f64]| {
                let m = mean(c)?;
                Some((c.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / c.len() as f64).sqrt())
            };
            let mut entry = serde_json::Map::new();
            entry.insert("min".into(), json!(extreme(&f64::min)));
            entry.insert("max".into(), json!(extreme(&f64::max)));
            entry.insert("mean".into(), json!(per(&mean)));
            entry.insert("std".into(), json!(per(&std)));
            entry.insert("count".into(), json!([columns.first().map_or(0, Vec::len)]));
            for (key, q) in [("q01", 0.01), ("q10", 0.1), ("q50", 0.5), ("q90", 0.9), ("q99", 0.99)] {
                entry.insert(key.into(), json!(sorted.iter().map(|c| quantile(c, q)).collect::<Vec<_>>()));
            }
            out.insert(f.key.clone(), Value::Object(entry));
        }
        Value::Object(out)
    }
}

/// The `q` quantile of `sorted` (ascending), linear between order statistics (numpy's
/// default).
fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let at = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (at - lo as f64))
}

/// One frame of a LeRobot dataset, as `flywheel import` reads it: the state and action
/// (already in the task's shape), and what the dataset has of flywheel's labels.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportedFrame {
    pub episode_index: i64,
    pub state: Vec<f64>,
    pub action: Vec<f64>,
    /// `flywheel.joints`, else empty.
    pub joints: Vec<f64>,
    /// `flywheel.reward_stage`, else `next.reward` rounded, else 0.
    pub reward_stage: u8,
    pub idle: bool,
    pub perturbed: bool,
    pub paused: bool,
    /// `next.success`, when the dataset has it.
    pub success: Option<bool>,
}

/// What an imported episode's metadata says of its task.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportTask {
    pub name: String,
    pub joint_names: Vec<String>,
    pub control_hz: f64,
    pub max_reward: u8,
}

/// The episodes of a dataset's frames (rows in order), one per `episode_index`, in the
/// order they come: each episode's frames must be one run. An episode succeeded if any
/// of its frames says `next.success`; a dataset without that column holds
/// demonstrations, all successful (LeRobot's teleoperation datasets have none).
/// `source` names the dataset in each episode's parameters.
pub fn episodes_of(
    frames: Vec<ImportedFrame>,
    task: &ImportTask,
    source: &str,
) -> Result<Vec<Episode>, String> {
    use crate::episode::{EndReason, EpisodeMeta, Step};
    let mut episodes: Vec<Episode> = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    let mut current: Option<i64> = None;
    let mut successes: Vec<Option<bool>> = Vec::new();
    for (row, f) in frames.into_iter().enumerate() {
        if current != Some(f.episode_index) {
            if !seen.insert(f.episode_index) {
                return Err(format!(
                    "row {row}: episode {} continues after other episodes' frames: an episode's frames must be one run",
                    f.episode_index
                ));
            }
            current = Some(f.episode_index);
            episodes.push(Episode {
                meta: EpisodeMeta {
                    task: task.name.clone(),
                    seed: f.episode_index as u64,
                    initial_joints: f.joints.clone(),
                    initial_objects: Vec::new(),
                    policy: format!("lerobot:{source}"),
                    strategy: "demo".into(),
                    params: serde_json::json!({"dataset": source, "episode_index": f.episode_index})
                        .to_string(),
                    joint_names: task.joint_names.clone(),
                    control_hz: task.control_hz,
                    success: false,
                    max_reward: 0,
                    end: EndReason::ScriptEnded,
                    steps: 0,
                    idle_segments: Vec::new(),
                },
                steps: Vec::new(),
                frames: Vec::new(),
            });
            successes.push(None);
        }
        let e = episodes.last_mut().expect("just pushed");
        let success = successes.last_mut().expect("just pushed");
        if let Some(s) = f.success {
            *success = Some(success.unwrap_or(false) || s);
        }
        e.meta.max_reward = e.meta.max_reward.max(f.reward_stage);
        e.steps.push(Step {
            step: e.steps.len() as u32,
            observation: f.state,
            action: f.action,
            predicted_action: None,
            joints: f.joints,
            reward_stage: f.reward_stage,
            idle: f.idle,
            perturbed: f.perturbed,
            paused: f.paused,
            action_variance: None,
            coordinate_variance: Vec::new(),
        });
    }
    for (e, success) in episodes.iter_mut().zip(successes) {
        e.meta.steps = e.steps.len() as u32;
        e.meta.success = success.unwrap_or(true);
        e.meta.end = if e.meta.success { EndReason::Success } else { EndReason::ScriptEnded };
        if success.is_none() {
            e.meta.max_reward = e.meta.max_reward.max(task.max_reward);
        }
    }
    Ok(episodes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::{EndReason, EpisodeMeta, Step};

    fn episode(steps: usize, success: bool, policy: bool) -> Episode {
        let step = |k: usize| Step {
            step: k as u32,
            observation: vec![k as f64, 0.5, -1.0],
            action: vec![0.1 * k as f64, 1.0],
            predicted_action: (policy && k == 1).then(|| vec![9.0, 8.0]),
            joints: vec![k as f64, 2.0],
            reward_stage: (k == steps - 1) as u8 * 2,
            idle: k == 0,
            perturbed: policy && k == 1,
            paused: false,
            action_variance: policy.then_some(0.25),
            coordinate_variance: if policy { vec![0.25, 4.0] } else { Vec::new() },
        };
        Episode {
            meta: EpisodeMeta {
                task: "peg-slot".into(),
                seed: 7,
                initial_joints: vec![0.0, 0.0],
                initial_objects: Vec::new(),
                policy: if policy { "sha256:ab".into() } else { "scripted-expert".into() },
                strategy: if policy { "pip".into() } else { "demo".into() },
                params: "{}".into(),
                joint_names: vec!["shoulder".into(), "elbow".into()],
                control_hz: 50.0,
                success,
                max_reward: 2,
                end: EndReason::Success,
                steps: steps as u32,
                idle_segments: Vec::new(),
            },
            steps: (0..steps).map(step).collect(),
            frames: Vec::new(),
        }
    }

    /// Hand-checked: two episodes of 3 and 2 frames; global rows, frame and episode
    /// indices, timestamps at 50 fps, done and success on the last frames only, one task,
    /// NaN where no prediction was made, and the episode records' row ranges.
    #[test]
    fn frames_and_records_by_hand() {
        let episodes = vec![
            ("a.mcap".to_owned(), episode(3, true, true)),
            ("b.mcap".to_owned(), episode(2, false, true)),
        ];
        let d = dataset(&episodes, &|e| format!("do {}", e.meta.task), Dtype::Float32).unwrap();
        let values = |key: &str| d.values[d.features.iter().position(|f| f.key == key).unwrap()].clone();
        assert_eq!(d.frames, 5);
        assert_eq!(values("index"), Values::I64(vec![0, 1, 2, 3, 4]));
        assert_eq!(values("frame_index"), Values::I64(vec![0, 1, 2, 0, 1]));
        assert_eq!(values("episode_index"), Values::I64(vec![0, 0, 0, 1, 1]));
        assert_eq!(values("task_index"), Values::I64(vec![0; 5]));
        assert_eq!(values("timestamp"), Values::F32(vec![0.0, 0.02, 0.04, 0.0, 0.02]));
        assert_eq!(values("next.done"), Values::Bool(vec![false, false, true, false, true]));
        assert_eq!(values("next.success"), Values::Bool(vec![false, false, true, false, false]));
        assert_eq!(values("next.reward"), Values::F32(vec![0.0, 0.0, 2.0, 0.0, 2.0]));
        let Values::F32(predicted) = values("flywheel.predicted_action") else { panic!() };
        assert!(predicted[0].is_nan() && predicted[2..4] == [9.0, 8.0] && predicted[4].is_nan());
        assert_eq!(
            values("flywheel.action_std"),
            Values::F32(vec![0.5, 2.0, 0.5, 2.0, 0.5, 2.0, 0.5, 2.0, 0.5, 2.0])
        );
        assert_eq!((d.tasks.clone(), d.fps), (vec!["do peg-slot".to_owned()], 50));
        assert_eq!((d.episodes[1].from, d.episodes[1].to, d.episodes[1].source.as_str()), (3, 5, "b.mcap"));
        let keys: Vec<&str> = d.features.iter().map(|f| f.key.as_str()).collect();
        assert_eq!(keys[..2], ["observation.state", "action"]);
        assert_eq!(
            keys[keys.len() - 5..],
            ["timestamp", "frame_index", "episode_index", "index", "task_index"]
        );
        assert_eq!(d.features[1].names.as_deref(), Some(&["shoulder".to_owned(), "elbow".to_owned()][..]));
        let info = d.info(None);
        assert_eq!(
            info["features"]["observation.state"],
            json!({"dtype": "float32", "shape": [3], "names": null})
        );
        assert_eq!((info["total_frames"].clone(), info["splits"]["train"].clone()), (json!(5), json!("0:2")));
        // Demos have no predictions and no variances: those features are left out.
        let demos =
            dataset(&[("d.mcap".to_owned(), episode(2, true, false))], &|_| "t".into(), Dtype::Float32)
                .unwrap();
        assert!(
            demos
                .features
                .iter()
                .all(|f| f.key != "flywheel.predicted_action" && f.key != "flywheel.action_std")
        );
    }

    /// Hand-computed stats: observation coordinate 0 over frames 0, 1, 2, 0, 1 has min
    /// 0, max 2, mean 0.8, population std sqrt(0.56), median 1; NaN-only coordinates
    /// are nulls and partly NaN ones count what they have (the prediction at frame 1 of
    /// each episode: 2); bools are booleans.
    #[test]
    fn stats_by_hand() {
        let episodes =
            vec![("a".to_owned(), episode(3, true, true)), ("b".to_owned(), episode(2, false, true))];
        let stats = dataset(&episodes, &|_| "t".into(), Dtype::Float32).unwrap().stats();
        let obs = &stats["observation.state"];
        assert_eq!(
            (obs["min"][0].clone(), obs["max"][0].clone(), obs["q50"][0].clone()),
            (json!(0.0), json!(2.0), json!(1.0))
        );
        assert!((obs["mean"][0].as_f64().unwrap() - 0.8).abs() < 1e-12);
        assert!((obs["std"][0].as_f64().unwrap() - 0.56f64.sqrt()).abs() < 1e-12);
        assert_eq!(obs["count"], json!([5]));
        let predicted = &stats["flywheel.predicted_action"];
        assert_eq!((predicted["count"].clone(), predicted["mean"][0].clone()), (json!([2]), json!(9.0)));
        assert_eq!(
            (stats["next.done"]["min"][0].clone(), stats["next.done"]["max"][0].clone()),
            (json!(false), json!(true))
        );
        assert_eq!(stats["index"]["max"], json!([4]));
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0], 0.1), Some(1.3));
    }

    #[test]
    fn mismatched_episodes_are_refused_by_name() {
        let mut odd = episode(2, true, false);
        odd.steps[1].observation.pop();
        let two = [("a".into(), episode(2, true, false)), ("b.mcap".into(), odd)];
        let err = dataset(&two, &|_| "t".into(), Dtype::Float32).unwrap_err();
        assert!(err.starts_with("b.mcap step 1: (observation, action, joints) sizes (2, 2, 2)"), "{err}");
        let mut slow = episode(2, true, false);
        slow.meta.control_hz = 12.5;
        let err = dataset(&[("s.mcap".into(), slow)], &|_| "t".into(), Dtype::Float32).unwrap_err();
        assert!(err.contains("s.mcap: control rate 12.5 Hz"), "{err}");
        assert_eq!(dataset(&[], &|_| "t".into(), Dtype::Float32).unwrap_err(), "no episodes to export");
    }

    /// Imported frames become episodes in order, with their labels; success comes from
    /// `next.success`, else every episode is a successful demonstration; an episode that
    /// comes back after another's frames is refused with its row.
    #[test]
    fn imported_frames_become_episodes() {
        let frame = |episode_index: i64, success: Option<bool>| ImportedFrame {
            episode_index,
            state: vec![1.0, 2.0],
            action: vec![0.5],
            joints: Vec::new(),
            reward_stage: 0,
            idle: false,
            perturbed: episode_index == 3,
            paused: true,
            success,
        };
        let task = ImportTask {
            name: "peg-slot".into(),
            joint_names: vec!["x".into()],
            control_hz: 50.0,
            max_reward: 2,
        };
        let e =
            episodes_of(vec![frame(3, Some(false)), frame(3, Some(true)), frame(1, Some(false))], &task, "d")
                .unwrap();
        assert_eq!(e.len(), 2);
        assert_eq!(
            (e[0].meta.seed, e[0].meta.steps, e[0].meta.success, e[1].meta.success),
            (3, 2, true, false)
        );
        assert!(e[0].steps.iter().all(|s| s.perturbed && s.paused) && e[0].steps[1].step == 1);
        let demos = episodes_of(vec![frame(0, None)], &task, "d").unwrap();
        assert_eq!((demos[0].meta.success, demos[0].meta.max_reward), (true, 2));
        let err = episodes_of(vec![frame(0, None), frame(1, None), frame(0, None)], &task, "d").unwrap_err();
        assert!(err.starts_with("row 2: episode 0 continues after"), "{err}");
    }
}
