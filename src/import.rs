//! `flywheel import`: a local LeRobot v3.0 dataset (yours, teleoperated, or one
//! `flywheel export` wrote) as flywheel demonstrations, one MCAP file per episode, for a
//! task whose dimensions and control rate it fits. `flywheel train --demos OUT` then
//! trains on them like on scripted ones. The frames become episodes in
//! `flywheel_core::lerobot::episodes_of`; this reads the parquet files and checks the
//! dataset against the task, naming the file, the feature and the value that do not fit.
//! Its `image` features (`observation.images.CAMERA`, inline PNG or JPEG) become the
//! episodes' camera frames, each with its frame's step; `video` features are not read
//! (flywheel decodes no video), and the import says so.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use flywheel_core::episode::Episode;
use flywheel_core::lerobot::{ImportTask, ImportedFrame, episodes_of};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The dataset's directory (LeRobot's `root`: meta/info.json, data/...).
    dataset: PathBuf,
    /// The task the episodes are of: its observation and action sizes and control
    /// rate must be the dataset's.
    #[arg(long, default_value = "peg-slot")]
    task: String,
    /// The feature that is the task's observation, or several (comma separated) whose
    /// values, one after the other, are (for example
    /// `observation.state,observation.environment_state`: joints, then object pose).
    #[arg(long, default_value = "observation.state", value_delimiter = ',')]
    state: Vec<String>,
    /// The feature that is the task's action (absolute joint targets).
    #[arg(long, default_value = "action")]
    action: String,
    /// Directory for the MCAP files (one per episode); it must not exist or be empty.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: &Args, assets: Option<&Path>) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    crate::export::ensure_new(&args.out, "the episodes")?;
    let assets = crate::explicit_assets(assets)?;
    let task = worker::tasks::make_task(&args.task, assets.as_ref())?;
    let spec = task.spec();
    let state: Vec<&str> = args.state.iter().map(String::as_str).collect();
    let features = Features { state: &state, action: &args.action };
    let Imported { episodes, videos } = read_dataset(&args.dataset, spec, &features)?;
    if !videos.is_empty() {
        eprintln!("import: left out the video features {} (flywheel reads no video)", videos.join(", "));
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;
    for (name, e) in &episodes {
        worker::episode_file::write_episode(&args.out.join(name), e)?;
    }
    let successes = episodes.iter().filter(|(_, e)| e.meta.success).count();
    println!(
        "imported {} episodes ({} successful, {} frames) of {} into {} in {:.2} s",
        episodes.len(),
        successes,
        episodes.iter().map(|(_, e)| e.steps.len()).sum::<usize>(),
        spec.name,
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The features of a dataset that are a task's observation (their values one after
/// the other) and action.
pub(crate) struct Features<'a> {
    pub state: &'a [&'a str],
    pub action: &'a str,
}

impl Features<'static> {
    /// LeRobot's names, `flywheel import`'s defaults.
    pub const LEROBOT: Features<'static> = Features { state: &["observation.state"], action: "action" };
}

