//! Result tables: per arm and round, the trials, successes, success rate with its
//! interval, the paired difference to the first arm (McNemar), the share of failures
//! that idle, action variance idle / non-idle, mean length and throughput. Computed
//! from plain data: the arms and the recorded trials (arm, round, trial, metrics),
//! whether they come from the coordinator's database or a local `flywheel rollout`.

use crate::bundle::short;
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::metrics::{EpisodeMetrics, Summary, paired};
use crate::pipeline::Stage;
use crate::schedule::ExperimentState;
use crate::sequential::{self, Anytime, Outcomes};
use crate::spec::{Family, IntervalKind, Replicate, SequenceKind, Spec};
use crate::stats::{Interval, PairedInterval, Pairs, clopper_pearson, wilson};

/// An arm as the tables name it.
#[derive(Debug, Clone, PartialEq)]
pub struct Arm {
    pub arm: u32,
    pub name: String,
    /// The strategy as `flywheel_core::strategy::Strategy` serialises it (a JSON object
    /// in the results' JSON, not a string holding JSON).
    pub strategy: serde_json::Value,
}

/// One recorded trial.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    pub arm: u32,
    pub round: u32,
    pub trial: u32,
    pub metrics: EpisodeMetrics,
    /// The episode's wall time on its worker (0 when not measured).
    pub wall_ms: u64,
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub arm: u32,
    pub name: String,
    pub strategy: serde_json::Value,
    pub round: u32,
    pub summary: Summary,
    /// The interval the spec asked for (Wilson or Clopper-Pearson).
    pub interval: Interval,
    /// Paired with the first arm on the trials both recorded.
    pub vs_first: Option<Paired>,
    /// From round 1 on: paired with this arm's own previous round on the trials both
    /// recorded (the same evaluation trials), so that what a round did to the arm is
    /// read off directly.
    #[serde(default)]
    pub vs_previous: Option<Paired>,
    /// Episodes per second of worker time (sum of episode wall times).
    pub episodes_per_worker_second: Option<f64>,
    /// Evaluation trials the spec plans for this row.
    #[serde(default)]
    pub planned: Option<u32>,
    /// Episodes collected with this row's policy for the next fine-tune, and their
    /// successes.
    #[serde(default)]
    pub collected: Option<(u64, u64)>,
    /// With `[stopping] rule = "anytime"`: the trials counted, the anytime-valid
    /// intervals (rate, and difference to the first arm) and where and why it stopped.
    /// The row's other columns are on the counted trials only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anytime: Option<Anytime>,
    /// In a spec with `replicates`: the written arm this row is a replicate of.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replicate: Option<Replicate>,
}

/// What anytime stopping saved against the fixed design.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Saving {
    /// Evaluation episodes the rows count.
    pub counted: u64,
    /// Evaluation episodes the fixed design runs (every arm and round its trials).
    pub fixed: u64,
    /// Episodes recorded past a stopping point (jobs in flight when the rule fired),
    /// kept in the database and left out of the rows.
    pub past_stop: u64,
    /// The confidence sequence of the anytime intervals.
    #[serde(default)]
    pub sequence: SequenceKind,
    /// The family the comparisons' error is split over.
    #[serde(default)]
    pub family: Family,
    /// Per round with comparisons: how many, and the level each difference holds at.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub levels: Vec<RoundLevel>,
}

/// A round's paired comparisons and the level each one's anytime interval holds at.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundLevel {
    pub round: u32,
    pub comparisons: u32,
    /// The comparisons whose intervals hold together with these at the spec's
    /// confidence (1 with no family).
    pub family: u32,
    /// The confidence of each comparison's interval on its own.
    pub confidence: f64,
}

/// A paired comparison: the difference of success rates on the trials both sides
/// recorded, its interval (the results' `paired_interval`, fixed-n) and the exact
/// McNemar p.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Paired {
    pub trials: u64,
    pub difference: f64,
    pub interval: Interval,
    pub p_value: f64,
}

impl Paired {
    /// The comparison `pairs` count, its interval `kind` at `confidence`.
    pub fn of(pairs: &Pairs, kind: PairedInterval, confidence: f64) -> Paired {
        Paired {
            trials: pairs.n,
            difference: pairs.difference(),
            interval: pairs.difference_interval(kind, confidence),
            p_value: pairs.mcnemar_p(),
        }
    }
}

/// One replicate's rate in a pooled row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplicateRate {
    pub replicate: u32,
    pub successes: u64,
    pub episodes: u64,
    /// Its paired difference to the first arm of its own replicate.
    pub vs_first: Option<f64>,
}

/// An arm and round pooled over the replicates of a spec with `replicates`: the pooled
/// rate, each replicate's, their spread, and paired differences computed within each
/// replicate and pooled (the pairs of every replicate together).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PooledRow {
    /// The arm as written.
    pub name: String,
    pub round: u32,
    pub successes: u64,
    pub episodes: u64,
    pub success_rate: f64,
    /// Wilson (or Clopper-Pearson) on the pooled counts: the spread between
    /// replicates is not in it, which is why `spread` is reported beside it.
    pub interval: Interval,
    pub replicates: Vec<ReplicateRate>,
    /// Largest minus smallest replicate rate.
    pub spread: f64,
    pub vs_first: Option<Paired>,
    /// Replicates whose own paired interval against the first arm lies above 0, and
    /// below 0: a conclusion that holds for one draw only shows here.
    pub replicates_above: u32,
    pub replicates_below: u32,
    pub vs_previous: Option<Paired>,
}

