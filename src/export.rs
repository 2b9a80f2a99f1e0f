//! `flywheel export`: episodes (a directory of MCAP files: demonstrations, kept
//! rollouts) as a LeRobot v3.0 dataset that `LeRobotDataset(repo_id, root=DIR)` loads
//! offline. What the dataset holds is `flywheel_core::lerobot`'s; this writes it:
//! `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`,
//! `meta/episodes/chunk-000/file-000.parquet` and `data/chunk-XXX/file-XXX.parquet`,
//! Snappy-compressed with one row group per episode, as LeRobot's own writer does.
//! Camera frames are `image` columns, `struct<bytes: binary, path: string>` with the
//! PNG inline and no path, as LeRobot's (Hugging Face `datasets`') `Image` stores them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    RecordBatch, StringArray, StructArray, UInt64Array,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use flywheel_core::lerobot::{CHUNKS_SIZE, DATA_FILE_MB, Dataset, Dtype, Rgb, Values, dataset};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A directory of MCAP episodes (`flywheel demos --out`, `flywheel rollout --out`),
    /// exported in file-name order; or give --experiment.
    #[arg(required_unless_present = "experiment", conflicts_with = "experiment")]
    episodes: Option<PathBuf>,
    /// Or an experiment (id, prefix or name): the episodes it kept (its spec's `keep`),
    /// in arm, round and trial order.
    #[arg(long)]
    experiment: Option<String>,
    /// With --experiment: only these arms (repeatable, or comma separated).
    #[arg(long, value_delimiter = ',', requires = "experiment")]
    arm: Vec<String>,
    /// With --experiment: only this round (0: the first evaluation and its collection).
    #[arg(long, requires = "experiment")]
    round: Option<u32>,
    #[command(flatten)]
    source: crate::cluster::ReadFrom,
    /// The dataset's directory (LeRobot's `root`); it must not exist or be empty.
    #[arg(long)]
    out: PathBuf,
    /// The natural-language task of every episode (LeRobot's `task`); default: the
    /// task's name.
    #[arg(long)]
    task: Option<String>,
    /// `robot_type` in `meta/info.json`.
    #[arg(long)]
    robot_type: Option<String>,
    /// Only the successful episodes, or only the failed ones.
    #[arg(long, value_parser = ["success", "failure"])]
    outcome: Option<String>,
    /// The state, action, joints, prediction and scale as float64: exactly flywheel's
    /// values, so that `flywheel import` gives back the same episodes (default float32,
    /// as LeRobot's datasets are).
    #[arg(long)]
    float64: bool,
    /// Leave the episodes' camera frames out (an image feature needs one at every
    /// frame: episodes rendered every N > 1 steps export only without them).
    #[arg(long)]
    no_images: bool,
}

pub fn run(args: &Args, data_dir: &Path) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    ensure_new(&args.out, "the dataset")?;
    let (mut episodes, from) = match (&args.episodes, &args.experiment) {
        (Some(dir), _) => (crate::train::load_episodes(dir)?, dir.display().to_string()),
        (None, Some(id)) => (
            crate::cluster::runtime()?.block_on(kept_episodes(args, id, data_dir))?,
            format!("experiment {id}"),
        ),
        (None, None) => bail!("give a directory of episodes or --experiment"),
    };
    // An experiment's episodes were chosen by outcome before they were fetched.
    if let Some(outcome) = args.outcome.as_ref().filter(|_| args.episodes.is_some()) {
        episodes.retain(|(_, e)| e.meta.success == (outcome == "success"));
    }
    if episodes.is_empty() {
        bail!("{from}: no episodes to export");
    }
    if args.no_images {
        episodes.iter_mut().for_each(|(_, e)| e.frames.clear());
    }
    let task = |e: &flywheel_core::episode::Episode| args.task.clone().unwrap_or_else(|| e.meta.task.clone());
    let precision = if args.float64 { Dtype::Float64 } else { Dtype::Float32 };
    let data =
        dataset(&episodes, &task, precision, &decode_png).map_err(|e| anyhow::anyhow!("{from}: {e}"))?;
    let files = write(&data, &args.out, args.robot_type.as_deref())?;
    println!(
        "exported {} episodes ({} frames, {} data files) to {} in {:.2} s ({:.0} episodes/s)",
        data.episodes.len(),
        data.frames,
        files,
        args.out.display(),
        started.elapsed().as_secs_f64(),
        data.episodes.len() as f64 / started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// A PNG frame as 8-bit RGB (what `flywheel demos --render` records).
pub(crate) fn decode_png(data: &[u8]) -> Result<Rgb, String> {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(data));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| format!("not a PNG: {e}"))?;
    let mut pixels = vec![0; reader.output_buffer_size().ok_or("a PNG too large")?];
    let info = reader.next_frame(&mut pixels).map_err(|e| format!("not a PNG: {e}"))?;
    if info.color_type != png::ColorType::Rgb || info.bit_depth != png::BitDepth::Eight {
        return Err(format!(
            "a {:?} {:?} PNG: only 8-bit RGB images export",
            info.color_type, info.bit_depth
        ));
    }
    pixels.truncate(info.buffer_size());
    Ok(Rgb { width: info.width, height: info.height, pixels })
}

