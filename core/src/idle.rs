//! Idle detection (paper, Sec. IV-A): a policy idles when a motion measure stays under
//! epsilon for more than T consecutive steps. The three measures the paper uses:
//!
//! - [`Measure::Step`]: l2 norm of the change in joint positions between consecutive
//!   steps (the general definition);
//! - [`Measure::Chunk`]: l2 norm of the joint pose change across one executed chunk,
//!   `|q_t - q_(t - len)|` (the PAC setting: epsilon 0.06, chunk 20, T 8);
//! - [`Measure::Prediction`]: mean absolute difference between consecutive action
//!   predictions (real robot: epsilon 0.001, T 2; diffusion: 0.02, 200).
//!
//! Streaming and O(1) per step (the chunk measure keeps a ring of `len` poses).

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

/// What a detector measures at each step (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "measure", rename_all = "snake_case")]
pub enum Measure {
    Step,
    Chunk { len: u32 },
    Prediction,
}

/// A streaming idle detector. A step is still when its measure is under epsilon
/// (strictly); a run of `n` consecutive still steps is idle once `n > t`, and its
/// segment covers the whole run. Steps without a measure yet (the first step, the
/// first `len` of the chunk measure) are not still.
#[derive(Debug, Clone)]
pub struct IdleDetector {
    measure: Measure,
    epsilon: f64,
    t: u32,
    /// The last input (step, prediction) or the last `len` inputs (chunk), oldest first.
    history: std::collections::VecDeque<Vec<f64>>,
    step: u32,
    /// Start of the current still run, if any.
    run_start: Option<u32>,
    /// Steps before this one are never still (the cooldown after a re-arm).
    armed_from: u32,
    segments: Vec<Segment>,
}

impl IdleDetector {
    pub fn new(measure: Measure, epsilon: f64, t: u32) -> IdleDetector {
        IdleDetector {
            measure,
            epsilon,
            t,
            history: std::collections::VecDeque::new(),
            step: 0,
            run_start: None,
            armed_from: 0,
            segments: Vec::new(),
        }
    }

    /// The per-step detector on joint positions.
    pub fn per_step(epsilon: f64, t: u32) -> IdleDetector {
        IdleDetector::new(Measure::Step, epsilon, t)
    }

