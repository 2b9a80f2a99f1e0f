//! `flywheel publish`: one experiment's numbers into a results directory
//! (`docs/results`), then that directory's pages rewritten from every experiment
//! published into it.
//!
//! For the experiment it writes `OUT/TASK/`: the report (`flywheel report`: figures as
//! SVG and PNG, a summary) and `published.json`, which holds the results with their
//! provenance (the workers and builds that ran it, its wall time), the paired
//! comparisons the result table lacks, and the idle measures re-run over the kept base
//! failures. `OUT/README.md` and `OUT/claims.md` are then written from every
//! `OUT/*/published.json`, so tasks can be published one at a time, each from its own
//! database, and the pages always show all of them.

use flywheel_core::bundle::short;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use flywheel_core::published::sweep::{PointLine, SweepRecord};
use flywheel_core::published::{self, COMPARED, IdleMeasures, Published, arms, reinterval};
use flywheel_core::results::Results;
use flywheel_core::spec::{PolicyRef, Spec};
use flywheel_core::stats::PairedInterval;
use flywheel_report::docs;

use crate::cluster::{ReadFrom, open_source, read_spec, runtime};
use crate::rpc;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    source: ReadFrom,
    /// Experiment id (or a prefix, or its name).
    experiment: String,
    /// The spec it was submitted from, as the pages name it; checked against the
    /// experiment's id.
    #[arg(long)]
    spec: PathBuf,
    /// The results directory.
    #[arg(long, default_value = "docs/results")]
    out: PathBuf,
    /// Joint-motion figures (paper Fig. 2) per arm of round 0.
    #[arg(long, default_value_t = 1)]
    episodes_per_arm: usize,
}

pub fn run(args: &Args, data_dir: &Path) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let (mut control, mut workers, embedded) = open_source(&args.source, data_dir).await?;
        let written = match rpc::results(&mut control, &args.experiment).await {
            Ok(results) => publish(&mut control, &mut workers, results, args).await,
            // Not an experiment: a sweep of that name, published as one page.
            Err(e) => match crate::cluster::sweep_results(&mut control, &args.experiment).await? {
                Some(points) => publish_sweep(&mut control, points, args).await,
                None => Err(e),
            },
        };
        if let Some(e) = embedded {
            e.close().await?;
        }
        for f in written? {
            println!("{}", f.display());
        }
        anyhow::Ok(())
    })
}

async fn publish(
    control: &mut client::Control,
    workers: &mut client::Worker,
    results: Results,
    args: &Args,
) -> anyhow::Result<Vec<PathBuf>> {
    let (points, _) = read_spec(&args.spec)?;
    // A sweep's point is published on its own: the one the experiment is.
    let spec = points.iter().find(|p| p.name == results.name).unwrap_or(&points[0]);
    check_spec_is(spec, &results, &args.spec)?;
    let provenance = rpc::provenance(control, &results.experiment_id).await?;

    let dir = args.out.join(&results.task);
    if dir.exists() {
        std::fs::remove_dir_all(&dir)
            .with_context(|| format!("{}: cannot clear the task's earlier pages", dir.display()))?;
    }
    let episodes = rpc::episodes(control, &results.experiment_id, false).await?;
    let files = crate::report::write(workers, &results, &episodes, &dir, args.episodes_per_arm).await?;
    let figures: Vec<String> = files
        .iter()
        .filter(|f| f.extension().is_some_and(|e| e == "svg" || e == "png"))
        .filter_map(|f| f.strip_prefix(&args.out).ok())
        .map(|f| f.to_string_lossy().into_owned())
        .collect();

    let comparisons = published::comparisons(&results, &episodes);
    let splits = published::splits(&results, &episodes);
    // The base arm's kept failures of round 0, every replicate: its evaluation's and
    // its collection's, the same policy and strategy from other start states.
    let base_arms: Vec<u32> =
        published::replicate_rows(&results, arms::BASE, 0).iter().map(|r| r.arm).collect();
    let mut measures = IdleMeasures::new(&COMPARED);
    let mut coordinates = Vec::new();
    for e in episodes.iter().filter(|e| base_arms.contains(&e.arm) && e.round == 0 && !e.success) {
        let Some(hash) = e.artifact.as_deref() else { continue };
        let bytes = client::fetch(workers, hash).await.map_err(anyhow::Error::msg)?;
        let episode = worker::episode_file::read_from(&bytes, Path::new(hash))?;
        if coordinates.is_empty() {
            coordinates = episode.meta.joint_names.clone();
        }
        measures.add(&episode);
    }
    let record = Published {
        spec: args.spec.to_string_lossy().into_owned(),
        results,
        provenance,
        published_by: crate::VERSION.to_owned(),
        machine: machine(),
        published_unix_ms: coordinator::db::now_unix_ms(),
        coordinates,
        figures,
        comparisons,
        idle_measures: (measures.episodes > 0).then_some(measures),
        splits,
    };
    let record_path = dir.join(docs::RECORD);
    write(&record_path, &(serde_json::to_string_pretty(&record)? + "\n"))?;
    let mut written = files;
    written.push(record_path);
    written.extend(pages(&args.out)?);
    Ok(written)
}

