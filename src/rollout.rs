//! `flywheel rollout`: a policy on a task with one or more strategies, locally on all
//! cores, recorded as MCAP, summarised with the paper's analysis columns. Every
//! strategy runs the same episode seeds, so the comparison to the first is paired.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use flywheel_core::chunking::Execution;
use flywheel_core::metrics::{EpisodeMetrics, Summary, paired};
use flywheel_core::rng::derive_seed;
use flywheel_core::strategy::{self, IdleConfig, MeasureName, Strategy};
use serde::Serialize;
use worker::policy::Policy;
use worker::pool::run_indexed;
use worker::record::write_episode;
use worker::rollout::{RolloutConfig, check, rollout};
use worker::task::make_task;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[arg(long, default_value = "peg-slot")]
    task: String,
    /// Policy artifact directory (from `flywheel train`).
    #[arg(long)]
    policy: PathBuf,
    /// The policy of the pause-filtered strategy (trained with --filter-small-actions);
    /// default: --policy.
    #[arg(long)]
    filtered_policy: Option<PathBuf>,
    /// Strategy, repeatable: NAME[:KEY=VALUE,...] with NAME one of base, pip, noise,
    /// rnd, pause-filtered, e.g. `pip:sigma=0.8,steps=5` or
    /// `pip:perturbation=retreat,offset=[0,0,0.05]`. The first is the baseline of the
    /// paired comparison.
    #[arg(long = "strategy", default_value = "base", value_parser = parse_strategy)]
    strategies: Vec<Strategy>,
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Base seed: episode i starts from the initial state of seed derive(seed, i) in
    /// every strategy.
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Write one MCAP file per episode here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the per-strategy summaries (and the per-episode metrics) as JSON here.
    #[arg(long)]
    summary_json: Option<PathBuf>,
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

