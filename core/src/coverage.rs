//! The exact coverage of a paired difference interval at a fixed n: every 2x2 table of
//! n paired trials, weighted by its multinomial probability, counted when its interval
//! holds the true difference. No Monte Carlo error, so two intervals compare on the
//! same footing at the edges that matter (few or no discordant pairs). What
//! `flywheel bench coverage` prints.

use crate::stats::{PairedInterval, Pairs};

/// Two arms' paired outcomes: each arm's success rate and the correlation of the two
/// outcomes on a trial.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairedCase {
    pub p_base: f64,
    pub p_other: f64,
    pub correlation: f64,
}

impl PairedCase {
    /// The probabilities of the four cells (both won, only other, only base, neither),
    /// or why the case is impossible.
    pub fn cells(&self) -> Result<[f64; 4], String> {
        let (b, o, r) = (self.p_base, self.p_other, self.correlation);
        if !((0.0..=1.0).contains(&b) && (0.0..=1.0).contains(&o) && (-1.0..=1.0).contains(&r)) {
            return Err(format!("rates {b}, {o} and correlation {r} must be in [0, 1], [0, 1], [-1, 1]"));
        }
        let both = b * o + r * (b * (1.0 - b) * o * (1.0 - o)).sqrt();
        let cells = [both, o - both, b - both, 1.0 - b - o + both];
        if cells.iter().any(|&c| c < -1e-12) {
            return Err(format!("no two outcomes of rates {b} and {o} have correlation {r}"));
        }
        Ok(cells.map(|c| c.max(0.0)))
    }

    pub fn difference(&self) -> f64 {
        self.p_other - self.p_base
    }
}

/// What the exact enumeration gives for one interval at one n.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coverage {
    /// The probability that the interval holds the true difference.
    pub coverage: f64,
    /// The probability of no discordant pair at all.
    pub no_discordant: f64,
    /// The expected width of the interval.
    pub mean_width: f64,
    /// The probability of all the tables enumerated: 1 up to rounding.
    pub total: f64,
}

/// `ln n!` for 0..=n.
fn ln_factorials(n: u64) -> Vec<f64> {
    let mut out = vec![0.0; n as usize + 1];
    for k in 1..=n as usize {
        out[k] = out[k - 1] + (k as f64).ln();
    }
    out
}

/// The exact coverage of `kind` at `confidence` over n trials of `case`.
pub fn exact(kind: PairedInterval, case: PairedCase, n: u64, confidence: f64) -> Result<Coverage, String> {
    let probs = case.cells()?;
    let ln_p = probs.map(|p| if p > 0.0 { p.ln() } else { f64::NEG_INFINITY });
    let ln_fact = ln_factorials(n);
    let truth = case.difference();
    let (mut coverage, mut no_discordant, mut width, mut total) = (0.0, 0.0, 0.0, 0.0);
    for e in 0..=n {
        for f in 0..=n - e {
            for g in 0..=n - e - f {
                let h = n - e - f - g;
                let counts = [e, f, g, h];
                // A cell of probability 0 with a count is impossible (0 * -inf is NaN).
                if counts.iter().zip(&probs).any(|(&c, &p)| c > 0 && p == 0.0) {
                    continue;
                }
                let ln_weight = ln_fact[n as usize]
                    + counts
                        .iter()
                        .zip(&ln_p)
                        .map(|(&c, &lp)| if c == 0 { 0.0 } else { c as f64 * lp - ln_fact[c as usize] })
                        .sum::<f64>();
                let weight = ln_weight.exp();
                if weight == 0.0 {
                    continue;
                }
                let i =
                    Pairs { n, only_other: f, only_base: g, both: e }.difference_interval(kind, confidence);
                // A bound within rounding of the truth holds it: an interval computed in
                // floating point must not lose coverage to the last bit.
                let tolerance = 1e-12;
                if i.lo - tolerance <= truth && truth <= i.hi + tolerance {
                    coverage += weight;
                }
                if f + g == 0 {
                    no_discordant += weight;
                }
                width += weight * (i.hi - i.lo);
                total += weight;
            }
        }
    }
    Ok(Coverage { coverage, no_discordant, mean_width: width, total })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() <= tol, "{a} vs {b}");
    }

    /// One trial: every Wald interval is a point (se = 0), so it holds the truth 0 only
    /// on a tie: P(both) + P(neither) = 0.25 + 0.25 for two independent fair coins.
    /// Newcombe's on one trial is wide enough to hold 0 whatever happens.
    #[test]
    fn one_trial_by_hand() {
        let fair = PairedCase { p_base: 0.5, p_other: 0.5, correlation: 0.0 };
        assert_eq!(fair.cells().unwrap(), [0.25, 0.25, 0.25, 0.25]);
        let wald = exact(PairedInterval::Wald, fair, 1, 0.9).unwrap();
        close(wald.coverage, 0.5, 1e-12);
        close(wald.no_discordant, 0.5, 1e-12);
        close(wald.mean_width, 0.0, 1e-12);
        let newcombe = exact(PairedInterval::Newcombe, fair, 1, 0.9).unwrap();
        close(newcombe.coverage, 1.0, 1e-12);
    }

    /// The weights of all tables sum to 1 (n = 30, an asymmetric case): with a
    /// correlation of 1 and equal rates every trial ties, and both intervals hold 0.
    #[test]
    fn the_tables_weigh_one_and_perfect_correlation_ties() {
        let case = PairedCase { p_base: 0.3, p_other: 0.7, correlation: 0.2 };
        close(exact(PairedInterval::Newcombe, case, 30, 0.9).unwrap().total, 1.0, 1e-9);
        let tied = PairedCase { p_base: 0.4, p_other: 0.4, correlation: 1.0 };
        assert_eq!(tied.cells().unwrap()[1..3], [0.0, 0.0]);
        for kind in [PairedInterval::Wald, PairedInterval::Newcombe] {
            let c = exact(kind, tied, 30, 0.9).unwrap();
            close(c.coverage, 1.0, 1e-12);
            close(c.no_discordant, 1.0, 1e-12);
        }
        assert!(PairedCase { p_base: 0.1, p_other: 0.9, correlation: 0.9 }.cells().is_err());
    }

    /// Rare events of unequal rates (2% and 5%, independent, 50 trials; the same in
    /// tests/peers/newcombe_coverage.py): Wald's interval is a point whenever nothing
    /// is discordant (3% of runs) and too narrow when little is, and covers 85.9%;
    /// Newcombe's holds the level (95.9%). Equal rates with a correlation of 0.95: most
    /// runs have no discordant pair (44.6%), where Wald's [0, 0] holds the true 0.
    #[test]
    fn few_discordant_pairs_undercover_with_wald_only() {
        let rare = PairedCase { p_base: 0.02, p_other: 0.05, correlation: 0.0 };
        let wald = exact(PairedInterval::Wald, rare, 50, 0.9).unwrap();
        let newcombe = exact(PairedInterval::Newcombe, rare, 50, 0.9).unwrap();
        close(wald.no_discordant, 0.03, 0.005);
        close(wald.coverage, 0.859, 0.0005);
        close(newcombe.coverage, 0.959, 0.0005);
        let tied = PairedCase { p_base: 0.2, p_other: 0.2, correlation: 0.95 };
        let wald = exact(PairedInterval::Wald, tied, 50, 0.9).unwrap();
        close(wald.no_discordant, 0.446, 0.0005);
        close(wald.coverage, 0.990, 0.0005);
    }
}