/// The episodes of the LeRobot v3.0 dataset at `dataset`, as demonstrations of the task
/// `spec`, each with its file name (an export's episodes keep the names they had; the
/// others are numbered). A dataset whose version, fps, features or shapes do not fit
/// is refused, naming `meta/info.json` (or the parquet file), the feature and the value.
pub(crate) fn read_dataset(
    dataset: &Path,
    spec: &worker::task::TaskSpec,
    features_of: &Features,
) -> anyhow::Result<Imported> {
    let info_path = dataset.join("meta/info.json");
    let text = std::fs::read_to_string(&info_path)
        .with_context(|| format!("{}: cannot read", info_path.display()))?;
    let info: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", info_path.display()))?;
    let bad = |what: String| anyhow::anyhow!("{}: {what}", info_path.display());
    let version = info["codebase_version"].as_str().unwrap_or("");
    if !version.starts_with("v3") {
        return Err(bad(format!("codebase_version {version:?}: flywheel reads LeRobot v3.0 datasets")));
    }
    let fps = info["fps"].as_f64().ok_or_else(|| bad("no fps".into()))?;
    if fps != spec.control_hz {
        return Err(bad(format!("fps {fps}, but task {} runs at {} Hz", spec.name, spec.control_hz)));
    }
    let features = info["features"].as_object().ok_or_else(|| bad("no features".into()))?;
    // The features `keys` (flag `flag`) give `want` floats, one after the other.
    let dims = |keys: &[&str], flag: &str, want: usize, what: &str| -> anyhow::Result<()> {
        let mut dims = Vec::new();
        for key in keys {
            let Some(f) = features.get(*key) else {
                let names: Vec<&str> = features.keys().map(String::as_str).collect();
                return Err(bad(format!(
                    "no feature {key:?} (its features: {}): give {flag} KEY",
                    names.join(", ")
                )));
            };
            let shape: Vec<u64> =
                f["shape"].as_array().into_iter().flatten().filter_map(|v| v.as_u64()).collect();
            let dtype = f["dtype"].as_str().unwrap_or("");
            let (&[dim], "float32" | "float64") = (&shape[..], dtype) else {
                return Err(bad(format!(
                    "{key}: {dtype} of shape {shape:?}, but task {} {what} floats",
                    spec.name
                )));
            };
            dims.push((key, dtype, dim));
        }
        let total: u64 = dims.iter().map(|d| d.2).sum();
        if total != want as u64 {
            let got = match &dims[..] {
                [(key, dtype, dim)] => format!("{key}: {dtype} of shape [{dim}]"),
                many => {
                    let keys: Vec<&str> = many.iter().map(|d| *d.0).collect();
                    let sizes: Vec<String> = many.iter().map(|d| d.2.to_string()).collect();
                    format!("{}: {} = {total} floats", keys.join(" + "), sizes.join(" + "))
                }
            };
            return Err(bad(format!("{got}, but task {} {what} {want} floats", spec.name)));
        }
        Ok(())
    };
    if features_of.state.is_empty() {
        return Err(bad("--state names no feature".into()));
    }
    dims(features_of.state, "--state", spec.obs_dim, "observes")?;
    dims(&[features_of.action], "--action", spec.act_dim, "acts with")?;
    if !features.contains_key("episode_index") {
        return Err(bad("no feature \"episode_index\"".into()));
    }
    let joints =
        features.get("flywheel.joints").is_some_and(|f| f["shape"] == serde_json::json!([spec.act_dim]));
    // The cameras: image features under LeRobot's observation.images. prefix.
    let cameras: Vec<(String, String)> = features
        .iter()
        .filter(|(_, f)| f["dtype"] == "image")
        .filter_map(|(key, _)| Some((key.clone(), key.strip_prefix("observation.images.")?.to_owned())))
        .collect();
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dataset.join("data"))
        .with_context(|| format!("{}: no data directory", dataset.display()))?
        .filter_map(|c| c.ok().map(|c| c.path()))
        .filter(|c| c.is_dir())
        .flat_map(|chunk| {
            std::fs::read_dir(chunk).into_iter().flatten().filter_map(|f| f.ok().map(|f| f.path()))
        })
        .filter(|f| f.extension().is_some_and(|e| e == "parquet"))
        .collect();
    paths.sort();
    if paths.is_empty() {
        bail!("{}: no data/chunk-*/file-*.parquet", dataset.display());
    }
    let mut frames = Vec::new();
    for path in &paths {
        let file = std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .and_then(|b| b.build())
            .with_context(|| format!("{}: not a parquet file", path.display()))?;
        for batch in reader {
            let batch = batch.with_context(|| format!("{}: cannot read", path.display()))?;
            read_frames(&batch, features_of, joints, &cameras, (spec.obs_dim, spec.act_dim), &mut frames)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        }
    }
    let task_info = ImportTask {
        name: spec.name.to_owned(),
        joint_names: spec.joint_names.iter().map(|s| s.to_string()).collect(),
        control_hz: spec.control_hz,
        max_reward: spec.max_reward,
    };
    let source = dataset.display().to_string();
    let episodes = episodes_of(frames, &task_info, &source).map_err(|e| anyhow::anyhow!("{source}: {e}"))?;
    let sources = sources(dataset)?;
    let episodes = episodes
        .into_iter()
        .map(|e| {
            let name = sources
                .get(&(e.meta.seed as i64))
                .cloned()
                .unwrap_or_else(|| format!("episode-{:06}.mcap", e.meta.seed));
            (name, e)
        })
        .collect();
    let videos = features.iter().filter(|(_, f)| f["dtype"] == "video").map(|(k, _)| k.clone()).collect();
    Ok(Imported { episodes, videos })
}