fn parse_strategy(text: &str) -> Result<Strategy, String> {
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

/// One strategy's results.
#[derive(Debug, Serialize)]
pub struct StrategyResult {
    pub strategy: Strategy,
    pub label: String,
    pub policy: String,
    pub summary: Summary,
    /// Paired with the first strategy: the difference of success rates, its interval,
    /// McNemar's exact p-value.
    pub vs_first: Option<Comparison>,
    pub episodes: Vec<EpisodeMetrics>,
}

#[derive(Debug, Serialize)]
pub struct Comparison {
    pub difference: f64,
    pub interval: flywheel_core::stats::Interval,
    pub p_value: f64,
}

pub fn run(args: &Args, assets: Option<&Path>) -> anyhow::Result<()> {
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
            execution: match args.ensemble {
                Some(m) => Execution::Ensemble { m },
                None => Execution::OpenLoop { open_loop: args.open_loop },
            },
            sample: args.sample,
            max_steps: args.max_steps,
            idle,
            strategy: strategy.clone(),
        })
        .collect();
    let filtered = args.filtered_policy.as_ref().unwrap_or(&args.policy);
    let policy_of = |config: &RolloutConfig| match config.strategy {
        Strategy::PauseFiltered { .. } => filtered,
        _ => &args.policy,
    };
    // Check every strategy against its policy and the task once, before starting threads.
    let mut policy_ids = Vec::new();
    for config in &configs {
        let policy = Policy::load(policy_of(config))?;
        check(probe_task.as_ref(), &policy, config)
            .map_err(|e| anyhow::anyhow!("--strategy {}: {e}", config.strategy.name()))?;
        policy_ids.push(policy.id().to_owned());
    }
    drop(probe_task);
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out)?;
    }
    // Batch-1 inference gains nothing from intra-op threads; the simulations use the cores.
    tch::set_num_threads(1);
    let threads = args.threads.unwrap_or_else(crate::default_threads);
    let needs_filtered = configs.iter().any(|c| matches!(c.strategy, Strategy::PauseFiltered { .. }));
    let init = || {
        let filtered = needs_filtered.then(|| Policy::load(filtered)).transpose()?;
        Ok((make_task(&args.task, assets.as_ref())?, Policy::load(&args.policy)?, filtered))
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
            let episode = rollout(task.as_mut(), policy, derive_seed(args.seed, i as u64), config)?;
            if let Some(out) = &args.out {
                let name = format!("{}-{}-{i:05}.mcap", args.task, config.strategy.name());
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
    let mut per_strategy: Vec<Vec<EpisodeMetrics>> = vec![Vec::new(); n_strategies];
    for (j, metrics) in results.into_iter().enumerate() {
        per_strategy[j % n_strategies].push(metrics);
    }
    let steps: u64 = per_strategy.iter().flatten().map(|m| u64::from(m.steps)).sum();
    let first = per_strategy[0].clone();
    let results: Vec<StrategyResult> = configs
        .iter()
        .zip(per_strategy)
        .zip(policy_ids)
        .enumerate()
        .map(|(s, ((config, episodes), policy))| {
            let vs_first = (s > 0).then(|| paired(&first, &episodes)).flatten().map(|pairs| Comparison {
                difference: pairs.difference(),
                interval: pairs.difference_interval(args.confidence),
                p_value: pairs.mcnemar_p(),
            });
            StrategyResult {
                strategy: config.strategy.clone(),
                label: config.strategy.label(),
                policy,
                summary: Summary::of(&episodes, args.confidence),
                vs_first,
                episodes,
            }
        })
        .collect();
    println!(
        "{}: {} episodes per strategy on shared seeds from {}; idle: {:?} measure, epsilon {}, T {}{}",
        args.task,
        args.episodes,
        args.seed,
        idle.measure,
        idle.epsilon,
        idle.t,
        if args.idle_measure == MeasureName::Chunk {
            format!(", chunk {}", args.idle_chunk)
        } else {
            String::new()
        }
    );
    print!("{}", table(&results, args.confidence));
    println!(
        "{total} episodes in {seconds:.1} s: {:.1} episodes/s, {:.0} steps/s on {threads} threads",
        total as f64 / seconds,
        steps as f64 / seconds
    );
    if let Some(path) = &args.summary_json {
        let text = serde_json::to_string_pretty(&results)?;
        std::fs::write(path, text + "\n").map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    }
    Ok(())
}

fn percent(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

fn optional(x: Option<f64>, f: impl Fn(f64) -> String) -> String {
    x.map_or_else(|| "-".to_owned(), f)
}

/// The summary table: one row per strategy.
pub fn table(results: &[StrategyResult], confidence: f64) -> String {
    let ci = format!("{:.0}% CI", 100.0 * confidence);
    let header = [
        "strategy",
        "success",
        ci.as_str(),
        "vs first",
        "diff CI",
        "p",
        "fail idle",
        "var idle",
        "var non-idle",
        "steps",
        "perturb",
        "unstable",
    ];
    let rows: Vec<[String; 12]> = results
        .iter()
        .map(|r| {
            let s = &r.summary;
            let (diff, diff_ci, p) = match &r.vs_first {
                Some(c) => (
                    format!("{:+.1}", 100.0 * c.difference),
                    format!("[{:+.1}, {:+.1}]", 100.0 * c.interval.lo, 100.0 * c.interval.hi),
                    format!("{:.3}", c.p_value),
                ),
                None => ("-".to_owned(), "-".to_owned(), "-".to_owned()),
            };
            [
                r.label.clone(),
                format!("{}% ({}/{})", percent(s.success_rate), s.successes, s.episodes),
                format!("[{}, {}]", percent(s.interval.lo), percent(s.interval.hi)),
                diff,
                diff_ci,
                p,
                optional(s.failures_idle_share, |x| {
                    format!("{}% ({}/{})", percent(x), s.failures_idle, s.failures)
                }),
                optional(s.variance_idle, |v| format!("{v:.2e}")),
                optional(s.variance_active, |v| format!("{v:.2e}")),
                format!("{:.1}", s.mean_steps),
                format!("{:.2}", s.mean_perturbations),
                format!("{}", s.unstable + s.bad_action),
            ]
        })
        .collect();
    let mut widths: Vec<usize> = header.iter().map(|h| h.len()).collect();
    for row in &rows {
        for (w, cell) in widths.iter_mut().zip(row) {
            *w = (*w).max(cell.len());
        }
    }
    let line = |cells: &mut dyn Iterator<Item = &str>| {
        let text: Vec<String> = cells.zip(&widths).map(|(c, w)| format!("{c:<w$}")).collect();
        text.join("  ").trim_end().to_owned() + "\n"
    };
    let mut out = line(&mut header.iter().copied());
    for row in &rows {
        out += &line(&mut row.iter().map(String::as_str));
    }
    out
}
