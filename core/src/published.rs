//! What `flywheel publish` records of an experiment for `docs/results`, and the
//! paper's claims computed from it: plain data in, numbers out.
//!
//! A [`Published`] holds an experiment's [`Results`] with where they came from
//! ([`Provenance`]: the workers and the builds that recorded them, the wall time) and
//! the two things the result table does not carry: paired comparisons between arms
//! other than the first ([`Comparison`]), and the idle measures re-run over the kept
//! failures of the base arm ([`IdleMeasures`]). The claims are read off it with the
//! helpers below ([`arm_line`], [`failures_idle`], [`variance`], [`Verdict`]); the
//! Markdown is the report crate's (`flywheel_report::docs`).

use serde::{Deserialize, Serialize};

use crate::episode::Episode;
use crate::idle::{Measure, segments_of};
use crate::results::{EpisodeRef, Paired, Results, Row};
use crate::stats::{Interval, Pairs, wilson};

/// Where an experiment's numbers came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub experiment_id: String,
    pub created_unix_ms: i64,
    /// `None` while it runs.
    pub finished_unix_ms: Option<i64>,
    /// Recorded episodes, those of them copied from identical rollout jobs (of another
    /// experiment, as a sweep's points share them, or of another round), and the wall
    /// time the others took on their slots, summed.
    pub episodes: u64,
    #[serde(default)]
    pub reused_episodes: u64,
    pub episode_wall_ms: u64,
    /// Every worker that ran one of its jobs, as it registered.
    pub workers: Vec<RanOn>,
}

/// A worker that ran jobs of an experiment.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RanOn {
    pub name: String,
    /// `flywheel X (COMMIT) mujoco Y libtorch Z`, as it registered.
    pub versions: String,
    pub slots: u32,
    pub cores: u32,
    pub cuda_devices: u32,
    pub free_memory_bytes: u64,
    /// Jobs of the experiment it ran last (a requeued job counts for its last worker).
    pub jobs: u64,
}

impl Provenance {
    /// From submission to the end, or to `now_unix_ms` while it runs.
    pub fn elapsed_ms(&self, now_unix_ms: i64) -> i64 {
        (self.finished_unix_ms.unwrap_or(now_unix_ms) - self.created_unix_ms).max(0)
    }

    /// The distinct builds that ran it, in the order of their workers.
    pub fn builds(&self) -> Vec<&str> {
        let mut out: Vec<&str> = Vec::new();
        for w in &self.workers {
            if !out.contains(&w.versions.as_str()) {
                out.push(&w.versions);
            }
        }
        out
    }
}

/// A paired comparison between two arms in one round, pooled over replicates:
/// `difference` is `other` minus `base`, on the trials both counted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub base: String,
    pub other: String,
    pub round: u32,
    pub paired: Option<Paired>,
}

/// The rows of written arm `name` in `round`: the arm itself, or its replicates
/// (`NAME/draw0`, `NAME/draw1`, ...), in replicate order.
pub fn replicate_rows<'a>(results: &'a Results, name: &str, round: u32) -> Vec<&'a Row> {
    results.rows.iter().filter(|r| r.round == round && written_arm(r) == name).collect()
}

/// The arm a row was written as: the one it is a replicate of, else its own.
pub fn written_arm(row: &Row) -> &str {
    row.replicate.as_ref().map_or(&row.name, |r| &r.arm)
}

/// Whether `row` counts trial `trial`: an evaluation trial before its stopping point.
fn counts(results: &Results, row: &Row, trial: u32) -> bool {
    trial < row.planned.unwrap_or(results.trials_per_arm)
        && row.anytime.as_ref().is_none_or(|a| a.stop.is_none() || trial < a.trials)
}