/// What [`read_dataset`] read of a dataset.
pub(crate) struct Imported {
    /// Its episodes, each with its file name.
    pub episodes: Vec<(String, Episode)>,
    /// Its `video` features, which flywheel does not read.
    pub videos: Vec<String>,
}

/// The file each episode came from, when `flywheel export` wrote the dataset (its
/// episodes' `flywheel/source`): a plain `*.mcap` file name, else left out.
fn sources(dataset: &Path) -> anyhow::Result<std::collections::BTreeMap<i64, String>> {
    let mut names = std::collections::BTreeMap::new();
    let path = dataset.join("meta/episodes/chunk-000/file-000.parquet");
    let Ok(file) = std::fs::File::open(&path) else { return Ok(names) };
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .with_context(|| format!("{}: not a parquet file", path.display()))?;
    for batch in reader {
        let batch = batch.with_context(|| format!("{}: cannot read", path.display()))?;
        let (Some(index), Some(source)) =
            (batch.column_by_name("episode_index"), batch.column_by_name("flywheel/source"))
        else {
            return Ok(names);
        };
        let index =
            integers(index, "episode_index").map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let Some(source) = source.as_string_opt::<i32>() else { return Ok(names) };
        for (i, name) in index.into_iter().zip(source.iter()) {
            let plain = name.filter(|n| n.ends_with(".mcap") && Path::new(n).file_name() == Some(n.as_ref()));
            if let Some(n) = plain {
                names.insert(i, n.to_owned());
            }
        }
    }
    Ok(names)
}

/// The frames of one record batch, appended to `frames`.
fn read_frames(
    batch: &RecordBatch,
    features: &Features,
    joints: bool,
    cameras: &[(String, String)],
    (obs_dim, act_dim): (usize, usize),
    frames: &mut Vec<ImportedFrame>,
) -> Result<(), String> {
    let column = |key: &str| batch.column_by_name(key).cloned();
    let need = |key: &str| column(key).ok_or_else(|| format!("no column {key:?}"));
    let mut state: Vec<Vec<f64>> = vec![Vec::new(); batch.num_rows()];
    for key in features.state {
        for (row, values) in state.iter_mut().zip(vectors(&need(key)?, key)?) {
            row.extend(values);
        }
    }
    let action = vectors(&need(features.action)?, features.action)?;
    let episode = integers(&need("episode_index")?, "episode_index")?;
    let joint_rows = if joints { Some(vectors(&need("flywheel.joints")?, "flywheel.joints")?) } else { None };
    let stage = match (column("flywheel.reward_stage"), column("next.reward")) {
        (Some(c), _) => Some(integers(&c, "flywheel.reward_stage")?),
        (None, Some(c)) => {
            Some(vectors(&c, "next.reward")?.into_iter().map(|r| r[0].round() as i64).collect())
        }
        (None, None) => None,
    };
    let flag = |key: &str| -> Result<Option<Vec<bool>>, String> {
        column(key)
            .map(|c| match c.data_type() {
                DataType::Boolean => Ok(c.as_boolean().iter().map(|b| b.unwrap_or(false)).collect()),
                other => Err(format!("{key}: {other}, expected bool")),
            })
            .transpose()
    };
    let (idle, perturbed, paused, success) = (
        flag("flywheel.idle")?,
        flag("flywheel.perturbed")?,
        flag("flywheel.paused")?,
        flag("next.success")?,
    );
    let at = |v: &Option<Vec<bool>>, i: usize| v.as_ref().is_some_and(|v| v[i]);
    let mut joint_rows = joint_rows.map(Vec::into_iter);
    // Each row's images are moved into its frame, not copied.
    let mut images: Vec<(&str, std::vec::IntoIter<Vec<u8>>)> = cameras
        .iter()
        .map(|(key, camera)| Ok((camera.as_str(), image_bytes(&need(key)?, key)?.into_iter())))
        .collect::<Result<_, String>>()?;
    let state_keys = features.state.join(" + ");
    for (i, ((state, action), episode_index)) in state.into_iter().zip(action).zip(episode).enumerate() {
        for (key, values, want) in
            [(&state_keys.as_str(), &state, obs_dim), (&features.action, &action, act_dim)]
        {
            if values.len() != want {
                return Err(format!("row {i}: {key} has {} values, expected {want}", values.len()));
            }
        }
        frames.push(ImportedFrame {
            episode_index,
            state,
            action,
            joints: joint_rows.as_mut().and_then(Iterator::next).unwrap_or_default(),
            reward_stage: stage.as_ref().map_or(0, |s| s[i].clamp(0, i64::from(u8::MAX)) as u8),
            idle: at(&idle, i),
            perturbed: at(&perturbed, i),
            paused: at(&paused, i),
            success: success.as_ref().map(|s| s[i]),
            images: images
                .iter_mut()
                .map(|(camera, rows)| (camera.to_string(), rows.next().expect("a row's image")))
                .collect(),
        });
    }
    Ok(())
}