/// The results of one experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Results {
    pub experiment_id: String,
    pub name: String,
    pub task: String,
    pub state: String,
    pub confidence: f64,
    pub interval: IntervalKind,
    /// The interval of every paired difference (`vs_first`, `vs_previous`); records
    /// written before this field carry Wald's.
    #[serde(default = "PairedInterval::recorded_before")]
    pub paired_interval: PairedInterval,
    /// Which intervals the rows carry, in words ([`intervals_text`]): under anytime
    /// stopping, that `interval`, `vs_first` and `vs_previous` are fixed-n and
    /// `anytime` holds the anytime-valid ones.
    #[serde(default)]
    pub intervals: String,
    pub trials_per_arm: u32,
    pub rows: Vec<Row>,
    /// The policies the pipeline made: (stage, artifact hash).
    #[serde(default)]
    pub policies: Vec<(String, String)>,
    /// With `replicates`: each written arm and round pooled over its replicates.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pooled: Vec<PooledRow>,
    /// With `[stopping] rule = "anytime"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub saving: Option<Saving>,
    /// Which point of a sweep the experiment is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep: Option<crate::spec::SweepPoint>,
    /// When the experiment is a confirmation: what it confirms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confirms: Option<crate::confirm::Confirms>,
    /// The experiment's confirmations, oldest first, each with its claims checked.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub confirmations: Vec<crate::confirm::Confirmation>,
    /// Experiments run on the same evaluation trials before this one (the same task and
    /// trials seed, a round-0 policy in common): the size of the search its table's
    /// claims come out of. `None` where the database was not asked.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub searched_before: Option<u32>,
}

/// A recorded episode, as listed for reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRef {
    pub arm: u32,
    pub round: u32,
    pub trial: u32,
    pub success: bool,
    pub steps: u32,
    pub idle_segments: u32,
    pub perturbations: u32,
    /// The highest task reward reached (the task's stage: 0 is nothing done).
    #[serde(default)]
    pub max_reward: u8,
    /// The step its first idle segment began, if it idled.
    #[serde(default)]
    pub first_idle: Option<u32>,
    /// The kept MCAP episode, if it was kept.
    pub artifact: Option<String>,
}

impl EpisodeRef {
    /// A trial and the artifact of its kept episode, if any.
    pub fn of(trial: &Trial, artifact: Option<String>) -> EpisodeRef {
        EpisodeRef {
            arm: trial.arm,
            round: trial.round,
            trial: trial.trial,
            success: trial.metrics.success,
            steps: trial.metrics.steps,
            idle_segments: trial.metrics.idle_segments,
            perturbations: trial.metrics.perturbations,
            max_reward: trial.metrics.max_reward,
            first_idle: trial.metrics.first_idle,
            artifact,
        }
    }
}

/// Builds the table of an experiment from its arms and recorded episodes (any order):
/// one row per evaluation stage, on its evaluation trials; collected episodes are
/// counted beside the row of the policy that collected them.
pub fn compute(id: &str, state: ExperimentState, spec: &Spec, arms: &[Arm], episodes: &[Trial]) -> Results {
    let Counted { recorded, anytime, eval } = counted(spec, episodes);
    let collected: Vec<&Trial> = episodes.iter().filter(|e| spec.is_collection_trial(e.trial)).collect();
    // Each arm is compared with the first arm of its replicate.
    let baseline = |arm: u32| spec.baseline(arm);
    let mut rows = rows(spec.confidence, spec.interval, spec.paired_interval, arms, &eval, &baseline);
    rows.retain(|r| r.round == 0 || spec.arms.get(r.arm as usize).is_some_and(|a| a.improve.is_some()));
    for row in &mut rows {
        row.planned = Some(spec.eval_trials(row.round));
        let mine = collected.iter().filter(|e| e.arm == row.arm && e.round == row.round);
        let (n, s) = mine.fold((0, 0), |(n, s), e| (n + 1, s + u64::from(e.metrics.success)));
        row.collected = (n > 0).then_some((n, s));
        row.anytime = anytime.get(&(row.arm, row.round)).copied();
        row.replicate = spec.arms.get(row.arm as usize).and_then(|a| a.replicate.clone());
    }
    let saving = spec.stop_rule(0).map(|rule| Saving {
        counted: eval.len() as u64,
        fixed: spec.stages().iter().filter(|s| matches!(s, Stage::Eval { .. })).map(|s| s.units(spec)).sum(),
        past_stop: (recorded - eval.len()) as u64,
        sequence: rule.sequence,
        family: spec.stopping.map(|s| s.family).unwrap_or_default(),
        levels: (0..=spec.round_count())
            .filter(|&r| spec.comparisons(r) > 0)
            .filter_map(|r| {
                let rule = spec.stop_rule(r)?;
                Some(RoundLevel {
                    round: r,
                    comparisons: spec.comparisons(r),
                    family: spec.family_size(r),
                    confidence: rule.difference_confidence,
                })
            })
            .collect(),
    });
    let pooled = pooled(spec, &rows, &eval, &baseline);
    let mut results = Results {
        experiment_id: id.to_owned(),
        name: spec.name.clone(),
        task: spec.task.clone(),
        state: state.to_string(),
        confidence: spec.confidence,
        interval: spec.interval,
        paired_interval: spec.paired_interval,
        intervals: String::new(),
        trials_per_arm: spec.trials,
        rows,
        policies: Vec::new(),
        pooled,
        saving,
        sweep: spec.sweep.clone(),
        confirms: spec.confirms.clone(),
        confirmations: Vec::new(),
        searched_before: None,
    };
    results.intervals = intervals_text(&results);
    results
}

/// The evaluation trials of `spec` that its table counts: under anytime stopping, a
/// stopped evaluation's trials before its stopping point only.
struct Counted {
    /// Evaluation trials recorded (collection trials left out).
    recorded: usize,
    anytime: BTreeMap<(u32, u32), Anytime>,
    eval: Vec<Trial>,
}

