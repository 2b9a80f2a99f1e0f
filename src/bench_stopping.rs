//! `flywheel bench stopping`: how many episodes the anytime-valid stopping rule
//! (`flywheel_core::sequential`) would save against a fixed number of trials per arm,
//! whether it reaches the same conclusions, and how often any of a spec's comparisons
//! errs, for each confidence sequence and family, on simulated evaluations.
//!
//! The outcomes come from given success rates (arms independent), or from a finished
//! experiment's per-trial results: each simulated evaluation draws trial indices with
//! replacement and takes every arm's outcome on the drawn trial, so the arms stay paired
//! as they are in the experiment. A simulated spec runs `--rounds` rounds, each a fresh
//! draw of the same arms. Each arm but the first stops against the first; the first
//! runs as long as the longest of them. The fixed design is every arm at `--trials`, and
//! its conclusion is whether the paired interval at that n, at the same level, excludes
//! 0. A comparison errs when it separates with the wrong sign (any separation, when the
//! arms are equal); the family-wise error is the share of simulated specs in which any
//! comparison of any round erred.

use std::path::Path;

use anyhow::{Context, bail};
use flywheel_core::rng::{Rng, derive_seed};
use flywheel_core::sequential::{Stop, StopRule, read};
use flywheel_core::spec::{Family, SequenceKind};
use flywheel_core::stats::{PairedInterval, Pairs};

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
    /// Rounds per simulated spec, each evaluating every arm on a fresh draw (the family
    /// "round" then differs from "experiment").
    #[arg(long, default_value_t = 1)]
    rounds: u32,
    /// The confidence sequences to compare.
    #[arg(long, value_delimiter = ',', default_value = "empirical-bernstein,betting", value_parser = sequence_kind)]
    sequence: Vec<SequenceKind>,
    /// The families to compare (`[stopping] family`).
    #[arg(long, value_delimiter = ',', default_value = "none,round,experiment", value_parser = family)]
    family: Vec<Family>,
}

pub(crate) fn sequence_kind(text: &str) -> Result<SequenceKind, String> {
    [SequenceKind::EmpiricalBernstein, SequenceKind::Betting]
        .into_iter()
        .find(|k| k.name() == text)
        .ok_or_else(|| format!("{text:?}: expected empirical-bernstein or betting"))
}