/// A float column (scalar, fixed-size list or list of float32 or float64) as one vector
/// per row.
fn vectors(column: &ArrayRef, key: &str) -> Result<Vec<Vec<f64>>, String> {
    let floats = |a: &ArrayRef| -> Result<Vec<f64>, String> {
        match a.data_type() {
            DataType::Float32 => {
                Ok(a.as_primitive::<Float32Type>().values().iter().map(|&x| f64::from(x)).collect())
            }
            DataType::Float64 => Ok(a.as_primitive::<Float64Type>().values().to_vec()),
            other => Err(format!("{key}: values of {other}, expected float32 or float64")),
        }
    };
    if column.null_count() > 0 {
        return Err(format!("{key}: {} null rows", column.null_count()));
    }
    match column.data_type() {
        DataType::FixedSizeList(_, n) => {
            let list = column.as_fixed_size_list();
            let values = floats(list.values())?;
            let n = *n as usize;
            Ok((0..list.len())
                .map(|i| values[(list.offset() + i) * n..(list.offset() + i + 1) * n].to_vec())
                .collect())
        }
        DataType::List(_) => {
            let list = column.as_list::<i32>();
            let values = floats(list.values())?;
            let offsets = list.value_offsets();
            Ok((0..list.len())
                .map(|i| values[offsets[i] as usize..offsets[i + 1] as usize].to_vec())
                .collect())
        }
        DataType::Float32 | DataType::Float64 => Ok(floats(column)?.into_iter().map(|x| vec![x]).collect()),
        other => Err(format!("{key}: {other}, expected floats")),
    }
}

/// An `image` column (`struct<bytes, path>`, as LeRobot stores images inline) as each
/// row's encoded bytes.
fn image_bytes(column: &ArrayRef, key: &str) -> Result<Vec<Vec<u8>>, String> {
    let Some(images) = column.as_struct_opt() else {
        return Err(format!("{key}: {}, expected an image struct<bytes, path>", column.data_type()));
    };
    let Some(bytes) = images.column_by_name("bytes") else {
        return Err(format!("{key}: no bytes field (an image stored as a path only is not read)"));
    };
    let rows: Vec<Option<&[u8]>> = match bytes.data_type() {
        DataType::Binary => bytes.as_binary::<i32>().iter().collect(),
        DataType::LargeBinary => bytes.as_binary::<i64>().iter().collect(),
        other => return Err(format!("{key}: bytes of {other}, expected binary")),
    };
    rows.into_iter()
        .enumerate()
        .map(|(i, r)| r.map(<[u8]>::to_vec).ok_or_else(|| format!("row {i}: {key} has no image bytes")))
        .collect()
}

/// An integer column (int64 or int32) as i64s.
fn integers(column: &ArrayRef, key: &str) -> Result<Vec<i64>, String> {
    match column.data_type() {
        DataType::Int64 => Ok(column.as_primitive::<Int64Type>().values().to_vec()),
        DataType::Int32 => {
            Ok(column.as_primitive::<Int32Type>().values().iter().map(|&x| i64::from(x)).collect())
        }
        other => Err(format!("{key}: {other}, expected int64")),
    }
}