fn counted(spec: &Spec, episodes: &[Trial]) -> Counted {
    // eval_trials(r) <= trials (the spec checks it): evaluation and collection never overlap.
    let recorded: Vec<&Trial> = episodes.iter().filter(|e| e.trial < spec.eval_trials(e.round)).collect();
    let mut outcomes = Outcomes::new();
    for e in &recorded {
        outcomes.record(spec, e.arm, e.round, e.trial, e.metrics.success);
    }
    let anytime = sequential::evaluate(spec, &outcomes);
    // A stopped evaluation counts its trials before the stopping point only.
    let counts =
        |e: &Trial| anytime.get(&(e.arm, e.round)).is_none_or(|a| a.stop.is_none() || e.trial < a.trials);
    let eval: Vec<Trial> = recorded.iter().filter(|e| counts(e)).map(|&e| e.clone()).collect();
    Counted { recorded: recorded.len(), anytime, eval }
}

/// The evaluation trials of `spec` its table counts (see [`compute`]).
pub fn counted_trials(spec: &Spec, episodes: &[Trial]) -> Vec<Trial> {
    counted(spec, episodes).eval
}

/// The round-0 comparisons `pairs` (base arm, other arm) of `trials` pooled: the
/// pairs of each on the trials both sides have, together.
pub fn pair_arms(
    trials: &[Trial],
    pairs: &[(u32, u32)],
    kind: PairedInterval,
    confidence: f64,
) -> Option<Paired> {
    let comparisons: Vec<(Vec<&Trial>, Vec<&Trial>)> =
        pairs.iter().map(|&(b, o)| (episodes_of(trials, b, 0), episodes_of(trials, o, 0))).collect();
    pair_all(&comparisons, kind, confidence)
}

/// The rows of replicated arms pooled per written arm and round.
fn pooled(spec: &Spec, rows: &[Row], eval: &[Trial], baseline: &dyn Fn(u32) -> u32) -> Vec<PooledRow> {
    let of = |arm: u32, round: u32| episodes_of(eval, arm, round);
    /// A written arm, a round, and its replicates' rows with their indices.
    type Group<'a> = (String, u32, Vec<(u32, &'a Row)>);
    let mut groups: Vec<Group<'_>> = Vec::new();
    for row in rows {
        let Some(r) = spec.arms.get(row.arm as usize).and_then(|a| a.replicate.as_ref()) else { continue };
        match groups.iter_mut().find(|(name, round, _)| *name == r.arm && *round == row.round) {
            Some((_, _, members)) => members.push((r.index, row)),
            None => groups.push((r.arm.clone(), row.round, vec![(r.index, row)])),
        }
    }
    let mut pooled = Vec::new();
    for (name, round, members) in groups {
        let successes: u64 = members.iter().map(|(_, r)| r.summary.successes).sum();
        let episodes: u64 = members.iter().map(|(_, r)| r.summary.episodes).sum();
        let rate = |s: u64, n: u64| if n == 0 { 0.0 } else { s as f64 / n as f64 };
        let interval = interval_of(spec.interval, successes, episodes, spec.confidence);
        // A replicate without trials yet has no rate: it neither widens the spread
        // nor reads as 0%.
        let rates: Vec<f64> = members
            .iter()
            .filter(|(_, r)| r.summary.episodes > 0)
            .map(|(_, r)| r.summary.success_rate)
            .collect();
        let spread = rates.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            - rates.iter().copied().fold(f64::INFINITY, f64::min);
        let against_first: Vec<(Vec<&Trial>, Vec<&Trial>)> = members
            .iter()
            .filter(|(_, r)| baseline(r.arm) != r.arm)
            .map(|(_, r)| (of(baseline(r.arm), round), of(r.arm, round)))
            .collect();
        let against_previous: Vec<(Vec<&Trial>, Vec<&Trial>)> = match round.checked_sub(1) {
            Some(previous) => members.iter().map(|(_, r)| (of(r.arm, previous), of(r.arm, round))).collect(),
            None => Vec::new(),
        };
        let (above, below) = replicate_sides(members.iter().map(|(_, r)| *r));
        pooled.push(PooledRow {
            name,
            round,
            successes,
            episodes,
            success_rate: rate(successes, episodes),
            interval,
            replicates: members
                .iter()
                .map(|(index, r)| ReplicateRate {
                    replicate: *index,
                    successes: r.summary.successes,
                    episodes: r.summary.episodes,
                    vs_first: r.vs_first.as_ref().map(|p| p.difference),
                })
                .collect(),
            spread: if rates.is_empty() { 0.0 } else { spread },
            vs_first: pair_all(&against_first, spec.paired_interval, spec.confidence),
            replicates_above: above,
            replicates_below: below,
            vs_previous: pair_all(&against_previous, spec.paired_interval, spec.confidence),
        });
    }
    pooled
}

/// Of `rows` (a written arm's replicates in one round), how many have their own
/// interval against the first arm above 0, and how many below.
pub(crate) fn replicate_sides<'a>(rows: impl IntoIterator<Item = &'a Row>) -> (u32, u32) {
    rows.into_iter().fold((0, 0), |(above, below), r| {
        match r.vs_first.as_ref().map(|p| p.interval.side_of_zero()) {
            Some(1) => (above + 1, below),
            Some(-1) => (above, below + 1),
            _ => (above, below),
        }
    })
}

