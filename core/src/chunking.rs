//! Executing action chunks: a policy predicts `chunk` actions at once; the executor
//! decides when to ask for a new chunk and which action to play at each step.
//!
//! - Open loop (ACT, the paper's PAC setting): query at step t, play the chunk's first
//!   `open_loop` actions, query again.
//! - Temporal ensembling (ACT): query every step; the action at step t averages every
//!   stored prediction for t, weighted `exp(-m * i)` with i = 0 for the oldest.

use std::collections::VecDeque;

/// How predicted chunks become executed actions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Execution {
    OpenLoop { open_loop: usize },
    Ensemble { m: f64 },
}

/// Why an execution setting does not fit a policy.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ExecutionError {
    OpenLoopOutOfRange { open_loop: usize, chunk: usize },
}

impl std::fmt::Display for ExecutionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ExecutionError::OpenLoopOutOfRange { open_loop, chunk } => {
                write!(f, "open loop {open_loop} is outside 1..={chunk} (the policy's chunk length)")
            }
        }
    }
}

impl std::error::Error for ExecutionError {}

/// Stateful chunk executor for one episode.
#[derive(Debug, Clone)]
pub struct ChunkExecutor {
    execution: Execution,
    chunk: usize,
    act_dim: usize,
    /// Predictions still covering the present: (step queried, chunk x act_dim values),
    /// oldest first.
    history: VecDeque<(u32, Vec<f64>)>,
}

impl ChunkExecutor {
    pub fn new(execution: Execution, chunk: usize, act_dim: usize) -> Result<ChunkExecutor, ExecutionError> {
        if let Execution::OpenLoop { open_loop } = execution
            && !(1..=chunk).contains(&open_loop)
        {
            return Err(ExecutionError::OpenLoopOutOfRange { open_loop, chunk });
        }
        Ok(ChunkExecutor { execution, chunk, act_dim, history: VecDeque::new() })
    }

    /// Forgets every prediction: the next step queries the policy afresh (after a
    /// perturbation, say).
    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// Whether the policy must be queried before playing step `step`.
    pub fn needs_query(&self, step: u32) -> bool {
        match (self.execution, self.history.back()) {
            (_, None) => true,
            (Execution::Ensemble { .. }, Some(_)) => true,
            (Execution::OpenLoop { open_loop }, Some((start, _))) => step >= start + open_loop as u32,
        }
    }

    /// Stores the chunk predicted at `step` (`chunk * act_dim` values, row-major).
    pub fn push(&mut self, step: u32, prediction: Vec<f64>) {
        assert_eq!(prediction.len(), self.chunk * self.act_dim, "chunk size");
        if matches!(self.execution, Execution::OpenLoop { .. }) {
            self.history.clear();
        }
        self.history.push_back((step, prediction));
        let chunk = self.chunk as u32;
        while self.history.front().is_some_and(|(start, _)| step >= start + chunk) {
            self.history.pop_front();
        }
    }

