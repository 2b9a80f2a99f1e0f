//! Anytime-valid evaluation: confidence sequences, and the rule that stops an arm once
//! they settle its question.
//!
//! A fixed-n interval (Wilson, the paired Wald interval) holds at the one sample size it
//! was planned for; looking at it after every trial and stopping when it excludes 0
//! makes the error rate far larger than nominal (the tests measure it). A confidence
//! sequence holds at every sample size at once: with probability at least the
//! confidence, the truth lies in the interval after trial 1, and after trial 2, and
//! after every later trial, so an experiment may stop whenever the interval settles the
//! question and still quote it.
//!
//! The sequence here is the predictable plug-in empirical-Bernstein one (PrPl-EB) of
//! Waudby-Smith and Ramdas, "Estimating means of bounded random variables by betting"
//! (JRSS-B 2024, Theorem 2), for outcomes in [0, 1]: closed form, one pass, and
//! adaptive to the variance, so a rate near 0 or a paired difference with few discordant
//! trials narrows quickly. Success rates are Bernoulli outcomes; a paired difference is
//! the mean of `other - base` in {-1, 0, 1}, mapped to {0, 1/2, 1}. The running
//! intersection of the intervals is reported (itself a confidence sequence).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::spec::{DEFAULT_MIN_TRIALS, Spec, StopRuleName};
use crate::stats::Interval;

/// A confidence sequence for the mean of outcomes in [0, 1], fed one outcome at a time.
#[derive(Debug, Clone, PartialEq)]
pub struct MeanSequence {
    /// `log(2 / alpha)`.
    log_term: f64,
    t: u64,
    sum_x: f64,
    /// Sum of `(x_i - mean_i)^2`, each against the mean including `x_i`.
    sum_sq: f64,
    sum_lambda: f64,
    sum_lambda_x: f64,
    /// Sum of `v_i psi(lambda_i)`.
    sum_penalty: f64,
    interval: Interval,
}

/// The largest bet (the paper's c; 1/2 keeps `psi` small).
const MAX_LAMBDA: f64 = 0.5;

impl MeanSequence {
    /// A sequence at `confidence` (e.g. 0.9: the truth stays inside at every n with
    /// probability at least 0.9).
    pub fn new(confidence: f64) -> MeanSequence {
        assert!(confidence > 0.0 && confidence < 1.0, "confidence {confidence} is outside (0, 1)");
        MeanSequence {
            log_term: (2.0 / (1.0 - confidence)).ln(),
            t: 0,
            sum_x: 0.0,
            sum_sq: 0.0,
            sum_lambda: 0.0,
            sum_lambda_x: 0.0,
            sum_penalty: 0.0,
            interval: Interval { lo: 0.0, hi: 1.0 },
        }
    }

    /// Outcomes seen.
    pub fn n(&self) -> u64 {
        self.t
    }

    /// Adds outcome `x` (in [0, 1]) and returns the interval after it.
    pub fn push(&mut self, x: f64) -> Interval {
        debug_assert!((0.0..=1.0).contains(&x), "outcome {x} is outside [0, 1]");
        let t = self.t + 1;
        // Predictable: the bet and the variance term use outcomes before this one.
        let mean_before = (0.5 + self.sum_x) / t as f64;
        let variance_before = (0.25 + self.sum_sq) / t as f64;
        let lambda = (2.0 * self.log_term / (variance_before * t as f64 * (1.0 + t as f64).ln()))
            .sqrt()
            .min(MAX_LAMBDA);
        let v = 4.0 * (x - mean_before) * (x - mean_before);
        let psi = (-(1.0 - lambda).ln() - lambda) / 4.0;
        self.t = t;
        self.sum_x += x;
        let mean_now = (0.5 + self.sum_x) / (t as f64 + 1.0);
        self.sum_sq += (x - mean_now) * (x - mean_now);
        self.sum_lambda += lambda;
        self.sum_lambda_x += lambda * x;
        self.sum_penalty += v * psi;
        let center = self.sum_lambda_x / self.sum_lambda;
        let radius = (self.log_term + self.sum_penalty) / self.sum_lambda;
        self.interval = Interval {
            lo: self.interval.lo.max(center - radius).min(1.0),
            hi: self.interval.hi.min(center + radius).max(0.0),
        };
        // The running intersection can cross only with probability under alpha; keep it
        // an interval around its last center when it does.
        if self.interval.lo > self.interval.hi {
            let mid = 0.5 * (self.interval.lo + self.interval.hi);
            self.interval = Interval { lo: mid, hi: mid };
        }
        self.interval
    }