/// LeRobot's `image` column type: the encoded image and its file path (none here).
fn image_type() -> DataType {
    DataType::Struct(image_fields())
}

fn image_fields() -> Fields {
    Fields::from(vec![Field::new("bytes", DataType::Binary, true), Field::new("path", DataType::Utf8, true)])
}

/// Refuses `dir` when it exists and is not empty: an export or import never writes into
/// what is already there.
pub(crate) fn ensure_new(dir: &Path, what: &str) -> anyhow::Result<()> {
    if dir.exists() && std::fs::read_dir(dir).map(|mut d| d.next().is_some()).unwrap_or(true) {
        bail!("{}: exists and is not empty: give a new directory for {what}", dir.display());
    }
    Ok(())
}

/// The episodes experiment `id` kept, of the arms, round and outcome asked for, named
/// `ARM-rROUND-tTRIAL.mcap`, fetched from the coordinator (or the local database).
async fn kept_episodes(
    args: &Args,
    id: &str,
    data_dir: &Path,
) -> anyhow::Result<Vec<(String, flywheel_core::episode::Episode)>> {
    let (mut control, mut workers, embedded) = crate::cluster::open_source(&args.source, data_dir).await?;
    let results = crate::rpc::results(&mut control, id).await?;
    let names: std::collections::BTreeMap<u32, String> =
        results.rows.iter().map(|r| (r.arm, r.name.clone())).collect();
    if let Some(unknown) = args.arm.iter().find(|a| !names.values().any(|n| n == *a)) {
        bail!(
            "experiment {id}: no arm {unknown:?} (its arms: {})",
            names.values().cloned().collect::<Vec<_>>().join(", ")
        );
    }
    let mut kept = crate::rpc::episodes(&mut control, &results.experiment_id, true).await?;
    kept.retain(|e| {
        (args.arm.is_empty() || names.get(&e.arm).is_some_and(|n| args.arm.contains(n)))
            && args.round.is_none_or(|r| e.round == r)
            && args.outcome.as_ref().is_none_or(|o| e.success == (o == "success"))
    });
    kept.sort_by_key(|e| (e.arm, e.round, e.trial));
    let mut episodes = Vec::with_capacity(kept.len());
    for e in &kept {
        let hash = e.artifact.as_deref().expect("kept episodes have an artifact");
        let bytes = client::fetch(&mut workers, hash).await.map_err(anyhow::Error::msg)?;
        let name =
            format!("{}-r{}-t{:05}.mcap", names.get(&e.arm).map_or("arm", String::as_str), e.round, e.trial);
        episodes.push((name.clone(), worker::episode_file::read_from(&bytes, Path::new(&name))?));
    }
    if let Some(embedded) = embedded {
        embedded.close().await?;
    }
    if episodes.is_empty() {
        bail!(
            "experiment {id}: kept no episodes of those arms and rounds (its spec's keep = \"all\" or \"failures\" keeps them)"
        );
    }
    Ok(episodes)
}

