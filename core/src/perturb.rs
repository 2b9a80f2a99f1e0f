//! Pause-induced perturbations (paper, Sec. IV-B): on detected idling, execute
//! `a = sigma * s_joints_t + (1 - sigma) * s_joints_0`, a step from the current joints
//! towards the initial ones, instead of the policy's action.

/// Why PIP parameters are unusable.
#[derive(Debug, Clone, PartialEq)]
pub enum PipError {
    Sigma(f64),
    Steps(u32),
}

impl std::fmt::Display for PipError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PipError::Sigma(s) => write!(f, "sigma {s} is outside [0, 1] (paper: 0.6, useful 0.6-1.0)"),
            PipError::Steps(n) => write!(f, "perturbation steps {n}: expected at least 1"),
        }
    }
}

impl std::error::Error for PipError {}

/// Validated PIP parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pip {
    sigma: f64,
    steps: u32,
}

impl Pip {
    /// `sigma` weights the current joints (1: no perturbation); `steps` is how many
    /// control steps the perturbed action replaces the policy's.
    pub fn new(sigma: f64, steps: u32) -> Result<Pip, PipError> {
        if !(0.0..=1.0).contains(&sigma) {
            return Err(PipError::Sigma(sigma));
        }
        if steps == 0 {
            return Err(PipError::Steps(steps));
        }
        Ok(Pip { sigma, steps })
    }

    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// The perturbed action for joints `current`, with `initial` the joints at reset.
    pub fn action(&self, current: &[f64], initial: &[f64], out: &mut [f64]) {
        for ((o, &c), &i) in out.iter_mut().zip(current).zip(initial) {
            *o = self.sigma * c + (1.0 - self.sigma) * i;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn by_hand() {
        let mut out = [0.0; 2];
        Pip::new(0.6, 1).unwrap().action(&[1.0, -2.0], &[0.0, 3.0], &mut out);
        // 0.6 * 1 + 0.4 * 0 = 0.6 and 0.6 * -2 + 0.4 * 3 = 0.
        assert!((out[0] - 0.6).abs() < 1e-15 && out[1].abs() < 1e-15, "{out:?}");
    }

    #[test]
    fn sigma_one_is_a_no_op_and_zero_returns_home() {
        let (current, initial) = ([0.3, 0.7, -1.1], [0.0, 1.0, 2.0]);
        let mut out = [0.0; 3];
        Pip::new(1.0, 1).unwrap().action(&current, &initial, &mut out);
        assert_eq!(out, current);
        Pip::new(0.0, 1).unwrap().action(&current, &initial, &mut out);
        assert_eq!(out, initial);
    }

    /// Applied repeatedly (each action reached), the joints approach s_0 monotonically:
    /// the distance shrinks by the factor sigma every time.
    #[test]
    fn repeated_perturbation_moves_monotonically_towards_the_start() {
        let pip = Pip::new(0.6, 10).unwrap();
        let initial = [0.0, 1.0];
        let mut joints = [2.0, -1.0];
        let mut last = crate::dataset::l2(&joints, &initial);
        for _ in 0..10 {
            let mut next = [0.0; 2];
            pip.action(&joints, &initial, &mut next);
            let d = crate::dataset::l2(&next, &initial);
            assert!(d < last, "{d} !< {last}");
            assert!((d - 0.6 * last).abs() < 1e-12);
            joints = next;
            last = d;
        }
    }

    #[test]
    fn bad_parameters_are_named() {
        assert_eq!(
            Pip::new(1.2, 5).unwrap_err().to_string(),
            "sigma 1.2 is outside [0, 1] (paper: 0.6, useful 0.6-1.0)"
        );
        assert_eq!(Pip::new(0.6, 0).unwrap_err(), PipError::Steps(0));
        assert!(Pip::new(f64::NAN, 5).is_err());
    }
}
