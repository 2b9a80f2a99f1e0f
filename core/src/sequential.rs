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
//! Two sequences are here, for outcomes in [0, 1], both from Waudby-Smith and Ramdas,
//! "Estimating means of bounded random variables by betting" (JRSS-B 2024), chosen by
//! `[stopping] sequence`:
//!
//! - `empirical-bernstein` ([`EmpiricalBernstein`]): the predictable plug-in
//!   empirical-Bernstein sequence (PrPl-EB, Theorem 2): closed form, one pass, adaptive
//!   to the variance. The default, so that stored experiments stop where they stopped.
//! - `betting` ([`Betting`]): the hedged-capital sequence (Section 4, "Hedged capital
//!   process", with the predictable plug-in bets of its eq. (26)): for each candidate
//!   mean m, two gamblers bet on the outcomes being above and below m; m leaves the
//!   sequence once either one's capital reaches 1/alpha (Ville's inequality). On the same
//!   outcomes it is tighter where a stopping rule looks (20-36% at n = 50, 11-20% at
//!   n = 100), since it pays what the outcomes cost instead of a Bernstein bound of it;
//!   by n = 1000 the two are as wide. Its set is found on a fixed grid of candidate means.
//!
//! Success rates are Bernoulli outcomes; a paired difference is the mean of
//! `other - base` in {-1, 0, 1}, mapped to {0, 1/2, 1}. Both report the running
//! intersection of their intervals (itself a confidence sequence), so an interval never
//! widens, and both are pure functions of the outcomes in order.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::spec::{DEFAULT_MIN_TRIALS, Family, SequenceKind, Spec, StopRuleName};
use crate::stats::Interval;

/// A confidence sequence for the mean of outcomes in [0, 1], fed one outcome at a time.
#[derive(Debug, Clone, PartialEq)]
pub enum MeanSequence {
    EmpiricalBernstein(EmpiricalBernstein),
    Betting(Betting),
}

impl MeanSequence {
    /// A sequence of `kind` at `confidence` (e.g. 0.9: the truth stays inside at every
    /// n with probability at least 0.9).
    pub fn new(kind: SequenceKind, confidence: f64) -> MeanSequence {
        match kind {
            SequenceKind::EmpiricalBernstein => {
                MeanSequence::EmpiricalBernstein(EmpiricalBernstein::new(confidence))
            }
            SequenceKind::Betting => MeanSequence::Betting(Betting::new(confidence)),
        }
    }

    /// Adds outcome `x` (in [0, 1]) and returns the interval after it.
    pub fn push(&mut self, x: f64) -> Interval {
        debug_assert!((0.0..=1.0).contains(&x), "outcome {x} is outside [0, 1]");
        match self {
            MeanSequence::EmpiricalBernstein(s) => s.push(x),
            MeanSequence::Betting(s) => s.push(x),
        }
    }

    /// The interval after the outcomes so far ([0, 1] before any).
    pub fn interval(&self) -> Interval {
        match self {
            MeanSequence::EmpiricalBernstein(s) => s.interval,
            MeanSequence::Betting(s) => s.interval,
        }
    }

    /// Outcomes seen.
    pub fn n(&self) -> u64 {
        self.estimates().t
    }

    fn estimates(&self) -> &Estimates {
        match self {
            MeanSequence::EmpiricalBernstein(s) => &s.estimates,
            MeanSequence::Betting(s) => &s.estimates,
        }
    }

    fn kind(&self) -> SequenceKind {
        match self {
            MeanSequence::EmpiricalBernstein(_) => SequenceKind::EmpiricalBernstein,
            MeanSequence::Betting(_) => SequenceKind::Betting,
        }
    }

    /// The mean estimate and the untruncated bet the next outcome gets.
    fn next_bet(&self) -> (f64, f64) {
        let log_term = match self {
            MeanSequence::EmpiricalBernstein(s) => s.log_term,
            MeanSequence::Betting(s) => s.log_term,
        };
        self.estimates().before_next(log_term)
    }
}

/// The running mean and variance estimates both sequences bet with, each regularised by
/// one fake outcome (mean 1/2, variance 1/4), and the bet of the next outcome.
#[derive(Debug, Clone, PartialEq)]
struct Estimates {
    t: u64,
    sum_x: f64,
    /// Sum of `(x_i - mean_i)^2`, each against the mean including `x_i`.
    sum_sq: f64,
}

impl Estimates {
    fn new() -> Estimates {
        Estimates { t: 0, sum_x: 0.0, sum_sq: 0.0 }
    }

    /// Before outcome `t + 1`: the mean estimate of outcomes `1..=t`, and the
    /// predictable plug-in bet `sqrt(2 log_term / (variance t' log(1 + t')))` with
    /// `t' = t + 1` and the variance estimate of those outcomes (untruncated).
    fn before_next(&self, log_term: f64) -> (f64, f64) {
        let t = (self.t + 1) as f64;
        let mean = (0.5 + self.sum_x) / t;
        let variance = (0.25 + self.sum_sq) / t;
        (mean, (2.0 * log_term / (variance * t * (1.0 + t).ln())).sqrt())
    }

    fn add(&mut self, x: f64) {
        self.t += 1;
        self.sum_x += x;
        let mean_now = (0.5 + self.sum_x) / (self.t as f64 + 1.0);
        self.sum_sq += (x - mean_now) * (x - mean_now);
    }
}

/// The largest empirical-Bernstein bet (the paper's c; 1/2 keeps `psi` small), and the
/// betting sequence's truncation scale (its bets stay under c/m and c/(1 - m)).
const MAX_LAMBDA: f64 = 0.5;

/// The predictable plug-in empirical-Bernstein sequence (PrPl-EB).
#[derive(Debug, Clone, PartialEq)]
pub struct EmpiricalBernstein {
    /// `log(2 / alpha)`.
    log_term: f64,
    estimates: Estimates,
    sum_lambda: f64,
    sum_lambda_x: f64,
    /// Sum of `v_i psi(lambda_i)`.
    sum_penalty: f64,
    interval: Interval,
}

