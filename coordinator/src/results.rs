//! Result tables: per arm and round, the trials, successes, success rate with its
//! interval, the paired difference to the first arm (McNemar), the share of failures
//! that idle, action variance idle / non-idle, mean length and throughput. Computed
//! from the recorded episodes with the pure `flywheel_core` statistics.

use flywheel_core::metrics::{EpisodeMetrics, Summary, paired};
use flywheel_core::spec::{IntervalKind, Spec};
use flywheel_core::stats::{Interval, clopper_pearson};
use serde::{Deserialize, Serialize};

use crate::db::{ArmRow, EpisodeRow};

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub arm: u32,
    pub name: String,
    pub strategy: String,
    pub round: u32,
    pub summary: Summary,
    /// The interval the spec asked for (Wilson or Clopper-Pearson).
    pub interval: Interval,
    /// Paired with the first arm on the trials both recorded.
    pub vs_first: Option<Paired>,
    /// Episodes per second of worker time (sum of episode wall times).
    pub episodes_per_worker_second: Option<f64>,
    /// Evaluation trials the spec plans for this row.
    #[serde(default)]
    pub planned: Option<u32>,
    /// Episodes collected with this row's policy for the next fine-tune, and their
    /// successes.
    #[serde(default)]
    pub collected: Option<(u64, u64)>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Paired {
    pub trials: u64,
    pub difference: f64,
    pub interval: Interval,
    pub p_value: f64,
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
    pub trials_per_arm: u32,
    pub rows: Vec<Row>,
    /// The policies the pipeline made: (stage, artifact hash).
    #[serde(default)]
    pub policies: Vec<(String, String)>,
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
    /// The kept MCAP episode, if it was kept.
    pub artifact: Option<String>,
}

impl EpisodeRef {
    pub fn of(row: &EpisodeRow) -> EpisodeRef {
        EpisodeRef {
            arm: row.arm,
            round: row.round,
            trial: row.trial,
            success: row.metrics.success,
            steps: row.metrics.steps,
            idle_segments: row.metrics.idle_segments,
            perturbations: row.metrics.perturbations,
            artifact: row.episode_artifact.clone(),
        }
    }
}

/// Builds the table of an experiment from its arms and recorded episodes (any order):
/// one row per evaluation stage, on its evaluation trials; collected episodes are
/// counted beside the row of the policy that collected them.
pub fn compute(id: &str, state: &str, spec: &Spec, arms: &[ArmRow], episodes: &[EpisodeRow]) -> Results {
    // eval_trials(r) <= trials (the spec checks it): evaluation and collection never overlap.
    let eval: Vec<EpisodeRow> =
        episodes.iter().filter(|e| e.trial < spec.eval_trials(e.round)).cloned().collect();
    let collected: Vec<&EpisodeRow> = episodes.iter().filter(|e| e.trial >= spec.trials).collect();
    let mut rows = rows(spec.confidence, spec.interval, arms, &eval);
    rows.retain(|r| r.round == 0 || spec.arms.get(r.arm as usize).is_some_and(|a| a.improve.is_some()));
    for row in &mut rows {
        row.planned = Some(spec.eval_trials(row.round));
        let mine = collected.iter().filter(|e| e.arm == row.arm && e.round == row.round);
        let (n, s) = mine.fold((0, 0), |(n, s), e| (n + 1, s + u64::from(e.metrics.success)));
        row.collected = (n > 0).then_some((n, s));
    }
    Results {
        experiment_id: id.to_owned(),
        name: spec.name.clone(),
        task: spec.task.clone(),
        state: state.to_owned(),
        confidence: spec.confidence,
        interval: spec.interval,
        trials_per_arm: spec.trials,
        rows,
        policies: Vec::new(),
    }
}

/// One row per arm and round (rounds in order, arms in order).
pub fn rows(
    confidence: f64,
    interval_kind: IntervalKind,
    arms: &[ArmRow],
    episodes: &[EpisodeRow],
) -> Vec<Row> {
    let mut rounds: Vec<u32> = episodes.iter().map(|e| e.round).collect();
    rounds.sort_unstable();
    rounds.dedup();
    if rounds.is_empty() {
        rounds.push(0);
    }
    let of = |arm: u32, round: u32| {
        let mut rows: Vec<&EpisodeRow> =
            episodes.iter().filter(|e| e.arm == arm && e.round == round).collect();
        rows.sort_by_key(|e| e.trial);
        rows
    };
    let mut rows = Vec::new();
    for &round in &rounds {
        // The first arm in the same round, else in its latest round before (a base arm
        // that does not improve is compared on the same trials).
        let first = arms
            .first()
            .and_then(|a| (0..=round).rev().map(|r| of(a.arm, r)).find(|rows| !rows.is_empty()))
            .unwrap_or_default();
        for arm in arms {
            let mine = of(arm.arm, round);
            if mine.is_empty() && round > 0 {
                continue;
            }
            let metrics: Vec<EpisodeMetrics> = mine.iter().map(|e| e.metrics.clone()).collect();
            let summary = Summary::of(&metrics, confidence);
            let interval = match interval_kind {
                IntervalKind::Wilson => summary.interval,
                IntervalKind::ClopperPearson => {
                    clopper_pearson(summary.successes, summary.episodes, confidence)
                }
            };
            let vs_first = (arm.arm != arms[0].arm).then(|| {
                // Pair on the trials both arms recorded.
                let common: Vec<(EpisodeMetrics, EpisodeMetrics)> = first
                    .iter()
                    .filter_map(|b| {
                        mine.iter()
                            .find(|m| m.trial == b.trial)
                            .map(|m| (b.metrics.clone(), m.metrics.clone()))
                    })
                    .collect();
                let (base, other): (Vec<EpisodeMetrics>, Vec<EpisodeMetrics>) = common.into_iter().unzip();
                paired(&base, &other).map(|p| Paired {
                    trials: p.n,
                    difference: p.difference(),
                    interval: p.difference_interval(confidence),
                    p_value: p.mcnemar_p(),
                })
            });
            let wall: u64 = mine.iter().map(|e| e.wall_ms).sum();
            rows.push(Row {
                arm: arm.arm,
                name: arm.name.clone(),
                strategy: arm.strategy_json.clone(),
                round,
                summary,
                interval,
                vs_first: vs_first.flatten(),
                episodes_per_worker_second: (wall > 0).then(|| mine.len() as f64 / (wall as f64 / 1000.0)),
                planned: None,
                collected: None,
            });
        }
    }
    rows
}