/// One row per arm and round (rounds in order, arms in order); each arm is paired with
/// `baseline(arm)` (an arm that is its own baseline has no `vs_first`).
pub fn rows(
    confidence: f64,
    interval_kind: IntervalKind,
    paired_kind: PairedInterval,
    arms: &[Arm],
    episodes: &[Trial],
    baseline: &dyn Fn(u32) -> u32,
) -> Vec<Row> {
    let mut rounds: Vec<u32> = episodes.iter().map(|e| e.round).collect();
    rounds.sort_unstable();
    rounds.dedup();
    if rounds.is_empty() {
        rounds.push(0);
    }
    let of = |arm: u32, round: u32| episodes_of(episodes, arm, round);
    let mut rows = Vec::new();
    for &round in &rounds {
        // The baseline arm in the same round, else in its latest round before (a base
        // arm that does not improve is compared on the same trials).
        let latest = |arm: u32| {
            (0..=round).rev().map(|r| of(arm, r)).find(|rows| !rows.is_empty()).unwrap_or_default()
        };
        for arm in arms {
            let mine = of(arm.arm, round);
            if mine.is_empty() && round > 0 {
                continue;
            }
            let metrics: Vec<EpisodeMetrics> = mine.iter().map(|e| e.metrics.clone()).collect();
            let summary = Summary::of(&metrics, confidence);
            let interval = interval_of(interval_kind, summary.successes, summary.episodes, confidence);
            let base = baseline(arm.arm);
            let pair = |base: &[&Trial]| pair_all(&[(base.to_vec(), mine.clone())], paired_kind, confidence);
            let vs_first = (base != arm.arm).then(|| pair(&latest(base))).flatten();
            let vs_previous = round.checked_sub(1).and_then(|r| pair(&of(arm.arm, r)));
            let wall: u64 = mine.iter().map(|e| e.wall_ms).sum();
            rows.push(Row {
                arm: arm.arm,
                name: arm.name.clone(),
                strategy: arm.strategy.clone(),
                round,
                summary,
                interval,
                vs_first,
                vs_previous,
                episodes_per_worker_second: (wall > 0).then(|| mine.len() as f64 / (wall as f64 / 1000.0)),
                planned: None,
                collected: None,
                anytime: None,
                replicate: None,
            });
        }
    }
    rows
}

/// The episodes of one arm and round, in trial order.
fn episodes_of(episodes: &[Trial], arm: u32, round: u32) -> Vec<&Trial> {
    let mut rows: Vec<&Trial> = episodes.iter().filter(|e| e.arm == arm && e.round == round).collect();
    rows.sort_by_key(|e| e.trial);
    rows
}

/// The interval the spec asked for on `successes` of `n`.
fn interval_of(kind: IntervalKind, successes: u64, n: u64, confidence: f64) -> Interval {
    match kind {
        IntervalKind::Wilson => wilson(successes, n, confidence),
        IntervalKind::ClopperPearson => clopper_pearson(successes, n, confidence),
    }
}

/// Several (base, other) comparisons pooled: the pairs of each, on the trials both of
/// its sides recorded, together; `None` without comparisons.
fn pair_all(
    comparisons: &[(Vec<&Trial>, Vec<&Trial>)],
    kind: PairedInterval,
    confidence: f64,
) -> Option<Paired> {
    let common: Vec<(EpisodeMetrics, EpisodeMetrics)> = comparisons
        .iter()
        .flat_map(|(base, other)| {
            base.iter().filter_map(|b| {
                other.iter().find(|m| m.trial == b.trial).map(|m| (b.metrics.clone(), m.metrics.clone()))
            })
        })
        .collect();
    if comparisons.is_empty() {
        return None;
    }
    let (base, other): (Vec<EpisodeMetrics>, Vec<EpisodeMetrics>) = common.into_iter().unzip();
    paired(&base, &other).map(|p| Paired::of(&p, kind, confidence))
}

/// The difference, its interval bounds and p as CSV fields (empty without a pairing).
fn csv_paired(p: Option<&Paired>) -> [String; 4] {
    match p {
        Some(p) => [
            format!("{}", p.difference),
            format!("{}", p.interval.lo),
            format!("{}", p.interval.hi),
            format!("{}", p.p_value),
        ],
        None => Default::default(),
    }
}

/// The difference with its interval, in points, and p, for the text table ("-" for
/// both without a pairing, "no data" for a pairing of no trials).
pub fn table_paired(p: Option<&Paired>) -> (String, String) {
    match p {
        // Paired on no trials (an arm not run yet): [-100, +100] would read as a result.
        Some(p) if p.trials == 0 => ("no data".into(), "-".into()),
        Some(p) => (
            format!(
                "{:+.1} [{:+.1}, {:+.1}]",
                100.0 * p.difference,
                100.0 * p.interval.lo,
                100.0 * p.interval.hi
            ),
            format!("{:.3}", p.p_value),
        ),
        None => ("-".into(), "-".into()),
    }
}

/// Rows of cells as left-aligned columns.
pub(crate) fn aligned(rows: &[Vec<String>]) -> String {
    let columns = rows.first().map_or(0, Vec::len);
    let widths: Vec<usize> =
        (0..columns).map(|c| rows.iter().map(|r| r[c].len()).max().unwrap_or(0)).collect();
    let mut out = String::new();
    for row in rows {
        let cells: Vec<String> = row.iter().zip(&widths).map(|(c, w)| format!("{c:<w$}")).collect();
        out += cells.join("  ").trim_end();
        out.push('\n');
    }
    out
}

