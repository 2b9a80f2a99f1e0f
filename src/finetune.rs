//! `flywheel finetune`: a new policy from rollouts, by BC on successes or PMPO.

use std::path::{Path, PathBuf};

use worker::policy::finetune::{FineTuneConfig, Recipe, fine_tune};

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
    /// Idle detector on failed episodes: joint motion per step under EPSILON ...
    #[arg(long, default_value_t = 5e-4)]
    idle_epsilon: f64,
    /// ... for more than T steps.
    #[arg(long, default_value_t = 25)]
    idle_t: u32,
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
}

pub fn run(args: &Args, _assets: Option<&Path>) -> anyhow::Result<()> {
    let episodes = load_episodes(&args.episodes)?;
    let recipe = match args.recipe {
        RecipeName::Bc => Recipe::Bc,
        RecipeName::Pmpo => {
            anyhow::ensure!(
                (0.0..=1.0).contains(&args.alpha),
                "--alpha {}: expected a weight in [0, 1]",
                args.alpha
            );
            anyhow::ensure!(args.beta >= 0.0, "--beta {}: expected a non-negative weight", args.beta);
            Recipe::Pmpo {
                alpha: args.alpha,
                beta: args.beta,
                window: args.window,
                idle_epsilon: args.idle_epsilon,
                idle_t: args.idle_t,
                reject_cap: args.reject_cap,
            }
        }
    };
    let config =
        FineTuneConfig { recipe, epochs: args.epochs, batch: args.batch, lr: args.lr, seed: args.seed };
    let report = fine_tune(&args.policy, &episodes, &config, &args.out, &mut |epoch, loss| {
        eprintln!("epoch {epoch:>3}/{}  objective {loss:.4}", config.epochs);
    })?;
    let rejected = report
        .rejected_nll
        .map(|(before, after)| format!(", rejected NLL {before:.3} -> {after:.3}"))
        .unwrap_or_default();
    println!(
        "policy {} in {}: {} accepted / {} rejected samples, KL to the parent {:.4}{rejected}, {:.1} s",
        &report.id[..16],
        args.out.display(),
        report.accepted,
        report.rejected,
        report.kl_to_reference,
        report.seconds
    );
    Ok(())
}