impl EmpiricalBernstein {
    pub fn new(confidence: f64) -> EmpiricalBernstein {
        assert!(confidence > 0.0 && confidence < 1.0, "confidence {confidence} is outside (0, 1)");
        EmpiricalBernstein {
            log_term: (2.0 / (1.0 - confidence)).ln(),
            estimates: Estimates::new(),
            sum_lambda: 0.0,
            sum_lambda_x: 0.0,
            sum_penalty: 0.0,
            interval: Interval { lo: 0.0, hi: 1.0 },
        }
    }

    fn push(&mut self, x: f64) -> Interval {
        // Predictable: the bet and the variance term use outcomes before this one.
        let (mean_before, lambda) = self.estimates.before_next(self.log_term);
        let lambda = lambda.min(MAX_LAMBDA);
        let v = 4.0 * (x - mean_before) * (x - mean_before);
        let psi = (-(1.0 - lambda).ln() - lambda) / 4.0;
        self.estimates.add(x);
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
}

/// Candidate means of the betting sequence: the midpoints `(j + 1/2) / G` of `G` equal
/// cells of [0, 1]. No candidate is 1/2, so a paired difference separates from 0
/// exactly when the candidate next above (or below) 1/2 leaves the sequence, and its
/// interval then excludes 0. 2000 cells resolve a difference to 0.1 points.
pub const BETTING_GRID: usize = 2000;

/// Candidates a refinement puts into the last bracket (see [`Betting`]): each one
/// divides the interval's width by about this much.
pub const BETTING_REFINE: usize = 64;

/// A bracket narrower than this is not refined again (far below any rate's meaning, and
/// above where the candidates' arithmetic would lose its resolution).
const REFINE_FLOOR: f64 = 1e-9;

/// The hedged-capital weight on the gambler betting on "above m" (the paper's theta).
const THETA: f64 = 0.5;

/// The hedged-capital betting sequence on the grid [`BETTING_GRID`].
///
/// For a candidate mean m, after outcomes `x_1..x_t`:
///
/// - the bet on outcome i is `l_i = sqrt(2 log(2 / alpha) / (s2_{i-1} i log(1 + i)))`,
///   from the variance estimate of outcomes before it (as in PrPl-EB, not truncated);
/// - the capital betting on "above m" is `K+ = prod (1 + min(l_i, c / m) (x_i - m))`,
///   on "below m" `K- = prod (1 - min(l_i, c / (1 - m)) (x_i - m))`, with c = 1/2, so
///   every factor is at least 1 - c;
/// - m is rejected at t once `theta K+ >= 1/alpha` or `(1 - theta) K- >= 1/alpha`
///   (theta = 1/2). Under the mean m both are nonnegative martingales started at 1,
///   so by Ville's inequality the true mean is ever rejected with probability at most
///   alpha.
///
/// Every factor of `K+` is non-increasing in m and every factor of `K-` non-decreasing,
/// so a candidate rejected by `K+` lies below every mean the exact sequence still holds
/// (all smaller means are rejected with it), one rejected by `K-` above. The interval
/// reported runs from the largest candidate rejected from below to the smallest
/// rejected from above (0 and 1 when there is none): it holds every mean the exact
/// sequence holds, and while grid candidates survive it is the run between the
/// rejected neighbours. Candidates still in the sequence are a run of neighbours.
///
/// When every candidate is rejected (a rate of 1 at n = 23,962, tied pairs at
/// n = 11,979: the exact set lies between two grid points), the bracket is refined:
/// [`BETTING_REFINE`] new candidates, the midpoints of equal cells of the bracket,
/// replay the outcomes so far (each outcome is kept with its bet, so a new candidate's
/// capitals are the ones it would have had on the grid from the start, bit for bit)
/// and the sequence goes on with those not rejected, so that the interval keeps
/// shrinking with n. A candidate rejected from both sides at once means the exact set
/// is empty (the truth was rejected, probability under alpha): the interval then stays
/// the last bracket, as the reference (`confseq`) returns it.
#[derive(Debug, Clone, PartialEq)]
pub struct Betting {
    /// `log(2 / alpha)`: the bets'.
    log_term: f64,
    /// `1 / alpha`: a gambler's capital that rejects.
    threshold: f64,
    estimates: Estimates,
    /// Every outcome so far with the (untruncated) bet on it: what a candidate a
    /// refinement adds replays.
    history: Vec<(f64, f64)>,
    /// The candidates, increasing: the grid, then each refinement's.
    candidates: Candidates,
    /// The candidates not yet rejected: a run of neighbours.
    run: std::ops::Range<usize>,
    /// Set once a candidate is rejected from both sides at once.
    exhausted: bool,
    interval: Interval,
}

/// Candidate means with the truncations `c / m` and `c / (1 - m)` of their bets and
/// their capitals `K+` and `K-` (current for those still in the run).
#[derive(Debug, Clone, PartialEq)]
struct Candidates {
    m: Vec<f64>,
    above_cap: Vec<f64>,
    below_cap: Vec<f64>,
    above: Vec<f64>,
    below: Vec<f64>,
}

impl Candidates {
    fn of(m: Vec<f64>) -> Candidates {
        Candidates {
            above_cap: m.iter().map(|m| MAX_LAMBDA / m).collect(),
            below_cap: m.iter().map(|m| MAX_LAMBDA / (1.0 - m)).collect(),
            above: vec![1.0; m.len()],
            below: vec![1.0; m.len()],
            m,
        }
    }

    /// One more outcome `x` with bet `lambda` on candidates `run`.
    fn bet(&mut self, run: std::ops::Range<usize>, x: f64, lambda: f64) {
        let (above, below) = (&mut self.above[run.clone()], &mut self.below[run.clone()]);
        let (m, above_cap, below_cap) =
            (&self.m[run.clone()], &self.above_cap[run.clone()], &self.below_cap[run]);
        for j in 0..m.len() {
            let gap = x - m[j];
            above[j] *= 1.0 + lambda.min(above_cap[j]) * gap;
            below[j] *= 1.0 - lambda.min(below_cap[j]) * gap;
        }
    }
}

/// Candidate `j` of the grid.
fn candidate(j: usize) -> f64 {
    (j as f64 + 0.5) / BETTING_GRID as f64
}

fn grid() -> &'static Candidates {
    static GRID: std::sync::OnceLock<Candidates> = std::sync::OnceLock::new();
    GRID.get_or_init(|| Candidates::of((0..BETTING_GRID).map(candidate).collect()))
}