/// The cells of the rows pooled over replicates, the header first: rate, interval,
/// each replicate's rate and the spread, the pooled paired differences, and in how
/// many replicates the difference to the first arm was significant each way.
pub fn pooled_cells(results: &Results) -> Vec<Vec<String>> {
    let fixed = |h: &str| fixed_label(results, h);
    let p = fixed("p");
    let header = [
        "arm",
        "round",
        "trials",
        "pooled success",
        &fixed(&format!("{:.0}% CI", 100.0 * results.confidence)),
        "per replicate",
        "spread",
        &fixed("vs first (within replicates)"),
        &p,
        "replicates +/-",
        &fixed("vs previous round"),
        &format!("{p} "),
    ];
    let mut rows: Vec<Vec<String>> = vec![header.iter().map(|h| h.to_string()).collect()];
    for r in &results.pooled {
        let (d, p) = table_paired(r.vs_first.as_ref());
        let (pd, pp) = table_paired(r.vs_previous.as_ref());
        let each: Vec<String> = r
            .replicates
            .iter()
            .map(|x| if x.episodes == 0 { "-".into() } else { pct(x.successes as f64 / x.episodes as f64) })
            .collect();
        let spread = if r.episodes == 0 { "-".into() } else { format!("{} pts", pct(r.spread)) };
        rows.push(vec![
            r.name.clone(),
            r.round.to_string(),
            r.episodes.to_string(),
            rate_cell(r.episodes, r.success_rate, r.successes),
            interval_cell(r.episodes, &r.interval),
            each.join(" / "),
            spread,
            d,
            p,
            if r.vs_first.is_some() {
                format!("{}+ {}-", r.replicates_above, r.replicates_below)
            } else {
                "-".into()
            },
            pd,
            pp,
        ]);
    }
    rows
}

/// [`pooled_cells`] aligned under a line saying what they are.
fn pooled_table(results: &Results) -> String {
    let n = results.pooled.iter().map(|p| p.replicates.len()).max().unwrap_or(0);
    format!("pooled over {n} replicates (paired differences within each replicate, pooled)\n")
        + &aligned(&pooled_cells(results))
}

/// Where and why a row's evaluation stopped ("" while it runs, and for a fixed design).
fn stop_text(results: &Results, row: &Row) -> String {
    let name = |arm: u32| results.rows.iter().find(|o| o.arm == arm).map(|o| o.name.as_str());
    row.anytime.and_then(|a| a.stopped(name)).unwrap_or_default()
}

/// The summary line of anytime stopping (`None` with a fixed design): the episodes
/// counted against the fixed design, and which sequence and family the anytime
/// intervals are, at which levels.
pub fn saving_line(results: &Results) -> Option<String> {
    let saving = results.saving.as_ref()?;
    let share = if saving.fixed == 0 { 0.0 } else { 1.0 - saving.counted as f64 / saving.fixed as f64 };
    Some(format!(
        "anytime stopping: {} of the fixed design's {} evaluation episodes counted ({}% saved); {}\n",
        saving.counted,
        saving.fixed,
        pct(share),
        levels_text(results.confidence, saving)
    ))
}

/// "betting sequences: rates at 90% each, the 5 differences of the experiment together
/// at 90% (each at 98.00%)".
fn levels_text(confidence: f64, saving: &Saving) -> String {
    let level = |c: f64| format!("{:.2}%", 100.0 * c);
    let whole = format!("{}%", pct(confidence).trim_end_matches(".0"));
    let differences = match saving.family {
        Family::None => format!("differences at {whole} each"),
        Family::Experiment => {
            let first = saving.levels.first();
            format!(
                "the {} differences of the experiment together at {whole} (each at {})",
                first.map_or(0, |l| l.family),
                first.map_or(whole.clone(), |l| level(l.confidence))
            )
        }
        Family::Round => {
            let rounds: Vec<String> = saving
                .levels
                .iter()
                .map(|l| format!("round {}: {}, each at {}", l.round, l.family, level(l.confidence)))
                .collect();
            format!("each round's differences together at {whole} ({})", rounds.join("; "))
        }
    };
    format!("{} sequences: rates at {whole} each, {differences}", saving.sequence.name())
}

/// A column of fixed-n intervals, `header`, marked "(fixed-n)" under anytime stopping:
/// computed at a data-dependent n, they hold no anytime guarantee.
fn fixed_label(results: &Results, header: &str) -> String {
    if results.saving.is_some() { format!("{header} (fixed-n)") } else { header.to_owned() }
}

/// Which intervals the table's columns are: "Wilson intervals, Newcombe paired
/// differences", and under anytime stopping which of them are fixed-n.
pub fn intervals_text(results: &Results) -> String {
    let rate = match results.interval {
        IntervalKind::Wilson => "Wilson",
        IntervalKind::ClopperPearson => "Clopper-Pearson",
    };
    let paired = results.paired_interval.name();
    match &results.saving {
        None => format!("{rate} intervals, {paired} paired differences"),
        Some(s) => format!(
            "{rate} intervals and {paired} paired differences at the stopped n (fixed-n, no anytime guarantee), \
             anytime intervals: {} sequences",
            s.sequence.name()
        ),
    }
}

/// A CSV field, quoted when it holds a comma, a quote or a newline.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

/// A success rate with its count, or "no data" for a row with no trials yet (whose
/// interval would read [0, 100]).
fn rate_cell(episodes: u64, rate: f64, successes: u64) -> String {
    if episodes == 0 { "no data".into() } else { format!("{}% ({successes})", pct(rate)) }
}

/// A row's counted trials of those planned.
fn trials_cell(results: &Results, r: &Row) -> String {
    format!("{}/{}", r.summary.episodes, r.planned.unwrap_or(results.trials_per_arm))
}

/// The share of failures that idle, with its counts.
fn fail_idle_cell(s: &Summary) -> String {
    s.failures_idle_share.map_or("-".into(), |x| format!("{}% ({}/{})", pct(x), s.failures_idle, s.failures))
}

