//! The Laplace distribution of the policy head (the paper's PAC policies): reference
//! formulas in f64, against which the tensor versions are tested.

/// Negative log-likelihood of `a` under Laplace(loc, b = exp(log_scale)):
/// |a - loc| / b + ln(2 b). Minimising it is an L1 regression weighted by 1/b.
pub fn nll(a: f64, loc: f64, log_scale: f64) -> f64 {
    let b = log_scale.exp();
    (a - loc).abs() / b + (2.0 * b).ln()
}

/// KL(Laplace(loc_p, b_p) || Laplace(loc_q, b_q)) in closed form:
/// ln(b_q / b_p) + |loc_p - loc_q| / b_q + (b_p / b_q) exp(-|loc_p - loc_q| / b_p) - 1.
pub fn kl(loc_p: f64, log_scale_p: f64, loc_q: f64, log_scale_q: f64) -> f64 {
    let (bp, bq) = (log_scale_p.exp(), log_scale_q.exp());
    let d = (loc_p - loc_q).abs();
    (bq / bp).ln() + d / bq + (bp / bq) * (-d / bp).exp() - 1.0
}

/// Variance of Laplace(loc, b): 2 b^2.
pub fn variance(log_scale: f64) -> f64 {
    2.0 * (2.0 * log_scale).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nll_by_hand() {
        // b = 1: |0.5| + ln 2.
        assert!((nll(0.5, 0.0, 0.0) - (0.5 + 2f64.ln())).abs() < 1e-15);
        // b = e^-1: 0.2 / e^-1 + ln(2 e^-1) = 0.2 e + ln 2 - 1.
        let want = 0.2 * std::f64::consts::E + 2f64.ln() - 1.0;
        assert!((nll(1.2, 1.0, -1.0) - want).abs() < 1e-12);
    }

    #[test]
    fn kl_is_zero_for_equal_and_positive_otherwise() {
        assert!(kl(0.3, -0.5, 0.3, -0.5).abs() < 1e-15);
        // Same scale b = 1, locations 1 apart: 0 + 1 + e^-1 - 1 = e^-1.
        assert!((kl(0.0, 0.0, 1.0, 0.0) - (-1f64).exp()).abs() < 1e-15);
        // Same location, b_p = 1, b_q = 2: ln 2 + 0 + 1/2 - 1.
        assert!((kl(0.0, 0.0, 0.0, 2f64.ln()) - (2f64.ln() - 0.5)).abs() < 1e-15);
        assert!(kl(0.0, 0.0, 0.1, 0.2) > 0.0);
    }

    #[test]
    fn variance_by_hand() {
        assert!((variance(0.0) - 2.0).abs() < 1e-15);
        assert!((variance(2f64.ln()) - 8.0).abs() < 1e-12);
    }
}