    /// The interval after the outcomes so far ([0, 1] before any).
    pub fn interval(&self) -> Interval {
        self.interval
    }
}

/// A confidence sequence for a success rate.
#[derive(Debug, Clone, PartialEq)]
pub struct RateSequence(MeanSequence);

impl RateSequence {
    pub fn new(confidence: f64) -> RateSequence {
        RateSequence(MeanSequence::new(confidence))
    }

    pub fn push(&mut self, success: bool) -> Interval {
        self.0.push(f64::from(u8::from(success)))
    }

    pub fn interval(&self) -> Interval {
        self.0.interval()
    }

    pub fn n(&self) -> u64 {
        self.0.n()
    }
}

/// A confidence sequence for the paired difference `rate(other) - rate(base)` over
/// trials both arms ran, in [-1, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct DifferenceSequence(MeanSequence);

impl DifferenceSequence {
    pub fn new(confidence: f64) -> DifferenceSequence {
        DifferenceSequence(MeanSequence::new(confidence))
    }

    /// Adds one trial's pair and returns the interval of the difference after it.
    pub fn push(&mut self, base: bool, other: bool) -> Interval {
        let d = f64::from(u8::from(other)) - f64::from(u8::from(base));
        let i = self.0.push((d + 1.0) / 2.0);
        Interval { lo: 2.0 * i.lo - 1.0, hi: 2.0 * i.hi - 1.0 }
    }

    pub fn interval(&self) -> Interval {
        let i = self.0.interval();
        Interval { lo: 2.0 * i.lo - 1.0, hi: 2.0 * i.hi - 1.0 }
    }

    pub fn n(&self) -> u64 {
        self.0.n()
    }
}

/// When an arm stops under the anytime rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StopRule {
    /// Confidence of the sequences.
    pub confidence: f64,
    /// An arm counts as measured once its paired interval is narrower than this on
    /// each side (a difference, e.g. 0.03 for 3 points).
    pub precision: f64,
    /// No arm stops before this many trials.
    pub min_trials: u32,
    /// Nor runs more than this many (the spec's `trials`).
    pub max_trials: u32,
}

/// Why an arm stopped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "kebab-case")]
pub enum Stop {
    /// Its paired interval against the first arm excludes 0: the sign is known.
    Separated { difference: Interval },
    /// Its paired interval is narrower than the precision on each side.
    Precise { difference: Interval, precision: f64 },
    /// It ran every trial.
    MaxTrials,
    /// The first arm: it ran as long as the arms compared with it.
    Compared,
}

impl Stop {
    /// Why an arm stopped at `n`, for tables: "separated from base at n = 212",
    /// "precision 3.0 reached at n = 480", "max trials", "as long as the arms compared
    /// with it".
    pub fn describe(&self, n: u32, first: &str) -> String {
        match self {
            Stop::Separated { .. } => format!("separated from {first} at n = {n}"),
            Stop::Precise { precision, .. } => {
                format!("precision {:.1} reached at n = {n}", 100.0 * precision)
            }
            Stop::MaxTrials => "max trials".to_owned(),
            Stop::Compared => format!("as long as the arms compared with it (n = {n})"),
        }
    }
}

impl std::fmt::Display for Stop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let points = |i: &Interval| format!("[{:+.1}, {:+.1}]", 100.0 * i.lo, 100.0 * i.hi);
        match self {
            Stop::Separated { difference } => {
                write!(f, "separated from the first arm {}", points(difference))
            }
            Stop::Precise { difference, .. } => {
                write!(f, "precise to the rule's precision {}", points(difference))
            }
            Stop::MaxTrials => f.write_str("max trials"),
            Stop::Compared => f.write_str("as long as the arms compared with it"),
        }
    }
}

