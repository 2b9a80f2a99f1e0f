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
//!
//! Camera frames, when the episodes have them, are `image` features, one per camera
//! (`observation.images.CAMERA`, shape [height, width, 3]): the PNG as recorded, inline
//! as LeRobot stores images (`struct<bytes, path>`), at every frame. A frame's image is
//! the one taken with its observation, so every step of every episode needs one (a
//! demonstration recorded with `--render-every 1`). Their stats are LeRobot's: per
//! channel, of the pixels scaled to [0, 1], shape [3, 1, 1], `count` the images; exact
//! over every pixel of every image (LeRobot samples about 100 images an episode).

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
    /// One encoded image per frame (PNG).
    Image,
}

impl Dtype {
    pub fn name(self) -> &'static str {
        match self {
            Dtype::Float32 => "float32",
            Dtype::Float64 => "float64",
            Dtype::Int64 => "int64",
            Dtype::Bool => "bool",
            Dtype::Image => "image",
        }
    }

    /// Bytes per element in memory (for sizing data files; an image's are its own).
    pub fn bytes(self) -> u64 {
        match self {
            Dtype::Float32 => 4,
            Dtype::Float64 | Dtype::Int64 => 8,
            Dtype::Bool => 1,
            Dtype::Image => 0,
        }
    }
}

/// One feature of the dataset: shape `[dim]`, or an image's `[height, width, 3]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    pub key: String,
    pub dtype: Dtype,
    /// Values per frame (1 for an image).
    pub dim: usize,
    pub names: Option<Vec<String>>,
    /// An image feature's height and width.
    pub image: Option<(u32, u32)>,
}

impl Feature {
    /// Its `shape` in `meta/info.json`.
    pub fn shape(&self) -> Vec<usize> {
        match self.image {
            Some((height, width)) => vec![height as usize, width as usize, 3],
            None => vec![self.dim],
        }
    }
}

/// A feature's values over every frame, frame-major (`dim` values per frame).
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
    /// The encoded image of each frame.
    Image(Vec<Vec<u8>>),
}

/// A decoded image: row-major RGB, 8 bits a channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rgb {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

/// Every pixel of an image feature, per channel: the image count and a histogram of
/// each channel's values (exact stats, quantiles included, without keeping pixels).
#[derive(Debug, Clone, PartialEq)]
pub struct PixelStats {
    pub images: u64,
    pub histogram: [Box<[u64; 256]>; 3],
}

impl PixelStats {
    fn new() -> PixelStats {
        PixelStats { images: 0, histogram: std::array::from_fn(|_| Box::new([0; 256])) }
    }

    fn add(&mut self, image: &Rgb) {
        self.images += 1;
        for pixel in image.pixels.chunks_exact(3) {
            for (c, &v) in pixel.iter().enumerate() {
                self.histogram[c][usize::from(v)] += 1;
            }
        }
    }

