//! `flywheel finetune`: a new policy from rollouts, by BC on successes or PMPO.

use std::path::{Path, PathBuf};

use flywheel_core::spec::{self, ExecutionSpec};
use flywheel_core::strategy::Strategy;
use worker::policy::finetune::{FineTuneConfig, Init, Recipe, Redetect, RoundData, fine_tune};
use worker::policy::{Policy, artifact_dir};
use worker::rollout::RolloutConfig;
use worker::task::Task;
use worker::tasks::make_task;

use crate::train::load_episodes;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum RecipeName {
    /// BC on the successful episodes.
    Bc,
    /// Preferences from idling: successes up, transitions into idling in failures down.
    Pmpo,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The policy to fine-tune: an artifact directory flywheel built, or a policy bundle
    /// as a run stores it (`DATA_DIR/artifacts/HASH`), unpacked into
    /// `DATA_DIR/worker-cache`.
    #[arg(long)]
    policy: PathBuf,
    /// Directory of MCAP rollouts (successes and failures).
    #[arg(long)]
    episodes: PathBuf,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value_t = RecipeName::Pmpo)]
    recipe: RecipeName,
    /// PMPO weight of the accepted transitions (paper: 0.9).
    #[arg(long, default_value_t = 0.9)]
    alpha: f64,
    /// PMPO weight of the KL to the policy before fine-tuning (paper: 0.3).
    #[arg(long, default_value_t = 0.3)]
    beta: f64,
    /// Steps before each idle onset that count as rejected.
    #[arg(long, default_value_t = 20)]
    window: u32,
    /// Find the failed episodes' idle segments again with a per-step detector: joint
    /// motion per step under EPSILON ... (default: the segments recorded in each
    /// episode by the rollout's own detector).
    #[arg(long, requires = "idle_t")]
    idle_epsilon: Option<f64>,
    /// ... for more than T steps.
    #[arg(long, requires = "idle_epsilon")]
    idle_t: Option<u32>,
    /// Rejected-sample NLL per action dimension above which PMPO stops pushing it down.
    #[arg(long, default_value_t = 5.0)]
    reject_cap: f64,
    /// The most epochs (selection or early stopping may end it sooner).
    #[arg(long, default_value_t = spec::default_ft_epochs() as usize)]
    epochs: usize,
    #[arg(long, default_value_t = spec::default_ft_batch() as usize)]
    batch: usize,
    /// Peak learning rate (cosine-decayed to 0); the rounds' default.
    #[arg(long, default_value_t = spec::default_ft_lr())]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Demonstrations (MCAP directory) to replay as --demo-share of every batch: the
    /// "demos+rollouts" data of a spec's rounds. Without it, the rollouts only.
    #[arg(long)]
    demos: Option<PathBuf>,
    /// Share of each batch from --demos.
    #[arg(long, default_value_t = flywheel_core::job::default_demo_share())]
    demo_share: f64,
    /// Start from fresh weights of the policy's shape instead of its own.
    #[arg(long)]
    scratch: bool,
    /// Weight of KL(parent || policy) in the BC recipe (PMPO uses --beta).
    #[arg(long, default_value_t = 0.0)]
    kl: f64,
    /// Share of the accepted episodes held out for early stopping (0: none).
    #[arg(long, default_value_t = flywheel_core::job::default_ft_val_fraction())]
    val_fraction: f64,
    /// Epochs without a lower held-out NLL before stopping (with --select-trials:
    /// evaluations without a better checkpoint).
    #[arg(long, default_value_t = flywheel_core::job::default_patience())]
    patience: u32,
    /// Held-out start states the parent and each checkpoint are rolled out from; the
    /// parent is replaced only by a checkpoint with a significant paired gain there
    /// (0: the held-out NLL chooses).
    #[arg(long, default_value_t = spec::default_round_select_trials())]
    select_trials: u32,
    /// Epochs between selection rollouts (the last is always evaluated).
    #[arg(long, default_value_t = flywheel_core::job::default_ft_select_every())]
    select_every: u32,
    /// Strategy of the selection rollouts: how the policy will be evaluated.
    #[arg(long, default_value = "base", value_parser = crate::rollout::parse_strategy)]
    strategy: Strategy,
    /// Open-loop steps of the selection rollouts.
    #[arg(long, default_value_t = ExecutionSpec::default().open_loop)]
    open_loop: u32,
    /// Step budget of the selection rollouts; default: the task's.
    #[arg(long)]
    max_steps: Option<u32>,
    /// libtorch threads; default: libtorch's choice.
    #[arg(long)]
    threads: Option<usize>,
}

