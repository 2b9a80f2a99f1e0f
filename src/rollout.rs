//! `flywheel rollout`: a policy on a task, locally on all cores, recorded as MCAP.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use flywheel_core::chunking::Execution;
use flywheel_core::rng::derive_seed;
use worker::policy::Policy;
use worker::pool::run_indexed;
use worker::record::write_episode;
use worker::rollout::{RolloutConfig, rollout};
use worker::task::make_task;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[arg(long, default_value = "peg-slot")]
    task: String,
    /// Policy artifact directory (from `flywheel train`).
    #[arg(long)]
    policy: PathBuf,
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Base seed: episode i starts from the initial state of seed derive(seed, i).
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Write one MCAP file per episode here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Actions of each chunk executed before the next query (paper: 20).
    #[arg(long, default_value_t = 20, conflicts_with = "ensemble")]
    open_loop: usize,
    /// ACT temporal ensembling with weights exp(-M i): query every step.
    #[arg(long, value_name = "M")]
    ensemble: Option<f64>,
    /// Sample from the policy's Laplace distribution instead of taking its location.
    #[arg(long)]
    sample: bool,
    /// Step budget per episode; default: the task's.
    #[arg(long)]
    max_steps: Option<usize>,
    /// Simulation threads; default: one per CPU thread.
    #[arg(long)]
    threads: Option<usize>,
}

pub fn run(args: &Args, assets: Option<&Path>) -> anyhow::Result<()> {
    let assets = crate::explicit_assets(assets)?;
    let config = RolloutConfig {
        execution: match args.ensemble {
            Some(m) => Execution::Ensemble { m },
            None => Execution::OpenLoop { open_loop: args.open_loop },
        },
        sample: args.sample,
        max_steps: args.max_steps,
    };
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out)?;
    }
    // Check the policy against the task once, before starting threads.
    let probe = Policy::load(&args.policy)?;
    probe.check_task(make_task(&args.task, assets.as_ref())?.spec())?;
    drop(probe);
    // Batch-1 inference gains nothing from intra-op threads; the simulations use the cores.
    tch::set_num_threads(1);
    let threads = args.threads.unwrap_or_else(crate::default_threads);
    let init = || Ok((make_task(&args.task, assets.as_ref())?, Policy::load(&args.policy)?));
    let tty = std::io::stderr().is_terminal();
    let started = Instant::now();
    let results = run_indexed(
        args.episodes,
        threads,
        &init,
        &|(task, policy), i| {
            let episode = rollout(task.as_mut(), policy, derive_seed(args.seed, i as u64), &config)?;
            if let Some(out) = &args.out {
                write_episode(&out.join(format!("{}-{i:05}.mcap", args.task)), &episode)?;
            }
            Ok((episode.meta.success, episode.meta.steps))
        },
        &|done| {
            if tty {
                eprint!("\rrollout: {done}/{} episodes", args.episodes);
            }
        },
    )?;
    if tty {
        eprintln!();
    }
    let seconds = started.elapsed().as_secs_f64();
    let successes = results.iter().filter(|(s, _)| *s).count();
    let steps: u64 = results.iter().map(|(_, n)| u64::from(*n)).sum();
    println!(
        "{}: {successes}/{} successes ({:.1}%), mean length {:.1} steps, {:.1} episodes/s, {:.0} steps/s on {threads} threads",
        args.task,
        args.episodes,
        100.0 * successes as f64 / args.episodes.max(1) as f64,
        steps as f64 / args.episodes.max(1) as f64,
        args.episodes as f64 / seconds,
        steps as f64 / seconds
    );
    Ok(())
}