/// Writes `data` as a LeRobot dataset into `out`; the number of data files.
pub fn write(data: &Dataset, out: &Path, robot_type: Option<&str>) -> anyhow::Result<u32> {
    let placement = write_frames(data, out)?;
    write_episodes(data, &placement, out)?;
    write_tasks(&data.tasks, out)?;
    let json = |name: &str, value: serde_json::Value| -> anyhow::Result<()> {
        let path = out.join("meta").join(name);
        let text = serde_json::to_string_pretty(&value).expect("JSON values serialise");
        std::fs::write(&path, text + "\n").with_context(|| format!("{}: cannot write", path.display()))
    };
    json("info.json", data.info(robot_type))?;
    json("stats.json", data.stats())?;
    Ok(placement.last().map_or(0, |p| p.0 * CHUNKS_SIZE + p.1 + 1))
}

fn properties() -> WriterProperties {
    WriterProperties::builder().set_compression(Compression::SNAPPY).build()
}

fn create(path: &Path) -> anyhow::Result<std::fs::File> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    }
    std::fs::File::create(path).with_context(|| format!("{}: cannot create", path.display()))
}

fn parquet_path(out: &Path, folder: &str, chunk: u32, file: u32) -> PathBuf {
    out.join(folder).join(format!("chunk-{chunk:03}")).join(format!("file-{file:03}.parquet"))
}

/// The data files: episodes in order, a row group each, a new file once one holds
/// about [`DATA_FILE_MB`]. Per episode, its (chunk, file).
fn write_frames(data: &Dataset, out: &Path) -> anyhow::Result<Vec<(u32, u32)>> {
    let fields: Vec<Field> = data
        .features
        .iter()
        .map(|f| {
            let element = match f.dtype {
                Dtype::Float32 => DataType::Float32,
                Dtype::Float64 => DataType::Float64,
                Dtype::Int64 => DataType::Int64,
                Dtype::Bool => DataType::Boolean,
                Dtype::Image => image_type(),
            };
            if f.dim == 1 {
                Field::new(&f.key, element, false)
            } else {
                let item = Arc::new(Field::new("element", element, true));
                Field::new(&f.key, DataType::FixedSizeList(item, f.dim as i32), false)
            }
        })
        .collect();
    let schema = Arc::new(Schema::new(fields));
    let budget = (DATA_FILE_MB << 20) / data.frame_bytes().max(1);
    let (mut placement, mut writer, mut in_file) =
        (Vec::new(), None::<(ArrowWriter<std::fs::File>, PathBuf)>, 0u64);
    let (mut chunk, mut file) = (0u32, 0u32);
    for e in &data.episodes {
        if writer.is_some() && in_file + u64::from(e.length) > budget {
            let (w, path) = writer.take().expect("open");
            w.close().with_context(|| format!("{}: cannot finish", path.display()))?;
            file += 1;
            if file == CHUNKS_SIZE {
                (chunk, file) = (chunk + 1, 0);
            }
            in_file = 0;
        }
        if writer.is_none() {
            let path = parquet_path(out, "data", chunk, file);
            let w = ArrowWriter::try_new(create(&path)?, schema.clone(), Some(properties()))
                .with_context(|| format!("{}: cannot start", path.display()))?;
            writer = Some((w, path));
        }
        let (w, path) = writer.as_mut().expect("open");
        let rows = e.from as usize..e.to as usize;
        let columns: Vec<ArrayRef> = data
            .features
            .iter()
            .zip(&data.values)
            .map(|(f, v)| column(v, f.dim, rows.clone()))
            .collect::<anyhow::Result<_>>()?;
        let batch = RecordBatch::try_new(schema.clone(), columns)?;
        w.write(&batch)
            .and_then(|()| w.flush())
            .with_context(|| format!("{}: cannot write", path.display()))?;
        in_file += u64::from(e.length);
        placement.push((chunk, file));
    }
    if let Some((w, path)) = writer {
        w.close().with_context(|| format!("{}: cannot finish", path.display()))?;
    }
    Ok(placement)
}

/// Frames `rows` of a feature of `dim` values per frame, as its column.
fn column(values: &Values, dim: usize, rows: std::ops::Range<usize>) -> anyhow::Result<ArrayRef> {
    let span = rows.start * dim..rows.end * dim;
    let flat: ArrayRef = match values {
        Values::F32(v) => Arc::new(Float32Array::from(v[span].to_vec())),
        Values::F64(v) => Arc::new(Float64Array::from(v[span].to_vec())),
        Values::I64(v) => Arc::new(Int64Array::from(v[span].to_vec())),
        Values::Bool(v) => Arc::new(BooleanArray::from(v[span].to_vec())),
        Values::Image(images) => {
            let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(&images[span]));
            let paths: ArrayRef = Arc::new(StringArray::new_null(bytes.len()));
            return Ok(Arc::new(StructArray::try_new(image_fields(), vec![bytes, paths], None)?));
        }
    };
    if dim == 1 {
        return Ok(flat);
    }
    let item = Arc::new(Field::new("element", flat.data_type().clone(), true));
    Ok(Arc::new(FixedSizeListArray::try_new(item, dim as i32, flat, None)?))
}