    /// LeRobot's entry of the feature in `stats.json`: per channel ([3, 1, 1]) of the
    /// values scaled to [0, 1], min, max, mean, population std and the quantiles
    /// (linear between order statistics, as for every other feature); `count` is the
    /// images.
    fn json(&self) -> Value {
        let per = |f: &dyn Fn(&[u64; 256]) -> Option<f64>| -> Value {
            json!(self.histogram.iter().map(|h| json!([[f(h).map(|x| x / 255.0)]])).collect::<Vec<_>>())
        };
        let n = |h: &[u64; 256]| h.iter().sum::<u64>();
        // The value of order statistic `r` (0-based).
        let order = |h: &[u64; 256], r: u64| {
            let mut seen = 0;
            h.iter().position(|&c| {
                seen += c;
                seen > r
            })
        };
        let mean = |h: &[u64; 256]| {
            (n(h) > 0)
                .then(|| h.iter().enumerate().map(|(v, &c)| v as f64 * c as f64).sum::<f64>() / n(h) as f64)
        };
        let mut entry = serde_json::Map::new();
        entry.insert("min".into(), per(&|h| h.iter().position(|&c| c > 0).map(|v| v as f64)));
        entry.insert("max".into(), per(&|h| h.iter().rposition(|&c| c > 0).map(|v| v as f64)));
        entry.insert("mean".into(), per(&mean));
        entry.insert(
            "std".into(),
            per(&|h| {
                let m = mean(h)?;
                let square: f64 = h.iter().enumerate().map(|(v, &c)| (v as f64 - m).powi(2) * c as f64).sum();
                Some((square / n(h) as f64).sqrt())
            }),
        );
        entry.insert("count".into(), json!([self.images]));
        for (key, q) in [("q01", 0.01), ("q10", 0.1), ("q50", 0.5), ("q90", 0.9), ("q99", 0.99)] {
            let quantile = |h: &[u64; 256]| {
                let total = n(h);
                if total == 0 {
                    return None;
                }
                let at = q * (total - 1) as f64;
                let (lo, hi) = (order(h, at.floor() as u64)?, order(h, at.ceil() as u64)?);
                Some(lo as f64 + (hi as f64 - lo as f64) * (at - at.floor()))
            };
            entry.insert(key.into(), per(&quantile));
        }
        Value::Object(entry)
    }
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
            Values::Image(_) => Vec::new(),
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
    /// Each image feature's pixels, by key.
    pub pixels: std::collections::BTreeMap<String, PixelStats>,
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
/// `decode` decodes a camera frame (PNG) for the image stats and sizes.
pub fn dataset(
    episodes: &[(String, Episode)],
    task: &dyn Fn(&Episode) -> String,
    precision: Dtype,
    decode: &dyn Fn(&[u8]) -> Result<Rgb, String>,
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
    let (cameras, images, pixels, sizes) = camera_images(episodes, decode)?;
    let joint_names = (first.meta.joint_names.len() == joints).then(|| first.meta.joint_names.clone());
    let action_names = joint_names.clone().filter(|_| joints == act);
    let predicted = episodes.iter().any(|(_, e)| e.steps.iter().any(|s| s.predicted_action.is_some()));
    let scaled = episodes.iter().any(|(_, e)| e.steps.iter().any(|s| !s.coordinate_variance.is_empty()));
    let feature = |key: &str, dtype, dim, names: Option<Vec<String>>| Feature {
        key: key.to_owned(),
        dtype,
        dim,
        names,
        image: None,
    };
    let mut features = vec![feature("observation.state", precision, obs, None)];
    let mut pixel_stats = std::collections::BTreeMap::new();
    for ((camera, size), stats) in cameras.iter().zip(&sizes).zip(pixels) {
        let names = ["height", "width", "channels"].map(str::to_owned).to_vec();
        let key = format!("observation.images.{camera}");
        features.push(Feature { image: Some(*size), ..feature(&key, Dtype::Image, 1, Some(names)) });
        pixel_stats.insert(key, stats);
    }
    features.extend([
        feature("action", precision, act, action_names.clone()),
        feature("next.reward", Dtype::Float32, 1, None),
        feature("next.done", Dtype::Bool, 1, None),
        feature("next.success", Dtype::Bool, 1, None),
    ]);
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
    let mut images = images.into_iter();
    let values = features
        .iter()
        .enumerate()
        .map(|(i, f)| match f.dtype {
            Dtype::Float32 => Values::F32(floats[i].iter().map(|&x| x as f32).collect()),
            Dtype::Float64 => Values::F64(std::mem::take(&mut floats[i])),
            Dtype::Int64 => Values::I64(std::mem::take(&mut i64s[i])),
            Dtype::Bool => Values::Bool(std::mem::take(&mut bools[i])),
            Dtype::Image => Values::Image(images.next().expect("an image column per camera")),
        })
        .collect();
    Ok(Dataset { fps, features, values, frames, episodes: records, tasks, pixels: pixel_stats })
}

/// The cameras of the episodes' frames (in order of first appearance in the first
/// episode) and, per camera, the encoded image of every frame of every episode in
/// order, its pixels, and its (height, width). Every episode must have each camera's
/// image at each of its steps, all of one size, and no other camera; frames after
/// the last step (of a step that ended the episode) are left out.
#[allow(clippy::type_complexity)]
fn camera_images(
    episodes: &[(String, Episode)],
    decode: &dyn Fn(&[u8]) -> Result<Rgb, String>,
) -> Result<(Vec<String>, Vec<Vec<Vec<u8>>>, Vec<PixelStats>, Vec<(u32, u32)>), String> {
    let mut cameras: Vec<String> = Vec::new();
    if let Some((_, first)) = episodes.first() {
        for f in &first.frames {
            if !cameras.contains(&f.camera) {
                cameras.push(f.camera.clone());
            }
        }
    }
    if let Some(bad) = cameras.iter().find(|c| c.is_empty() || c.contains('/')) {
        return Err(format!(
            "camera {bad:?}: an image feature is named observation.images.CAMERA, without '/'"
        ));
    }
    let mut images: Vec<Vec<Vec<u8>>> = cameras.iter().map(|_| Vec::new()).collect();
    let mut pixels: Vec<PixelStats> = cameras.iter().map(|_| PixelStats::new()).collect();
    let mut sizes: Vec<Option<(u32, u32)>> = vec![None; cameras.len()];
    for (name, e) in episodes {
        let steps = e.steps.len();
        let mut at: Vec<Vec<Option<&[u8]>>> = cameras.iter().map(|_| vec![None; steps]).collect();
        for f in &e.frames {
            let Some(c) = cameras.iter().position(|c| *c == f.camera) else {
                return Err(format!(
                    "{name}: frames of camera {:?}, which the first episode has not (its cameras: {cameras:?}): a dataset has one shape",
                    f.camera
                ));
            };
            if f.format != "png" {
                return Err(format!(
                    "{name}: a {:?} frame of camera {:?}: only PNG frames export",
                    f.format, f.camera
                ));
            }
            let Some(slot) = at[c].get_mut(f.step as usize) else { continue };
            if slot.replace(&f.data).is_some() {
                return Err(format!("{name}: two frames of camera {:?} at step {}", f.camera, f.step));
            }
        }
        for (c, frames) in at.into_iter().enumerate() {
            let have = frames.iter().filter(|f| f.is_some()).count();
            if have < steps {
                return Err(format!(
                    "{name}: camera {:?} has frames at {have} of its {steps} steps: an image feature needs one at \
                     every frame (record with --render-every 1, or export with --no-images)",
                    cameras[c]
                ));
            }
            for (k, data) in frames.into_iter().flatten().enumerate() {
                let rgb =
                    decode(data).map_err(|e| format!("{name}: camera {:?} step {k}: {e}", cameras[c]))?;
                let size = (rgb.height, rgb.width);
                if rgb.pixels.len() != rgb.width as usize * rgb.height as usize * 3 {
                    return Err(format!("{name}: camera {:?} step {k}: not an RGB image", cameras[c]));
                }
                match sizes[c] {
                    None => sizes[c] = Some(size),
                    Some(first) if first != size => {
                        return Err(mismatch(
                            &format!("{name} step {k}"),
                            "image (height, width)",
                            size,
                            first,
                        ));
                    }
                    Some(_) => {}
                }
                pixels[c].add(&rgb);
                images[c].push(data.to_vec());
            }
        }
    }
    Ok((cameras, images, pixels, sizes.into_iter().map(|s| s.unwrap_or_default()).collect()))
}

impl Dataset {
    /// Bytes a frame takes in memory, for closing data files at about [`DATA_FILE_MB`]:
    /// an image counts its mean encoded size.
    pub fn frame_bytes(&self) -> u64 {
        let images: u64 = self
            .values
            .iter()
            .map(|v| match v {
                Values::Image(images) => {
                    images.iter().map(|i| i.len() as u64).sum::<u64>() / images.len().max(1) as u64
                }
                _ => 0,
            })
            .sum();
        images + self.features.iter().map(|f| f.dim as u64 * f.dtype.bytes()).sum::<u64>()
    }

