//! `flywheel finetune`: a new policy from rollouts, by BC on successes or PMPO.

use std::path::{Path, PathBuf};

use worker::policy::finetune::{FineTuneConfig, Init, Recipe, Redetect, RoundData, fine_tune};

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
    /// The policy to fine-tune (an artifact flywheel built).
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
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    #[arg(long, default_value_t = 256)]
    batch: usize,
    #[arg(long, default_value_t = 3e-4)]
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
    /// Epochs without a lower held-out NLL before stopping.
    #[arg(long, default_value_t = flywheel_core::job::default_patience())]
    patience: u32,
}

pub fn run(args: &Args, _assets: Option<&Path>) -> anyhow::Result<()> {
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
    };
    config.validate().map_err(anyhow::Error::msg)?;
    let report = fine_tune(&args.policy, &episodes, &demos, &config, &args.out, &mut |epoch, loss| {
        eprintln!("epoch {epoch:>3}/{}  objective {loss:.4}", config.epochs);
        std::ops::ControlFlow::Continue(())
    })?;
    let rejected = report
        .rejected_nll
        .map(|(before, after)| format!(", rejected NLL {before:.3} -> {after:.3}"))
        .unwrap_or_default();
    let held_out = match report.val_losses.as_slice() {
        [] => String::new(),
        losses => format!(
            ", held-out NLL {}, epoch {} kept",
            losses.iter().map(|l| format!("{l:.3}")).collect::<Vec<_>>().join(" "),
            report.kept_epoch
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