    /// The action to play at `step`. Panics if no stored prediction covers it (call
    /// `needs_query` and `push` first).
    pub fn action(&self, step: u32, out: &mut [f64]) {
        let d = self.act_dim;
        match self.execution {
            Execution::OpenLoop { .. } => {
                let (start, prediction) = self.history.back().expect("a chunk was pushed");
                let i = (step - start) as usize;
                out.copy_from_slice(&prediction[i * d..(i + 1) * d]);
            }
            Execution::Ensemble { m } => {
                out.fill(0.0);
                let mut total = 0.0;
                let covering = self
                    .history
                    .iter()
                    .filter(|(start, _)| step >= *start && step < start + self.chunk as u32);
                for (age, (start, prediction)) in covering.enumerate() {
                    let weight = (-m * age as f64).exp();
                    let i = (step - start) as usize;
                    for (o, &a) in out.iter_mut().zip(&prediction[i * d..(i + 1) * d]) {
                        *o += weight * a;
                    }
                    total += weight;
                }
                assert!(total > 0.0, "no prediction covers step {step}");
                for o in out.iter_mut() {
                    *o /= total;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A chunk of 4 one-dimensional actions whose entry i is `base + i`.
    fn ramp(base: f64) -> Vec<f64> {
        (0..4).map(|i| base + f64::from(i)).collect()
    }

    #[test]
    fn open_loop_queries_every_open_loop_steps_and_plays_the_chunk_head() {
        let mut ex = ChunkExecutor::new(Execution::OpenLoop { open_loop: 2 }, 4, 1).unwrap();
        let mut played = Vec::new();
        let mut queries = Vec::new();
        let mut out = [0.0];
        for step in 0..6u32 {
            if ex.needs_query(step) {
                queries.push(step);
                ex.push(step, ramp(f64::from(step) * 10.0));
            }
            ex.action(step, &mut out);
            played.push(out[0]);
        }
        assert_eq!(queries, [0, 2, 4]);
        assert_eq!(played, [0.0, 1.0, 20.0, 21.0, 40.0, 41.0]);
    }

    #[test]
    fn reset_forces_a_fresh_query() {
        let mut ex = ChunkExecutor::new(Execution::OpenLoop { open_loop: 3 }, 4, 1).unwrap();
        ex.push(0, ramp(0.0));
        assert!(!ex.needs_query(1));
        ex.reset();
        assert!(ex.needs_query(1));
    }

    /// Steps 0, 1, 2 each push a chunk; at step 2 three predictions cover it: from step
    /// 0 entry 2 (value 2), from step 1 entry 1 (value 101), from step 2 entry 0 (200).
    /// Weights exp(-m i) for m = ln 2: 1, 1/2, 1/4, so (2 + 50.5 + 50) / 1.75.
    #[test]
    fn temporal_ensemble_weights_the_oldest_most() {
        let mut ex = ChunkExecutor::new(Execution::Ensemble { m: std::f64::consts::LN_2 }, 4, 1).unwrap();
        let mut out = [0.0];
        for step in 0..3u32 {
            assert!(ex.needs_query(step));
            ex.push(step, ramp(100.0 * f64::from(step)));
        }
        ex.action(2, &mut out);
        let want = (2.0 + 0.5 * 101.0 + 0.25 * 200.0) / 1.75;
        assert!((out[0] - want).abs() < 1e-12, "{} vs {want}", out[0]);
        // m = 0 is a plain mean.
        let mut flat = ChunkExecutor::new(Execution::Ensemble { m: 0.0 }, 4, 1).unwrap();
        for step in 0..3u32 {
            flat.push(step, ramp(100.0 * f64::from(step)));
        }
        flat.action(2, &mut out);
        assert!((out[0] - (2.0 + 101.0 + 200.0) / 3.0).abs() < 1e-12);
    }

    /// Predictions older than the chunk length stop contributing and are dropped.
    #[test]
    fn ensemble_forgets_chunks_that_no_longer_cover_the_step() {
        let mut ex = ChunkExecutor::new(Execution::Ensemble { m: 0.0 }, 2, 1).unwrap();
        let mut out = [0.0];
        ex.push(0, vec![1.0, 2.0]);
        ex.push(1, vec![10.0, 20.0]);
        ex.push(2, vec![100.0, 200.0]);
        ex.action(2, &mut out);
        assert_eq!(out[0], (20.0 + 100.0) / 2.0);
        assert_eq!(ex.history.len(), 2);
    }

    #[test]
    fn multi_dimensional_actions_are_rows() {
        let mut ex = ChunkExecutor::new(Execution::OpenLoop { open_loop: 2 }, 2, 3).unwrap();
        ex.push(5, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let mut out = [0.0; 3];
        ex.action(6, &mut out);
        assert_eq!(out, [4.0, 5.0, 6.0]);
    }

    #[test]
    fn open_loop_must_fit_the_chunk() {
        assert_eq!(
            ChunkExecutor::new(Execution::OpenLoop { open_loop: 0 }, 50, 4).unwrap_err(),
            ExecutionError::OpenLoopOutOfRange { open_loop: 0, chunk: 50 }
        );
        let err = ChunkExecutor::new(Execution::OpenLoop { open_loop: 60 }, 50, 4).unwrap_err();
        assert_eq!(err.to_string(), "open loop 60 is outside 1..=50 (the policy's chunk length)");
    }
}
