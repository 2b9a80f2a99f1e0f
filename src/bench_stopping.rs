//! `flywheel bench stopping`: how many episodes the anytime-valid stopping rule
//! (`flywheel_core::sequential`) would save against a fixed number of trials per arm,
//! and whether it reaches the same conclusions, on simulated evaluations.
//!
//! The outcomes come from given success rates (arms independent), or from a finished
//! experiment's per-trial results: each simulated evaluation draws trial indices with
//! replacement and takes every arm's outcome on the drawn trial, so the arms stay paired
//! as they are in the experiment. Each arm but the first stops against the first; the
//! first runs as long as the longest of them. The fixed design is every arm at
//! `--trials`, and its conclusion is whether the paired interval at that n excludes 0.

use std::path::Path;

use anyhow::{Context, bail};
use flywheel_core::rng::{Rng, derive_seed};
use flywheel_core::sequential::{Stop, StopRule, stop_point};
use flywheel_core::stats::Pairs;

use crate::cluster::{ReadFrom, open_source};
use crate::rpc::{episodes, results};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Success rates of the arms, the first arm first (e.g. 0.85,0.6,0.9); the arms'
    /// outcomes are drawn independently.
    #[arg(long, value_delimiter = ',', conflicts_with = "experiment")]
    rates: Vec<f64>,
    /// Or a finished experiment (id, prefix or name) whose round-0 trials are resampled
    /// with their pairing.
    #[arg(long)]
    experiment: Option<String>,
    #[command(flatten)]
    source: ReadFrom,
    /// Trials per arm of the fixed design, and the most the rule runs.
    #[arg(long, default_value_t = 1000)]
    trials: u32,
    /// Trials before any arm may stop.
    #[arg(long, default_value_t = flywheel_core::spec::DEFAULT_MIN_TRIALS)]
    min_trials: u32,
    /// Also stop an arm whose paired interval is narrower than this on each side (a
    /// difference: 0.03 is 3 points; 0: only once separated).
    #[arg(long, default_value_t = 0.0)]
    precision: f64,
    #[arg(long, default_value_t = 0.9)]
    confidence: f64,
    /// Simulated evaluations.
    #[arg(long, default_value_t = 2000)]
    runs: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// Where the outcomes come from: per arm, a draw for trial `k` of a simulated run.
enum Population {
    Rates(Vec<f64>),
    /// Per recorded trial (all arms recorded it), every arm's outcome.
    Trials(Vec<Vec<bool>>),
}

impl Population {
    fn arms(&self) -> usize {
        match self {
            Population::Rates(r) => r.len(),
            Population::Trials(t) => t.first().map_or(0, Vec::len),
        }
    }

    /// One simulated evaluation: `trials` outcomes per arm.
    fn draw(&self, trials: u32, rng: &mut Rng) -> Vec<Vec<bool>> {
        let mut arms = vec![Vec::with_capacity(trials as usize); self.arms()];
        for _ in 0..trials {
            match self {
                Population::Rates(rates) => {
                    for (arm, &p) in arms.iter_mut().zip(rates) {
                        arm.push(rng.chance(p));
                    }
                }
                Population::Trials(rows) => {
                    let row = &rows[rng.int_inclusive(0, rows.len() as u64 - 1) as usize];
                    for (arm, &success) in arms.iter_mut().zip(row) {
                        arm.push(success);
                    }
                }
            }
        }
        arms
    }

    /// The true difference of each arm to the first (the population's own).
    fn truth(&self) -> Vec<f64> {
        match self {
            Population::Rates(r) => r.iter().map(|p| p - r[0]).collect(),
            Population::Trials(rows) => (0..self.arms())
                .map(|a| {
                    let first: Vec<bool> = rows.iter().map(|r| r[0]).collect();
                    let arm: Vec<bool> = rows.iter().map(|r| r[a]).collect();
                    Pairs::of(&first, &arm).difference()
                })
                .collect(),
        }
    }
}

/// The per-trial outcomes of round 0 of an experiment, on the trials every arm recorded.
async fn experiment_trials(
    args: &Args,
    id: &str,
    data_dir: &Path,
) -> anyhow::Result<(Vec<String>, Population)> {
    let (mut control, _, embedded) = open_source(&args.source, data_dir).await?;
    let table = results(&mut control, id).await?;
    let episodes = episodes(&mut control, &table.experiment_id, false).await?;
    if let Some(e) = embedded {
        e.close().await?;
    }
    let names: Vec<String> = table.rows.iter().filter(|r| r.round == 0).map(|r| r.name.clone()).collect();
    let arms: Vec<u32> = table.rows.iter().filter(|r| r.round == 0).map(|r| r.arm).collect();
    let mut by_trial: std::collections::BTreeMap<u32, Vec<Option<bool>>> = Default::default();
    for e in episodes.iter().filter(|e| e.round == 0 && e.trial < table.trials_per_arm) {
        if let Some(i) = arms.iter().position(|&a| a == e.arm) {
            by_trial.entry(e.trial).or_insert_with(|| vec![None; arms.len()])[i] = Some(e.success);
        }
    }
    let rows: Vec<Vec<bool>> =
        by_trial.into_values().filter_map(|row| row.into_iter().collect::<Option<Vec<bool>>>()).collect();
    if rows.is_empty() || arms.len() < 2 {
        bail!("experiment {id}: needs two arms with round-0 trials recorded by both");
    }
    Ok((names, Population::Trials(rows)))
}