/// The trials `base` and `other` both count in `round`, each replicate paired with the
/// same replicate: (base's episode, other's episode), pooled over the replicates.
fn paired_episodes<'e>(
    results: &Results,
    episodes: &'e [EpisodeRef],
    base: &str,
    other: &str,
    round: u32,
) -> Vec<(&'e EpisodeRef, &'e EpisodeRef)> {
    let mut pairs = Vec::new();
    for base_row in replicate_rows(results, base, round) {
        let replicate = base_row.replicate.as_ref().map(|r| r.index);
        let Some(other_row) = replicate_rows(results, other, round)
            .into_iter()
            .find(|r| r.replicate.as_ref().map(|r| r.index) == replicate)
        else {
            continue;
        };
        let counted = |row: &Row| {
            let mut by_trial: Vec<&EpisodeRef> = episodes
                .iter()
                .filter(|e| e.arm == row.arm && e.round == round && counts(results, row, e.trial))
                .collect();
            by_trial.sort_unstable_by_key(|e| e.trial);
            by_trial
        };
        let (ob, oo) = (counted(base_row), counted(other_row));
        for b in ob {
            if let Ok(i) = oo.binary_search_by_key(&b.trial, |e| e.trial) {
                pairs.push((b, oo[i]));
            }
        }
    }
    pairs
}

/// `other` against `base` in `round`, each replicate paired with the same replicate,
/// on the trials both rows count, pooled.
pub fn compare(
    results: &Results,
    episodes: &[EpisodeRef],
    base: &str,
    other: &str,
    round: u32,
) -> Comparison {
    let pairs = paired_episodes(results, episodes, base, other, round);
    let paired = (!pairs.is_empty()).then(|| {
        let (b, o): (Vec<bool>, Vec<bool>) = pairs.iter().map(|(b, o)| (b.success, o.success)).unzip();
        Paired::of(&Pairs::of(&b, &o), results.paired_interval, results.confidence)
    });
    Comparison { base: base.to_owned(), other: other.to_owned(), round, paired }
}

/// Where two arms' paired trials part, in one round pooled over the replicates: the
/// trials only base succeeded in, and those only `other` did, with what the failing
/// run did. With PIP as `other`, both runs of a trial are the same episode up to PIP's
/// first perturbation (same start state, same policy), so a trial lost after one is a
/// trial PIP's perturbation changed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Split {
    pub base: String,
    pub other: String,
    pub round: u32,
    /// The trials both arms count.
    pub pairs: u64,
    /// Base succeeded and `other` failed.
    pub lost: Parting,
    /// `other` succeeded and base failed.
    pub won: Parting,
}

/// The discordant trials of one direction.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Parting {
    pub trials: u64,
    /// Of them, those in which `other` perturbed (PIP fired at least once).
    pub perturbed: u64,
    /// The step the first idle segment began in `other`'s run, over the perturbed
    /// trials: their lower median.
    pub first_idle_median: Option<u32>,
    /// The failing run's highest reward, counted: `failed_max_reward[r]` trials reached
    /// reward `r` and no higher.
    pub failed_max_reward: Vec<u64>,
}

impl Parting {
    fn add(&mut self, other: &EpisodeRef, failed: &EpisodeRef, first_idles: &mut Vec<u32>) {
        self.trials += 1;
        if other.perturbations > 0 {
            self.perturbed += 1;
            first_idles.extend(other.first_idle);
        }
        let r = usize::from(failed.max_reward);
        if self.failed_max_reward.len() <= r {
            self.failed_max_reward.resize(r + 1, 0);
        }
        self.failed_max_reward[r] += 1;
    }
}

/// The lower median: the middle value, or the lower of the two middle ones.
fn lower_median(mut xs: Vec<u32>) -> Option<u32> {
    xs.sort_unstable();
    xs.get(xs.len().saturating_sub(1) / 2).copied()
}

/// `other` against `base` in `round`, split by which one succeeded (see [`Split`]).
pub fn split(results: &Results, episodes: &[EpisodeRef], base: &str, other: &str, round: u32) -> Split {
    let pairs = paired_episodes(results, episodes, base, other, round);
    let (mut lost, mut won) = (Parting::default(), Parting::default());
    let (mut lost_idles, mut won_idles) = (Vec::new(), Vec::new());
    for (b, o) in &pairs {
        match (b.success, o.success) {
            (true, false) => lost.add(o, o, &mut lost_idles),
            (false, true) => won.add(o, b, &mut won_idles),
            _ => {}
        }
    }
    lost.first_idle_median = lower_median(lost_idles);
    won.first_idle_median = lower_median(won_idles);
    Split { base: base.to_owned(), other: other.to_owned(), round, pairs: pairs.len() as u64, lost, won }
}

