//! `flywheel train`: behaviour cloning from recorded episodes into a policy artifact.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::Context;
use flywheel_core::episode::Episode;
use flywheel_core::job::{ActConfig, Model, RawTrainConfig};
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
    /// The network: mlp, or act (ACT's CVAE transformer; its sizes below). The recipe's
    /// defaults are the network's (`flywheel_core::job::Model::defaults`).
    #[arg(long, value_enum, default_value_t = ModelArg::Mlp)]
    model: ModelArg,
    /// Actions predicted per query [default: 50].
    #[arg(long)]
    chunk: Option<u32>,
    /// The MLP's hidden layer widths, comma separated [default: 256,256].
    #[arg(long, value_delimiter = ',')]
    hidden: Option<Vec<u32>>,
    /// Passes over the samples [default: 60 for the MLP, 5 for ACT].
    #[arg(long)]
    epochs: Option<u32>,
    /// [default: 256 for the MLP, 8 for ACT]
    #[arg(long)]
    batch: Option<u32>,
    /// Peak learning rate of AdamW, after the warmup, cosine-decayed to 0 [default: 1e-3
    /// for the MLP, 1e-4 for ACT].
    #[arg(long)]
    lr: Option<f64>,
    /// AdamW's decoupled weight decay [default: 1e-4].
    #[arg(long)]
    weight_decay: Option<f64>,
    /// Optimiser steps of linear warmup [default: 500 for the MLP, 200 for ACT].
    #[arg(long)]
    warmup_steps: Option<u32>,
    /// Power of the EMA decay 1 - (1 + step)^-power; 0 saves the live weights [default: 0.75].
    #[arg(long)]
    ema_power: Option<f64>,
    /// Largest EMA decay [default: 0.9999].
    #[arg(long)]
    ema_max: Option<f64>,
    /// Floor of the Laplace scale, normalised action units [default: 0.01].
    #[arg(long)]
    min_scale: Option<f64>,
    /// ACT: width of the tokens [default: 256].
    #[arg(long)]
    d_model: Option<u32>,
    /// ACT: attention heads [default: 8].
    #[arg(long)]
    heads: Option<u32>,
    /// ACT: width of the feed-forward blocks [default: 1024].
    #[arg(long)]
    ff: Option<u32>,
    /// ACT: layers of the CVAE encoder [default: 2].
    #[arg(long)]
    vae_layers: Option<u32>,
    /// ACT: layers of the encoder [default: 2].
    #[arg(long)]
    enc_layers: Option<u32>,
    /// ACT: layers of the decoder [default: 1].
    #[arg(long)]
    dec_layers: Option<u32>,
    /// ACT: size of the latent [default: 32].
    #[arg(long)]
    latent: Option<u32>,
    /// ACT: weight of the latent's KL [default: 10].
    #[arg(long)]
    kl_weight: Option<f64>,
    /// ACT: dropout while training [default: 0.1].
    #[arg(long)]
    dropout: Option<f64>,
    /// Held-out start states each checkpoint is rolled out from (0: keep the last
    /// weights) [default: 50].
    #[arg(long)]
    select_trials: Option<u32>,
    /// Epochs between checkpoint evaluations, the last always evaluated [default: 10 for
    /// the MLP, 1 for ACT].
    #[arg(long)]
    select_every: Option<u32>,
    /// Open-loop steps of the selection rollouts (the experiment's execution).
    #[arg(long, default_value_t = ExecutionSpec::default().open_loop)]
    open_loop: u32,
    /// Step budget of the selection rollouts; default: the task's.
    #[arg(long)]
    max_steps: Option<u32>,
    /// Share of episodes held out for validation [default: 0.1].
    #[arg(long)]
    val_fraction: Option<f64>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Pause-filtered baseline: drop steps whose action moved less than EPS (paper: 0.0015).
    #[arg(long, value_name = "EPS")]
    filter_small_actions: Option<f64>,
    /// libtorch threads; default: libtorch's choice.
    #[arg(long)]
    threads: Option<usize>,
}

/// `--model` of `flywheel train` and `flywheel bench train`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ModelArg {
    Mlp,
    Act,
}

impl From<ModelArg> for Model {
    fn from(arg: ModelArg) -> Model {
        match arg {
            ModelArg::Mlp => Model::Mlp,
            ModelArg::Act => Model::Act,
        }
    }
}

impl Args {
    /// The training config the flags give, the network's defaults for the rest.
    fn config(&self) -> anyhow::Result<TrainConfig> {
        let model = Model::from(self.model);
        let sizes = [
            self.d_model,
            self.heads,
            self.ff,
            self.vae_layers,
            self.enc_layers,
            self.dec_layers,
            self.latent,
        ];
        let act = (sizes.iter().any(Option::is_some) || self.kl_weight.is_some() || self.dropout.is_some())
            .then(|| {
                let d = ActConfig::default();
                ActConfig {
                    d_model: self.d_model.unwrap_or(d.d_model),
                    heads: self.heads.unwrap_or(d.heads),
                    ff: self.ff.unwrap_or(d.ff),
                    vae_layers: self.vae_layers.unwrap_or(d.vae_layers),
                    enc_layers: self.enc_layers.unwrap_or(d.enc_layers),
                    dec_layers: self.dec_layers.unwrap_or(d.dec_layers),
                    latent: self.latent.unwrap_or(d.latent),
                    kl_weight: self.kl_weight.unwrap_or(d.kl_weight),
                    dropout: self.dropout.unwrap_or(d.dropout),
                }
            });
        anyhow::ensure!(
            model == Model::Act || act.is_none(),
            "flywheel train: --d-model, --heads, --ff, --vae-layers, --enc-layers, --dec-layers, --latent, --kl-weight and --dropout size ACT: give --model act"
        );
        anyhow::ensure!(
            model == Model::Mlp || self.hidden.is_none(),
            "flywheel train: --hidden gives the MLP's widths; ACT's sizes are --d-model, --ff and the layer counts"
        );
        let raw = RawTrainConfig {
            model: Some(model),
            chunk: self.chunk,
            hidden: self.hidden.clone(),
            epochs: self.epochs,
            batch: self.batch,
            lr: self.lr,
            weight_decay: self.weight_decay,
            warmup_steps: self.warmup_steps,
            ema_power: self.ema_power,
            ema_max: self.ema_max,
            min_scale: self.min_scale,
            select_trials: self.select_trials,
            select_every: self.select_every,
            val_fraction: self.val_fraction,
            seed: Some(self.seed),
            filter_small_actions: self.filter_small_actions,
            act,
        };
        let config = TrainConfig::try_from(raw).map_err(|e| anyhow::anyhow!("flywheel train: {e}"))?;
        config.validate().map_err(|e| anyhow::anyhow!("flywheel train: {e}"))?;
        Ok(config)
    }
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
    let config = args.config()?;
    let execution = ExecutionSpec { open_loop: args.open_loop, ..ExecutionSpec::default() };
    let select = RolloutConfig::base(&execution, args.max_steps, task.spec().idle_epsilon);
    eprintln!(
        "train: {} episodes from {} ({failed} failed ones skipped), {}, chunk {}, {} epochs",
        episodes.len(),
        args.demos.display(),
        config.model().name(),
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
