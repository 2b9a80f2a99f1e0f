//! Statistics for success rates: Wilson score intervals, the exact McNemar test for
//! paired episodes (the arms share initial states) and an interval for the paired
//! difference. Checked against published and hand-computed values.

/// A two-sided interval `[lo, hi]`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    /// Which side of 0 the whole interval lies on: 1 above, -1 below, 0 when it holds
    /// 0 (a difference whose sign the interval does not settle).
    pub fn side_of_zero(&self) -> i8 {
        if self.lo > 0.0 {
            1
        } else if self.hi < 0.0 {
            -1
        } else {
            0
        }
    }
}

/// The standard normal quantile (Acklam's rational approximation, relative error
/// under 1.2e-9).
pub fn normal_quantile(p: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0, "quantile of p = {p}");
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.38357751867269e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [7.784695709041462e-3, 3.224671290700398e-1, 2.445134137142996, 3.754408661907416];
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// z for a two-sided interval at `confidence` (0.9 gives 1.6449).
pub fn z_two_sided(confidence: f64) -> f64 {
    normal_quantile(0.5 + confidence / 2.0)
}

/// The Wilson score interval for `successes` out of `n` at `confidence`
/// (`[0, 1]` when `n` is 0).
pub fn wilson(successes: u64, n: u64, confidence: f64) -> Interval {
    if n == 0 {
        return Interval { lo: 0.0, hi: 1.0 };
    }
    let (k, n) = (successes as f64, n as f64);
    let z = z_two_sided(confidence);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    Interval { lo: (centre - half).max(0.0), hi: (centre + half).min(1.0) }
}

/// The Clopper-Pearson ("exact") interval: the beta quantiles
/// `B(alpha/2; k, n - k + 1)` and `B(1 - alpha/2; k + 1, n - k)`.
pub fn clopper_pearson(successes: u64, n: u64, confidence: f64) -> Interval {
    if n == 0 {
        return Interval { lo: 0.0, hi: 1.0 };
    }
    let (k, nf) = (successes as f64, n as f64);
    let alpha = 1.0 - confidence;
    let lo = if successes == 0 { 0.0 } else { beta_quantile(alpha / 2.0, k, nf - k + 1.0) };
    let hi = if successes >= n { 1.0 } else { beta_quantile(1.0 - alpha / 2.0, k + 1.0, nf - k) };
    Interval { lo, hi }
}

/// ln Gamma(x) for x > 0 (Lanczos, g = 7, 9 terms; ~1e-15 relative).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.5203681218851,
        -1259.1392167224028,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507343278686905,
        -0.13857109526572012,
        9.984_369_578_019_572e-6,
        1.5056327351493116e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + 7.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The regularised incomplete beta function I_x(a, b) (continued fraction, Lentz).
pub fn incomplete_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front = (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - incomplete_beta(1.0 - x, b, a);
    }
    let tiny = 1e-300;
    let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
    d = if d.abs() < tiny { tiny } else { d };
    d = 1.0 / d;
    let mut f = d;
    for m in 1..500 {
        let m = f64::from(m);
        for numerator in [
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0)),
        ] {
            d = 1.0 + numerator * d;
            d = if d.abs() < tiny { tiny } else { d };
            c = 1.0 + numerator / c;
            c = if c.abs() < tiny { tiny } else { c };
            d = 1.0 / d;
            f *= c * d;
        }
        if (c * d - 1.0).abs() < 1e-15 {
            break;
        }
    }
    front * f / a
}

/// The `p` quantile of Beta(a, b), by bisection on [`incomplete_beta`].
fn beta_quantile(p: f64, a: f64, b: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if incomplete_beta(mid, a, b) < p { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

/// Which interval a paired difference of success rates gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PairedInterval {
    /// Newcombe's (1998) method 10: the Wilson intervals of the two rates combined
    /// with the (continuity-corrected) correlation of the pairs. Keeps its width when
    /// there are few or no discordant pairs.
    #[default]
    Newcombe,
    /// `d +- z se`: zero width with no discordant pairs, undercovers with few.
    Wald,
}

impl PairedInterval {
    pub fn name(self) -> &'static str {
        match self {
            PairedInterval::Newcombe => "Newcombe",
            PairedInterval::Wald => "Wald",
        }
    }

    pub fn is_default(&self) -> bool {
        *self == PairedInterval::default()
    }

    /// What a record written before the choice existed holds: Wald's.
    pub fn recorded_before() -> PairedInterval {
        PairedInterval::Wald
    }
}

