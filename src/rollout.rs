//! `flywheel rollout`: a policy on a task with one or more strategies, locally on all
//! cores, recorded as MCAP, summarised with the paper's analysis columns. Every
//! strategy runs the same episode seeds, so the comparison to the first is paired.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use flywheel_core::job::trial_seed;
use flywheel_core::metrics::EpisodeMetrics;
use flywheel_core::results::{Arm, Results, Trial, intervals_text, render, rows};
use flywheel_core::schedule::ExperimentState;
use flywheel_core::spec::{ExecutionSpec, IntervalKind, PairedInterval};
use flywheel_core::strategy::{self, IdleConfig, MeasureName, Strategy};
use worker::episode_file::write_episode;
use worker::policy::{Handle, artifact_dir};
use worker::pool::run_indexed;
use worker::remote::served::{Served, ServedConfig};
use worker::rollout::{RolloutConfig, check, rollout};
use worker::tasks::make_task;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[arg(long, default_value = "peg-slot")]
    task: String,
    /// The policy: an artifact directory (from `flywheel train`), a policy bundle as a
    /// run stores it (`DATA_DIR/artifacts/HASH`, the hashes its results list),
    /// unpacked into `DATA_DIR/worker-cache`, or a policy server's URL
    /// (`http://HOST:PORT`, see `flywheel serve-policy`), whose queries from every
    /// thread go to it in batches.
    #[arg(long, value_parser = parse_policy)]
    policy: PolicyArg,
    /// The policy of the pause-filtered strategy (trained with --filter-small-actions),
    /// as --policy; default: --policy.
    #[arg(long, value_parser = parse_policy)]
    filtered_policy: Option<PolicyArg>,
    #[command(flatten)]
    served: ServedArgs,
    /// Strategy, repeatable: NAME[:KEY=VALUE,...] with NAME one of base, pip, noise,
    /// rnd, pause-filtered, e.g. `pip:sigma=0.8,steps=5` or
    /// `pip:perturbation=retreat,offset=[0,0,0.05]`. The first is the baseline of the
    /// paired comparison.
    #[arg(long = "strategy", default_value = "base", value_parser = parse_strategy)]
    strategies: Vec<Strategy>,
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Base seed: episode i starts from the initial state of trial seed (seed, i) in
    /// every strategy, as trial i of an experiment with this seed does.
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Write one MCAP file per episode here, named TASK-ARM-STRATEGY-EPISODE.mcap (ARM: the
    /// --strategy's index).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the table (every summary, the paired comparisons) as JSON here.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// How to print the table.
    #[arg(long, default_value = "table", value_parser = ["table", "csv", "json"])]
    format: String,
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
    /// Idle measure: step (joint change per step), chunk (joint change across
    /// --idle-chunk steps, the paper's PAC setting) or prediction (change between
    /// consecutive predicted actions).
    #[arg(long, default_value = "chunk", value_parser = parse_measure)]
    idle_measure: MeasureName,
    /// Default: the task's (0.06 for the ALOHA arms, the paper's; 0.01 for peg-slot).
    #[arg(long)]
    idle_epsilon: Option<f64>,
    /// Idle when the measure stays under epsilon for more than T steps.
    #[arg(long, default_value_t = 8)]
    idle_t: u32,
    #[arg(long, default_value_t = 20)]
    idle_chunk: u32,
    /// Confidence level of the intervals.
    #[arg(long, default_value_t = 0.9)]
    confidence: f64,
    /// Simulation threads; default: one per CPU thread.
    #[arg(long)]
    threads: Option<usize>,
}

/// A policy on the command line: a path, or a policy server's URL.
#[derive(Debug, Clone)]
pub(crate) enum PolicyArg {
    Path(PathBuf),
    Served(String),
}

pub(crate) fn parse_policy(text: &str) -> Result<PolicyArg, String> {
    match text {
        "" => Err("an empty path".to_owned()),
        url if url.starts_with("http://") || url.starts_with("https://") => {
            Ok(PolicyArg::Served(url.to_owned()))
        }
        path => Ok(PolicyArg::Path(PathBuf::from(path))),
    }
}