pub fn run(args: &Args, data_dir: &Path, assets: Option<&Path>) -> anyhow::Result<()> {
    let policy = artifact_dir(&args.policy, &data_dir.join("worker-cache"))?;
    if let Some(threads) = args.threads {
        worker::kernels::set_torch_threads(threads);
    }
    let episodes = load_episodes(&args.episodes)?;
    let recipe = match args.recipe {
        RecipeName::Bc => Recipe::Bc,
        RecipeName::Pmpo => {
            let recipe = Recipe::Pmpo {
                alpha: args.alpha,
                beta: args.beta,
                window: args.window,
                reject_cap: args.reject_cap,
                redetect: args.idle_epsilon.zip(args.idle_t).map(|(epsilon, t)| Redetect { epsilon, t }),
            };
            recipe.validate().map_err(anyhow::Error::msg)?;
            recipe
        }
    };
    let demos = match &args.demos {
        Some(dir) => load_episodes(dir)?.into_iter().filter(|(_, e)| e.meta.success).collect(),
        None => Vec::new(),
    };
    let config = FineTuneConfig {
        recipe,
        epochs: args.epochs,
        batch: args.batch,
        lr: args.lr,
        seed: args.seed,
        data: if args.demos.is_some() { RoundData::DemosAndRollouts } else { RoundData::Rollouts },
        demo_share: args.demo_share,
        init: if args.scratch { Init::Scratch } else { Init::Parent },
        kl: args.kl,
        val_fraction: args.val_fraction,
        patience: args.patience,
        select_trials: args.select_trials,
        select_every: args.select_every,
    };
    config.validate().map_err(anyhow::Error::msg)?;
    let mut task = match args.select_trials {
        0 => None,
        _ => {
            let task_name = Policy::load(&policy)?.meta.task;
            Some(make_task(&task_name, crate::explicit_assets(assets)?.as_ref())?)
        }
    };
    let rollout = task.as_ref().map(|task| {
        let execution = ExecutionSpec { open_loop: args.open_loop, ..ExecutionSpec::default() };
        RolloutConfig {
            strategy: args.strategy.clone(),
            ..RolloutConfig::base(&execution, args.max_steps, task.spec().idle_epsilon)
        }
    });
    let select =
        task.as_mut().zip(rollout.as_ref()).map(|(task, rollout)| (task.as_mut() as &mut dyn Task, rollout));
    let report = fine_tune(&policy, &episodes, &demos, &config, select, &args.out, &mut |epoch, loss| {
        eprintln!("epoch {epoch:>3}/{}  objective {loss:.4}", config.epochs);
        std::ops::ControlFlow::Continue(())
    })?;
    let rejected = report
        .rejected_nll
        .map(|(before, after)| format!(", rejected NLL {before:.3} -> {after:.3}"))
        .unwrap_or_default();
    let held_out = match (report.checkpoints.as_slice(), report.val_losses.as_slice()) {
        ([], []) => String::new(),
        ([], losses) => format!(
            ", held-out NLL {}, epoch {} kept",
            losses.iter().map(|l| format!("{l:.3}")).collect::<Vec<_>>().join(" "),
            report.kept_epoch
        ),
        (checkpoints, _) => format!(
            ", held-out successes {} of {} (epochs {}), epoch {} kept, {:.1} s of selection rollouts",
            checkpoints.iter().map(|c| c.successes.to_string()).collect::<Vec<_>>().join(" "),
            config.select_trials,
            checkpoints.iter().map(|c| c.epoch.to_string()).collect::<Vec<_>>().join(" "),
            report.kept_epoch,
            report.select_seconds
        ),
    };
    println!(
        "policy {} in {}: {} accepted + {} demo / {} rejected samples, KL to the parent {:.4}{rejected}{held_out}, {:.1} s",
        &report.id[..16],
        args.out.display(),
        report.accepted,
        report.demo_samples,
        report.rejected,
        report.kl_to_reference,
        report.seconds
    );
    Ok(())
}
