//! `flywheel train`: behaviour cloning from recorded episodes into a policy artifact.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::Context;
use flywheel_core::episode::Episode;
use worker::policy::train::{BcConfig, train_bc};
use worker::record::read_episode;
use worker::task::make_task;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Task the policy is for.
    #[arg(long, default_value = "peg-slot")]
    task: String,
    /// Directory of MCAP episodes (e.g. from `flywheel demos`); failed episodes are skipped.
    #[arg(long, default_value = "demos")]
    demos: PathBuf,
    /// Directory for the policy artifact.
    #[arg(long, default_value = "policy")]
    out: PathBuf,
    /// Actions predicted per query.
    #[arg(long, default_value_t = BcConfig::default().chunk)]
    chunk: usize,
    /// Hidden layer widths, comma separated.
    #[arg(long, value_delimiter = ',', default_values_t = BcConfig::default().hidden)]
    hidden: Vec<usize>,
    #[arg(long, default_value_t = BcConfig::default().epochs)]
    epochs: usize,
    #[arg(long, default_value_t = BcConfig::default().batch)]
    batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = BcConfig::default().lr)]
    lr: f64,
    /// Share of episodes held out for validation.
    #[arg(long, default_value_t = BcConfig::default().val_fraction)]
    val_fraction: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Pause-filtered baseline: drop steps whose action moved less than EPS (paper: 0.0015).
    #[arg(long, value_name = "EPS")]
    filter_small_actions: Option<f64>,
    /// libtorch threads; default: libtorch's choice.
    #[arg(long)]
    threads: Option<i32>,
}

/// Reads every `*.mcap` in `dir`, sorted by name.
pub fn load_episodes(dir: &Path) -> anyhow::Result<Vec<(String, Episode)>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot list episodes", dir.display()))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    paths.sort();
    paths
        .iter()
        .map(|path| {
            let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            Ok((name, read_episode(path)?))
        })
        .collect()
}

pub fn run(args: &Args, assets: Option<&Path>) -> anyhow::Result<()> {
    if let Some(threads) = args.threads {
        tch::set_num_threads(threads);
    }
    let assets = crate::explicit_assets(assets)?;
    let task = make_task(&args.task, assets.as_ref())?;
    let (episodes, failed): (Vec<_>, Vec<_>) =
        load_episodes(&args.demos)?.into_iter().partition(|(_, e)| e.meta.success);
    let failed = failed.len();
    anyhow::ensure!(!episodes.is_empty(), "{}: no successful episodes to train on", args.demos.display());
    let config = BcConfig {
        chunk: args.chunk,
        hidden: args.hidden.clone(),
        epochs: args.epochs,
        batch: args.batch,
        lr: args.lr,
        val_fraction: args.val_fraction,
        seed: args.seed,
        filter_small_actions: args.filter_small_actions,
    };
    eprintln!(
        "train: {} episodes from {} ({failed} failed ones skipped), chunk {}, {} epochs",
        episodes.len(),
        args.demos.display(),
        config.chunk,
        config.epochs
    );
    let tty = std::io::stderr().is_terminal();
    let report = train_bc(task.spec(), &episodes, &config, &args.out, &mut |log| {
        let val = log.val_loss.map(|v| format!("{v:.4}")).unwrap_or_else(|| "-".into());
        let line =
            format!("epoch {:>3}/{}  train {:.4}  val {val}", log.epoch, config.epochs, log.train_loss);
        if tty {
            eprint!("\r{line}");
        } else {
            eprintln!("{line}");
        }
    })?;
    if tty {
        eprintln!();
    }
    let last = report.epochs.last();
    println!(
        "policy {} in {}: {} train / {} val samples ({} / {} episodes{}), final train loss {:.4}, val {}, {:.1} s ({:.0} samples/s)",
        &report.id[..16],
        args.out.display(),
        report.train_samples,
        report.val_samples,
        report.train_episodes,
        report.val_episodes,
        if args.filter_small_actions.is_some() {
            format!(", {} steps filtered", report.filtered_steps)
        } else {
            String::new()
        },
        last.map_or(f64::NAN, |l| l.train_loss),
        last.and_then(|l| l.val_loss).map_or("-".into(), |v| format!("{v:.4}")),
        report.seconds,
        (report.train_samples * config.epochs) as f64 / report.seconds
    );
    Ok(())
}