/// A CSV field, quoted when it holds a comma, a quote or a newline.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

/// The table as text (one row per arm and round), CSV, or JSON.
pub fn render(results: &Results, format: &str) -> Result<String, String> {
    match format {
        "json" => serde_json::to_string_pretty(results).map(|s| s + "\n").map_err(|e| e.to_string()),
        "csv" => {
            let mut out = String::from(
                "task,arm,round,trials,successes,success_rate,ci_lo,ci_hi,diff_vs_first,diff_lo,diff_hi,p_value,\
                 failures_idle_share,variance_idle,variance_active,mean_steps,mean_perturbations,unstable,\
                 collected,collected_successes\n",
            );
            for r in &results.rows {
                let s = &r.summary;
                let opt = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v}"));
                let (d, lo, hi, p) = match &r.vs_first {
                    Some(p) => (
                        format!("{}", p.difference),
                        format!("{}", p.interval.lo),
                        format!("{}", p.interval.hi),
                        format!("{}", p.p_value),
                    ),
                    None => Default::default(),
                };
                out += &format!(
                    "{},{},{},{},{},{},{},{},{d},{lo},{hi},{p},{},{},{},{},{},{},{},{}\n",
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
            let ci = format!("{:.0}% CI", 100.0 * results.confidence);
            let header = [
                "arm",
                "round",
                "trials",
                "success",
                &ci,
                "vs first",
                "p",
                "fail idle",
                "var idle",
                "var non-idle",
                "steps",
                "perturb",
                "unstable",
                "collected",
            ];
            let mut rows: Vec<Vec<String>> = vec![header.iter().map(|h| h.to_string()).collect()];
            for r in &results.rows {
                let s = &r.summary;
                let (d, p) = match &r.vs_first {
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
                };
                rows.push(vec![
                    r.name.clone(),
                    r.round.to_string(),
                    format!("{}/{}", s.episodes, r.planned.unwrap_or(results.trials_per_arm)),
                    format!("{}% ({})", pct(s.success_rate), s.successes),
                    format!("[{}, {}]", pct(r.interval.lo), pct(r.interval.hi)),
                    d,
                    p,
                    s.failures_idle_share
                        .map_or("-".into(), |x| format!("{}% ({}/{})", pct(x), s.failures_idle, s.failures)),
                    s.variance_idle.map_or("-".into(), |v| format!("{v:.2e}")),
                    s.variance_active.map_or("-".into(), |v| format!("{v:.2e}")),
                    format!("{:.1}", s.mean_steps),
                    format!("{:.2}", s.mean_perturbations),
                    (s.unstable + s.bad_action).to_string(),
                    r.collected.map_or("-".into(), |(n, k)| format!("{k}/{n} ok")),
                ]);
            }
            let widths: Vec<usize> =
                (0..header.len()).map(|c| rows.iter().map(|r| r[c].len()).max().unwrap_or(0)).collect();
            let mut out = format!(
                "{} ({}), {}, {} trials per arm, {} intervals\n",
                results.name,
                &results.experiment_id[..12.min(results.experiment_id.len())],
                results.task,
                results.trials_per_arm,
                match results.interval {
                    IntervalKind::Wilson => "Wilson",
                    IntervalKind::ClopperPearson => "Clopper-Pearson",
                }
            );
            for row in rows {
                let cells: Vec<String> = row.iter().zip(&widths).map(|(c, w)| format!("{c:<w$}")).collect();
                out += cells.join("  ").trim_end();
                out.push('\n');
            }
            for (stage, hash) in &results.policies {
                out += &format!("policy {stage}: sha256:{}\n", &hash[..16.min(hash.len())]);
            }
            Ok(out)
        }
        other => Err(format!("unknown format {other:?} (expected table, csv or json)")),
    }
}