/// Where an arm stops against the first arm, from their outcomes on trials 0, 1, ...
/// in trial order (both as long as either has run, aligned by trial): the number of
/// trials it needs and why, or `None` while the rule has not fired. A pure function of
/// the outcomes, so that the same episodes always stop at the same n.
pub fn stop_point(first: &[bool], arm: &[bool], rule: &StopRule) -> Option<(u32, Stop)> {
    let mut sequence = DifferenceSequence::new(rule.confidence);
    let n = first.len().min(arm.len()).min(rule.max_trials as usize);
    for (k, (&b, &o)) in first.iter().zip(arm).take(n).enumerate() {
        let difference = sequence.push(b, o);
        let trials = k as u32 + 1;
        if trials < rule.min_trials {
            continue;
        }
        if difference.side_of_zero() != 0 {
            return Some((trials, Stop::Separated { difference }));
        }
        if (difference.hi - difference.lo) / 2.0 < rule.precision {
            return Some((trials, Stop::Precise { difference, precision: rule.precision }));
        }
    }
    (n as u32 >= rule.max_trials).then_some((rule.max_trials, Stop::MaxTrials))
}

/// Recorded evaluation outcomes, by (arm, round), then trial.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Outcomes(BTreeMap<(u32, u32), BTreeMap<u32, bool>>);

impl Outcomes {
    pub fn new() -> Outcomes {
        Outcomes::default()
    }

    /// Adds a recorded trial of `spec`; one that is not an evaluation trial of its
    /// round (a collection trial) is left out.
    pub fn record(&mut self, spec: &Spec, arm: u32, round: u32, trial: u32, success: bool) {
        if trial < spec.eval_trials(round) {
            self.0.entry((arm, round)).or_default().insert(trial, success);
        }
    }
}

/// Where one evaluation (an arm in a round) stands under the anytime rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Anytime {
    /// The trials that count: its stopping point once it stopped, else the trials
    /// recorded without a gap from trial 0.
    pub trials: u32,
    /// Successes among them.
    pub successes: u32,
    /// The confidence sequence of its success rate after those trials.
    pub rate: Interval,
    /// The confidence sequence of its paired difference to the arm it is compared with
    /// (`None` for a first arm).
    pub vs_first: Option<Interval>,
    /// The arm it is compared with (`None` for a first arm).
    pub against: Option<u32>,
    /// Where and why it stopped (`None` while it runs, and for an evaluation the rule
    /// does not stop: see [`crate::spec::StoppingSpec`]).
    pub stop: Option<Stop>,
}

impl Anytime {
    /// Where and why it stopped, for people ("separated from base at n = 212"), with
    /// `name` giving an arm's name; `None` while it runs.
    pub fn stopped<'a>(&self, name: impl Fn(u32) -> Option<&'a str>) -> Option<String> {
        let first = self.against.and_then(name).unwrap_or("the first arm");
        Some(self.stop?.describe(self.trials, first))
    }
}

impl Spec {
    /// The anytime rule of round `round`'s evaluations (`None` with `rule = "fixed"`).
    pub fn stop_rule(&self, round: u32) -> Option<StopRule> {
        let stopping = self.stopping.filter(|s| s.rule == StopRuleName::Anytime)?;
        let max_trials = self.eval_trials(round);
        Some(StopRule {
            confidence: self.confidence,
            precision: stopping.precision.unwrap_or(0.0),
            min_trials: stopping.min_trials.unwrap_or(DEFAULT_MIN_TRIALS).min(max_trials),
            max_trials,
        })
    }

    /// The name of arm `arm`.
    pub fn arm_name(&self, arm: u32) -> Option<&str> {
        self.arms.get(arm as usize).map(|a| a.name.as_str())
    }

    /// The arm that arm `arm` is compared with in the results and by the stopping
    /// rule: the first arm of its replicate (the first arm when it has none). An arm
    /// that is its own baseline is a first arm.
    pub fn baseline(&self, arm: u32) -> u32 {
        let replicate = |a: usize| self.arms.get(a).and_then(|a| a.replicate.as_ref()).map(|r| r.index);
        match replicate(arm as usize) {
            None => 0,
            Some(r) => (0..self.arms.len()).find(|&a| replicate(a) == Some(r)).unwrap_or(0) as u32,
        }
    }