    /// Feeds the next step's input (joint positions, or the action predicted for this
    /// step with [`Measure::Prediction`]); returns whether that step is idle.
    pub fn push(&mut self, input: &[f64]) -> Result<bool, IdleError> {
        let step = self.step;
        if input.iter().any(|x| !x.is_finite()) {
            return Err(IdleError::NotFinite { step });
        }
        if let Some(prev) = self.history.back().filter(|p| p.len() != input.len()) {
            return Err(IdleError::DimensionChanged { step, got: input.len(), expected: prev.len() });
        }
        let keep = match self.measure {
            Measure::Chunk { len } => len.max(1) as usize,
            Measure::Step | Measure::Prediction => 1,
        };
        let measure = match self.measure {
            Measure::Step => self.history.back().map(|prev| crate::dataset::l2(prev, input)),
            Measure::Chunk { .. } => {
                (self.history.len() == keep).then(|| crate::dataset::l2(&self.history[0], input))
            }
            Measure::Prediction => self.history.back().map(|prev| {
                prev.iter().zip(input).map(|(a, b)| (a - b).abs()).sum::<f64>() / input.len().max(1) as f64
            }),
        };
        let still = step >= self.armed_from && measure.is_some_and(|m| m < self.epsilon);
        if self.history.len() == keep {
            self.history.pop_front();
        }
        self.history.push_back(input.to_vec());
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

    /// Ends the current run (a perturbation starts at the next step) and ignores the
    /// next `cooldown` steps: none of them is still, so the next segment can start at
    /// the step after the last push plus `cooldown`, and fire `t` steps later at the
    /// earliest.
    pub fn rearm(&mut self, cooldown: u32) {
        let end = self.step;
        self.close_run(end);
        self.armed_from = end + cooldown;
    }

    /// The number of steps pushed so far.
    pub fn steps(&self) -> u32 {
        self.step
    }

    /// The segments closed so far (a run still going on is not among them).
    pub fn segments(&self) -> &[Segment] {
        &self.segments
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
    segments_of(Measure::Step, trace, epsilon, t)
}

/// Runs a detector over a whole trace.
pub fn segments_of(
    measure: Measure,
    trace: &[Vec<f64>],
    epsilon: f64,
    t: u32,
) -> Result<Vec<Segment>, IdleError> {
    let mut detector = IdleDetector::new(measure, epsilon, t);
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
        let mut d = IdleDetector::per_step(0.1, 3);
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
        let mut d = IdleDetector::per_step(0.1, 1);
        for _ in 0..4 {
            d.push(&[0.0]).unwrap();
        }
        d.rearm(0);
        assert!(!d.push(&[0.0]).unwrap(), "a fresh run starts after re-arming");
        assert!(d.push(&[0.0]).unwrap(), "and is idle after T + 1 still steps");
        assert_eq!(d.finish(), [Segment { start: 1, end: 4 }, Segment { start: 4, end: 6 }]);
    }

    /// Re-armed after step 3 (4 pushes) with cooldown 3: steps 4, 5, 6 are never still;
    /// the run starts at 7 and with T = 1 is idle at step 8.
    #[test]
    fn cooldown_ignores_steps_after_a_rearm() {
        let mut d = IdleDetector::per_step(0.1, 1);
        for _ in 0..4 {
            d.push(&[0.0]).unwrap();
        }
        d.rearm(3);
        let flags: Vec<bool> = (0..6).map(|_| d.push(&[0.0]).unwrap()).collect();
        assert_eq!(flags, [false, false, false, false, true, true]);
        assert_eq!(d.finish(), [Segment { start: 1, end: 4 }, Segment { start: 7, end: 10 }]);
    }

    /// Chunk measure with len 2: the pose change over the last two steps. Poses
    /// 0, 1, 1.05, 1.1, 1.15, 3: changes over two steps from step 2 on are 1.05, 0.1,
    /// 0.1, 1.9; under 0.2 at steps 3 and 4, a run of 2 > T = 1.
    #[test]
    fn chunk_measure_compares_poses_a_chunk_apart() {
        let t = trace(&[0.0, 1.0, 1.05, 1.1, 1.15, 3.0]);
        assert_eq!(
            segments_of(Measure::Chunk { len: 2 }, &t, 0.2, 1).unwrap(),
            [Segment { start: 3, end: 5 }]
        );
        // The per-step measure sees 0.05 steps as still from step 2 on: run 2..5.
        assert_eq!(segments_of(Measure::Step, &t, 0.2, 1).unwrap(), [Segment { start: 2, end: 5 }]);
    }

    /// Prediction measure: the mean absolute change of the predicted action.
    /// [0, 0] -> [0.001, 0.003] (mean 0.002) -> [0.0015, 0.0035] (0.0005) ->
    /// [0.002, 0.003] (0.0005) -> [0.5, 0.5] (0.4975).
    #[test]
    fn prediction_measure_averages_over_dimensions() {
        let t = vec![
            vec![0.0, 0.0],
            vec![0.001, 0.003],
            vec![0.0015, 0.0035],
            vec![0.002, 0.003],
            vec![0.5, 0.5],
        ];
        assert_eq!(segments_of(Measure::Prediction, &t, 0.001, 1).unwrap(), [Segment { start: 2, end: 4 }]);
        assert_eq!(segments_of(Measure::Prediction, &t, 0.0025, 2).unwrap(), [Segment { start: 1, end: 4 }]);
    }

    #[test]
    fn nan_and_dimension_changes_are_errors() {
        let mut d = IdleDetector::per_step(0.1, 1);
        d.push(&[0.0, 0.0]).unwrap();
        assert_eq!(d.push(&[f64::NAN, 0.0]).unwrap_err(), IdleError::NotFinite { step: 1 });
        let err = d.push(&[0.0]).unwrap_err();
        assert_eq!(err.to_string(), "step 1: 1 joint positions, earlier steps had 2");
    }
}