/// One idle detector setting, and what it found in the episodes it ran over.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeasureTally {
    pub measure: Measure,
    pub epsilon: f64,
    pub t: u32,
    /// Episodes with at least one idle segment, and the idle steps in all of them.
    pub episodes_idle: u64,
    pub idle_steps: u64,
}

/// The idle detectors re-run over the same episodes (the base arm's kept failures of
/// round 0, evaluation and collection): how often each finds idling and how often two
/// agree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IdleMeasures {
    pub episodes: u64,
    pub steps: u64,
    pub tallies: Vec<MeasureTally>,
    /// Episodes idle under the first two settings, under exactly one, under neither.
    pub both: u64,
    pub one: u64,
    pub neither: u64,
    /// Episodes the live detector (the spec's) flagged, recorded in the files.
    pub recorded_idle: u64,
}

/// The settings compared: the paper's PAC detector (chunk 20, epsilon 0.06, T 8: the
/// one PIP runs on in the ALOHA specs) and its per-prediction one (epsilon 0.001, T 2,
/// the real-robot setting).
pub const COMPARED: [(Measure, f64, u32); 2] =
    [(Measure::Chunk { len: 20 }, 0.06, 8), (Measure::Prediction, 0.001, 2)];

impl IdleMeasures {
    /// Nothing run yet, with `settings` to run.
    pub fn new(settings: &[(Measure, f64, u32)]) -> IdleMeasures {
        IdleMeasures {
            episodes: 0,
            steps: 0,
            tallies: settings
                .iter()
                .map(|&(measure, epsilon, t)| MeasureTally {
                    measure,
                    epsilon,
                    t,
                    episodes_idle: 0,
                    idle_steps: 0,
                })
                .collect(),
            both: 0,
            one: 0,
            neither: 0,
            recorded_idle: 0,
        }
    }

    /// Runs each setting over `episode`: the chunk and step measures over the joint
    /// positions, the prediction measure over the policy's predicted actions (the
    /// executed action where no strategy replaced it).
    pub fn add(&mut self, episode: &Episode) {
        self.episodes += 1;
        self.steps += episode.steps.len() as u64;
        self.recorded_idle += u64::from(!episode.meta.idle_segments.is_empty());
        let joints: Vec<Vec<f64>> = episode.steps.iter().map(|s| s.joints.clone()).collect();
        let predictions: Vec<Vec<f64>> = episode
            .steps
            .iter()
            .map(|s| s.predicted_action.clone().unwrap_or_else(|| s.action.clone()))
            .collect();
        let mut idle = Vec::with_capacity(self.tallies.len());
        for tally in &mut self.tallies {
            let trace = if tally.measure == Measure::Prediction { &predictions } else { &joints };
            // A setting that cannot run (epsilon not positive) finds nothing.
            let segments = segments_of(tally.measure, trace, tally.epsilon, tally.t).unwrap_or_default();
            tally.episodes_idle += u64::from(!segments.is_empty());
            tally.idle_steps += segments.iter().map(|s| u64::from(s.end - s.start)).sum::<u64>();
            idle.push(!segments.is_empty());
        }
        match (idle.first().copied().unwrap_or(false), idle.get(1).copied().unwrap_or(false)) {
            (true, true) => self.both += 1,
            (false, false) => self.neither += 1,
            _ => self.one += 1,
        }
    }
}

/// What `flywheel publish` wrote of one experiment (`docs/results/TASK/published.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Published {
    /// The spec file, as the commands name it.
    pub spec: String,
    pub results: Results,
    pub provenance: Provenance,
    /// The publishing build (`flywheel --version`) and machine, and when.
    pub published_by: String,
    pub machine: String,
    pub published_unix_ms: i64,
    /// The action coordinates' names, in order (from a kept episode; empty without one).
    pub coordinates: Vec<String>,
    /// The report's files, relative to the published directory (`TASK/fig3-success.svg`).
    pub figures: Vec<String>,
    pub comparisons: Vec<Comparison>,
    pub idle_measures: Option<IdleMeasures>,
    /// PIP against base in every round, split by which one succeeded (records
    /// published before this field have none).
    #[serde(default)]
    pub splits: Vec<Split>,
}