/// How to talk to a policy server.
#[derive(Debug, Clone, clap::Args)]
pub(crate) struct ServedArgs {
    /// Bearer token for a policy server that wants one.
    #[arg(long, env = "FLYWHEEL_POLICY_TOKEN", hide_env_values = true)]
    policy_token: Option<String>,
    /// Most queries in one call to a policy server.
    #[arg(long, default_value_t = 64)]
    policy_max_batch: usize,
    /// How long a call to a policy server waits for more queries (0: it goes at once
    /// with whatever is queued).
    #[arg(long, default_value_t = 0)]
    policy_max_wait_ms: u64,
    /// Seconds a policy server may take to answer a call.
    #[arg(long, default_value_t = 30)]
    policy_timeout: u64,
}

impl ServedArgs {
    /// The policy `arg` names, ready for threads to load: a path resolved (a bundle
    /// unpacked into `cache`), or a server connected to.
    pub(crate) fn open(&self, arg: &PolicyArg, cache: &Path) -> anyhow::Result<Handle> {
        match arg {
            PolicyArg::Path(path) => Ok(Handle::Dir(artifact_dir(path, cache)?)),
            PolicyArg::Served(url) => {
                let config = ServedConfig {
                    token: self.policy_token.clone(),
                    max_batch: self.policy_max_batch.max(1),
                    max_wait: std::time::Duration::from_millis(self.policy_max_wait_ms),
                    timeout: std::time::Duration::from_secs(self.policy_timeout.max(1)),
                    ..ServedConfig::default()
                };
                Ok(Handle::Served(Served::connect(url, config).map_err(anyhow::Error::msg)?))
            }
        }
    }
}

pub(crate) fn parse_strategy(text: &str) -> Result<Strategy, String> {
    strategy::parse(text).map_err(|e| e.to_string())
}

fn parse_measure(text: &str) -> Result<MeasureName, String> {
    match text {
        "step" => Ok(MeasureName::Step),
        "chunk" => Ok(MeasureName::Chunk),
        "prediction" => Ok(MeasureName::Prediction),
        _ => Err(format!("unknown idle measure {text:?} (expected step, chunk or prediction)")),
    }
}