/// What the rule did with one arm over the runs.
#[derive(Debug, Default)]
struct Tally {
    trials: Vec<u32>,
    separated: u32,
    precise: u32,
    wrong_sign: u32,
    /// Runs whose conclusion (which sign, or none) matched the fixed design's.
    agreed: u32,
}

fn quantile(sorted: &[u32], q: f64) -> u32 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

pub fn run(args: &Args, data_dir: &Path) -> anyhow::Result<()> {
    if !(args.confidence > 0.0 && args.confidence < 1.0) {
        bail!("--confidence {} is outside (0, 1)", args.confidence);
    }
    if args.trials == 0 || args.runs == 0 {
        bail!("--trials and --runs must be positive");
    }
    let (names, population) = match &args.experiment {
        Some(id) => tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()?
            .block_on(experiment_trials(args, id, data_dir))?,
        None => {
            if args.rates.len() < 2 || args.rates.iter().any(|p| !(0.0..=1.0).contains(p)) {
                bail!(
                    "give --rates with at least two rates in [0, 1] (the first arm first), or --experiment"
                );
            }
            let names = (0..args.rates.len()).map(|a| format!("arm {a} ({})", args.rates[a])).collect();
            (names, Population::Rates(args.rates.clone()))
        }
    };
    let rule = StopRule {
        confidence: args.confidence,
        precision: args.precision,
        min_trials: args.min_trials,
        max_trials: args.trials,
    };
    let truth = population.truth();
    let n_arms = population.arms();
    let mut tallies: Vec<Tally> = (0..n_arms).map(|_| Tally::default()).collect();
    let (mut used, fixed) = (0u64, u64::from(args.runs) * u64::from(args.trials) * n_arms as u64);
    for run in 0..args.runs {
        let mut rng = Rng::new(derive_seed(args.seed, u64::from(run)));
        let outcomes = population.draw(args.trials, &mut rng);
        let mut longest = 0;
        for a in 1..n_arms {
            let (n, stop) = stop_point(&outcomes[0], &outcomes[a], &rule).context("the rule always ends")?;
            let t = &mut tallies[a];
            t.trials.push(n);
            longest = longest.max(n);
            let sign = match stop {
                Stop::Separated { difference } => {
                    t.separated += 1;
                    let sign = difference.side_of_zero();
                    t.wrong_sign += u32::from(f64::from(sign) * truth[a] <= 0.0);
                    sign
                }
                Stop::Precise { .. } => {
                    t.precise += 1;
                    0
                }
                Stop::MaxTrials | Stop::Compared => 0,
            };
            let whole = Pairs::of(&outcomes[0], &outcomes[a]).difference_interval(args.confidence);
            t.agreed += u32::from(sign == whole.side_of_zero());
        }
        tallies[0].trials.push(longest);
        used += tallies.iter().map(|t| u64::from(*t.trials.last().unwrap_or(&0))).sum::<u64>();
    }
    println!(
        "anytime stopping at confidence {} (min {} trials, precision {}), {} simulated evaluations against {} trials per arm:",
        args.confidence, args.min_trials, args.precision, args.runs, args.trials
    );
    for (a, t) in tallies.iter_mut().enumerate() {
        t.trials.sort_unstable();
        let mean = t.trials.iter().map(|&n| f64::from(n)).sum::<f64>() / t.trials.len() as f64;
        let share = |k: u32| 100.0 * f64::from(k) / f64::from(args.runs);
        let what = if a == 0 {
            "first arm: runs as long as the longest other".to_owned()
        } else {
            format!(
                "true difference {:+.1} pts; separated {:.1}% (wrong sign {:.2}%), precise {:.1}%, same conclusion as the fixed design {:.1}%",
                100.0 * truth[a],
                share(t.separated),
                share(t.wrong_sign),
                share(t.precise),
                share(t.agreed)
            )
        };
        println!("  {:<24} trials mean {:.0}, p90 {}: {what}", names[a], mean, quantile(&t.trials, 0.9));
    }
    println!(
        "episodes: {:.0} per evaluation against {} fixed: {:.1}% saved",
        used as f64 / f64::from(args.runs),
        fixed / u64::from(args.runs),
        100.0 * (1.0 - used as f64 / fixed as f64)
    );
    Ok(())
}