/// Paired binary outcomes of two arms over the same trials.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Pairs {
    pub n: u64,
    /// Trials the other arm won and the base lost.
    pub only_other: u64,
    /// Trials the base won and the other arm lost.
    pub only_base: u64,
    /// Trials both arms won.
    #[serde(default)]
    pub both: u64,
}

impl Pairs {
    /// Counts from outcomes aligned by trial.
    pub fn of(base: &[bool], other: &[bool]) -> Pairs {
        assert_eq!(base.len(), other.len(), "paired outcomes");
        let only_other = base.iter().zip(other).filter(|&(b, o)| !b && *o).count() as u64;
        let only_base = base.iter().zip(other).filter(|&(b, o)| *b && !o).count() as u64;
        let both = base.iter().zip(other).filter(|&(b, o)| *b && *o).count() as u64;
        Pairs { n: base.len() as u64, only_other, only_base, both }
    }

    /// Success rate of the other arm minus the base's.
    pub fn difference(&self) -> f64 {
        if self.n == 0 { 0.0 } else { (self.only_other as f64 - self.only_base as f64) / self.n as f64 }
    }

    /// The interval `kind` for the difference at `confidence` (`[-1, 1]` with no pairs).
    pub fn difference_interval(&self, kind: PairedInterval, confidence: f64) -> Interval {
        match kind {
            PairedInterval::Newcombe => self.newcombe_interval(confidence),
            PairedInterval::Wald => self.wald_interval(confidence),
        }
    }

    /// Newcombe's (1998, Statistics in Medicine 17:2635) method 10. With the cells
    /// e (both won), f (only the other arm), g (only the base), h (neither), the rates
    /// p1 = (e + f)/n (other) and p2 = (e + g)/n (base) and their Wilson intervals
    /// (l1, u1) and (l2, u2), and the correlation phi of the 2x2 table, corrected
    /// towards 0 by n/2 when positive:
    /// `L = d - sqrt((p1 - l1)^2 - 2 phi (p1 - l1)(u2 - p2) + (u2 - p2)^2)`,
    /// `U = d + sqrt((u1 - p1)^2 - 2 phi (u1 - p1)(p2 - l2) + (p2 - l2)^2)`.
    pub fn newcombe_interval(&self, confidence: f64) -> Interval {
        if self.n == 0 {
            return Interval { lo: -1.0, hi: 1.0 };
        }
        let (e, f, g) = (self.both, self.only_other, self.only_base);
        let h = self.n - e - f - g;
        let nf = self.n as f64;
        let (p1, p2) = ((e + f) as f64 / nf, (e + g) as f64 / nf);
        let first = wilson(e + f, self.n, confidence);
        let second = wilson(e + g, self.n, confidence);
        let margins = [e + f, g + h, e + g, f + h].map(|m| m as f64);
        let denominator = margins.iter().product::<f64>().sqrt();
        let a = e as f64 * h as f64 - f as f64 * g as f64;
        let phi = if denominator == 0.0 {
            0.0
        } else if a > nf / 2.0 {
            (a - nf / 2.0) / denominator
        } else if a >= 0.0 {
            0.0
        } else {
            a / denominator
        };
        let spread = |x: f64, y: f64| (x * x - 2.0 * phi * x * y + y * y).max(0.0).sqrt();
        let d = p1 - p2;
        Interval {
            lo: (d - spread(p1 - first.lo, second.hi - p2)).max(-1.0),
            hi: (d + spread(first.hi - p1, p2 - second.lo)).min(1.0),
        }
    }

    /// The Wald interval for the paired difference:
    /// `d +- z sqrt((b + c) - (b - c)^2 / n) / n`, clipped to [-1, 1].
    pub fn wald_interval(&self, confidence: f64) -> Interval {
        if self.n == 0 {
            return Interval { lo: -1.0, hi: 1.0 };
        }
        let (b, c, n) = (self.only_other as f64, self.only_base as f64, self.n as f64);
        let d = (b - c) / n;
        let se = ((b + c) - (b - c) * (b - c) / n).max(0.0).sqrt() / n;
        let z = z_two_sided(confidence);
        Interval { lo: (d - z * se).max(-1.0), hi: (d + z * se).min(1.0) }
    }