/// The folder of `OUT` that sweeps are published into.
pub const SWEEPS: &str = "regime";

/// A sweep's points into `OUT/regime/`: `NAME.json` (the record: each point's line,
/// results and provenance), `NAME-gain.svg`/`.png` (PIP's gain against the share of
/// base failures that idle) and the folder's README.md, rewritten from every record
/// in it. Every point the database has is published, finished or not, and every
/// point the record already held that the database lacks is kept.
async fn publish_sweep(
    control: &mut client::Control,
    points: Vec<Results>,
    args: &Args,
) -> anyhow::Result<Vec<PathBuf>> {
    use flywheel_core::published::sweep::{merge_points, point_lines};
    let (specs, _) = read_spec(&args.spec)?;
    // `r` is one of the spec's points, as run.
    let point_of_spec = |r: &Results| -> anyhow::Result<()> {
        let Some(spec) = specs.iter().find(|s| s.name == r.name) else {
            bail!("{}: its sweep has no point {} ({})", args.spec.display(), r.name, short(&r.experiment_id));
        };
        check_spec_is(spec, r, &args.spec)
    };
    for r in &points {
        point_of_spec(r)?;
    }
    let mut fresh = Vec::new();
    for r in points {
        let provenance = rpc::provenance(control, &r.experiment_id).await?;
        fresh.push((r, provenance));
    }
    let dir = args.out.join(SWEEPS);
    std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    // The points published before and not in this database (a sweep run in parts,
    // `flywheel run --points`) stay as they were recorded.
    let record_path = dir.join(format!("{}.json", args.experiment));
    let recorded: Option<SweepRecord> =
        record_path.exists().then(|| read_record(&record_path)).transpose()?;
    let (merged, stale) = merge_points(recorded.as_ref(), fresh, |r| point_of_spec(r).is_ok());
    for name in stale {
        eprintln!(
            "publish: {}: point {name} left out: {} no longer has it",
            record_path.display(),
            args.spec.display()
        );
    }
    let (points, provenance): (Vec<Results>, Vec<_>) = merged.into_iter().unzip();
    let lines = point_lines(&points);
    let confidence = points.first().map_or(0.9, |p| p.confidence);
    let task = points.first().map(|p| p.task.clone()).unwrap_or_default();
    let figures = gain_figure(&dir, &args.experiment, &lines, confidence)?;
    let record = SweepRecord {
        sweep: args.experiment.clone(),
        spec: args.spec.to_string_lossy().into_owned(),
        task,
        confidence,
        lines,
        points,
        provenance,
        figures: figures
            .iter()
            .filter_map(|f| f.file_name())
            .map(|f| f.to_string_lossy().into_owned())
            .collect(),
        published_by: crate::VERSION.to_owned(),
        machine: machine(),
        published_unix_ms: coordinator::db::now_unix_ms(),
    };
    write(&record_path, &(serde_json::to_string_pretty(&record)? + "\n"))?;
    let mut written = figures;
    written.extend([record_path, sweeps_page(&dir)?]);
    Ok(written)
}

