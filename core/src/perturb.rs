//! Pause-induced perturbations (paper, Sec. IV-B): on detected idling, execute
//! `a = sigma * s_joints_t + (1 - sigma) * s_joints_0`, a step from the current joints
//! towards the initial ones, instead of the policy's action; or the scripted retreat
//! variant, which moves end-effector sites by a Cartesian offset through the inverse of
//! their Jacobians (damped least squares), spread over a number of steps.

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

/// The joint step `dq = J^T (J J^T + lambda^2 I)^-1 dx` that moves the points whose
/// stacked position Jacobian is `jac` (`dx.len()` rows by `cols` columns, row-major) by
/// `dx`: the least-squares solution, damped near singularities. `None` when the system
/// is singular even with the damping (lambda 0 and a rank-deficient Jacobian).
pub fn damped_least_squares(jac: &[f64], cols: usize, dx: &[f64], lambda: f64) -> Option<Vec<f64>> {
    let rows = dx.len();
    assert_eq!(jac.len(), rows * cols, "Jacobian size");
    // A = J J^T + lambda^2 I (rows x rows), then solve A y = dx by Gaussian elimination
    // with partial pivoting; dq = J^T y.
    let mut a = vec![0.0; rows * rows];
    for i in 0..rows {
        for j in 0..rows {
            a[i * rows + j] = (0..cols).map(|k| jac[i * cols + k] * jac[j * cols + k]).sum::<f64>();
        }
        a[i * rows + i] += lambda * lambda;
    }
    let mut y = dx.to_vec();
    for col in 0..rows {
        let pivot =
            (col..rows).max_by(|&p, &q| a[p * rows + col].abs().total_cmp(&a[q * rows + col].abs()))?;
        if a[pivot * rows + col].abs() < 1e-12 {
            return None;
        }
        for k in 0..rows {
            a.swap(col * rows + k, pivot * rows + k);
        }
        y.swap(col, pivot);
        for row in col + 1..rows {
            let f = a[row * rows + col] / a[col * rows + col];
            for k in col..rows {
                a[row * rows + k] -= f * a[col * rows + k];
            }
            y[row] -= f * y[col];
        }
    }
    for col in (0..rows).rev() {
        let tail: f64 = (col + 1..rows).map(|k| a[col * rows + k] * y[k]).sum();
        y[col] = (y[col] - tail) / a[col * rows + col];
    }
    Some((0..cols).map(|k| (0..rows).map(|i| jac[i * cols + k] * y[i]).sum()).collect())
}

/// A scripted retreat: from the action `start`, ramp linearly to `start + dq` over
/// `steps` steps (the last step reaches it).
#[derive(Debug, Clone, PartialEq)]
pub struct Retreat {
    start: Vec<f64>,
    dq: Vec<f64>,
    steps: u32,
}

impl Retreat {
    pub fn new(start: Vec<f64>, dq: Vec<f64>, steps: u32) -> Retreat {
        assert_eq!(start.len(), dq.len(), "retreat dimensions");
        Retreat { start, dq, steps: steps.max(1) }
    }

    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// The action of step `i` (0-based) of the retreat.
    pub fn action(&self, i: u32, out: &mut [f64]) {
        let f = f64::from(i.min(self.steps - 1) + 1) / f64::from(self.steps);
        for ((o, &s), &d) in out.iter_mut().zip(&self.start).zip(&self.dq) {
            *o = s + f * d;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A gantry (x, y, z slides and a gripper column that moves nothing): the Jacobian
    /// is [I 0], so the retreat is the offset itself, exactly.
    #[test]
    fn gantry_jacobian_gives_the_offset() {
        let jac = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let dq = damped_least_squares(&jac, 4, &[0.0, 0.0, 0.05], 0.0).unwrap();
        assert_eq!(dq, [0.0, 0.0, 0.05, 0.0]);
    }

    /// Planar two-link arm, unit links, q = (0, pi/2): tip at (1, 1);
    /// J = [[-1, -1], [1, 0]]. Moving the tip by (0, 0.1) needs dq = J^-1 dx =
    /// [[0, 1], [-1, -1]] (0, 0.1) = (0.1, -0.1).
    #[test]
    fn two_link_arm_by_hand() {
        let jac = [-1.0, -1.0, 1.0, 0.0];
        let dq = damped_least_squares(&jac, 2, &[0.0, 0.1], 0.0).unwrap();
        assert!((dq[0] - 0.1).abs() < 1e-12 && (dq[1] + 0.1).abs() < 1e-12, "{dq:?}");
        // Damping shortens the step but keeps it finite.
        let damped = damped_least_squares(&jac, 2, &[0.0, 0.1], 0.1).unwrap();
        assert!(crate::dataset::l2(&damped, &[0.0, 0.0]) < crate::dataset::l2(&dq, &[0.0, 0.0]));
    }

    /// A stretched-out arm (both links along x) cannot move along x: J has rank 1.
    #[test]
    fn singular_jacobians_need_damping() {
        let jac = [0.0, 0.0, 2.0, 1.0];
        assert_eq!(damped_least_squares(&jac, 2, &[0.1, 0.0], 0.0), None);
        let dq = damped_least_squares(&jac, 2, &[0.1, 0.0], 0.05).unwrap();
        assert!(dq.iter().all(|x| x.is_finite() && x.abs() < 1e-12), "x is unreachable: {dq:?}");
    }

    #[test]
    fn retreat_ramps_to_the_target() {
        let r = Retreat::new(vec![1.0, 0.5], vec![0.0, 0.1], 4);
        let mut out = [0.0; 2];
        r.action(0, &mut out);
        assert!((out[1] - 0.525).abs() < 1e-12 && out[0] == 1.0);
        r.action(3, &mut out);
        assert!((out[1] - 0.6).abs() < 1e-12);
        r.action(9, &mut out);
        assert!((out[1] - 0.6).abs() < 1e-12, "holds the end");
    }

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
