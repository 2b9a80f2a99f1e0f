//! `flywheel train`: behaviour cloning from recorded episodes into a policy artifact.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::Context;
use flywheel_core::episode::Episode;
use flywheel_core::spec::ExecutionSpec;
use worker::episode_file::read_episode;
use worker::policy::train::{TrainConfig, train_bc};
use worker::rollout::RolloutConfig;
use worker::tasks::make_task;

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
    #[arg(long, default_value_t = TrainConfig::default().chunk)]
    chunk: u32,
    /// Hidden layer widths, comma separated.
    #[arg(long, value_delimiter = ',', default_values_t = TrainConfig::default().hidden)]
    hidden: Vec<u32>,
    #[arg(long, default_value_t = TrainConfig::default().epochs)]
    epochs: u32,
    #[arg(long, default_value_t = TrainConfig::default().batch)]
    batch: u32,
    /// Peak learning rate of AdamW (after the warmup, cosine-decayed to 0).
    #[arg(long, default_value_t = TrainConfig::default().lr)]
    lr: f64,
    /// AdamW's decoupled weight decay.
    #[arg(long, default_value_t = TrainConfig::default().weight_decay)]
    weight_decay: f64,
    /// Optimiser steps of linear warmup.
    #[arg(long, default_value_t = TrainConfig::default().warmup_steps)]
    warmup_steps: u32,
    /// Power of the EMA decay 1 - (1 + step)^-power; 0 saves the live weights.
    #[arg(long, default_value_t = TrainConfig::default().ema_power)]
    ema_power: f64,
    /// Largest EMA decay.
    #[arg(long, default_value_t = TrainConfig::default().ema_max)]
    ema_max: f64,
    /// Floor of the Laplace scale (normalised action units).
    #[arg(long, default_value_t = TrainConfig::default().min_scale)]
    min_scale: f64,
    /// Held-out start states each checkpoint is rolled out from (0: keep the last weights).
    #[arg(long, default_value_t = TrainConfig::default().select_trials)]
    select_trials: u32,
    /// Epochs between checkpoint evaluations (the last is always evaluated).
    #[arg(long, default_value_t = TrainConfig::default().select_every)]
    select_every: u32,
    /// Open-loop steps of the selection rollouts (the experiment's execution).
    #[arg(long, default_value_t = ExecutionSpec::default().open_loop)]
    open_loop: u32,
    /// Step budget of the selection rollouts; default: the task's.
    #[arg(long)]
    max_steps: Option<u32>,
    /// Share of episodes held out for validation.
    #[arg(long, default_value_t = TrainConfig::default().val_fraction)]
    val_fraction: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Pause-filtered baseline: drop steps whose action moved less than EPS (paper: 0.0015).
    #[arg(long, value_name = "EPS")]
    filter_small_actions: Option<f64>,
    /// libtorch threads; default: libtorch's choice.
    #[arg(long)]
    threads: Option<usize>,
}

/// Every `*.mcap` in `dir`, sorted by name: (file name, path).
pub fn episode_files(dir: &Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot list episodes", dir.display()))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    paths.sort();
    Ok(paths
        .into_iter()
        .map(|path| (path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(), path))
        .collect())
}

/// Reads every `*.mcap` in `dir`, sorted by name.
pub fn load_episodes(dir: &Path) -> anyhow::Result<Vec<(String, Episode)>> {
    episode_files(dir)?.into_iter().map(|(name, path)| Ok((name, read_episode(&path)?))).collect()
}

pub fn run(args: &Args, assets: Option<&Path>) -> anyhow::Result<()> {
    if let Some(threads) = args.threads {
        worker::kernels::set_torch_threads(threads);
    }
    let assets = crate::explicit_assets(assets)?;
    let mut task = make_task(&args.task, assets.as_ref())?;
    let (episodes, failed): (Vec<_>, Vec<_>) =
        load_episodes(&args.demos)?.into_iter().partition(|(_, e)| e.meta.success);
    let failed = failed.len();
    anyhow::ensure!(!episodes.is_empty(), "{}: no successful episodes to train on", args.demos.display());
    let config = TrainConfig {
        chunk: args.chunk,
        hidden: args.hidden.clone(),
        epochs: args.epochs,
        batch: args.batch,
        lr: args.lr,
        weight_decay: args.weight_decay,
        warmup_steps: args.warmup_steps,
        ema_power: args.ema_power,
        ema_max: args.ema_max,
        min_scale: args.min_scale,
        select_trials: args.select_trials,
        select_every: args.select_every,
        val_fraction: args.val_fraction,
        seed: args.seed,
        filter_small_actions: args.filter_small_actions,
    };
    config.validate().map_err(|e| anyhow::anyhow!("flywheel train: {e}"))?;
    let execution = ExecutionSpec { open_loop: args.open_loop, ..ExecutionSpec::default() };
    let select = RolloutConfig::base(&execution, args.max_steps, task.spec().idle_epsilon);
    eprintln!(
        "train: {} episodes from {} ({failed} failed ones skipped), chunk {}, {} epochs",
        episodes.len(),
        args.demos.display(),
        config.chunk,
        config.epochs
    );
    let tty = std::io::stderr().is_terminal();
    let report = train_bc(task.as_mut(), &episodes, &config, &select, &args.out, &mut |log| {
        let val = log.val_loss.map(|v| format!("{v:.4}")).unwrap_or_else(|| "-".into());
        let rollouts = log.select.map(|(k, n)| format!("  select {k}/{n}")).unwrap_or_default();
        let line = format!(
            "epoch {:>3}/{}  lr {:.2e}  train {:.4}  val {val}{rollouts}",
            log.epoch, config.epochs, log.lr, log.train_loss
        );
        if tty {
            eprint!("\r{line}");
        } else {
            eprintln!("{line}");
        }
        std::ops::ControlFlow::Continue(())
    })?;
    if tty {
        eprintln!();
    }
    let last = report.epochs.last();
    let selected = match report.selected {
        Some(c) => format!("epoch {} kept ({}/{} held-out successes)", c.epoch, c.successes, c.trials),
        None => "the last epoch kept".to_owned(),
    };
    println!(
        "policy {} in {}: {} train / {} val samples ({} / {} episodes{}), final train loss {:.4}, val {}, {selected}, {:.1} s ({:.1} s of selection rollouts, {:.0} samples/s)",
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
        report.select_seconds,
        (report.train_samples * config.epochs as usize) as f64 / report.seconds
    );
    Ok(())
}