/// A sweep's figure, PIP's gain against the share of base failures that idle, drawn
/// from its `lines` into `dir` (none while no point has both numbers).
fn gain_figure(
    dir: &Path,
    sweep: &str,
    lines: &[PointLine],
    confidence: f64,
) -> anyhow::Result<Vec<PathBuf>> {
    let title = format!("{sweep}: PIP's gain against base failures that idle");
    let stem = dir.join(format!("{sweep}-gain"));
    match flywheel_report::gain_vs_idle(lines, &title, confidence, &stem) {
        Ok(files) => Ok(files),
        // No point has both numbers yet: the page says so by its table.
        Err(flywheel_report::Error::NoData { .. }) => Ok(Vec::new()),
        Err(e) => Err(e.into()),
    }
}

/// The sweep records of `dir` (`NAME.json`), in name order, with their paths.
fn sweep_records(dir: &Path) -> anyhow::Result<Vec<(PathBuf, SweepRecord)>> {
    let mut records = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("{}: cannot list", dir.display()))? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "json") {
            let record: SweepRecord = read_record(&path)?;
            records.push((path, record));
        }
    }
    records.sort_by(|a, b| a.1.sweep.cmp(&b.1.sweep));
    Ok(records)
}

/// Rewrites `dir/README.md` from every sweep record in `dir`; returns the page.
fn sweeps_page(dir: &Path) -> anyhow::Result<PathBuf> {
    let records: Vec<SweepRecord> = sweep_records(dir)?.into_iter().map(|(_, r)| r).collect();
    write_sweeps_page(dir, &records)
}

/// Writes `dir/README.md` from the sweep `records` (in name order); returns the page.
fn write_sweeps_page(dir: &Path, records: &[SweepRecord]) -> anyhow::Result<PathBuf> {
    let page = dir.join(docs::README);
    write(&page, &docs::sweeps_page(records))?;
    Ok(page)
}

#[derive(Debug, clap::Args)]
pub struct PagesArgs {
    /// The results directory.
    #[arg(default_value = "docs/results")]
    out: PathBuf,
}

/// `flywheel pages`: every page of a results directory written again from its records
/// alone, no database: each `TASK/published.json` with its task page and the figures
/// drawn from its table, each sweep record of `regime/` with its figure and page, then
/// `README.md` and `claims.md`. A record written with Wald paired intervals has them
/// recomputed as Newcombe's from the counts it holds ([`reinterval`]) and is written
/// back; one whose counts do not pin its tables down is kept as it is and said so.
pub fn rewrite(args: &PagesArgs) -> anyhow::Result<()> {
    let kind = PairedInterval::default();
    let out = &args.out;
    let mut written = Vec::new();
    let said = |path: &Path, outcome: &Result<reinterval::Outcome, String>| match outcome {
        Ok(reinterval::Outcome::Current) => {}
        Ok(reinterval::Outcome::Recomputed(n)) => {
            eprintln!("{}: {n} paired intervals recomputed as {}'s", path.display(), kind.name())
        }
        Err(e) => eprintln!("{}: kept with its Wald intervals: {e}", path.display()),
    };
    let mut records = Vec::new();
    for (dir, mut record) in task_records(out)? {
        let path = dir.join(docs::RECORD);
        let outcome = reinterval::published(&mut record, kind);
        said(&path, &outcome);
        if let Ok(reinterval::Outcome::Recomputed(_)) = outcome {
            write(&path, &(serde_json::to_string_pretty(&record)? + "\n"))?;
            written.push(path);
            written.extend(crate::report::result_figures(&record.results, &dir, &mut false)?);
        }
        let files: Vec<PathBuf> = record.figures.iter().map(|f| out.join(f)).collect();
        let page = dir.join(docs::README);
        write(&page, &crate::report::summary_page(&record.results, &files, &dir)?)?;
        written.push(page);
        records.push(record);
    }
    let sweeps = out.join(SWEEPS);
    if sweeps.is_dir() {
        let mut swept = Vec::new();
        for (path, mut record) in sweep_records(&sweeps)? {
            let outcome = reinterval::sweep(&mut record, kind);
            said(&path, &outcome);
            if let Ok(reinterval::Outcome::Recomputed(_)) = outcome {
                written.extend(gain_figure(&sweeps, &record.sweep, &record.lines, record.confidence)?);
                write(&path, &(serde_json::to_string_pretty(&record)? + "\n"))?;
                written.push(path);
            }
            swept.push(record);
        }
        written.push(write_sweeps_page(&sweeps, &swept)?);
    }
    written.extend(write_pages(out, &records)?);
    for f in written {
        println!("{}", f.display());
    }
    Ok(())
}

