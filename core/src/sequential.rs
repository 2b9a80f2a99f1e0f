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

use serde::{Deserialize, Serialize};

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
    Precise { difference: Interval },
    /// It ran every trial.
    MaxTrials,
}

impl std::fmt::Display for Stop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let points = |i: &Interval| format!("[{:+.1}, {:+.1}]", 100.0 * i.lo, 100.0 * i.hi);
        match self {
            Stop::Separated { difference } => {
                write!(f, "separated from the first arm {}", points(difference))
            }
            Stop::Precise { difference } => {
                write!(f, "precise to the rule's precision {}", points(difference))
            }
            Stop::MaxTrials => f.write_str("max trials"),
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
            return Some((trials, Stop::Precise { difference }));
        }
    }
    (n as u32 >= rule.max_trials).then_some((rule.max_trials, Stop::MaxTrials))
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