    /// `meta/info.json`, with `robot_type` (LeRobot's null when `None`).
    pub fn info(&self, robot_type: Option<&str>) -> Value {
        let features: serde_json::Map<String, Value> = self
            .features
            .iter()
            .map(|f| (f.key.clone(), json!({"dtype": f.dtype.name(), "shape": f.shape(), "names": f.names})))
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
            if let Some(pixels) = self.pixels.get(&f.key) {
                out.insert(f.key.clone(), pixels.json());
                continue;
            }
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
                            Dtype::Float32 | Dtype::Float64 | Dtype::Image => json!(x),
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
    /// The frame's images (`observation.images.CAMERA`): camera and encoded bytes.
    pub images: Vec<(String, Vec<u8>)>,
}

/// The format of an encoded image, by its signature ("png" or "jpeg"), as
/// `foxglove.CompressedImage` names it.
pub fn image_format(data: &[u8]) -> Option<&'static str> {
    if data.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some("png")
    } else if data.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some("jpeg")
    } else {
        None
    }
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
    use crate::episode::{EndReason, EpisodeMeta, Frame, Step};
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
        let step = e.steps.len() as u32;
        for (camera, data) in f.images {
            let Some(format) = image_format(&data) else {
                return Err(format!(
                    "row {row}: observation.images.{camera} is neither a PNG nor a JPEG image"
                ));
            };
            e.frames.push(Frame { step, camera, format: format.into(), data });
        }
        e.steps.push(Step {
            step,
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
    use crate::episode::{EndReason, EpisodeMeta, Frame, Step};

    fn no_frames(_: &[u8]) -> Result<Rgb, String> {
        panic!("no episode here has frames")
    }

    /// A test image format: width, height, then the RGB bytes.
    fn raw(data: &[u8]) -> Result<Rgb, String> {
        match data {
            [w, h, pixels @ ..] => {
                Ok(Rgb { width: u32::from(*w), height: u32::from(*h), pixels: pixels.to_vec() })
            }
            _ => Err("too short".into()),
        }
    }

    fn frame(step: u32, camera: &str, data: Vec<u8>) -> Frame {
        Frame { step, camera: camera.into(), format: "png".into(), data }
    }

    /// Hand-checked: two cameras' images at every step become two image features of
    /// shape [height, width, 3], each frame's image the one taken with its
    /// observation (a frame past the last step is left out); the pixel stats are per
    /// channel in [0, 1] of shape [3, 1, 1], the count being the images.
    #[test]
    fn camera_frames_are_image_features_by_hand() {
        let mut a = episode(2, true, false);
        // 2x1 images: step 0 red (255, 0, 0) and black; step 1 all 51; a third, after
        // the last step, is not a frame.
        let image = |p: [u8; 6]| [vec![2, 1], p.to_vec()].concat();
        a.frames = vec![
            frame(0, "top", image([255, 0, 0, 0, 0, 0])),
            frame(0, "wrist", image([1; 6])),
            frame(1, "top", image([51; 6])),
            frame(1, "wrist", image([2; 6])),
            frame(2, "top", image([9; 6])),
        ];
        let d = dataset(&[("a.mcap".into(), a.clone())], &|_| "t".into(), Dtype::Float32, &raw).unwrap();
        let at = |key: &str| d.features.iter().position(|f| f.key == key).unwrap();
        assert_eq!((at("observation.images.top"), at("observation.images.wrist")), (1, 2));
        let top = &d.features[1];
        assert_eq!((top.dtype, top.shape()), (Dtype::Image, vec![1, 2, 3]));
        assert_eq!(d.values[1], Values::Image(vec![image([255, 0, 0, 0, 0, 0]), image([51; 6])]));
        let info = d.info(None);
        assert_eq!(
            info["features"]["observation.images.wrist"],
            json!({"dtype": "image", "shape": [1, 2, 3], "names": ["height", "width", "channels"]})
        );
        let stats = &d.stats()["observation.images.top"];
        // Red over 4 pixels: 255, 0, 51, 51; green and blue: 0, 0, 51, 51.
        assert_eq!(stats["count"], json!([2]));
        assert_eq!(stats["max"], json!([[[1.0]], [[0.2]], [[0.2]]]));
        assert_eq!(stats["min"], json!([[[0.0]], [[0.0]], [[0.0]]]));
        assert_eq!(stats["mean"][0], json!([[(255.0 + 102.0) / 4.0 / 255.0]]));
        assert_eq!(stats["mean"][1], json!([[0.1]]));
        let std = (4.0f64 * 25.5 * 25.5 / 4.0).sqrt() / 255.0;
        assert!((stats["std"][1][0][0].as_f64().unwrap() - std).abs() < 1e-12);
        // Quantiles as numpy's on (0, 0, 51, 51): q50 at 1.5 is 25.5; q10 at 0.3 is 0.
        assert_eq!((stats["q50"][1].clone(), stats["q10"][1].clone()), (json!([[0.1]]), json!([[0.0]])));
        assert!((stats["q90"][1][0][0].as_f64().unwrap() - 0.2).abs() < 1e-12);

        // Refused by name: a step without an image, another size, another camera.
        let mut sparse = a.clone();
        sparse.frames.remove(2);
        let err = dataset(&[("s.mcap".into(), sparse)], &|_| "t".into(), Dtype::Float32, &raw).unwrap_err();
        assert!(err.starts_with("s.mcap: camera \"top\" has frames at 1 of its 2 steps"), "{err}");
        let mut big = a.clone();
        big.frames[3] = frame(1, "wrist", [vec![1, 2], vec![0; 6]].concat());
        let two = [("a.mcap".into(), a.clone()), ("b.mcap".into(), big)];
        let err = dataset(&two, &|_| "t".into(), Dtype::Float32, &raw).unwrap_err();
        assert!(err.starts_with("b.mcap step 1: image (height, width) (2, 1)"), "{err}");
        let mut other = a.clone();
        other.frames[1].camera = "side".into();
        let two = [("a.mcap".into(), a.clone()), ("o.mcap".into(), other)];
        let err = dataset(&two, &|_| "t".into(), Dtype::Float32, &raw).unwrap_err();
        assert!(err.starts_with("o.mcap: frames of camera \"side\""), "{err}");
        let plain = [("a.mcap".into(), a), ("p.mcap".into(), episode(2, true, false))];
        let err = dataset(&plain, &|_| "t".into(), Dtype::Float32, &raw).unwrap_err();
        assert!(err.starts_with("p.mcap: camera \"top\" has frames at 0 of its 2 steps"), "{err}");
    }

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
        let d = dataset(&episodes, &|e| format!("do {}", e.meta.task), Dtype::Float32, &no_frames).unwrap();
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
        let demos = dataset(
            &[("d.mcap".to_owned(), episode(2, true, false))],
            &|_| "t".into(),
            Dtype::Float32,
            &no_frames,
        )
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
        let stats = dataset(&episodes, &|_| "t".into(), Dtype::Float32, &no_frames).unwrap().stats();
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
        let err = dataset(&two, &|_| "t".into(), Dtype::Float32, &no_frames).unwrap_err();
        assert!(err.starts_with("b.mcap step 1: (observation, action, joints) sizes (2, 2, 2)"), "{err}");
        let mut slow = episode(2, true, false);
        slow.meta.control_hz = 12.5;
        let err =
            dataset(&[("s.mcap".into(), slow)], &|_| "t".into(), Dtype::Float32, &no_frames).unwrap_err();
        assert!(err.contains("s.mcap: control rate 12.5 Hz"), "{err}");
        assert_eq!(
            dataset(&[], &|_| "t".into(), Dtype::Float32, &no_frames).unwrap_err(),
            "no episodes to export"
        );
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
            images: vec![("top".into(), b"\x89PNG\r\n\x1a\n...".to_vec())],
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
        // Each frame's image is a camera frame of its step.
        let frames: Vec<(u32, &str, &str)> =
            e[0].frames.iter().map(|f| (f.step, f.camera.as_str(), f.format.as_str())).collect();
        assert_eq!(frames, [(0, "top", "png"), (1, "top", "png")]);
        let mut gif = frame(0, None);
        gif.images[0].1 = b"GIF89a".to_vec();
        let err = episodes_of(vec![gif], &task, "d").unwrap_err();
        assert_eq!(err, "row 0: observation.images.top is neither a PNG nor a JPEG image");
        let demos = episodes_of(vec![frame(0, None)], &task, "d").unwrap();
        assert_eq!((demos[0].meta.success, demos[0].meta.max_reward), (true, 2));
        let err = episodes_of(vec![frame(0, None), frame(1, None), frame(0, None)], &task, "d").unwrap_err();
        assert!(err.starts_with("row 2: episode 0 continues after"), "{err}");
    }
}
