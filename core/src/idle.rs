//! Idle detection (paper, Sec. IV-A): a policy idles when the l2 norm of the change
//! in joint positions between consecutive steps stays under epsilon for more than T
//! steps. Streaming and O(1) per step.

use serde::{Deserialize, Serialize};

/// `[start, end)` in control steps: the steps whose motion stayed under epsilon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment {
    pub start: u32,
    pub end: u32,
}

/// Why an input cannot be judged.
#[derive(Debug, Clone, PartialEq)]
pub enum IdleError {
    NotFinite { step: u32 },
    DimensionChanged { step: u32, got: usize, expected: usize },
}

impl std::fmt::Display for IdleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            IdleError::NotFinite { step } => write!(f, "step {step}: joint positions are not finite"),
            IdleError::DimensionChanged { step, got, expected } => {
                write!(f, "step {step}: {got} joint positions, earlier steps had {expected}")
            }
        }
    }
}

impl std::error::Error for IdleError {}

/// The per-step detector. Step k's motion is `|q_k - q_{k-1}|`; a run of `n`
/// consecutive still steps (motion < epsilon) is idle once `n > t`, and the segment
/// covers the whole run.
#[derive(Debug, Clone)]
pub struct StepIdleDetector {
    epsilon: f64,
    t: u32,
    previous: Option<Vec<f64>>,
    step: u32,
    /// Start of the current still run, if any.
    run_start: Option<u32>,
    segments: Vec<Segment>,
}

impl StepIdleDetector {
    pub fn new(epsilon: f64, t: u32) -> StepIdleDetector {
        StepIdleDetector { epsilon, t, previous: None, step: 0, run_start: None, segments: Vec::new() }
    }

    /// Feeds the joint positions observed at the next step; returns whether that step
    /// is idle.
    pub fn push(&mut self, joints: &[f64]) -> Result<bool, IdleError> {
        let step = self.step;
        if joints.iter().any(|x| !x.is_finite()) {
            return Err(IdleError::NotFinite { step });
        }
        let still = match &self.previous {
            None => false,
            Some(prev) if prev.len() != joints.len() => {
                return Err(IdleError::DimensionChanged { step, got: joints.len(), expected: prev.len() });
            }
            Some(prev) => crate::dataset::l2(prev, joints) < self.epsilon,
        };
        self.previous = Some(joints.to_vec());
        self.step += 1;
        if still {
            let start = *self.run_start.get_or_insert(step);
            Ok(step - start + 1 > self.t)
        } else {
            self.close_run(step);
            Ok(false)
        }
    }

    fn close_run(&mut self, end: u32) {
        if let Some(start) = self.run_start.take()
            && end - start > self.t
        {
            self.segments.push(Segment { start, end });
        }
    }

    /// Forgets the current run (after a perturbation): the detector re-arms.
    pub fn rearm(&mut self) {
        let end = self.step;
        self.close_run(end);
    }

    /// The idle segments, closing a run that reaches the episode's end.
    pub fn finish(mut self) -> Vec<Segment> {
        let end = self.step;
        self.close_run(end);
        self.segments
    }
}

/// Runs the per-step detector over a whole trace.
pub fn idle_segments(trace: &[Vec<f64>], epsilon: f64, t: u32) -> Result<Vec<Segment>, IdleError> {
    let mut detector = StepIdleDetector::new(epsilon, t);
    for joints in trace {
        detector.push(joints)?;
    }
    Ok(detector.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace(values: &[f64]) -> Vec<Vec<f64>> {
        values.iter().map(|&v| vec![v]).collect()
    }

    /// Still steps 3..=6 (motion 0 from step 3 on): a run of 4; with T = 3 it is idle
    /// from its 4th step (step 6) and the segment is [3, 7).
    #[test]
    fn a_run_longer_than_t_is_one_segment() {
        let t = trace(&[0.0, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 3.0]);
        let mut d = StepIdleDetector::new(0.1, 3);
        let flags: Vec<bool> = t.iter().map(|q| d.push(q).unwrap()).collect();
        assert_eq!(flags, [false, false, false, false, false, false, true, false]);
        assert_eq!(d.finish(), [Segment { start: 3, end: 7 }]);
    }

    #[test]
    fn exactly_t_still_steps_is_not_idle() {
        let t = trace(&[0.0, 1.0, 1.0, 1.0, 1.0, 2.0]);
        assert_eq!(idle_segments(&t, 0.1, 3).unwrap(), []);
        assert_eq!(idle_segments(&t, 0.1, 2).unwrap(), [Segment { start: 2, end: 5 }]);
    }

    /// Motion exactly epsilon is movement (the test is strict).
    #[test]
    fn exactly_epsilon_is_not_still() {
        let t = trace(&[0.0, 0.5, 1.0, 1.5, 2.0]);
        assert_eq!(idle_segments(&t, 0.5, 1).unwrap(), []);
        assert_eq!(idle_segments(&t, 0.5000001, 1).unwrap(), [Segment { start: 1, end: 5 }]);
    }

    #[test]
    fn idling_at_the_episode_end_is_closed_by_finish() {
        let t = trace(&[0.0, 1.0, 1.0, 1.0]);
        assert_eq!(idle_segments(&t, 0.1, 1).unwrap(), [Segment { start: 2, end: 4 }]);
    }

    #[test]
    fn l2_over_all_joints() {
        // Each step moves 0.06 in two joints: l2 0.085 > 0.08 but < 0.09.
        let t: Vec<Vec<f64>> = (0..5).map(|k| vec![0.06 * f64::from(k), 0.06 * f64::from(k)]).collect();
        assert_eq!(idle_segments(&t, 0.08, 1).unwrap(), []);
        assert_eq!(idle_segments(&t, 0.09, 1).unwrap(), [Segment { start: 1, end: 5 }]);
    }

    #[test]
    fn rearm_ends_the_current_run() {
        let mut d = StepIdleDetector::new(0.1, 1);
        for _ in 0..4 {
            d.push(&[0.0]).unwrap();
        }
        d.rearm();
        assert!(!d.push(&[0.0]).unwrap(), "a fresh run starts after re-arming");
        assert_eq!(d.finish(), [Segment { start: 1, end: 4 }]);
    }

    #[test]
    fn nan_and_dimension_changes_are_errors() {
        let mut d = StepIdleDetector::new(0.1, 1);
        d.push(&[0.0, 0.0]).unwrap();
        assert_eq!(d.push(&[f64::NAN, 0.0]).unwrap_err(), IdleError::NotFinite { step: 1 });
        let err = d.push(&[0.0]).unwrap_err();
        assert_eq!(err.to_string(), "step 1: 1 joint positions, earlier steps had 2");
    }
}