pub fn run(args: &Args, data_dir: &Path, assets: Option<&Path>) -> anyhow::Result<()> {
    let cache = data_dir.join("worker-cache");
    let policy = args.served.open(&args.policy, &cache)?;
    let filtered = match &args.filtered_policy {
        Some(arg) => args.served.open(arg, &cache)?,
        None => policy.clone(),
    };
    let assets = crate::explicit_assets(assets)?;
    let probe_task = make_task(&args.task, assets.as_ref())?;
    let idle = IdleConfig {
        measure: args.idle_measure,
        chunk: args.idle_chunk,
        epsilon: args.idle_epsilon.unwrap_or(probe_task.spec().idle_epsilon),
        t: args.idle_t,
    };
    if !(args.confidence > 0.0 && args.confidence < 1.0) {
        anyhow::bail!("--confidence {} is outside (0, 1)", args.confidence);
    }
    let configs: Vec<RolloutConfig> = args
        .strategies
        .iter()
        .map(|strategy| RolloutConfig {
            execution: ExecutionSpec {
                open_loop: args.open_loop as u32,
                ensemble: args.ensemble,
                sample: args.sample,
            }
            .execution(),
            sample: args.sample,
            max_steps: args.max_steps,
            idle,
            strategy: strategy.clone(),
        })
        .collect();
    let policy_of = |config: &RolloutConfig| match config.strategy {
        Strategy::PauseFiltered { .. } => &filtered,
        _ => &policy,
    };
    // Check every strategy against its policy and the task once, before starting threads,
    // and name each policy used by its hash, as a run's results do.
    let mut policies: Vec<(String, String)> = Vec::new();
    for config in &configs {
        let policy = policy_of(config).load()?;
        check(probe_task.as_ref(), &policy, config)
            .map_err(|e| anyhow::anyhow!("--strategy {}: {e}", config.strategy.name()))?;
        let stage = match config.strategy {
            Strategy::PauseFiltered { .. } => "filtered-policy",
            _ => "policy",
        };
        if !policies.iter().any(|(s, _)| s == stage) {
            policies.push((stage.to_owned(), policy.id().to_owned()));
        }
    }
    drop(probe_task);
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out)?;
    }
    // Batch-1 inference gains nothing from intra-op threads; the simulations use the cores.
    worker::kernels::set_torch_threads(1);
    let threads = args.threads.unwrap_or_else(crate::default_threads);
    let needs_filtered = configs.iter().any(|c| matches!(c.strategy, Strategy::PauseFiltered { .. }));
    let init = || {
        let filtered = needs_filtered.then(|| filtered.load()).transpose()?;
        Ok((make_task(&args.task, assets.as_ref())?, policy.load()?, filtered))
    };
    let n_strategies = configs.len();
    let total = args.episodes * n_strategies;
    let tty = std::io::stderr().is_terminal();
    let started = Instant::now();
    // Items interleave the strategies (item j: strategy j % S, episode j / S), so
    // partial progress stays balanced.
    let results = run_indexed(
        total,
        threads,
        &init,
        &|(task, policy, filtered), j| {
            let (s, i) = (j % n_strategies, j / n_strategies);
            let config = &configs[s];
            let policy = match (&config.strategy, filtered.as_ref()) {
                (Strategy::PauseFiltered { .. }, Some(f)) => f,
                _ => &*policy,
            };
            let episode = rollout(task.as_mut(), policy, trial_seed(args.seed, i as u32), config)?;
            if let Some(out) = &args.out {
                // By arm index: two arms of one strategy (pip, pip:sigma=0.9) must not
                // share a file, nor two threads write one.
                let name = format!("{}-{s}-{}-{i:05}.mcap", args.task, config.strategy.name());
                write_episode(&out.join(name), &episode)?;
            }
            Ok(EpisodeMetrics::of(&episode))
        },
        &|done| {
            if tty {
                let rate = done as f64 / started.elapsed().as_secs_f64().max(1e-9);
                let eta = (total - done) as f64 / rate.max(1e-9);
                eprint!("\rrollout: {done}/{total} episodes, {rate:.1}/s, ETA {eta:.0} s   ");
            }
        },
    )?;
    if tty {
        eprintln!();
    }
    let seconds = started.elapsed().as_secs_f64();
    let steps: u64 = results.iter().map(|m| u64::from(m.steps)).sum();
    let table = table(args, &configs, results, policies);
    eprintln!(
        "{}: {} episodes per strategy on shared seeds from {}; idle: {:?} measure, epsilon {}, T {}{}",
        args.task,
        args.episodes,
        args.seed,
        idle.measure,
        idle.epsilon,
        idle.t,
        if idle.measure == MeasureName::Chunk { format!(", chunk {}", idle.chunk) } else { String::new() }
    );
    print!("{}", render(&table, &args.format).map_err(anyhow::Error::msg)?);
    eprintln!(
        "{total} episodes in {seconds:.1} s: {:.1} episodes/s, {:.0} steps/s on {threads} threads",
        total as f64 / seconds,
        steps as f64 / seconds
    );
    if let Some(path) = &args.summary_json {
        let text = serde_json::to_string_pretty(&table)?;
        std::fs::write(path, text + "\n").map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    }
    Ok(())
}

/// The same table as an experiment's: one arm per strategy, trials paired by seed
/// (`results` interleave the strategies: item j is strategy j % S, episode j / S),
/// with the `policies` rolled out as (`policy` or `filtered-policy`, artifact hash).
fn table(
    args: &Args,
    configs: &[RolloutConfig],
    results: Vec<EpisodeMetrics>,
    policies: Vec<(String, String)>,
) -> Results {
    let n_strategies = configs.len();
    let arms: Vec<Arm> = configs
        .iter()
        .enumerate()
        .map(|(s, config)| Arm {
            arm: s as u32,
            name: config.strategy.label(),
            strategy: serde_json::to_value(&config.strategy).expect("strategies serialise"),
        })
        .collect();
    let trials: Vec<Trial> = results
        .into_iter()
        .enumerate()
        .map(|(j, metrics)| Trial {
            arm: (j % n_strategies) as u32,
            round: 0,
            trial: (j / n_strategies) as u32,
            metrics,
            wall_ms: 0,
        })
        .collect();
    let mut results = Results {
        // Not an experiment: a local run has no id, and is done when it prints.
        experiment_id: "local".into(),
        name: "rollout".into(),
        task: args.task.clone(),
        state: ExperimentState::Done.to_string(),
        confidence: args.confidence,
        interval: IntervalKind::Wilson,
        paired_interval: PairedInterval::default(),
        intervals: String::new(),
        trials_per_arm: args.episodes as u32,
        rows: rows(args.confidence, IntervalKind::Wilson, PairedInterval::default(), &arms, &trials, &|_| 0),
        policies,
        pooled: Vec::new(),
        saving: None,
        sweep: None,
        confirms: None,
        confirmations: Vec::new(),
        searched_before: None,
    };
    results.intervals = intervals_text(&results);
    results
}