fn family(text: &str) -> Result<Family, String> {
    [Family::None, Family::Round, Family::Experiment]
        .into_iter()
        .find(|f| f.name() == text)
        .ok_or_else(|| format!("{text:?}: expected none, round or experiment"))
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

/// One sequence and family over every simulated spec.
struct Simulated {
    /// Per arm, over runs and rounds.
    tallies: Vec<Tally>,
    /// Evaluation episodes the rule used, over all runs.
    used: u64,
    /// Simulated specs in which some comparison erred.
    family_errors: u32,
    /// The level each comparison held at.
    level: f64,
}

fn simulate(
    args: &Args,
    population: &Population,
    sequence: SequenceKind,
    family: Family,
) -> anyhow::Result<Simulated> {
    let n_arms = population.arms();
    let comparisons = match family {
        Family::None => 1,
        Family::Round => n_arms - 1,
        Family::Experiment => (n_arms - 1) * args.rounds as usize,
    };
    let level = 1.0 - (1.0 - args.confidence) / comparisons as f64;
    let rule = StopRule {
        sequence,
        confidence: args.confidence,
        difference_confidence: level,
        precision: args.precision,
        min_trials: args.min_trials,
        max_trials: args.trials,
    };
    let truth = population.truth();
    let mut tallies: Vec<Tally> = (0..n_arms).map(|_| Tally::default()).collect();
    let (mut used, mut family_errors) = (0u64, 0u32);
    for run in 0..args.runs {
        // The same draws for every sequence and family: they differ only in what they read.
        let mut rng = Rng::new(derive_seed(args.seed, u64::from(run)));
        let mut erred = false;
        for _ in 0..args.rounds {
            let outcomes = population.draw(args.trials, &mut rng);
            let mut longest = 0;
            for a in 1..n_arms {
                let reading = read(&outcomes[0], &outcomes[a], &rule);
                let (n, stop) = (reading.trials, reading.stop.context("the rule always ends")?);
                let t = &mut tallies[a];
                t.trials.push(n);
                longest = longest.max(n);
                let sign = match stop {
                    Stop::Separated { difference } => {
                        t.separated += 1;
                        let sign = difference.side_of_zero();
                        let wrong = f64::from(sign) * truth[a] <= 0.0;
                        t.wrong_sign += u32::from(wrong);
                        erred |= wrong;
                        sign
                    }
                    Stop::Precise { .. } => {
                        t.precise += 1;
                        0
                    }
                    Stop::MaxTrials | Stop::Compared => 0,
                };
                let whole = Pairs::of(&outcomes[0], &outcomes[a])
                    .difference_interval(PairedInterval::default(), level);
                t.agreed += u32::from(sign == whole.side_of_zero());
            }
            tallies[0].trials.push(longest);
            used += tallies.iter().map(|t| u64::from(*t.trials.last().unwrap_or(&0))).sum::<u64>();
        }
        family_errors += u32::from(erred);
    }
    Ok(Simulated { tallies, used, family_errors, level })
}

pub fn run(args: &Args, data_dir: &Path) -> anyhow::Result<()> {
    if !(args.confidence > 0.0 && args.confidence < 1.0) {
        bail!("--confidence {} is outside (0, 1)", args.confidence);
    }
    if args.trials == 0 || args.runs == 0 || args.rounds == 0 {
        bail!("--trials, --runs and --rounds must be positive");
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
    let truth = population.truth();
    let n_arms = population.arms();
    let fixed = u64::from(args.runs) * u64::from(args.rounds) * u64::from(args.trials) * n_arms as u64;
    let mut families = args.family.clone();
    // With one round a round's family is the experiment's.
    if args.rounds == 1 && families.contains(&Family::Experiment) {
        families.retain(|&f| f != Family::Round);
    }
    println!(
        "anytime stopping at confidence {} (min {} trials, precision {}), {} simulated specs of {} round(s) x {} arms \
         against {} trials per arm:",
        args.confidence, args.min_trials, args.precision, args.runs, args.rounds, n_arms, args.trials
    );
    let mut summary = Vec::new();
    for &sequence in &args.sequence {
        for &family in &families {
            let mut s = simulate(args, &population, sequence, family)?;
            println!(
                "\n{} sequence, family {} (each comparison at {:.2}%):",
                sequence.name(),
                family.name(),
                100.0 * s.level
            );
            let share = |k: u32, of: usize| 100.0 * f64::from(k) / of as f64;
            for (a, t) in s.tallies.iter_mut().enumerate() {
                t.trials.sort_unstable();
                let mean = t.trials.iter().map(|&n| f64::from(n)).sum::<f64>() / t.trials.len() as f64;
                let of = t.trials.len();
                let what = if a == 0 {
                    "first arm: runs as long as the longest other".to_owned()
                } else {
                    format!(
                        "true difference {:+.1} pts; separated {:.1}% (wrong sign {:.2}%), precise {:.1}%, same conclusion as the fixed design {:.1}%",
                        100.0 * truth[a],
                        share(t.separated, of),
                        share(t.wrong_sign, of),
                        share(t.precise, of),
                        share(t.agreed, of)
                    )
                };
                println!(
                    "  {:<24} trials mean {:.0}, p90 {}: {what}",
                    names[a],
                    mean,
                    quantile(&t.trials, 0.9)
                );
            }
            let saved = 100.0 * (1.0 - s.used as f64 / fixed as f64);
            let decided: u32 = s.tallies.iter().skip(1).map(|t| t.separated + t.precise).sum();
            let decided = share(decided, s.tallies.iter().skip(1).map(|t| t.trials.len()).sum());
            let family_error = share(s.family_errors, args.runs as usize);
            println!(
                "  episodes: {:.0} per spec against {} fixed: {saved:.1}% saved; {decided:.1}% of comparisons decided; \
                 family-wise error over the spec {family_error:.2}%",
                s.used as f64 / f64::from(args.runs),
                fixed / u64::from(args.runs),
            );
            summary.push((sequence, family, s.level, saved, decided, family_error));
        }
    }
    println!(
        "\n| sequence | family | each comparison at | episodes saved | comparisons decided | family-wise error |"
    );
    println!("| --- | --- | --- | --- | --- | --- |");
    for (sequence, family, level, saved, decided, error) in summary {
        println!(
            "| {} | {} | {:.2}% | {saved:.1}% | {decided:.1}% | {error:.2}% |",
            sequence.name(),
            family.name(),
            100.0 * level
        );
    }
    Ok(())
}