fn interval_cell(episodes: u64, interval: &Interval) -> String {
    if episodes == 0 { "-".into() } else { format!("[{}, {}]", pct(interval.lo), pct(interval.hi)) }
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

/// The result table's cells, the header first: what `render(_, "table")` aligns and
/// the dashboard shows as HTML.
pub fn table(results: &Results) -> Vec<Vec<String>> {
    let anytime = results.saving.is_some();
    let fixed = |h: &str| fixed_label(results, h);
    let (ci, first, previous, p) = (
        fixed(&format!("{:.0}% CI", 100.0 * results.confidence)),
        fixed("vs first"),
        fixed("vs previous round"),
        fixed("p"),
    );
    // The second p column differs from the first by a trailing space.
    let previous_p = format!("{p} ");
    let mut header = vec![
        "arm",
        "round",
        "trials",
        "success",
        &ci,
        &first,
        &p,
        &previous,
        &previous_p,
        "fail idle",
        "var idle",
        "var non-idle",
        "steps",
        "perturb",
        "unstable",
        "collected",
    ];
    // With a family, the level the differences hold at on their own, when they share one.
    let versus = match results.saving.as_ref().map(|s| (s.family, &s.levels)) {
        Some((family, levels))
            if family != Family::None && levels.windows(2).all(|w| w[0].confidence == w[1].confidence) =>
        {
            levels.first().map(|l| format!("vs first (anytime, {:.2}% each)", 100.0 * l.confidence))
        }
        _ => None,
    }
    .unwrap_or_else(|| "vs first (anytime)".to_owned());
    if anytime {
        header.extend(["anytime CI", &versus, "p (anytime)", "stopped"]);
    }
    let mut rows: Vec<Vec<String>> = vec![header.iter().map(|h| h.to_string()).collect()];
    for r in &results.rows {
        let s = &r.summary;
        let (d, p) = table_paired(r.vs_first.as_ref());
        let (pd, pp) = table_paired(r.vs_previous.as_ref());
        rows.push(vec![
            r.name.clone(),
            r.round.to_string(),
            trials_cell(results, r),
            rate_cell(s.episodes, s.success_rate, s.successes),
            interval_cell(s.episodes, &r.interval),
            d,
            p,
            pd,
            pp,
            fail_idle_cell(s),
            s.variance_idle.map_or("-".into(), |v| format!("{v:.2e}")),
            s.variance_active.map_or("-".into(), |v| format!("{v:.2e}")),
            format!("{:.1}", s.mean_steps),
            format!("{:.2}", s.mean_perturbations),
            (s.unstable + s.bad_action).to_string(),
            r.collected.map_or("-".into(), |(n, k)| format!("{k}/{n} ok")),
        ]);
        if anytime {
            let a = r.anytime.as_ref();
            let cell = rows.last_mut().expect("just pushed");
            cell.push(a.map_or("-".into(), |a| format!("[{}, {}]", pct(a.rate.lo), pct(a.rate.hi))));
            cell.push(
                a.and_then(|a| a.vs_first)
                    .map_or("-".into(), |i| format!("[{:+.1}, {:+.1}]", 100.0 * i.lo, 100.0 * i.hi)),
            );
            cell.push(a.and_then(|a| a.vs_first_p).map_or("-".into(), |p| format!("{p:.3}")));
            cell.push(Some(stop_text(results, r)).filter(|t| !t.is_empty()).unwrap_or("-".into()));
        }
    }
    rows
}

/// One table of a sweep's points (each point's [`Results`], in point order): the swept
/// keys as the first columns, then per arm and round its trials, success with interval,
/// the paired difference to the point's first arm with p, and the share of failures
/// that idle; the header first.
pub fn sweep_cells(points: &[Results]) -> Vec<Vec<String>> {
    let keys: Vec<String> = points
        .iter()
        .find_map(|p| p.sweep.as_ref())
        .map(|s| s.values.iter().map(|(k, _)| k.clone()).collect())
        .unwrap_or_default();
    let ci = format!("{:.0}% CI", 100.0 * points.first().map_or(0.9, |p| p.confidence));
    let mut header = keys.clone();
    header.extend(
        ["point", "state", "arm", "round", "trials", "success", &ci, "vs first", "p", "fail idle"]
            .map(String::from),
    );
    let mut rows = vec![header];
    for p in points {
        // The points of one sweep have its keys in the same order.
        let values: Vec<String> = p.sweep.as_ref().map_or_else(
            || vec!["-".to_owned(); keys.len()],
            |s| s.values.iter().map(|(_, v)| v.clone()).collect(),
        );
        let point = p.sweep.as_ref().map_or("-".into(), |s| s.index.to_string());
        for r in &p.rows {
            let s = &r.summary;
            let (d, pv) = table_paired(r.vs_first.as_ref());
            let mut row = values.clone();
            row.extend([
                point.clone(),
                p.state.clone(),
                r.name.clone(),
                r.round.to_string(),
                trials_cell(p, r),
                rate_cell(s.episodes, s.success_rate, s.successes),
                interval_cell(s.episodes, &r.interval),
                d,
                pv,
                fail_idle_cell(s),
            ]);
            rows.push(row);
        }
    }
    rows
}

/// A sweep's points as one table (text), CSV (the same cells) or JSON (every point's
/// whole results).
pub fn render_sweep(points: &[Results], format: &str) -> Result<String, String> {
    match format {
        "json" => serde_json::to_string_pretty(points).map(|s| s + "\n").map_err(|e| e.to_string()),
        "csv" => Ok(sweep_cells(points)
            .iter()
            .map(|row| row.iter().map(|c| csv_field(c)).collect::<Vec<_>>().join(",") + "\n")
            .collect()),
        "table" => {
            let name = points.iter().find_map(|p| p.sweep.as_ref()).map_or("", |s| s.sweep.as_str());
            Ok(format!("sweep {name}: {} points\n", points.len()) + &aligned(&sweep_cells(points)))
        }
        other => Err(format!("unknown format {other:?} (expected table, csv or json)")),
    }
}

/// The table as text (one row per arm and round), CSV, or JSON.
pub fn render(results: &Results, format: &str) -> Result<String, String> {
    match format {
        "json" => serde_json::to_string_pretty(results).map(|s| s + "\n").map_err(|e| e.to_string()),
        "csv" => {
            let mut out = String::from(
                "task,arm,round,trials,successes,success_rate,ci_lo,ci_hi,diff_vs_first,diff_lo,diff_hi,p_value,\
                 diff_vs_previous,previous_lo,previous_hi,previous_p_value,\
                 failures_idle_share,variance_idle,variance_active,mean_steps,mean_perturbations,unstable,\
                 collected,collected_successes,anytime_trials,anytime_lo,anytime_hi,anytime_diff_lo,anytime_diff_hi,\
                 stop_reason,anytime_diff_confidence,anytime_p_value\n",
            );
            for r in &results.rows {
                let s = &r.summary;
                let opt = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v}"));
                let [d, lo, hi, p] = csv_paired(r.vs_first.as_ref());
                let [pd, plo, phi, pp] = csv_paired(r.vs_previous.as_ref());
                let a = r.anytime.as_ref();
                let anytime = [
                    a.map_or(String::new(), |a| a.trials.to_string()),
                    opt(a.map(|a| a.rate.lo)),
                    opt(a.map(|a| a.rate.hi)),
                    opt(a.and_then(|a| a.vs_first).map(|i| i.lo)),
                    opt(a.and_then(|a| a.vs_first).map(|i| i.hi)),
                    csv_field(&stop_text(results, r)),
                    opt(a.and_then(|a| a.vs_first_confidence)),
                    opt(a.and_then(|a| a.vs_first_p)),
                ]
                .join(",");
                out += &format!(
                    "{},{},{},{},{},{},{},{},{d},{lo},{hi},{p},{pd},{plo},{phi},{pp},{},{},{},{},{},{},{},{},{anytime}\n",
                    csv_field(&results.task),
                    csv_field(&r.name),
                    r.round,
                    s.episodes,
                    s.successes,
                    s.success_rate,
                    r.interval.lo,
                    r.interval.hi,
                    opt(s.failures_idle_share),
                    opt(s.variance_idle),
                    opt(s.variance_active),
                    s.mean_steps,
                    s.mean_perturbations,
                    s.unstable + s.bad_action,
                    r.collected.map_or(String::new(), |c| c.0.to_string()),
                    r.collected.map_or(String::new(), |c| c.1.to_string())
                );
            }
            Ok(out)
        }
        "table" => {
            let rows = table(results);
            let mut out = format!(
                "{} ({}), {}, {} trials per arm, {}\n",
                results.name,
                short(&results.experiment_id),
                results.task,
                results.trials_per_arm,
                intervals_text(results)
            );
            out += &aligned(&rows);
            out += &saving_line(results).unwrap_or_default();
            if !results.pooled.is_empty() {
                out += &pooled_table(results);
            }
            out += &crate::confirm::claims_text(results);
            for (stage, hash) in &results.policies {
                out += &format!("policy {stage}: sha256:{}\n", &hash[..16.min(hash.len())]);
            }
            Ok(out)
        }
        other => Err(format!("unknown format {other:?} (expected table, csv or json)")),
    }
}