    /// The round whose evaluation of `base` arm `arm`'s round `round` is compared with:
    /// the same round, else the latest before it (a first arm that does not improve).
    pub fn baseline_round(&self, base: u32, round: u32) -> u32 {
        (0..=round).rev().find(|&r| self.evaluates(base, r)).unwrap_or(0)
    }
}

/// The outcomes of trials 0, 1, ... while none is missing (arrival order does not
/// matter: trial 7 counts only once trials 0 to 6 are in).
fn prefix(outcomes: &Outcomes, arm: u32, round: u32) -> Vec<bool> {
    let Some(trials) = outcomes.0.get(&(arm, round)) else { return Vec::new() };
    trials.iter().enumerate().take_while(|(i, (t, _))| **t == *i as u32).map(|(_, (_, &s))| s).collect()
}

/// Where every evaluation of `spec` stands under its anytime rule, from the outcomes
/// recorded so far (empty with `rule = "fixed"`). A pure function of the outcomes of
/// trials 0..n in trial order, so a restarted coordinator, the results and a re-run of
/// the same spec all stop every arm at the same n.
///
/// An arm stops by [`stop_point`] against its baseline's evaluation in the same round.
/// A first arm stops once every arm compared with it stopped, at the largest of their
/// stopping points. A first arm whose round-0 evaluation a later round is compared with
/// (it does not improve, arms of its group do) runs every trial, and so do those later
/// evaluations (their baseline has no trials past its own).
pub fn evaluate(spec: &Spec, outcomes: &Outcomes) -> BTreeMap<(u32, u32), Anytime> {
    let mut all = BTreeMap::new();
    for round in 0..=spec.round_count() {
        let Some(rule) = spec.stop_rule(round) else { return all };
        let arms: Vec<u32> = (0..spec.arms.len() as u32).filter(|&a| spec.evaluates(a, round)).collect();
        // Each evaluation's outcomes and its baseline's, as `stop_point` reads them.
        let mine: BTreeMap<u32, Vec<bool>> = arms.iter().map(|&a| (a, prefix(outcomes, a, round))).collect();
        let theirs: BTreeMap<u32, Vec<bool>> = arms
            .iter()
            .map(|&a| spec.baseline(a))
            .map(|b| (b, prefix(outcomes, b, spec.baseline_round(b, round))))
            .collect();
        let mut stops: BTreeMap<u32, (u32, Stop)> = BTreeMap::new();
        for &arm in &arms {
            let base = spec.baseline(arm);
            if base != arm && spec.evaluates(base, round) {
                let point = stop_point(&theirs[&base], &mine[&arm], &rule);
                stops.extend(point.map(|p| (arm, p)));
            }
        }
        for &base in arms.iter().filter(|&&a| spec.baseline(a) == a) {
            let compared: Vec<u32> =
                arms.iter().copied().filter(|&a| a != base && spec.baseline(a) == base).collect();
            let later = (round + 1..=spec.round_count())
                .any(|r| !spec.evaluates(base, r) && compared.iter().any(|&a| spec.evaluates(a, r)));
            if later || compared.is_empty() {
                continue;
            }
            let points: Option<Vec<u32>> = compared.iter().map(|a| stops.get(a).map(|s| s.0)).collect();
            if let Some(n) = points.and_then(|p| p.into_iter().max()) {
                stops.insert(base, (n, if n >= rule.max_trials { Stop::MaxTrials } else { Stop::Compared }));
            }
        }
        for &arm in &arms {
            let mine = &mine[&arm];
            let stop = stops.get(&arm).copied();
            let trials = stop.map_or(mine.len() as u32, |s| s.0).min(mine.len() as u32);
            let mut rate = RateSequence::new(rule.confidence);
            mine.iter().take(trials as usize).for_each(|&s| {
                rate.push(s);
            });
            let base = spec.baseline(arm);
            let vs_first = (base != arm).then(|| {
                let mut d = DifferenceSequence::new(rule.confidence);
                theirs[&base].iter().zip(mine).take(trials as usize).for_each(|(&b, &o)| {
                    d.push(b, o);
                });
                d.interval()
            });
            let against = (base != arm).then_some(base);
            let successes = mine.iter().take(trials as usize).filter(|&&s| s).count() as u32;
            all.insert(
                (arm, round),
                Anytime {
                    trials,
                    successes,
                    rate: rate.interval(),
                    vs_first,
                    against,
                    stop: stop.map(|s| s.1),
                },
            );
        }
    }
    all
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Rng, derive_seed};
    use crate::stats::{Pairs, wilson};

    /// Hand-computed first steps of PrPl-EB at confidence 0.9 (alpha 0.1):
    /// log(2 / 0.1) = 2.9957; t = 1: mean 0.5, variance 0.25, lambda = min(sqrt(2 *
    /// 2.9957 / (0.25 * 1 * ln 2)), 0.5) = 0.5; x = 1: v = 4 * 0.25 = 1, psi(0.5) =
    /// (ln 2 - 0.5) / 4 = 0.048287; center 1, radius (2.9957 + 0.048287) / 0.5 = 6.088:
    /// the interval is still [0, 1].
    #[test]
    fn the_first_outcome_settles_nothing() {
        let mut s = MeanSequence::new(0.9);
        assert_eq!(s.push(1.0), Interval { lo: 0.0, hi: 1.0 });
        assert_eq!(s.n(), 1);
        let psi = (2f64.ln() - 0.5) / 4.0;
        assert!((s.sum_penalty - psi).abs() < 1e-12);
        assert!((s.sum_lambda - 0.5).abs() < 1e-12);
    }

    #[test]
    fn intervals_shrink_around_the_rate_and_never_widen() {
        let mut s = RateSequence::new(0.9);
        let mut last = s.interval();
        let mut rng = Rng::new(3);
        for _ in 0..5000 {
            let i = s.push(rng.chance(0.3));
            assert!(i.lo >= last.lo && i.hi <= last.hi, "{i:?} after {last:?}");
            last = i;
        }
        assert!(last.lo < 0.3 && 0.3 < last.hi && last.hi - last.lo < 0.06, "{last:?}");
    }

    /// The rule fires on the first n where the paired interval excludes 0, never
    /// before `min_trials`, and otherwise at `max_trials`.
    #[test]
    fn the_stopping_rule_on_hand_made_outcomes() {
        let rule = StopRule { confidence: 0.9, precision: 0.0, min_trials: 10, max_trials: 400 };
        // The arm always fails where the first always succeeds: separated quickly.
        let (n, why) = stop_point(&[true; 400], &[false; 400], &rule).unwrap();
        assert!(matches!(why, Stop::Separated { difference } if difference.hi < 0.0), "{why:?}");
        assert!((10..40).contains(&n), "{n}");
        // The same outcomes: never separated, run to the end; before the end, no stop.
        assert_eq!(stop_point(&[true; 400], &[true; 400], &rule), Some((400, Stop::MaxTrials)));
        assert_eq!(stop_point(&[true; 399], &[true; 399], &rule), None);
        // Precision: identical outcomes are measured to 10 points quickly.
        let precise = StopRule { precision: 0.1, ..rule };
        let (n, why) = stop_point(&[true; 400], &[true; 400], &precise).unwrap();
        assert!(matches!(why, Stop::Precise { .. }) && n < 400, "{n} {why:?}");
        // A stop depends only on the trials before it: more outcomes change nothing.
        let short = stop_point(&[true; 40], &[false; 40], &rule);
        assert_eq!(short, stop_point(&[true; 400], &[false; 400], &rule));
    }

    /// base, better, same, worse on `trials` given policies, anytime from 10 trials;
    /// `rounds` makes `better` improve (one round).
    fn spec(trials: u32, rounds: bool) -> Spec {
        let improve = if rounds { "improve = { recipe = \"bc\" }\n" } else { "" };
        let rounds_table = if rounds { "[rounds]\ncount = 1\nrollouts = 10\n" } else { "" };
        let arms: String = ["base", "better", "same", "worse"]
            .iter()
            .map(|name| {
                let improve = if *name == "better" { improve } else { "" };
                format!("[[arms]]\nname = \"{name}\"\npolicy = \"p\"\nstrategy = {{ name = \"base\" }}\n{improve}\n")
            })
            .collect();
        let text = format!(
            "name = \"s\"\ntask = \"peg-slot\"\ntrials = {trials}\n[policies]\np = \"sha256:{}\"\n{rounds_table}\
             [stopping]\nrule = \"anytime\"\nmin_trials = 10\n{arms}",
            "0".repeat(64)
        );
        crate::spec::parse("s.toml", &text).unwrap()
    }

    /// Outcomes of every arm on trials `0..n` of `round`: base succeeds on 60%, better
    /// always, same as base, worse never.
    fn outcomes(spec: &Spec, round: u32, n: u32) -> Outcomes {
        let mut o = Outcomes::new();
        for t in 0..n {
            let base = t % 5 < 3;
            for (arm, success) in [base, true, base, false].into_iter().enumerate() {
                o.record(spec, arm as u32, round, t, success);
            }
        }
        o
    }

    /// Hand-checked: better and worse separate from base early, the arm identical to
    /// base runs to the end, and base runs as long as the longest; before the end the
    /// same arm and base are still running. Arrival order does not matter, and a gap
    /// counts nothing after it.
    #[test]
    fn each_arm_stops_against_the_first_and_the_first_runs_as_long_as_the_longest() {
        let spec = spec(200, false);
        let all = evaluate(&spec, &outcomes(&spec, 0, 200));
        let at = |arm: u32| all[&(arm, 0)];
        let rule = spec.stop_rule(0).unwrap();
        let base: Vec<bool> = (0..200).map(|t| t % 5 < 3).collect();
        let (better_n, _) = stop_point(&base, &[true; 200], &rule).unwrap();
        let (worse_n, _) = stop_point(&base, &[false; 200], &rule).unwrap();
        assert!(better_n < 200 && worse_n < 200, "{better_n} {worse_n}");
        assert!(matches!(at(1).stop, Some(Stop::Separated { difference }) if difference.lo > 0.0));
        assert!(matches!(at(3).stop, Some(Stop::Separated { difference }) if difference.hi < 0.0));
        assert_eq!((at(1).trials, at(3).trials), (better_n, worse_n));
        assert_eq!((at(2).trials, at(2).stop), (200, Some(Stop::MaxTrials)));
        assert_eq!((at(0).trials, at(0).stop, at(0).against), (200, Some(Stop::MaxTrials), None));
        assert_eq!(at(3).against, Some(0));
        assert_eq!((at(3).successes, at(1).successes), (0, better_n));
        let rate = at(3).rate;
        assert!(rate.lo == 0.0 && rate.hi < 0.3, "{rate:?}");
        // Half way: same and base still run.
        let half = evaluate(&spec, &outcomes(&spec, 0, 100));
        assert_eq!((half[&(2, 0)].stop, half[&(0, 0)].stop, half[&(0, 0)].trials), (None, None, 100));
        assert_eq!(half[&(3, 0)], at(3), "a stop does not move as trials come in");
        // Without the arm identical to base, base stops with the longest of the others.
        let mut two = outcomes(&spec, 0, 200);
        two.0.remove(&(2, 0));
        let mut no_same = spec.clone();
        no_same.arms.remove(2);
        let two =
            Outcomes(two.0.into_iter().map(|((a, r), t)| ((if a == 3 { 2 } else { a }, r), t)).collect());
        let stopped = evaluate(&no_same, &two);
        assert_eq!(stopped[&(0, 0)].trials, better_n.max(worse_n));
        assert_eq!(stopped[&(0, 0)].stop, Some(Stop::Compared));
        // A gap at trial 3: nothing after it counts, whatever arrived.
        let mut gap = outcomes(&spec, 0, 200);
        gap.0.get_mut(&(3, 0)).unwrap().remove(&3);
        assert_eq!(evaluate(&spec, &gap)[&(3, 0)].trials, 3);
        assert_eq!(evaluate(&spec, &gap)[&(3, 0)].stop, None);
    }

    /// With rounds: base does not improve while better does, so later rounds are
    /// compared with base's round 0, which then runs every trial, and so does the
    /// improving arm's later evaluation; the others stop as before.
    #[test]
    fn a_first_arm_that_later_rounds_compare_with_runs_every_trial() {
        let spec = spec(200, true);
        let mut o = outcomes(&spec, 0, 200);
        for t in 0..200 {
            o.record(&spec, 1, 1, t, true);
        }
        let all = evaluate(&spec, &o);
        assert_eq!((all[&(0, 0)].trials, all[&(0, 0)].stop), (200, None));
        assert!(all[&(3, 0)].trials < 200 && all[&(3, 0)].stop.is_some());
        assert_eq!((all[&(1, 1)].trials, all[&(1, 1)].stop), (200, None));
        assert!(all[&(1, 1)].vs_first.is_some_and(|i| i.lo > 0.0));
        assert!(!all.contains_key(&(2, 1)), "arms that do not improve have no round 1");
        // Fixed specs have nothing to evaluate.
        let mut fixed = spec.clone();
        fixed.stopping = None;
        assert!(evaluate(&fixed, &o).is_empty());
    }

    /// Over `sequences` seeded sequences: the share for which `sequence` holds.
    fn share_always(sequences: u64, mut sequence: impl FnMut(&mut Rng) -> bool) -> f64 {
        let held = (0..sequences).filter(|&k| sequence(&mut Rng::new(derive_seed(77, k)))).count();
        held as f64 / sequences as f64
    }

    /// The guarantee, by simulation: at confidence 0.9, in at least 90% of 10,000
    /// sequences the interval covers the true rate at every n up to 2000, for rates
    /// from 0.02 to 0.9, and the paired difference for discordance from 5% to 60%.
    /// Peeking at the fixed-n interval after every trial does not: printed beside.
    #[test]
    fn coverage_holds_at_every_n_and_peeking_does_not() {
        let (sequences, n, confidence) = (10_000, 2000, 0.9);
        for p in [0.02, 0.1, 0.3, 0.5, 0.9] {
            let cs = share_always(sequences, |rng| {
                let mut s = RateSequence::new(confidence);
                (0..n).all(|_| {
                    let i = s.push(rng.chance(p));
                    i.lo <= p && p <= i.hi
                })
            });
            let peek = share_always(sequences, |rng| {
                let mut k = 0;
                (1..=n as u64).all(|t| {
                    k += u64::from(rng.chance(p));
                    let i = wilson(k, t, confidence);
                    i.lo <= p && p <= i.hi
                })
            });
            eprintln!(
                "rate {p}: confidence sequence covers at every n in {cs:.4}, Wilson peeked at every n {peek:.4}"
            );
            assert!(cs >= 0.9, "rate {p}: {cs}");
            assert!(peek < 0.9, "rate {p}: peeking covered {peek}");
        }
        // Pairs: discordance q split between the two sides as (q/2 + d/2, q/2 - d/2).
        for (q, d) in [(0.05, 0.0), (0.05, 0.03), (0.2, 0.0), (0.2, -0.1), (0.6, 0.0), (0.6, 0.2)] {
            let (up, down) = (q / 2.0 + d / 2.0, q / 2.0 - d / 2.0);
            let draw = |rng: &mut Rng| {
                let u = rng.next_f64();
                if u < up {
                    (false, true)
                } else if u < up + down {
                    (true, false)
                } else {
                    (true, true)
                }
            };
            let cs = share_always(sequences, |rng| {
                let mut s = DifferenceSequence::new(confidence);
                (0..n).all(|_| {
                    let (b, o) = draw(rng);
                    let i = s.push(b, o);
                    i.lo <= d && d <= i.hi
                })
            });
            let peek = share_always(sequences, |rng| {
                let mut pairs = Pairs { n: 0, only_other: 0, only_base: 0 };
                (0..n).all(|_| {
                    let (b, o) = draw(rng);
                    pairs.n += 1;
                    pairs.only_other += u64::from(!b && o);
                    pairs.only_base += u64::from(b && !o);
                    let i = pairs.difference_interval(confidence);
                    // Before any discordant pair the Wald interval is a point: skip it.
                    pairs.only_other + pairs.only_base == 0 || (i.lo <= d && d <= i.hi)
                })
            });
            eprintln!(
                "difference {d:+} at discordance {q}: confidence sequence {cs:.4}, paired Wald peeked {peek:.4}"
            );
            assert!(cs >= 0.9, "q {q} d {d}: {cs}");
            assert!(peek < 0.9, "q {q} d {d}: peeking covered {peek}");
        }
    }
}
