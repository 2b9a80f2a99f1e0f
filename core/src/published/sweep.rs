//! What `flywheel publish` records of a sweep (the regime study): per point, its swept
//! values, base's success, the share of base's failures that idle, and PIP and the
//! pause-filtered policy against base, paired; the lines the page and the figure
//! (PIP's gain against the share of failures that idle) are drawn from.

use serde::{Deserialize, Serialize};

use super::{Provenance, arm_line, arms, failures_idle, share};
use crate::confirm::Verdict;
use crate::results::{Paired, Results};
use crate::stats::Interval;

/// One point of a sweep, as the regime study reports it (round 0).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointLine {
    pub index: u32,
    /// The swept keys with this point's values, as TOML.
    pub values: Vec<(String, String)>,
    pub experiment_id: String,
    pub state: String,
    /// Base: successes of episodes counted, with its interval.
    pub base: Option<Rate>,
    /// Base's failures that idle, of its failures, with the Wilson interval.
    pub failures_idle: Option<Rate>,
    /// PIP (arm `pip`) against base on the trials both ran: difference, interval, p.
    pub pip: Option<Paired>,
    /// The pause-filtered policy against base.
    pub filtered: Option<Paired>,
    /// PIP against base on fresh trials (`flywheel confirm` of the point): its latest
    /// confirmation that has trials for the claim.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pip_confirmed: Option<Confirmed>,
}

/// A claim of a point checked on fresh trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Confirmed {
    /// The same two policies on the confirmation's trials.
    pub paired: Paired,
    pub verdict: Verdict,
    /// The confirmation's seed.
    pub seed: u64,
}

/// A count of a count, its share and interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    pub part: u64,
    pub of: u64,
    pub share: f64,
    pub interval: Interval,
}

/// The lines of a sweep's points (their results, in any order), in point order.
pub fn point_lines(points: &[Results]) -> Vec<PointLine> {
    let mut lines: Vec<PointLine> = points
        .iter()
        .map(|r| {
            let base = arm_line(r, arms::BASE, 0).filter(|b| b.episodes > 0);
            let (idle, failures) = failures_idle(r, arms::BASE);
            let paired = |name: &str| arm_line(r, name, 0).and_then(|l| l.vs_first).filter(|p| p.trials > 0);
            PointLine {
                index: r.sweep.as_ref().map_or(0, |s| s.index),
                values: r.sweep.as_ref().map(|s| s.values.clone()).unwrap_or_default(),
                experiment_id: r.experiment_id.clone(),
                state: r.state.clone(),
                base: base.map(|b| Rate {
                    part: b.successes,
                    of: b.episodes,
                    share: b.rate,
                    interval: b.interval,
                }),
                failures_idle: share(idle, failures, r.confidence).map(|(share, interval)| Rate {
                    part: idle,
                    of: failures,
                    share,
                    interval,
                }),
                pip: paired(arms::PIP),
                filtered: paired(arms::PAUSE_FILTERED),
                pip_confirmed: r.confirmations.iter().rev().find_map(|c| {
                    let claim = c.vs_first(arms::PIP, 0)?;
                    Some(Confirmed {
                        paired: claim.confirmation.clone()?,
                        verdict: claim.verdict,
                        seed: c.seed,
                    })
                }),
            }
        })
        .collect();
    lines.sort_by_key(|l| l.index);
    lines
}

