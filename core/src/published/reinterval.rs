//! Records written before the paired interval was a choice carry Wald intervals. The
//! interval is a view of the recorded trials, and a Wald record holds enough of them to
//! recompute it: the difference and the interval's width give the discordant counts
//! (`f - g = n d`, `f + g = (half n / z)^2 + (f - g)^2 / n`), and the row the
//! comparison belongs to gives the other side's successes on the same trials (so the
//! concordant wins `e = successes - f`). Each recovered table is checked against the
//! record (the Wald interval and the McNemar p it gives must be the stored ones) before
//! its Newcombe interval replaces Wald's; a record any of whose comparisons cannot be
//! recovered exactly is left as it is.

use super::Comparison;
use super::sweep::SweepRecord;
use crate::results::{Paired, Results};
use crate::stats::{PairedInterval, Pairs, z_two_sided};

/// What [`results`] did to one record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Already carried the interval asked for.
    Current,
    /// Every paired interval recomputed, this many.
    Recomputed(usize),
}

/// The 2x2 table behind a Wald `paired` whose other side won `successes` of `episodes`
/// (the trials paired, all of them), if the record pins it down exactly.
pub fn cells(paired: &Paired, successes: u64, episodes: u64, confidence: f64) -> Result<Pairs, String> {
    let n = paired.trials;
    if n == 0 {
        return Ok(Pairs { n: 0, only_other: 0, only_base: 0, both: 0 });
    }
    if episodes != n {
        return Err(format!("paired on {n} trials, its row counts {episodes}"));
    }
    let nf = n as f64;
    let gap = (paired.difference * nf).round();
    if (paired.difference * nf - gap).abs() > 1e-6 {
        return Err(format!("difference {} is not a count over {n}", paired.difference));
    }
    let (lo, hi, d) = (paired.interval.lo, paired.interval.hi, paired.difference);
    let half = match (lo > -1.0, hi < 1.0) {
        (true, true) => (hi - lo) / 2.0,
        (_, true) => hi - d,
        (true, _) => d - lo,
        _ => return Err("the interval is clipped on both sides".into()),
    };
    let z = z_two_sided(confidence);
    let sum = (half * nf / z).powi(2) + gap * gap / nf;
    let discordant = sum.round();
    if (sum - discordant).abs() > 1e-3 || (discordant + gap) as i64 % 2 != 0 || discordant < gap.abs() {
        return Err(format!("width {} gives {sum} discordant pairs", hi - lo));
    }
    let only_other = ((discordant + gap) / 2.0) as u64;
    let only_base = ((discordant - gap) / 2.0) as u64;
    let both = successes
        .checked_sub(only_other)
        .filter(|e| e + only_other + only_base <= n)
        .ok_or_else(|| format!("{successes} successes with {only_other} trials only it won"))?;
    let pairs = Pairs { n, only_other, only_base, both };
    let wald = pairs.wald_interval(confidence);
    let agrees = |a: f64, b: f64| (a - b).abs() <= 1e-9;
    if !(agrees(wald.lo, lo) && agrees(wald.hi, hi) && agrees(pairs.mcnemar_p(), paired.p_value)) {
        return Err(format!("recovered {pairs:?} does not give the recorded interval and p"));
    }
    Ok(pairs)
}

/// `results` and the `extra` comparisons beside it with every paired interval
/// recomputed as `kind`; on an error nothing is changed.
pub fn results(
    results: &mut Results,
    extra: &mut [Comparison],
    kind: PairedInterval,
) -> Result<Outcome, String> {
    if results.paired_interval == kind {
        return Ok(Outcome::Current);
    }
    if results.paired_interval != PairedInterval::Wald {
        return Err(format!("recorded with {} intervals, not Wald", results.paired_interval.name()));
    }
    let mut new = results.clone();
    let confidence = results.confidence;
    let mut count = 0;
    let mut redo =
        |p: &mut Option<Paired>, successes: u64, episodes: u64, what: &str| -> Result<(), String> {
            if let Some(p) = p {
                let pairs = cells(p, successes, episodes, confidence).map_err(|e| format!("{what}: {e}"))?;
                *p = Paired::of(&pairs, kind, confidence);
                count += 1;
            }
            Ok(())
        };
    for r in &mut new.rows {
        let what = format!("{} round {}", r.name, r.round);
        let (s, n) = (r.summary.successes, r.summary.episodes);
        redo(&mut r.vs_first, s, n, &format!("{what} vs first"))?;
        redo(&mut r.vs_previous, s, n, &format!("{what} vs previous"))?;
    }
    for p in &mut new.pooled {
        let what = format!("{} round {} pooled", p.name, p.round);
        redo(&mut p.vs_first, p.successes, p.episodes, &format!("{what} vs first"))?;
        redo(&mut p.vs_previous, p.successes, p.episodes, &format!("{what} vs previous"))?;
    }
    let mut comparisons = extra.to_vec();
    for c in &mut comparisons {
        let line = super::arm_line(&new, &c.other, c.round);
        let (s, n) = line.map_or((0, 0), |l| (l.successes, l.episodes));
        redo(&mut c.paired, s, n, &format!("{} vs {} round {}", c.other, c.base, c.round))?;
    }
    // Which replicates' own intervals lie above or below 0 follows their new intervals.
    for p in &mut new.pooled {
        let members = new.rows.iter().filter(|r| {
            r.round == p.round && r.replicate.as_ref().is_some_and(|replicate| replicate.arm == p.name)
        });
        (p.replicates_above, p.replicates_below) = crate::results::replicate_sides(members);
    }
    new.paired_interval = kind;
    new.intervals = crate::results::intervals_text(&new);
    *results = new;
    extra.clone_from_slice(&comparisons);
    Ok(Outcome::Recomputed(count))
}