    /// The exact McNemar test: two-sided binomial test of the discordant pairs against
    /// p = 1/2; 1 when there are none.
    pub fn mcnemar_p(&self) -> f64 {
        binomial_two_sided_half(self.only_other + self.only_base, self.only_other.min(self.only_base))
    }
}

/// `min(1, 2 P(X <= k))` for X ~ Binomial(n, 1/2), summed in log space so that large
/// `n` does not underflow.
fn binomial_two_sided_half(n: u64, k: u64) -> f64 {
    if n == 0 {
        return 1.0;
    }
    let mut log_pmf = -(n as f64) * std::f64::consts::LN_2;
    let mut terms = vec![log_pmf];
    for i in 1..=k {
        log_pmf += ((n - i + 1) as f64).ln() - (i as f64).ln();
        terms.push(log_pmf);
    }
    let max = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let cdf = max.exp() * terms.iter().map(|t| (t - max).exp()).sum::<f64>();
    (2.0 * cdf).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_side_of_zero_an_interval_settles() {
        assert_eq!(Interval { lo: 0.01, hi: 0.2 }.side_of_zero(), 1);
        assert_eq!(Interval { lo: -0.3, hi: -0.01 }.side_of_zero(), -1);
        assert_eq!(Interval { lo: -0.1, hi: 0.1 }.side_of_zero(), 0);
        assert_eq!(Interval { lo: 0.0, hi: 0.1 }.side_of_zero(), 0);
    }

    fn close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() < tol, "{a} vs {b}");
    }

    #[test]
    fn normal_quantiles() {
        close(z_two_sided(0.90), 1.644854, 1e-6);
        close(z_two_sided(0.95), 1.959964, 1e-6);
        close(normal_quantile(0.001), -3.090232, 1e-6);
        close(normal_quantile(0.5), 0.0, 1e-12);
    }

    /// Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson),
    /// 95%: 81/263 -> 0.2553-0.3662; 15/148 -> 0.0624-0.1605; 0/20 -> 0-0.1611;
    /// 1/29 -> 0.0061-0.1718.
    #[test]
    fn wilson_matches_newcombe() {
        for (k, n, lo, hi) in [
            (81, 263, 0.2553, 0.3662),
            (15, 148, 0.0624, 0.1605),
            (0, 20, 0.0, 0.1611),
            (1, 29, 0.0061, 0.1718),
        ] {
            let i = wilson(k, n, 0.95);
            close(i.lo, lo, 6e-5);
            close(i.hi, hi, 6e-5);
        }
        assert_eq!(wilson(0, 0, 0.9), Interval { lo: 0.0, hi: 1.0 });
        // 90% is narrower than 95%.
        let (w90, w95) = (wilson(50, 100, 0.9), wilson(50, 100, 0.95));
        assert!(w90.lo > w95.lo && w90.hi < w95.hi);
    }

    /// Closed forms: 0/n has upper bound 1 - (alpha/2)^(1/n), n/n lower bound
    /// (alpha/2)^(1/n); 5/10 at 95% is [0.187086, 0.812914] (symmetric).
    #[test]
    fn clopper_pearson_reference_values() {
        let i = clopper_pearson(0, 20, 0.95);
        assert_eq!(i.lo, 0.0);
        close(i.hi, 1.0 - 0.025f64.powf(1.0 / 20.0), 1e-9);
        close(clopper_pearson(20, 20, 0.95).lo, 0.025f64.powf(1.0 / 20.0), 1e-9);
        let i = clopper_pearson(5, 10, 0.95);
        close(i.lo, 0.187086, 1e-6);
        close(i.hi, 0.812914, 1e-6);
        // Exact intervals are wider than Wilson's.
        let (cp, w) = (clopper_pearson(30, 100, 0.9), wilson(30, 100, 0.9));
        assert!(cp.lo < w.lo && cp.hi > w.hi);
        close(incomplete_beta(0.5, 2.0, 2.0), 0.5, 1e-12);
        // I_x(1, 1) = x; I_x(2, 1) = x^2.
        close(incomplete_beta(0.3, 1.0, 1.0), 0.3, 1e-12);
        close(incomplete_beta(0.3, 2.0, 1.0), 0.09, 1e-12);
    }

    /// b = 8 trials only the other arm won, c = 2 only the base: two-sided exact
    /// p = 2 (1 + 10 + 45) / 1024 = 0.109375.
    #[test]
    fn mcnemar_by_hand() {
        let base = [true, true, false, false, false, false, false, false, false, false, false, true];
        let other = [false, false, true, true, true, true, true, true, true, true, false, true];
        let pairs = Pairs::of(&base, &other);
        assert_eq!(pairs, Pairs { n: 12, only_other: 8, only_base: 2, both: 1 });
        close(pairs.mcnemar_p(), 0.109375, 1e-12);
        close(pairs.difference(), 0.5, 1e-12);
        assert_eq!(Pairs { n: 5, only_other: 0, only_base: 0, both: 0 }.mcnemar_p(), 1.0);
        // Equal discordant counts: p = 1.
        assert_eq!(Pairs { n: 10, only_other: 3, only_base: 3, both: 0 }.mcnemar_p(), 1.0);
        // Large n does not underflow: 600 vs 400 of 1000 discordant is very significant.
        let p = Pairs { n: 1000, only_other: 600, only_base: 400, both: 0 }.mcnemar_p();
        assert!(p > 0.0 && p < 1e-9, "{p}");
    }

    /// b = 8, c = 2, n = 12: d = 0.5, se = sqrt(10 - 36/12)/12 = sqrt(7)/12 = 0.220479;
    /// at 90%: 0.5 +- 1.644854 * 0.220479 = [0.137344, 0.862656].
    #[test]
    fn paired_difference_interval_by_hand() {
        let i = Pairs { n: 12, only_other: 8, only_base: 2, both: 1 }.wald_interval(0.9);
        close(i.lo, 0.137344, 1e-6);
        close(i.hi, 0.862656, 1e-6);
    }

    /// Newcombe (1998), Table III, method 10 at 95%, to the printed 4 digits: cells
    /// (e both, f first only, g second only, h neither) with the first arm as "other".
    #[test]
    fn newcombe_reproduces_the_published_examples() {
        // (e, f, g, h) -> (lo, hi)
        let cases: [([u64; 4], [f64; 2]); 6] = [
            ([36, 12, 2, 0], [0.0569, 0.3404]),
            ([20, 12, 2, 16], [0.0562, 0.3292]),
            ([2, 97, 1, 0], [0.8721, 0.9854]),
            ([0, 29, 1, 0], [0.6666, 0.9882]),
            ([2, 98, 0, 0], [0.9178, 0.9945]),
            ([54, 0, 0, 0], [-0.0664, 0.0664]),
        ];
        for ([e, f, g, h], [lo, hi]) in cases {
            let pairs = Pairs { n: e + f + g + h, only_other: f, only_base: g, both: e };
            let i = pairs.difference_interval(PairedInterval::Newcombe, 0.95);
            assert_eq!(
                (format!("{:.4}", i.lo), format!("{:.4}", i.hi)),
                (format!("{lo:.4}"), format!("{hi:.4}")),
                "{e} {f} {g} {h}"
            );
        }
    }

    /// 200 trials both arms failed (or both won): Wald says [0, 0], Newcombe keeps a
    /// width of about the Wilson interval of 0 of 200 on each side (1.3 points at 90%).
    #[test]
    fn all_ties_keep_a_width() {
        for both in [0, 200] {
            let ties = Pairs { n: 200, only_other: 0, only_base: 0, both };
            let w = ties.difference_interval(PairedInterval::Wald, 0.9);
            assert_eq!((w.lo, w.hi), (0.0, 0.0));
            let i = ties.difference_interval(PairedInterval::Newcombe, 0.9);
            let wilson_hi = wilson(0, 200, 0.9).hi;
            close(i.hi, wilson_hi, 1e-12);
            close(i.lo, -wilson_hi, 1e-12);
            assert!(i.hi > 0.013 && i.hi < 0.014, "{i:?}");
        }
        // One discordant pair: Wald's interval is narrower than Newcombe's.
        let one = Pairs { n: 200, only_other: 1, only_base: 0, both: 0 };
        let (w, n) = (one.wald_interval(0.9), one.newcombe_interval(0.9));
        assert!(n.lo < w.lo && n.hi > w.hi, "{w:?} {n:?}");
        assert_eq!(
            Pairs { n: 0, only_other: 0, only_base: 0, both: 0 }.newcombe_interval(0.9),
            Interval { lo: -1.0, hi: 1.0 }
        );
    }
}