/// Which gambler's capital rejected a candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    /// `K+`: the candidate lies below the sequence.
    Below,
    /// `K-`: above it.
    Above,
    Both,
}

impl Betting {
    pub fn new(confidence: f64) -> Betting {
        assert!(confidence > 0.0 && confidence < 1.0, "confidence {confidence} is outside (0, 1)");
        let alpha = 1.0 - confidence;
        Betting {
            log_term: (2.0 / alpha).ln(),
            threshold: 1.0 / alpha,
            estimates: Estimates::new(),
            history: Vec::new(),
            candidates: grid().clone(),
            run: 0..BETTING_GRID,
            exhausted: false,
            interval: Interval { lo: 0.0, hi: 1.0 },
        }
    }

    /// Which side rejects candidate `j` now, if any.
    fn rejects(&self, j: usize) -> Option<Side> {
        let below = THETA * self.candidates.above[j] >= self.threshold;
        let above = (1.0 - THETA) * self.candidates.below[j] >= self.threshold;
        match (below, above) {
            (false, false) => None,
            (true, false) => Some(Side::Below),
            (false, true) => Some(Side::Above),
            (true, true) => Some(Side::Both),
        }
    }

    /// Candidate `j`, rejected from `side`, narrows the interval.
    fn reject(&mut self, j: usize, side: Side) {
        let m = self.candidates.m[j];
        match side {
            Side::Below => self.interval.lo = self.interval.lo.max(m),
            Side::Above => self.interval.hi = self.interval.hi.min(m),
            Side::Both => self.exhausted = true,
        }
    }

    /// Drops the rejected candidates from both ends of the run.
    fn drop_rejected(&mut self) {
        while let Some(side) = (!self.run.is_empty()).then(|| self.rejects(self.run.start)).flatten() {
            self.reject(self.run.start, side);
            self.run.start += 1;
        }
        while let Some(side) = (!self.run.is_empty()).then(|| self.rejects(self.run.end - 1)).flatten() {
            self.reject(self.run.end - 1, side);
            self.run.end -= 1;
        }
    }

    /// New candidates in the bracket, each replaying the outcomes so far; those not
    /// rejected on the way are the run.
    fn refine(&mut self) {
        let Interval { lo, hi } = self.interval;
        if hi - lo <= REFINE_FLOOR {
            self.exhausted = true;
            return;
        }
        let cells = BETTING_REFINE as f64;
        self.candidates = Candidates::of(
            (0..BETTING_REFINE).map(|k| lo + (hi - lo) * ((k as f64 + 0.5) / cells)).collect(),
        );
        self.run = 0..BETTING_REFINE;
        let history = std::mem::take(&mut self.history);
        for &(x, lambda) in &history {
            if self.run.is_empty() || self.exhausted {
                break;
            }
            self.candidates.bet(self.run.clone(), x, lambda);
            self.drop_rejected();
        }
        self.history = history;
        if self.exhausted {
            // The exact set is empty: the last bracket stands.
            self.interval = Interval { lo, hi };
            self.run = 0..0;
        }
    }

    fn push(&mut self, x: f64) -> Interval {
        let (_, lambda) = self.estimates.before_next(self.log_term);
        self.estimates.add(x);
        self.history.push((x, lambda));
        if self.exhausted {
            return self.interval;
        }
        let before = self.interval;
        self.candidates.bet(self.run.clone(), x, lambda);
        self.drop_rejected();
        if self.exhausted {
            self.interval = before;
            self.run = 0..0;
        }
        while self.run.is_empty() && !self.exhausted {
            self.refine();
        }
        self.interval
    }
}

/// The e-process a sequence's bets make against the mean 1/2 (a paired difference of
/// 0), with the same predictable bets its intervals use:
///
/// - betting: the hedged capital `theta K+ + (1 - theta) K-` at m = 1/2 (bets truncated
///   at c / m = 1);
/// - empirical Bernstein: `(E+ + E-) / 2` with `E+- = exp(+-sum l_i (x_i - 1/2) - sum
///   v_i psi(l_i))`, the supermartingales whose crossing of 2 / alpha excludes 1/2.
///
/// Under a true difference of 0 each is a nonnegative supermartingale started at 1, so
/// its running maximum reaches 1/alpha with probability at most alpha, at any n; and
/// whenever the interval at level 1 - alpha excludes 0, it has (so p <= alpha).
#[derive(Debug, Clone, PartialEq)]
struct Evidence {
    /// Betting: `K+` and `K-` at 1/2.
    above: f64,
    below: f64,
    /// Empirical Bernstein: `sum l_i (x_i - 1/2)` and `sum v_i psi(l_i)`.
    sum_gap: f64,
    sum_penalty: f64,
    /// The running maximum of the e-process (1 before any outcome).
    best: f64,
}

impl Evidence {
    fn new() -> Evidence {
        Evidence { above: 1.0, below: 1.0, sum_gap: 0.0, sum_penalty: 0.0, best: 1.0 }
    }

    /// Outcome `x` with the bet `sequence` gives it (`next_bet`, before the outcome).
    fn push(&mut self, kind: SequenceKind, x: f64, (mean_before, lambda): (f64, f64)) {
        let gap = x - 0.5;
        let e = match kind {
            SequenceKind::Betting => {
                let l = lambda.min(MAX_LAMBDA / 0.5);
                self.above *= 1.0 + l * gap;
                self.below *= 1.0 - l * gap;
                THETA * self.above + (1.0 - THETA) * self.below
            }
            SequenceKind::EmpiricalBernstein => {
                let l = lambda.min(MAX_LAMBDA);
                let v = 4.0 * (x - mean_before) * (x - mean_before);
                self.sum_gap += l * gap;
                self.sum_penalty += v * (-(1.0 - l).ln() - l) / 4.0;
                0.5 * ((self.sum_gap - self.sum_penalty).exp() + (-self.sum_gap - self.sum_penalty).exp())
            }
        };
        self.best = self.best.max(e);
    }
}

/// A confidence sequence for a success rate.
#[derive(Debug, Clone, PartialEq)]
pub struct RateSequence(MeanSequence);