/// A record's results and comparisons with every paired interval recomputed as `kind`.
pub fn published(record: &mut super::Published, kind: PairedInterval) -> Result<Outcome, String> {
    results(&mut record.results, &mut record.comparisons, kind)
}

/// A sweep's record with every point's paired intervals recomputed as `kind`, and its
/// lines drawn again from them; on an error nothing is changed.
pub fn sweep(record: &mut SweepRecord, kind: PairedInterval) -> Result<Outcome, String> {
    if record.points.iter().all(|p| p.paired_interval == kind) {
        return Ok(Outcome::Current);
    }
    let mut points = record.points.clone();
    let mut count = 0;
    for p in &mut points {
        if let Outcome::Recomputed(n) =
            results(p, &mut [], kind).map_err(|e| format!("point {}: {e}", p.name))?
        {
            count += n;
        }
    }
    record.lines = super::sweep::point_lines(&points);
    record.points = points;
    Ok(Outcome::Recomputed(count))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::EpisodeMetrics;
    use crate::published::comparisons;
    use crate::results::{Arm, EpisodeRef, Trial, compute};
    use crate::rng::Rng;
    use crate::schedule::ExperimentState;

    /// Base, pip-bc and pip in 2 replicates over 2 rounds of 60 trials, every arm
    /// improving; outcomes drawn with a seeded Rng so that some rows tie, some differ.
    fn experiment(paired: &str) -> (crate::spec::Spec, Vec<Arm>, Vec<Trial>) {
        let text = format!(
            "name = \"t\"\ntask = \"peg-slot\"\ntrials = 60\nreplicates = 2\n{paired}\n[demos]\nepisodes = 10\n\
             [train.b]\n[rounds]\ncount = 1\nrollouts = 20\n\
             [[arms]]\nname = \"base\"\npolicy = \"b\"\nstrategy = {{ name = \"base\" }}\nimprove = {{ recipe = \"bc\" }}\n\
             [[arms]]\nname = \"pip-bc\"\npolicy = \"b\"\nstrategy = {{ name = \"pip\" }}\nimprove = {{ recipe = \"bc\" }}\n\
             [[arms]]\nname = \"pip\"\npolicy = \"b\"\nstrategy = {{ name = \"pip\" }}\nimprove = {{ recipe = \"pmpo\" }}\n"
        );
        let spec = crate::spec::parse("t.toml", &text).unwrap();
        let arms = crate::results::spec_arms(&spec);
        let mut rng = Rng::new(7);
        let mut trials = Vec::new();
        for round in 0..2 {
            for arm in &arms {
                // pip-bc/draw1 never succeeds in round 0: its rows tie with nothing won.
                let rate = if arm.name == "pip-bc/draw1" && round == 0 {
                    0.0
                } else {
                    0.3 + 0.1 * f64::from(arm.arm % 3)
                };
                for t in 0..60 {
                    let success = rng.chance(rate);
                    let metrics = EpisodeMetrics::outcome(u64::from(t), success, 10);
                    trials.push(Trial { arm: arm.arm, round, trial: t, metrics, wall_ms: 1 });
                }
            }
        }
        (spec, arms, trials)
    }

    /// A record computed with Wald intervals, recomputed, is the record Newcombe's
    /// computes from the same trials: rows, pooled rows (their replicates above and
    /// below 0 included), the comparisons beside them, and the label.
    #[test]
    fn a_wald_record_recomputes_to_what_newcombe_computes() {
        let (wald_spec, arms, trials) = experiment("paired_interval = \"wald\"");
        let (spec, _, _) = experiment("");
        assert_eq!(spec.paired_interval, PairedInterval::Newcombe);
        let episodes: Vec<EpisodeRef> = trials.iter().map(|t| EpisodeRef::of(t, None)).collect();
        let mut old = compute("x", ExperimentState::Done, &wald_spec, &arms, &trials);
        let mut old_comparisons = comparisons(&old, &episodes);
        let new = compute("x", ExperimentState::Done, &spec, &arms, &trials);
        let new_comparisons = comparisons(&new, &episodes);
        assert_ne!(old.rows, new.rows);
        let outcome = results(&mut old, &mut old_comparisons, PairedInterval::Newcombe).unwrap();
        // 12 rows: 8 vs first (pip-bc, pip x 2 replicates x 2 rounds), 6 vs previous;
        // 6 pooled rows: 4 vs first, 3 vs previous; 2 comparisons.
        assert_eq!(outcome, Outcome::Recomputed(8 + 6 + 4 + 3 + 2));
        for (a, b) in old.rows.iter().zip(&new.rows) {
            for (x, y) in [(&a.vs_first, &b.vs_first), (&a.vs_previous, &b.vs_previous)] {
                let (x, y) = (x.as_ref().map(|p| p.interval), y.as_ref().map(|p| p.interval));
                let close = match (x, y) {
                    (Some(x), Some(y)) => (x.lo - y.lo).abs() < 1e-12 && (x.hi - y.hi).abs() < 1e-12,
                    (x, y) => x.is_none() && y.is_none(),
                };
                assert!(close, "{} round {}: {x:?} {y:?}", a.name, a.round);
            }
        }
        let tie = new.rows.iter().find(|r| r.name == "pip-bc/draw1" && r.round == 0).unwrap();
        assert!(tie.vs_first.as_ref().unwrap().interval.hi > tie.vs_first.as_ref().unwrap().difference);
        for (a, b) in old.pooled.iter().zip(&new.pooled) {
            assert_eq!((a.replicates_above, a.replicates_below), (b.replicates_above, b.replicates_below));
            let gap = |p: &Option<Paired>, q: &Option<Paired>| match (p, q) {
                (Some(p), Some(q)) => {
                    (p.interval.lo - q.interval.lo).abs().max((p.interval.hi - q.interval.hi).abs())
                }
                _ => 0.0,
            };
            assert!(gap(&a.vs_first, &b.vs_first) < 1e-12 && gap(&a.vs_previous, &b.vs_previous) < 1e-12);
        }
        for (a, b) in old_comparisons.iter().zip(&new_comparisons) {
            let (a, b) = (a.paired.as_ref().unwrap(), b.paired.as_ref().unwrap());
            assert!(
                (a.interval.lo - b.interval.lo).abs() < 1e-12
                    && (a.interval.hi - b.interval.hi).abs() < 1e-12
            );
        }
        assert_eq!((old.paired_interval, &old.intervals), (new.paired_interval, &new.intervals));
        // Done once, it is current.
        assert_eq!(results(&mut old, &mut old_comparisons, PairedInterval::Newcombe), Ok(Outcome::Current));
    }

    /// A record whose pairing does not cover its row's trials (a stopped arm, say), or
    /// whose numbers are not a Wald interval of counts, is refused and left unchanged.
    #[test]
    fn records_that_do_not_pin_the_table_are_left_alone() {
        let wald = Pairs { n: 40, only_other: 9, only_base: 3, both: 5 };
        let p = Paired::of(&wald, PairedInterval::Wald, 0.9);
        assert_eq!(cells(&p, 14, 40, 0.9), Ok(wald));
        assert!(cells(&p, 14, 39, 0.9).unwrap_err().contains("its row counts 39"));
        assert!(cells(&p, 8, 40, 0.9).unwrap_err().contains("8 successes"));
        let widened =
            Paired { interval: crate::stats::Interval { lo: p.interval.lo - 0.01, ..p.interval }, ..p };
        assert!(cells(&widened, 14, 40, 0.9).is_err());
        let (spec, arms, trials) = experiment("paired_interval = \"wald\"");
        let mut record = compute("x", ExperimentState::Done, &spec, &arms, &trials);
        record.rows[1].summary.episodes -= 1;
        let before = record.clone();
        assert!(
            results(&mut record, &mut [], PairedInterval::Newcombe).unwrap_err().contains("round 0 vs first")
        );
        assert_eq!(record, before);
    }
}