/// The arms the claims read, as the ALOHA specs name them.
pub mod arms {
    pub const BASE: &str = "base";
    pub const PIP: &str = "pip";
    /// PIP with BC on successes: the "variant without preference-based training".
    pub const PIP_BC: &str = "pip-bc";
    pub const PAUSE_FILTERED: &str = "pause-filtered";
    /// Every arm, in the order tables list them.
    pub const ALL: [&str; 6] = [BASE, PIP, PIP_BC, "noise", "rnd", PAUSE_FILTERED];
    /// The arms that improve over rounds.
    pub const IMPROVING: [&str; 3] = [BASE, PIP, PIP_BC];
}

/// The comparisons `flywheel publish` computes: in every round, PIP + PMPO against PIP
/// + BC (the issue of Figs. 5-6 the result table's first-arm pairing does not cover).
pub fn comparisons(results: &Results, episodes: &[EpisodeRef]) -> Vec<Comparison> {
    (0..=last_round(results))
        .map(|round| compare(results, episodes, arms::PIP_BC, arms::PIP, round))
        .collect()
}

/// PIP against base in every round, split by which one succeeded: where PIP's
/// perturbations win and lose trials.
pub fn splits(results: &Results, episodes: &[EpisodeRef]) -> Vec<Split> {
    (0..=last_round(results)).map(|round| split(results, episodes, arms::BASE, arms::PIP, round)).collect()
}

/// The last round of the result table.
pub fn last_round(results: &Results) -> u32 {
    results.rows.iter().map(|r| r.round).max().unwrap_or(0)
}

/// An arm in one round with its replicates pooled (or its one row).
#[derive(Debug, Clone, PartialEq)]
pub struct ArmLine {
    pub successes: u64,
    pub episodes: u64,
    pub rate: f64,
    pub interval: Interval,
    /// Each replicate's rate, and how many replicates' own paired intervals against
    /// the first arm lie above and below 0.
    pub replicate_rates: Vec<f64>,
    pub above: u32,
    pub below: u32,
    pub vs_first: Option<Paired>,
    pub vs_previous: Option<Paired>,
}

/// Written arm `name` in `round`: the pooled row, else its one row.
pub fn arm_line(results: &Results, name: &str, round: u32) -> Option<ArmLine> {
    if let Some(p) = results.pooled.iter().find(|p| p.name == name && p.round == round) {
        return Some(ArmLine {
            successes: p.successes,
            episodes: p.episodes,
            rate: p.success_rate,
            interval: p.interval,
            replicate_rates: p
                .replicates
                .iter()
                .map(|r| if r.episodes == 0 { 0.0 } else { r.successes as f64 / r.episodes as f64 })
                .collect(),
            above: p.replicates_above,
            below: p.replicates_below,
            vs_first: p.vs_first.clone(),
            vs_previous: p.vs_previous.clone(),
        });
    }
    let row = results.rows.iter().find(|r| r.name == name && r.round == round)?;
    let (above, below) = crate::results::replicate_sides([row]);
    Some(ArmLine {
        successes: row.summary.successes,
        episodes: row.summary.episodes,
        rate: row.summary.success_rate,
        interval: row.interval,
        replicate_rates: vec![row.summary.success_rate],
        above,
        below,
        vs_first: row.vs_first.clone(),
        vs_previous: row.vs_previous.clone(),
    })
}

/// Failures that idle, pooled over an arm's replicates in round 0: (idle, failures).
pub fn failures_idle(results: &Results, name: &str) -> (u64, u64) {
    replicate_rows(results, name, 0)
        .iter()
        .fold((0, 0), |(i, f), r| (i + r.summary.failures_idle, f + r.summary.failures))
}

/// An arm's action variance at idle and non-idle query steps in round 0, per
/// replicate, and per coordinate averaged over the replicates.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Variance {
    /// (idle, non-idle) of each replicate that has both.
    pub replicates: Vec<(f64, f64)>,
    /// Per coordinate: (idle, non-idle), each the mean over the replicates that have it.
    pub by_coordinate: Vec<(Option<f64>, Option<f64>)>,
}

impl Variance {
    /// The mean over replicates of (idle, non-idle).
    pub fn mean(&self) -> Option<(f64, f64)> {
        mean_of_pairs(&self.replicates)
    }