/// The cells of the regime table, the header first: the swept keys, then per point
/// base's success, the failures that idle, PIP vs base with p, pause-filtered vs base
/// with p (points, "no data" where an arm has none yet).
pub fn cells(lines: &[PointLine], confidence: f64) -> Vec<Vec<String>> {
    let ci = format!("{:.0}%", 100.0 * confidence);
    let mut header: Vec<String> =
        lines.first().map(|l| l.values.iter().map(|(k, _)| k.clone()).collect()).unwrap_or_default();
    header.extend([
        "point".to_owned(),
        "state".to_owned(),
        format!("base success [{ci}]"),
        format!("base failures that idle [{ci}]"),
        format!("PIP vs base, pts [{ci}]"),
        "p".to_owned(),
        format!("pause-filtered vs base, pts [{ci}]"),
        "p ".to_owned(),
        format!("PIP vs base on fresh trials, pts [{ci}]"),
    ]);
    let rate = |r: &Option<Rate>| {
        r.map_or("no data".to_owned(), |r| {
            format!(
                "{:.1}% ({}/{}) [{:.1}, {:.1}]",
                100.0 * r.share,
                r.part,
                r.of,
                100.0 * r.interval.lo,
                100.0 * r.interval.hi
            )
        })
    };
    let points = |p: &Paired| {
        format!(
            "{:+.1} [{:+.1}, {:+.1}] ({} pairs)",
            100.0 * p.difference,
            100.0 * p.interval.lo,
            100.0 * p.interval.hi,
            p.trials
        )
    };
    let paired = |p: &Option<Paired>| match p {
        Some(p) => (points(p), format!("{:.3}", p.p_value)),
        None => ("no data".to_owned(), "-".to_owned()),
    };
    let mut rows = vec![header];
    for l in lines {
        let (pip, pip_p) = paired(&l.pip);
        let (filtered, filtered_p) = paired(&l.filtered);
        let mut row: Vec<String> = l.values.iter().map(|(_, v)| v.clone()).collect();
        row.extend([
            l.index.to_string(),
            l.state.clone(),
            rate(&l.base),
            rate(&l.failures_idle),
            pip,
            pip_p,
            filtered,
            filtered_p,
            l.pip_confirmed
                .as_ref()
                .map_or("-".to_owned(), |c| format!("{}, {}", points(&c.paired), c.verdict.as_str())),
        ]);
        rows.push(row);
    }
    rows
}

/// What `flywheel publish` records of a sweep: `OUT/regime/NAME.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRecord {
    pub sweep: String,
    /// The spec it was run from, as given to publish.
    pub spec: String,
    pub task: String,
    pub confidence: f64,
    pub lines: Vec<PointLine>,
    /// Each point's whole results and provenance, in point order.
    pub points: Vec<Results>,
    pub provenance: Vec<Provenance>,
    /// The figure files, relative to the page.
    pub figures: Vec<String>,
    pub published_by: String,
    pub machine: String,
    pub published_unix_ms: i64,
}

impl SweepRecord {
    /// The wall time some point ran (from its submission to its end, or `now` while it
    /// runs; points that ran together counted once, a point run again later apart), and
    /// the episodes' slot time summed, in seconds.
    pub fn times(&self, now_unix_ms: i64) -> (f64, f64) {
        let mut spans: Vec<(i64, i64)> = self
            .provenance
            .iter()
            .map(|p| (p.created_unix_ms, p.finished_unix_ms.unwrap_or(now_unix_ms).max(p.created_unix_ms)))
            .collect();
        spans.sort_unstable();
        let (mut wall, mut reached) = (0i64, i64::MIN);
        for (start, end) in spans {
            let start = start.max(reached);
            if end > start {
                wall += end - start;
                reached = end;
            }
        }
        let slots: u64 = self.provenance.iter().map(|p| p.episode_wall_ms).sum();
        (wall as f64 / 1000.0, slots as f64 / 1000.0)
    }
}

/// The points a sweep's record is published with: every point of `fresh` (the
/// database's, each with its provenance), and every point of `recorded` (the record
/// published before) that the database lacks and that is still one of the spec's
/// points (`current`), kept as it was recorded; in point order. A sweep can so be run
/// in parts (`flywheel run --points`) and each part published into one record. Also
/// the names of the recorded points left out because the spec no longer has them.
pub fn merge_points(
    recorded: Option<&SweepRecord>,
    fresh: Vec<(Results, Provenance)>,
    current: impl Fn(&Results) -> bool,
) -> (Vec<(Results, Provenance)>, Vec<String>) {
    let index = |r: &Results| r.sweep.as_ref().map_or(0, |s| s.index);
    let mut points = fresh;
    let mut stale = Vec::new();
    if let Some(recorded) = recorded {
        for (r, p) in recorded.points.iter().zip(&recorded.provenance) {
            if points.iter().any(|(f, _)| index(f) == index(r)) {
                continue;
            }
            if current(r) {
                points.push((r.clone(), p.clone()));
            } else {
                stale.push(r.name.clone());
            }
        }
    }
    points.sort_by_key(|(r, _)| index(r));
    (points, stale)
}