impl RateSequence {
    pub fn new(kind: SequenceKind, confidence: f64) -> RateSequence {
        RateSequence(MeanSequence::new(kind, confidence))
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
/// trials both arms ran, in [-1, 1], with the e-process against a difference of 0
/// that its bets make ([`Evidence`]): an anytime-valid p-value beside the interval.
#[derive(Debug, Clone, PartialEq)]
pub struct DifferenceSequence {
    sequence: MeanSequence,
    evidence: Evidence,
}

impl DifferenceSequence {
    pub fn new(kind: SequenceKind, confidence: f64) -> DifferenceSequence {
        DifferenceSequence { sequence: MeanSequence::new(kind, confidence), evidence: Evidence::new() }
    }

    /// Adds one trial's pair and returns the interval of the difference after it.
    pub fn push(&mut self, base: bool, other: bool) -> Interval {
        let d = f64::from(u8::from(other)) - f64::from(u8::from(base));
        let x = (d + 1.0) / 2.0;
        self.evidence.push(self.sequence.kind(), x, self.sequence.next_bet());
        let i = self.sequence.push(x);
        Interval { lo: 2.0 * i.lo - 1.0, hi: 2.0 * i.hi - 1.0 }
    }

    pub fn interval(&self) -> Interval {
        let i = self.sequence.interval();
        Interval { lo: 2.0 * i.lo - 1.0, hi: 2.0 * i.hi - 1.0 }
    }

    /// The anytime-valid p-value of "no difference" after the pairs so far:
    /// `min(1, 1 / max_t E_t)`, valid at any stopping time (Ville's inequality).
    pub fn p_value(&self) -> f64 {
        (1.0 / self.evidence.best).min(1.0)
    }

    pub fn n(&self) -> u64 {
        self.sequence.n()
    }
}

/// When an arm stops under the anytime rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StopRule {
    /// The confidence sequence of rates and differences.
    #[serde(default)]
    pub sequence: SequenceKind,
    /// Confidence of each arm's rate sequence: the spec's.
    pub confidence: f64,
    /// Confidence of each paired difference's sequence: the spec's, with its error
    /// split over the comparisons of the family (the spec's with no family).
    pub difference_confidence: f64,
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

/// What the rule reads of an arm against the first arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// The trials that count: the stopping point once it stopped, else every trial both
    /// ran (up to the most the rule runs).
    pub trials: u32,
    /// Where the rule stopped it (`None` while it has not fired).
    pub stop: Option<Stop>,
    /// The paired interval after those trials.
    pub difference: Interval,
    /// The anytime-valid p-value of "no difference" after them.
    pub p_value: f64,
}

/// Reads an arm against the first arm from their outcomes on trials 0, 1, ... in trial
/// order (both as long as either has run, aligned by trial): where the rule stops it,
/// if it does, and the paired interval there. A pure function of the outcomes, so that
/// the same episodes always stop at the same n.
pub fn read(first: &[bool], arm: &[bool], rule: &StopRule) -> Reading {
    let mut sequence = DifferenceSequence::new(rule.sequence, rule.difference_confidence);
    let n = first.len().min(arm.len()).min(rule.max_trials as usize);
    for (k, (&b, &o)) in first.iter().zip(arm).take(n).enumerate() {
        let difference = sequence.push(b, o);
        let trials = k as u32 + 1;
        if trials < rule.min_trials {
            continue;
        }
        let stop = if difference.side_of_zero() != 0 {
            Stop::Separated { difference }
        } else if (difference.hi - difference.lo) / 2.0 < rule.precision {
            Stop::Precise { difference, precision: rule.precision }
        } else {
            continue;
        };
        return Reading { trials, stop: Some(stop), difference, p_value: sequence.p_value() };
    }
    let stop = (n as u32 >= rule.max_trials).then_some(Stop::MaxTrials);
    Reading { trials: n as u32, stop, difference: sequence.interval(), p_value: sequence.p_value() }
}

/// Where an arm stops against the first arm ([`read`]): the number of trials it needs
/// and why, or `None` while the rule has not fired.
pub fn stop_point(first: &[bool], arm: &[bool], rule: &StopRule) -> Option<(u32, Stop)> {
    let reading = read(first, arm, rule);
    Some((reading.trials, reading.stop?))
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
    /// The confidence `vs_first` holds at on its own: the spec's, or less of the error
    /// budget when a family shares it (`None` for a first arm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vs_first_confidence: Option<f64>,
    /// The anytime-valid p-value of "no difference" to the arm it is compared with,
    /// from the e-process of the same bets (`None` for a first arm, and in records
    /// written before it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vs_first_p: Option<f64>,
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
            sequence: stopping.sequence,
            confidence: self.confidence,
            difference_confidence: 1.0 - (1.0 - self.confidence) / f64::from(self.family_size(round).max(1)),
            precision: stopping.precision.unwrap_or(0.0),
            min_trials: stopping.min_trials.unwrap_or(DEFAULT_MIN_TRIALS).min(max_trials),
            max_trials,
        })
    }

    /// The paired comparisons of round `round`: each evaluation in it of an arm that is
    /// not its own baseline, whether or not the rule stops it.
    pub fn comparisons(&self, round: u32) -> u32 {
        (0..self.arms.len() as u32).filter(|&a| self.evaluates(a, round) && self.baseline(a) != a).count()
            as u32
    }

    /// The comparisons whose intervals hold together with those of round `round` under
    /// `[stopping] family`: 1 with no family (each on its own), the round's, or the
    /// whole experiment's.
    pub fn family_size(&self, round: u32) -> u32 {
        match self.stopping.map(|s| s.family).unwrap_or_default() {
            Family::None => 1,
            Family::Round => self.comparisons(round),
            Family::Experiment => (0..=self.round_count()).map(|r| self.comparisons(r)).sum(),
        }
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
        let mut readings: BTreeMap<u32, Reading> = BTreeMap::new();
        for &arm in &arms {
            let base = spec.baseline(arm);
            if base != arm && spec.evaluates(base, round) {
                let reading = read(&theirs[&base], &mine[&arm], &rule);
                stops.extend(reading.stop.map(|s| (arm, (reading.trials, s))));
                readings.insert(arm, reading);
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
            let mut rate = RateSequence::new(rule.sequence, rule.confidence);
            mine.iter().take(trials as usize).for_each(|&s| {
                rate.push(s);
            });
            let base = spec.baseline(arm);
            // Its reading's interval is after the same trials; an arm the rule does not
            // stop has none.
            let versus = (base != arm).then(|| {
                if let Some(reading) = readings.get(&arm) {
                    return (reading.difference, reading.p_value);
                }
                let mut d = DifferenceSequence::new(rule.sequence, rule.difference_confidence);
                theirs[&base].iter().zip(mine).take(trials as usize).for_each(|(&b, &o)| {
                    d.push(b, o);
                });
                (d.interval(), d.p_value())
            });
            let against = (base != arm).then_some(base);
            let successes = mine.iter().take(trials as usize).filter(|&&s| s).count() as u32;
            all.insert(
                (arm, round),
                Anytime {
                    trials,
                    successes,
                    rate: rate.interval(),
                    vs_first: versus.map(|v| v.0),
                    against,
                    vs_first_confidence: against.map(|_| rule.difference_confidence),
                    vs_first_p: versus.map(|v| v.1),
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

    const EB: SequenceKind = SequenceKind::EmpiricalBernstein;
    const BETTING: SequenceKind = SequenceKind::Betting;

    /// Hand-computed first steps of PrPl-EB at confidence 0.9 (alpha 0.1):
    /// log(2 / 0.1) = 2.9957; t = 1: mean 0.5, variance 0.25, lambda = min(sqrt(2 *
    /// 2.9957 / (0.25 * 1 * ln 2)), 0.5) = 0.5; x = 1: v = 4 * 0.25 = 1, psi(0.5) =
    /// (ln 2 - 0.5) / 4 = 0.048287; center 1, radius (2.9957 + 0.048287) / 0.5 = 6.088:
    /// the interval is still [0, 1].
    #[test]
    fn the_first_outcome_settles_nothing() {
        let mut s = EmpiricalBernstein::new(0.9);
        assert_eq!(s.push(1.0), Interval { lo: 0.0, hi: 1.0 });
        assert_eq!(s.estimates.t, 1);
        let psi = (2f64.ln() - 0.5) / 4.0;
        assert!((s.sum_penalty - psi).abs() < 1e-12);
        assert!((s.sum_lambda - 0.5).abs() < 1e-12);
        let mut b = MeanSequence::new(BETTING, 0.9);
        assert_eq!((b.push(1.0), b.n()), (Interval { lo: 0.0, hi: 1.0 }, 1));
    }

    /// Hand-computed betting at confidence 0.9 (alpha 0.1: a gambler rejects at capital
    /// 10 / theta = 20). Bets: l_1 = sqrt(2 ln 20 / (0.25 * 1 * ln 2)) = 5.880; after a
    /// success the mean estimate is 0.75 and the variance (0.25 + 0.0625) / 2 = 0.15625,
    /// so l_2 = sqrt(2 ln 20 / (0.15625 * 2 * ln 3)) = 4.178. After two successes, for
    /// m above 0.5 / 4.178 = 0.1197 both bets are truncated at 0.5 / m, each factor is
    /// 1 + (0.5 / m)(1 - m) = (1 + m) / (2m), and K+ = ((1 + m) / (2m))^2 >= 20 exactly
    /// for m <= 1 / (2 sqrt 20 - 1) = 0.12588: candidates 0..=251 ((j + 0.5) / 2000 up
    /// to 0.12575) are rejected, 252 (0.12625) is not. K- never grows on successes (its
    /// factors are at most 1). So the interval is [0.12575, 1].
    #[test]
    fn betting_after_two_successes_by_hand() {
        let mut s = Betting::new(0.9);
        assert_eq!(s.push(1.0), Interval { lo: 0.0, hi: 1.0 }, "one success: 0.5 * 6.88 < 10 everywhere");
        let i = s.push(1.0);
        assert_eq!(s.run, 252..BETTING_GRID);
        assert_eq!(i, Interval { lo: 251.5 / 2000.0, hi: 1.0 });
        let k = |m: f64| ((1.0 + m) / (2.0 * m)).powi(2);
        let above = s.candidates.above[252];
        assert!((above - k(candidate(252))).abs() < 1e-12 && 0.5 * above < 10.0);
        // The same two outcomes as paired differences (other succeeds, base fails):
        // the difference's lower end is 2 * 0.12575 - 1.
        let mut d = DifferenceSequence::new(BETTING, 0.9);
        d.push(false, true);
        assert_eq!(d.push(false, true), Interval { lo: 2.0 * 251.5 / 2000.0 - 1.0, hi: 1.0 });
    }

    /// The e-process by hand at 90%. Betting, two pairs the other arm alone won (x = 1):
    /// bets 5.880 and 4.178, truncated at c / (1/2) = 1, so K+ = 1.5^2 = 2.25 and
    /// K- = 0.5^2 = 0.25; the hedged capital is 1.0 after one pair, 1.25 after two:
    /// p = 1 / 1.25 = 0.8. Empirical Bernstein, one such pair: bet 1/2, v = 4 (1 - 1/2)^2
    /// = 1, psi = (ln 2 - 1/2) / 4, so E+- = exp(+-1/4 - psi) average 0.9828 < 1: p = 1.
    #[test]
    fn the_anytime_p_value_by_hand() {
        let mut d = DifferenceSequence::new(BETTING, 0.9);
        d.push(false, true);
        assert!((d.p_value() - 1.0).abs() < 1e-12, "{}", d.p_value());
        d.push(false, true);
        assert!((d.p_value() - 0.8).abs() < 1e-12, "{}", d.p_value());
        let mut e = DifferenceSequence::new(EB, 0.9);
        e.push(false, true);
        let psi = (2f64.ln() - 0.5) / 4.0;
        let average = 0.5 * ((0.25 - psi).exp() + (-0.25 - psi).exp());
        assert!(average < 1.0 && (average - 0.98279).abs() < 1e-5, "{average}");
        assert_eq!(e.p_value(), 1.0);
    }

    /// The anytime p-value is valid and agrees with the interval: under no difference
    /// (20% of pairs discordant each way) it reaches 0.1 at some n of 2000 in under 10%
    /// of 2000 streams, for both sequences; and on streams with a difference, whenever
    /// the interval at 90% excludes 0 the p-value is at most 0.1.
    #[test]
    fn the_anytime_p_value_holds_its_level_and_follows_the_interval() {
        for kind in [EB, BETTING] {
            let rejected = (0..2000u64)
                .filter(|&k| {
                    let mut rng = Rng::new(derive_seed(91, k));
                    let mut d = DifferenceSequence::new(kind, 0.9);
                    for _ in 0..2000 {
                        let u = rng.next_f64();
                        d.push(u < 0.2, (0.2..0.4).contains(&u));
                    }
                    d.p_value() <= 0.1
                })
                .count();
            eprintln!("{kind:?}: p <= 0.1 under no difference in {rejected} of 2000 streams");
            assert!(rejected < 200, "{kind:?}: {rejected}");
            let mut rng = Rng::new(17);
            let mut separated = 0;
            for _ in 0..200 {
                let mut d = DifferenceSequence::new(kind, 0.9);
                for _ in 0..500 {
                    let i = d.push(rng.chance(0.5), rng.chance(0.62));
                    if i.side_of_zero() != 0 {
                        separated += 1;
                        assert!(d.p_value() <= 0.1, "{kind:?}: {i:?} with p {}", d.p_value());
                    }
                }
            }
            assert!(separated > 0, "{kind:?}: no stream separated, the check proves nothing");
        }
    }

    /// A difference separates from 0 exactly when its interval excludes 0: the grid has
    /// no candidate at 1/2, and the interval's ends are rejected candidates.
    #[test]
    fn a_betting_difference_separates_with_its_interval() {
        let rule = StopRule {
            sequence: BETTING,
            confidence: 0.9,
            difference_confidence: 0.9,
            precision: 0.0,
            min_trials: 1,
            max_trials: 400,
        };
        let mut rng = Rng::new(5);
        for _ in 0..50 {
            let base: Vec<bool> = (0..400).map(|_| rng.chance(0.5)).collect();
            let arm: Vec<bool> = (0..400).map(|_| rng.chance(0.7)).collect();
            let Some((n, Stop::Separated { difference })) = stop_point(&base, &arm, &rule) else { continue };
            let mut d = DifferenceSequence::new(BETTING, 0.9);
            let before: Vec<Interval> =
                base.iter().zip(&arm).take(n as usize).map(|(&b, &o)| d.push(b, o)).collect();
            assert_eq!(before.last(), Some(&difference));
            assert!(difference.lo > 0.0, "{difference:?}");
            assert!(
                before[..n as usize - 1].iter().all(|i| i.side_of_zero() == 0),
                "separated at n = {n} first"
            );
        }
    }

    /// The two streams that empty the grid (issue 46): a rate of 1 rejects every grid
    /// candidate at n = 23,962, tied pairs (every x = 1/2) at n = 11,979. Up to the
    /// trial limit the interval keeps the truth (1, and a difference of 0) and never
    /// widens; refined inside the last bracket, it goes on shrinking, to well under a
    /// grid cell (1/2000 of a rate, 1/1000 of a difference) by the limit. The other
    /// edges the same way: a rate of 0, and outcomes alternating (mean 1/2).
    #[test]
    fn an_emptied_grid_keeps_the_truth_and_shrinks_to_the_trial_limit() {
        let limit = crate::limits::TRIALS as usize;
        let mut rate = RateSequence::new(BETTING, 0.9);
        let mut pairs = DifferenceSequence::new(BETTING, 0.9);
        let mut zero = RateSequence::new(BETTING, 0.9);
        let mut alternating = RateSequence::new(BETTING, 0.9);
        let (mut last_rate, mut last_pairs) = (rate.interval(), pairs.interval());
        let (mut last_zero, mut last_alternating) = (zero.interval(), alternating.interval());
        let mut widths = Vec::new();
        for n in 1..=limit {
            let (r, d) = (rate.push(true), pairs.push(n % 2 == 0, n % 2 == 0));
            assert!(r.lo < 1.0 && r.hi == 1.0, "rate 1 at n = {n}: {r:?}");
            assert!(d.lo < 0.0 && 0.0 < d.hi, "tied pairs at n = {n}: {d:?}");
            assert!(r.lo >= last_rate.lo && d.lo >= last_pairs.lo && d.hi <= last_pairs.hi, "n = {n}");
            let (z, a) = (zero.push(false), alternating.push(n % 2 == 0));
            assert!(z.lo == 0.0 && 0.0 < z.hi && z.hi <= last_zero.hi, "rate 0 at n = {n}: {z:?}");
            assert!(a.lo < 0.5 && 0.5 < a.hi, "alternating at n = {n}: {a:?}");
            assert!(a.lo >= last_alternating.lo && a.hi <= last_alternating.hi, "alternating at n = {n}");
            (last_zero, last_alternating) = (z, a);
            (last_rate, last_pairs) = (r, d);
            if [23_961, 23_962, 11_978, 11_979, limit].contains(&n) {
                widths.push((n, r.hi - r.lo, d.hi - d.lo));
            }
        }
        eprintln!("(n, rate width, difference width): {widths:?}");
        let cell = 1.0 / BETTING_GRID as f64;
        assert!(last_rate.hi - last_rate.lo < 0.1 * cell, "{last_rate:?}");
        assert!(last_pairs.hi - last_pairs.lo < 0.1 * 2.0 * cell, "{last_pairs:?}");
        assert!(last_zero.hi < 0.1 * cell, "{last_zero:?}");
        eprintln!("rate 0 at the limit: {last_zero:?}; alternating: {last_alternating:?}");
    }

    /// A refinement's candidates replay the outcomes so far: their capitals are the
    /// ones they would have had from the first outcome on, so a refined sequence rejects
    /// exactly what a sequence that held those candidates from the start rejects.
    #[test]
    fn refined_candidates_replay_the_outcomes_bit_for_bit() {
        // A rate of 1 empties the grid at n = 23,962.
        let mut s = Betting::new(0.9);
        for _ in 0..30_000 {
            s.push(1.0);
        }
        assert!(s.candidates.m.len() == BETTING_REFINE, "the grid emptied and was refined: {:?}", s.interval);
        for j in s.run.clone() {
            let m = s.candidates.m[j];
            let mut fresh = Candidates::of(vec![m]);
            for &(x, lambda) in &s.history {
                fresh.bet(0..1, x, lambda);
            }
            assert_eq!(
                (fresh.above[0], fresh.below[0]),
                (s.candidates.above[j], s.candidates.below[j]),
                "m {m}"
            );
        }
        assert!(
            s.interval.lo <= s.candidates.m[s.run.start] && s.candidates.m[s.run.end - 1] <= s.interval.hi
        );
    }

    #[test]
    fn intervals_shrink_around_the_rate_and_never_widen() {
        for kind in [EB, BETTING] {
            let mut s = RateSequence::new(kind, 0.9);
            let mut last = s.interval();
            let mut rng = Rng::new(3);
            for _ in 0..5000 {
                let i = s.push(rng.chance(0.3));
                assert!(i.lo >= last.lo && i.hi <= last.hi, "{kind:?}: {i:?} after {last:?}");
                last = i;
            }
            assert!(last.lo < 0.3 && 0.3 < last.hi && last.hi - last.lo < 0.06, "{kind:?}: {last:?}");
        }
    }

    /// On the same outcomes the betting sequence is narrower than the empirical-Bernstein
    /// one where a stopping rule looks (the mean width over 200 streams at n = 50 and
    /// 100, for a rate and for paired differences with few and with many discordant
    /// pairs; the two come together as n grows, printed up to 1000), and it separates a
    /// 12-point gain sooner (PIP's on the quickstart: base 72%, 5% of base successes
    /// and 43% of base failures flip).
    #[test]
    fn betting_is_tighter_than_empirical_bernstein() {
        let width = |i: Interval| i.hi - i.lo;
        let checkpoints = [50, 100, 400, 1000];
        for (what, p_base, p_other) in
            [("rate 0.3", 0.3, 0.3), ("pairs 0.8 / 0.85", 0.8, 0.85), ("pairs 0.5 / 0.5", 0.5, 0.5)]
        {
            let mut sums = [[0.0; 4]; 2];
            for k in 0..200 {
                let mut rng = Rng::new(derive_seed(9, k));
                let stream: Vec<(bool, bool)> =
                    (0..1000).map(|_| (rng.chance(p_base), rng.chance(p_other))).collect();
                for (sum, kind) in sums.iter_mut().zip([EB, BETTING]) {
                    let mut rate = RateSequence::new(kind, 0.9);
                    let mut pairs = DifferenceSequence::new(kind, 0.9);
                    for (t, &(b, o)) in stream.iter().enumerate() {
                        let i = if what.starts_with("rate") { rate.push(o) } else { pairs.push(b, o) };
                        if let Some(slot) = checkpoints.iter().position(|&n| n == t + 1) {
                            sum[slot] += width(i);
                        }
                    }
                }
            }
            for (slot, n) in checkpoints.iter().enumerate() {
                let ratio = sums[1][slot] / sums[0][slot];
                eprintln!("{what}: betting width / empirical-Bernstein width at n = {n}: {ratio:.3}");
                assert!(*n > 100 || ratio < 0.95, "{what} at n = {n}: {ratio}");
            }
        }
        let rule = |sequence| StopRule {
            sequence,
            confidence: 0.9,
            difference_confidence: 0.9,
            precision: 0.0,
            min_trials: 1,
            max_trials: 1000,
        };
        let [eb, betting] = [EB, BETTING].map(|kind| {
            let trials: u32 = (0..200)
                .map(|k| {
                    let mut rng = Rng::new(derive_seed(10, k));
                    let base: Vec<bool> = (0..1000).map(|_| rng.chance(0.72)).collect();
                    let arm: Vec<bool> =
                        base.iter().map(|&b| b != rng.chance(if b { 0.05 } else { 0.43 })).collect();
                    stop_point(&base, &arm, &rule(kind)).expect("runs to its end").0
                })
                .sum();
            f64::from(trials) / 200.0
        });
        eprintln!(
            "a 12-point gain separates after {eb:.1} trials (empirical Bernstein), {betting:.1} (betting)"
        );
        assert!(betting < 0.8 * eb, "{betting} {eb}");
    }

    /// The rule fires on the first n where the paired interval excludes 0, never
    /// before `min_trials`, and otherwise at `max_trials`.
    #[test]
    fn the_stopping_rule_on_hand_made_outcomes() {
        let rule = StopRule {
            sequence: EB,
            confidence: 0.9,
            difference_confidence: 0.9,
            precision: 0.0,
            min_trials: 10,
            max_trials: 400,
        };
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
    /// sequences the interval covers the true rate at every n up to 2000 (betting: 1000),
    /// for rates
    /// from 0.02 to 0.9, and the paired difference for discordance from 5% to 60%.
    /// Peeking at the fixed-n interval after every trial does not: printed beside.
    #[test]
    fn coverage_holds_at_every_n_and_peeking_does_not() {
        let (sequences, n, confidence) = (10_000, 2000, 0.9);
        // Betting costs a pass over its live candidates per outcome: up to 1000 trials,
        // the most the paper's specs run.
        let steps = |kind: SequenceKind| if kind == BETTING { 1000 } else { n };
        for p in [0.02, 0.1, 0.3, 0.5, 0.9] {
            let [eb, betting] = [EB, BETTING].map(|kind| {
                share_always(sequences, |rng| {
                    let mut s = RateSequence::new(kind, confidence);
                    (0..steps(kind)).all(|_| {
                        let i = s.push(rng.chance(p));
                        i.lo <= p && p <= i.hi
                    })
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
                "rate {p}: covered at every n by empirical Bernstein in {eb:.4}, by betting in {betting:.4}, \
                 by Wilson peeked at every n in {peek:.4}"
            );
            assert!(eb >= 0.9 && betting >= 0.9, "rate {p}: {eb} {betting}");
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
            let [eb, betting] = [EB, BETTING].map(|kind| {
                share_always(sequences, |rng| {
                    let mut s = DifferenceSequence::new(kind, confidence);
                    (0..steps(kind)).all(|_| {
                        let (b, o) = draw(rng);
                        let i = s.push(b, o);
                        i.lo <= d && d <= i.hi
                    })
                })
            });
            let peek = share_always(sequences, |rng| {
                let mut pairs = Pairs { n: 0, only_other: 0, only_base: 0, both: 0 };
                (0..n).all(|_| {
                    let (b, o) = draw(rng);
                    pairs.n += 1;
                    pairs.only_other += u64::from(!b && o);
                    pairs.only_base += u64::from(b && !o);
                    pairs.both += u64::from(b && o);
                    let i = pairs.wald_interval(confidence);
                    // Before any discordant pair the Wald interval is a point: skip it.
                    pairs.only_other + pairs.only_base == 0 || (i.lo <= d && d <= i.hi)
                })
            });
            eprintln!(
                "difference {d:+} at discordance {q}: empirical Bernstein {eb:.4}, betting {betting:.4}, \
                 paired Wald peeked {peek:.4}"
            );
            assert!(eb >= 0.9 && betting >= 0.9, "q {q} d {d}: {eb} {betting}");
            assert!(peek < 0.9, "q {q} d {d}: peeking covered {peek}");
        }
    }

    /// A spec of `arms` arms, all improving, over `rounds` rounds, `trials` trials, with
    /// the anytime rule on `sequence` and `family`.
    fn family_spec(arms: usize, rounds: u32, trials: u32, sequence: SequenceKind, family: Family) -> Spec {
        let arms: String = (0..arms)
            .map(|a| {
                format!(
                    "[[arms]]\nname = \"a{a}\"\npolicy = \"p\"\nstrategy = {{ name = \"base\" }}\n\
                     improve = {{ recipe = \"bc\" }}\n"
                )
            })
            .collect();
        let text = format!(
            "name = \"f\"\ntask = \"peg-slot\"\ntrials = {trials}\n[policies]\np = \"sha256:{}\"\n\
             [rounds]\ncount = {}\nrollouts = 10\n[stopping]\nrule = \"anytime\"\nsequence = \"{}\"\n\
             family = \"{}\"\n{arms}",
            "0".repeat(64),
            rounds - 1,
            sequence.name(),
            family.name()
        );
        crate::spec::parse("f.toml", &text).unwrap()
    }

    /// Hand-counted families: 6 arms over 3 rounds make 5 comparisons a round; a round's
    /// family splits 10% over 5, the experiment's over 15. With only the first arm
    /// improving none of the later rounds has a comparison.
    #[test]
    fn a_family_splits_the_error_over_its_comparisons() {
        for (family, size) in [(Family::None, 1), (Family::Round, 5), (Family::Experiment, 15)] {
            let spec = family_spec(6, 3, 100, BETTING, family);
            for round in 0..3 {
                assert_eq!((spec.comparisons(round), spec.family_size(round)), (5, size), "{family:?}");
                let rule = spec.stop_rule(round).unwrap();
                assert!((rule.difference_confidence - (1.0 - 0.1 / f64::from(size))).abs() < 1e-15);
                assert_eq!((rule.confidence, rule.sequence), (0.9, BETTING));
            }
        }
        // The 4-arm spec with rounds: round 1 holds one comparison (better against base's
        // round 0), so the experiment's family has 4.
        let mut rounds = spec(200, true);
        rounds.stopping =
            Some(crate::spec::StoppingSpec { family: Family::Experiment, ..rounds.stopping.unwrap() });
        assert_eq!((rounds.comparisons(0), rounds.comparisons(1), rounds.family_size(0)), (3, 1, 4));
        // evaluate() puts the family's level on every comparison.
        let all = evaluate(&rounds, &outcomes(&rounds, 0, 50));
        assert_eq!(all[&(3, 0)].vs_first_confidence, Some(1.0 - 0.1 / 4.0));
        assert_eq!(all[&(0, 0)].vs_first_confidence, None);
    }

    /// The family-wise guarantee, by simulation of 10,000 whole experiments: 6 arms (the
    /// first and five compared with it) over 3 rounds, 500 trials, the anytime rule with
    /// the experiment's family. Each arm's trials are paired with the first arm's (base
    /// succeeds on 70%; an arm differs from base on about 14% of the trials). With every
    /// arm equal to base, no comparison may separate; with two arms 2 points above and
    /// below, none may separate with the wrong sign: in at most 10% of the experiments for
    /// both sequences, and all 15 intervals cover their truth together in at least 90%.
    /// Without the family the same experiments err far more often (printed).
    #[test]
    fn a_family_holds_together_under_the_stopping_rule() {
        let (experiments, trials) = (10_000u64, 500u32);
        for differences in [[0.0; 5], [0.02, -0.02, 0.0, 0.0, 0.0]] {
            for sequence in [EB, BETTING] {
                let mut line = Vec::new();
                for family in [Family::None, Family::Experiment] {
                    let spec = family_spec(6, 3, trials, sequence, family);
                    let rules: Vec<StopRule> = (0..3).map(|r| spec.stop_rule(r).unwrap()).collect();
                    let run = |k: u64| {
                        let mut rng = Rng::new(derive_seed(31, k));
                        let (mut wrong, mut covered) = (false, true);
                        for rule in &rules {
                            let base: Vec<bool> = (0..trials).map(|_| rng.chance(0.7)).collect();
                            for &d in &differences {
                                // Flip a base success with 0.1, a failure with (0.07 + d) / 0.3.
                                let arm: Vec<bool> = base
                                    .iter()
                                    .map(|&b| b != rng.chance(if b { 0.1 } else { (0.07 + d) / 0.3 }))
                                    .collect();
                                let interval = read(&base, &arm, rule).difference;
                                let sign = interval.side_of_zero();
                                wrong |= sign != 0 && f64::from(sign) * d <= 0.0;
                                covered &= interval.lo <= d && d <= interval.hi;
                            }
                        }
                        (wrong, covered)
                    };
                    let (wrong, covered) = (0..experiments)
                        .map(run)
                        .fold((0u64, 0u64), |(w, c), (x, y)| (w + u64::from(x), c + u64::from(y)));
                    let (error, coverage) =
                        (wrong as f64 / experiments as f64, covered as f64 / experiments as f64);
                    line.push(format!(
                        "family {}: family-wise error {error:.4}, all covered {coverage:.4}",
                        family.name()
                    ));
                    if family == Family::Experiment {
                        assert!(
                            error <= 0.1 && coverage >= 0.9,
                            "{differences:?} {sequence:?}: {error} {coverage}"
                        );
                    }
                }
                eprintln!("differences {differences:?}, {}: {}", sequence.name(), line.join("; "));
            }
        }
    }
}