    /// Replicates whose idle variance is below their non-idle one, of all.
    pub fn idle_lower(&self) -> (usize, usize) {
        (self.replicates.iter().filter(|(i, a)| i < a).count(), self.replicates.len())
    }

    /// The mean over the coordinates `keep` picks (by index) of (idle, non-idle),
    /// over those coordinates that have both.
    pub fn over(&self, keep: impl Fn(usize) -> bool) -> Option<(f64, f64)> {
        let picked: Vec<(f64, f64)> = self
            .by_coordinate
            .iter()
            .enumerate()
            .filter(|(c, _)| keep(*c))
            .filter_map(|(_, v)| Some((v.0?, v.1?)))
            .collect();
        mean_of_pairs(&picked)
    }
}

/// The mean of each side of `pairs` (`None` for none).
fn mean_of_pairs(pairs: &[(f64, f64)]) -> Option<(f64, f64)> {
    let n = pairs.len() as f64;
    (n > 0.0).then(|| {
        let (i, a) = pairs.iter().fold((0.0, 0.0), |(i, a), (x, y)| (i + x, a + y));
        (i / n, a / n)
    })
}

pub fn variance(results: &Results, name: &str) -> Variance {
    let rows = replicate_rows(results, name, 0);
    let replicates =
        rows.iter().filter_map(|r| Some((r.summary.variance_idle?, r.summary.variance_active?))).collect();
    let coordinates = rows.iter().map(|r| r.summary.variance_by_coordinate.len()).max().unwrap_or(0);
    let mean =
        |values: Vec<f64>| (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64);
    let by_coordinate = (0..coordinates)
        .map(|c| {
            let at = |f: fn(&crate::metrics::CoordinateVariance) -> Option<f64>| {
                mean(
                    rows.iter().filter_map(|r| r.summary.variance_by_coordinate.get(c).and_then(f)).collect(),
                )
            };
            (at(|v| v.idle), at(|v| v.active))
        })
        .collect();
    Variance { replicates, by_coordinate }
}

/// Whether a coordinate name is a gripper's (in 0..1 units, not radians or metres).
pub fn is_gripper(name: &str) -> bool {
    name.contains("gripper")
}

impl Published {
    /// Whether action coordinate `c` is a gripper's (by its name; `false` unnamed).
    pub fn is_gripper_at(&self, c: usize) -> bool {
        self.coordinates.get(c).is_some_and(|n| is_gripper(n))
    }
}

/// How a number of ours stands to the paper's claim.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Verdict {
    Agrees,
    Disagrees,
    /// The interval holds both answers, or the replicates split.
    Unsettled,
    /// Nothing to compare yet.
    Missing,
}

impl Verdict {
    pub fn text(self) -> &'static str {
        match self {
            Verdict::Agrees => "agrees",
            Verdict::Disagrees => "disagrees",
            Verdict::Unsettled => "unsettled",
            Verdict::Missing => "no data yet",
        }
    }

    /// A claim that a difference is positive, read off its interval.
    pub fn positive(interval: Option<Interval>) -> Verdict {
        match interval.map(|i| i.side_of_zero()) {
            None => Verdict::Missing,
            Some(1) => Verdict::Agrees,
            Some(-1) => Verdict::Disagrees,
            Some(_) => Verdict::Unsettled,
        }
    }

    /// A claim that holds in `agree` of `n` draws (and fails in the others).
    pub fn of_draws(agree: usize, n: usize) -> Verdict {
        match (agree, n) {
            (_, 0) => Verdict::Missing,
            (a, n) if a == n => Verdict::Agrees,
            (0, _) => Verdict::Disagrees,
            _ => Verdict::Unsettled,
        }
    }
}

/// A share of failures with its Wilson interval at `confidence`.
pub fn share(part: u64, of: u64, confidence: f64) -> Option<(f64, Interval)> {
    (of > 0).then(|| (part as f64 / of as f64, wilson(part, of, confidence)))
}

/// `2026-12-17 03:04:05` (UTC) from Unix milliseconds (civil-from-days, proleptic Gregorian).
pub fn utc(unix_ms: i64) -> String {
    let secs = unix_ms.div_euclid(1000);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

pub mod reinterval;
pub mod sweep;

#[cfg(test)]
mod tests;