/// Rewrites `OUT/README.md` and `OUT/claims.md` from every `OUT/*/published.json`,
/// in task order; returns the pages.
pub fn pages(out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let records: Vec<Published> = task_records(out)?.into_iter().map(|(_, r)| r).collect();
    write_pages(out, &records)
}

/// Every `OUT/*/published.json`, with its folder, in task order.
fn task_records(out: &Path) -> anyhow::Result<Vec<(PathBuf, Published)>> {
    let mut records: Vec<(PathBuf, Published)> = Vec::new();
    let listing = std::fs::read_dir(out).with_context(|| format!("{}: cannot list", out.display()))?;
    for entry in listing {
        let dir = entry?.path();
        let path = dir.join(docs::RECORD);
        if !path.is_file() {
            continue;
        }
        let record = read_record(&path)?;
        records.push((dir, record));
    }
    records.sort_by(|a, b| a.1.results.task.cmp(&b.1.results.task));
    Ok(records)
}

/// Writes `OUT/README.md` and `OUT/claims.md` from `records` (in task order); returns
/// the pages.
fn write_pages(out: &Path, records: &[Published]) -> anyhow::Result<Vec<PathBuf>> {
    let readme = out.join(docs::README);
    write(&readme, &docs::readme(records, &out.display().to_string()))?;
    let claims = out.join(docs::CLAIMS);
    write(&claims, &docs::claims(records))?;
    Ok(vec![readme, claims])
}

/// Refuses to publish `results` as run from `spec` (the point of `path` it names)
/// unless it is that experiment. A spec naming policies by path (or served ones without
/// their id) has its id only once they are uploaded (or asked), so it is taken at its
/// word.
fn check_spec_is(spec: &Spec, results: &Results, path: &Path) -> anyhow::Result<()> {
    let by_hash =
        spec.policies.values().all(|p| !matches!(p, PolicyRef::Path(_) | PolicyRef::Served { id: None, .. }));
    if by_hash && spec.id() != results.experiment_id {
        bail!(
            "{}: this spec is experiment {}, not {} ({}): publish names the spec it was run from",
            path.display(),
            short(&spec.id()),
            short(&results.experiment_id),
            results.name
        );
    }
    Ok(())
}

/// A record `flywheel publish` wrote (an experiment's or a sweep's), read back.
fn read_record<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{}: not a record `flywheel publish` wrote", path.display()))
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))
}

/// This machine in a few words: its CPU model, CPU threads and memory.
fn machine() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name").and_then(|r| r.split_once(':')).map(|(_, m)| m.trim()))
        .unwrap_or("unknown CPU");
    let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let kib: u64 = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|r| r.split_whitespace().next()?.parse().ok())
        .unwrap_or(0);
    format!(
        "{model}, {} CPU threads, {:.1} GiB",
        crate::default_threads(),
        kib as f64 / f64::from(1u32 << 20)
    )
}