/// `meta/episodes/chunk-000/file-000.parquet`: LeRobot's columns (episodes in order),
/// then flywheel's labels of each episode under `flywheel/`.
fn write_episodes(data: &Dataset, placement: &[(u32, u32)], out: &Path) -> anyhow::Result<()> {
    let e = &data.episodes;
    let ints = |f: &dyn Fn(usize) -> i64| -> ArrayRef {
        Arc::new(Int64Array::from((0..e.len()).map(f).collect::<Vec<_>>()))
    };
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for record in e {
        tasks.values().append_value(&record.task);
        tasks.append(true);
    }
    let strings = |f: &dyn Fn(usize) -> String| -> ArrayRef {
        Arc::new(StringArray::from((0..e.len()).map(f).collect::<Vec<String>>()))
    };
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("episode_index", ints(&|i| i64::from(e[i].index))),
        ("tasks", Arc::new(tasks.finish())),
        ("length", ints(&|i| i64::from(e[i].length))),
        ("data/chunk_index", ints(&|i| i64::from(placement[i].0))),
        ("data/file_index", ints(&|i| i64::from(placement[i].1))),
        ("dataset_from_index", ints(&|i| e[i].from as i64)),
        ("dataset_to_index", ints(&|i| e[i].to as i64)),
        ("meta/episodes/chunk_index", ints(&|_| 0)),
        ("meta/episodes/file_index", ints(&|_| 0)),
        ("flywheel/success", Arc::new(BooleanArray::from(e.iter().map(|r| r.success).collect::<Vec<_>>()))),
        ("flywheel/max_reward", ints(&|i| i64::from(e[i].max_reward))),
        ("flywheel/idle_segments", ints(&|i| i64::from(e[i].idle_segments))),
        ("flywheel/strategy", strings(&|i| e[i].strategy.clone())),
        ("flywheel/policy", strings(&|i| e[i].policy.clone())),
        ("flywheel/seed", Arc::new(UInt64Array::from(e.iter().map(|r| r.seed).collect::<Vec<_>>()))),
        ("flywheel/source", strings(&|i| e[i].source.clone())),
    ];
    write_table(&parquet_path(out, "meta/episodes", 0, 0), columns, HashMap::new())
}

/// `meta/tasks.parquet` as pandas writes a frame indexed by task: `task_index`, then the
/// index column with the pandas metadata that makes it the index again (LeRobot reads
/// a frame's task by `tasks.iloc[task_index].name`).
fn write_tasks(tasks: &[String], out: &Path) -> anyhow::Result<()> {
    let pandas = serde_json::json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ]
    });
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("task_index", Arc::new(Int64Array::from((0..tasks.len() as i64).collect::<Vec<_>>()))),
        ("__index_level_0__", Arc::new(StringArray::from(tasks.to_vec()))),
    ];
    write_table(
        &out.join("meta/tasks.parquet"),
        columns,
        HashMap::from([("pandas".to_owned(), pandas.to_string())]),
    )
}

fn write_table(
    path: &Path,
    columns: Vec<(&str, ArrayRef)>,
    metadata: HashMap<String, String>,
) -> anyhow::Result<()> {
    let fields: Vec<Field> =
        columns.iter().map(|(name, a)| Field::new(*name, a.data_type().clone(), false)).collect();
    let schema = Arc::new(Schema::new_with_metadata(fields, metadata));
    let batch = RecordBatch::try_new(schema.clone(), columns.into_iter().map(|(_, a)| a).collect())?;
    let mut w = ArrowWriter::try_new(create(path)?, schema, Some(properties()))?;
    w.write(&batch).with_context(|| format!("{}: cannot write", path.display()))?;
    w.close().with_context(|| format!("{}: cannot finish", path.display()))?;
    Ok(())
}