/// A spec's arms as the tables name them, strategies left out (for tests).
#[cfg(test)]
pub(crate) fn spec_arms(spec: &Spec) -> Vec<Arm> {
    (0..spec.arms.len() as u32)
        .map(|a| Arm { arm: a, name: spec.arms[a as usize].name.clone(), strategy: serde_json::Value::Null })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trial(arm: u32, trial: u32, success: bool) -> Trial {
        let metrics = EpisodeMetrics::outcome(u64::from(trial), success, 10);
        Trial { arm, round: 0, trial, metrics, wall_ms: 500 }
    }

    /// A spec of `trials` with `extra` tables, arms base and `name` (strategy
    /// `strategy`), and the arms as the tables name them.
    fn two_arms(trials: u32, extra: &str, name: &str, strategy: &str) -> (Spec, Vec<Arm>) {
        let text = format!(
            "name = \"t\"\ntask = \"peg-slot\"\ntrials = {trials}\n[policies]\np = \"sha256:{}\"\n{extra}\
             [[arms]]\nname = \"base\"\npolicy = \"p\"\nstrategy = {{ name = \"base\" }}\n\
             [[arms]]\nname = \"{name}\"\npolicy = \"p\"\nstrategy = {{ name = \"{strategy}\" }}\n",
            "0".repeat(64)
        );
        let spec = crate::spec::parse("t.toml", &text).unwrap();
        let arms = (0..2)
            .map(|a| Arm {
                arm: a,
                name: spec.arms[a as usize].name.clone(),
                strategy: serde_json::Value::Null,
            })
            .collect();
        (spec, arms)
    }

    /// An arm with no trials yet reads "no data", in its rate and in its pairing with
    /// base, instead of 0.0% [0.0, 100.0] and +0.0 [-100.0, +100.0].
    #[test]
    fn an_arm_with_no_trials_reads_no_data() {
        let (spec, arms) = two_arms(4, "", "pip", "pip");
        let trials: Vec<Trial> = (0..4).map(|k| trial(0, k, k % 2 == 0)).collect();
        let results = compute("x", ExperimentState::Running, &spec, &arms, &trials);
        let cells = table(&results);
        let pip = cells.iter().find(|row| row[0] == "pip").unwrap();
        assert_eq!(pip[2..7], ["0/4", "no data", "-", "no data", "-"].map(String::from));
        let base = cells.iter().find(|row| row[0] == "base").unwrap();
        assert_eq!(base[3], "50.0% (2)");
    }

    /// Pooled over replicates, a replicate with no trials yet reads "-" in the
    /// per-replicate rates and leaves the spread to those that have trials; an arm with
    /// none in any replicate reads "no data" and "-", not 0.0% and 0.0 points.
    #[test]
    fn pooled_rows_say_which_replicates_have_no_data() {
        let text = "name = \"t\"\ntask = \"peg-slot\"\ntrials = 4\nreplicates = 2\n[demos]\nepisodes = 10\n\
                    [train.b]\n[[arms]]\nname = \"base\"\npolicy = \"b\"\nstrategy = { name = \"base\" }\n\
                    [[arms]]\nname = \"pip\"\npolicy = \"b\"\nstrategy = { name = \"pip\" }\n";
        let spec = crate::spec::parse("t.toml", text).unwrap();
        let arms = spec_arms(&spec);
        let base0 = arms.iter().find(|a| a.name == "base/draw0").unwrap().arm;
        let trials: Vec<Trial> = (0..4).map(|k| trial(base0, k, k % 2 == 0)).collect();
        let results = compute("x", ExperimentState::Running, &spec, &arms, &trials);
        let cells = pooled_cells(&results);
        let row = |name: &str| cells.iter().find(|row| row[0] == name).unwrap().clone();
        assert_eq!(row("base")[5..7], ["50.0 / -", "0.0 pts"].map(String::from), "{cells:?}");
        assert_eq!(row("pip")[3..7], ["no data", "-", "- / -", "-"].map(String::from), "{cells:?}");
    }

    /// Two arms on four evaluation trials, by hand: base 2/4, pip 3/4, and one trial
    /// (trial 1) where only pip succeeded, so pip - base = +1/4 on 4 pairs and the exact
    /// McNemar p with one discordant pair is min(1, 2 * 1/2) = 1. Trial 4 is past the
    /// evaluation trials: counted as collected, not in the rates.
    #[test]
    fn rates_pairs_and_collection_by_hand() {
        let (spec, arms) = two_arms(4, "", "pip", "pip");
        let mut trials = Vec::new();
        for (k, (base, pip)) in
            [(true, true), (false, true), (true, true), (false, false)].into_iter().enumerate()
        {
            trials.push(trial(0, k as u32, base));
            trials.push(trial(1, k as u32, pip));
        }
        trials.push(trial(1, 4, true));
        trials.reverse(); // any order
        let results = compute("id", ExperimentState::Done, &spec, &arms, &trials);
        let [base, pip] = &results.rows[..] else { panic!("{:?}", results.rows) };
        assert_eq!((base.summary.successes, base.summary.episodes, base.vs_first.clone()), (2, 4, None));
        assert_eq!((pip.summary.successes, pip.summary.episodes), (3, 4));
        let paired = pip.vs_first.as_ref().unwrap();
        assert_eq!((paired.trials, paired.difference, paired.p_value), (4, 0.25, 1.0));
        assert_eq!((pip.planned, pip.collected, base.collected), (Some(4), Some((1, 1)), None));
        // 4 evaluation episodes of 0.5 s each: 2 episodes per worker second.
        assert_eq!(pip.episodes_per_worker_second, Some(2.0));
        let csv = render(&results, "csv").unwrap();
        assert_eq!(csv.lines().count(), 3, "{csv}");
        assert!(csv.lines().nth(2).unwrap().starts_with("peg-slot,pip,0,4,3,0.75,"), "{csv}");
    }

    /// With anytime stopping the rows count the trials before each stopping point:
    /// an arm that never succeeds against a base that always does stops early, and the
    /// trials it ran past the point (in flight) are recorded but left out; the table
    /// says where and why, and what the design saved.
    #[test]
    fn stopped_arms_count_their_trials_before_the_stopping_point() {
        let stopping = "[stopping]\nrule = \"anytime\"\nmin_trials = 5\n";
        let (spec, arms) = two_arms(100, stopping, "worse", "base");
        let rule = spec.stop_rule(0).unwrap();
        let (n, _) = sequential::stop_point(&[true; 100], &[false; 100], &rule).unwrap();
        // Both ran n + 7 trials before the skip reached the workers.
        let ran = n + 7;
        let trials: Vec<Trial> = (0..ran).flat_map(|t| [trial(0, t, true), trial(1, t, false)]).collect();
        let results = compute("id", ExperimentState::Done, &spec, &arms, &trials);
        let [base, worse] = &results.rows[..] else { panic!("{:?}", results.rows) };
        assert_eq!((base.summary.episodes, worse.summary.episodes), (u64::from(n), u64::from(n)));
        let a = worse.anytime.unwrap();
        assert_eq!((a.trials, a.against), (n, Some(0)));
        assert!(a.vs_first.is_some_and(|i| i.hi < 0.0) && a.rate.hi < 0.5, "{a:?}");
        assert_eq!(base.anytime.unwrap().stop, Some(sequential::Stop::Compared));
        let saving = results.saving.clone().unwrap();
        assert_eq!((saving.counted, saving.fixed, saving.past_stop), (2 * u64::from(n), 200, 14));
        let table = render(&results, "table").unwrap();
        assert!(table.contains(&format!("separated from base at n = {n}")), "{table}");
        assert!(table.contains(&format!("anytime stopping: {} of the fixed design's 200", 2 * n)), "{table}");
        let csv = render(&results, "csv").unwrap();
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let worse_row: Vec<&str> = csv.lines().nth(2).unwrap().split(',').collect();
        assert_eq!(header.len(), worse_row.len());
        assert_eq!(worse_row[header.iter().position(|h| *h == "anytime_trials").unwrap()], n.to_string());
    }
}
