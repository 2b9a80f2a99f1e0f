//! What an episode says about idling, and what a set of episodes says about a strategy:
//! the paper's analysis columns (success rate with its interval, share of failures that
//! idle (Table I), action variance at idle and non-idle states (Table II)).
//!
//! Everything is computed from the recorded [`Episode`], so a summary can be recomputed
//! from MCAP files or the results database and must agree with the worker's.

use serde::{Deserialize, Serialize};

use crate::episode::{EndReason, Episode};
use crate::stats::{Interval, Pairs, wilson};

/// A running mean.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Mean {
    pub sum: f64,
    pub n: u64,
}

impl Mean {
    pub fn add(&mut self, x: f64) {
        self.sum += x;
        self.n += 1;
    }

    pub fn merge(&mut self, other: Mean) {
        self.sum += other.sum;
        self.n += other.n;
    }

    pub fn mean(&self) -> Option<f64> {
        (self.n > 0).then(|| self.sum / self.n as f64)
    }
}

/// Per-episode metrics, reported with the episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub seed: u64,
    pub success: bool,
    pub steps: u32,
    pub max_reward: u8,
    pub end: EndReason,
    /// Number of idle segments, their total length and the first one's start.
    pub idle_segments: u32,
    pub idle_steps: u32,
    pub first_idle: Option<u32>,
    /// Perturbations started (runs of perturbed steps) and steps perturbed.
    pub perturbations: u32,
    pub perturbed_steps: u32,
    /// The policy's action variance at its queries, split by whether the query step
    /// lies inside an idle segment.
    pub variance_idle: Mean,
    pub variance_active: Mean,
    /// The same per action coordinate (empty for episodes without per-coordinate
    /// variances).
    #[serde(default, skip_serializing_if = "CoordinateMeans::is_empty")]
    pub by_coordinate: CoordinateMeans,
}

/// Running means of the action variance per action coordinate, at idle and at
/// non-idle query steps.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CoordinateMeans {
    pub idle: Vec<Mean>,
    pub active: Vec<Mean>,
}

impl CoordinateMeans {
    pub fn is_empty(&self) -> bool {
        self.idle.is_empty() && self.active.is_empty()
    }

    /// The action coordinates it has means of.
    pub fn coordinates(&self) -> usize {
        self.idle.len().max(self.active.len())
    }

    fn add(&mut self, idle: bool, variances: &[f64]) {
        let side = if idle { &mut self.idle } else { &mut self.active };
        grow(side, variances.len());
        for (m, v) in side.iter_mut().zip(variances) {
            m.add(*v);
        }
    }

    pub fn merge(&mut self, other: &CoordinateMeans) {
        for (mine, theirs) in [(&mut self.idle, &other.idle), (&mut self.active, &other.active)] {
            grow(mine, theirs.len());
            for (m, t) in mine.iter_mut().zip(theirs) {
                m.merge(*t);
            }
        }
    }
}

fn grow(means: &mut Vec<Mean>, len: usize) {
    if means.len() < len {
        means.resize(len, Mean::default());
    }
}

/// One action coordinate's variance, pooled over every query: at idle and non-idle
/// states (Table II, per coordinate).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CoordinateVariance {
    pub idle: Option<f64>,
    pub active: Option<f64>,
}

impl EpisodeMetrics {
    pub fn of(episode: &Episode) -> EpisodeMetrics {
        let meta = &episode.meta;
        let segments = &meta.idle_segments;
        let in_idle = |k: u32| segments.iter().any(|s| (s.start..s.end).contains(&k));
        let (mut variance_idle, mut variance_active) = (Mean::default(), Mean::default());
        let mut by_coordinate = CoordinateMeans::default();
        let (mut perturbations, mut perturbed_steps, mut previous) = (0, 0, false);
        for step in &episode.steps {
            if let Some(v) = step.action_variance {
                if in_idle(step.step) { variance_idle.add(v) } else { variance_active.add(v) }
            }
            by_coordinate.add(in_idle(step.step), &step.coordinate_variance);
            if step.perturbed {
                perturbed_steps += 1;
                if !previous {
                    perturbations += 1;
                }
            }
            previous = step.perturbed;
        }
        EpisodeMetrics {
            seed: meta.seed,
            success: meta.success,
            steps: meta.steps,
            max_reward: meta.max_reward,
            end: meta.end.clone(),
            idle_segments: segments.len() as u32,
            idle_steps: segments.iter().map(|s| s.end - s.start).sum(),
            first_idle: segments.first().map(|s| s.start),
            perturbations,
            perturbed_steps,
            variance_idle,
            variance_active,
            by_coordinate,
        }
    }

    /// An episode known by its outcome alone: it ended in success or ran out of steps,
    /// with no idling, no perturbations and no variances recorded.
    pub fn outcome(seed: u64, success: bool, steps: u32) -> EpisodeMetrics {
        EpisodeMetrics {
            seed,
            success,
            steps,
            max_reward: u8::from(success),
            end: if success { EndReason::Success } else { EndReason::MaxSteps },
            idle_segments: 0,
            idle_steps: 0,
            first_idle: None,
            perturbations: 0,
            perturbed_steps: 0,
            variance_idle: Mean::default(),
            variance_active: Mean::default(),
            by_coordinate: CoordinateMeans::default(),
        }
    }

    /// Whether the episode contains idling.
    pub fn idled(&self) -> bool {
        self.idle_segments > 0
    }
}

/// One strategy's results over a set of episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: u64,
    pub successes: u64,
    pub success_rate: f64,
    /// Wilson interval at `confidence`.
    pub interval: Interval,
    pub confidence: f64,
    pub failures: u64,
    /// Failures that contain idling, and their share of all failures (`None` without
    /// failures).
    pub failures_idle: u64,
    pub failures_idle_share: Option<f64>,
    /// Episodes (successful or not) that contain idling.
    pub episodes_idle: u64,
    /// Pooled over all queries of all episodes.
    pub variance_idle: Option<f64>,
    pub variance_active: Option<f64>,
    /// The same per action coordinate, in the action's order (empty when the episodes
    /// have no per-coordinate variances).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub variance_by_coordinate: Vec<CoordinateVariance>,
    pub mean_steps: f64,
    pub mean_perturbations: f64,
    /// Failures that ended because the simulation diverged or the action was not finite.
    pub unstable: u64,
    pub bad_action: u64,
}

impl Summary {
    pub fn of(episodes: &[EpisodeMetrics], confidence: f64) -> Summary {
        let n = episodes.len() as u64;
        let successes = episodes.iter().filter(|e| e.success).count() as u64;
        let failures = n - successes;
        let failures_idle = episodes.iter().filter(|e| !e.success && e.idled()).count() as u64;
        let (mut idle, mut active) = (Mean::default(), Mean::default());
        let mut by_coordinate = CoordinateMeans::default();
        for e in episodes {
            idle.merge(e.variance_idle);
            active.merge(e.variance_active);
            by_coordinate.merge(&e.by_coordinate);
        }
        let coordinates = by_coordinate.coordinates();
        let at = |side: &[Mean], i: usize| side.get(i).and_then(Mean::mean);
        let variance_by_coordinate = (0..coordinates)
            .map(|i| CoordinateVariance {
                idle: at(&by_coordinate.idle, i),
                active: at(&by_coordinate.active, i),
            })
            .collect();
        let per_episode = |f: fn(&EpisodeMetrics) -> f64| {
            if n == 0 { 0.0 } else { episodes.iter().map(f).sum::<f64>() / n as f64 }
        };
        let ends = |want: fn(&EndReason) -> bool| episodes.iter().filter(|e| want(&e.end)).count() as u64;
        Summary {
            episodes: n,
            successes,
            success_rate: if n == 0 { 0.0 } else { successes as f64 / n as f64 },
            interval: wilson(successes, n, confidence),
            confidence,
            failures,
            failures_idle,
            failures_idle_share: (failures > 0).then(|| failures_idle as f64 / failures as f64),
            episodes_idle: episodes.iter().filter(|e| e.idled()).count() as u64,
            variance_idle: idle.mean(),
            variance_active: active.mean(),
            variance_by_coordinate,
            mean_steps: per_episode(|e| f64::from(e.steps)),
            mean_perturbations: per_episode(|e| f64::from(e.perturbations)),
            unstable: ends(|e| matches!(e, EndReason::Unstable(_))),
            bad_action: ends(|e| matches!(e, EndReason::BadAction(_))),
        }
    }
}

/// Pairs the outcomes of `other` with `base` by seed (the arms share initial states);
/// `None` when their seeds differ.
pub fn paired(base: &[EpisodeMetrics], other: &[EpisodeMetrics]) -> Option<Pairs> {
    if base.len() != other.len() || base.iter().zip(other).any(|(b, o)| b.seed != o.seed) {
        return None;
    }
    let (b, o): (Vec<bool>, Vec<bool>) = base.iter().zip(other).map(|(b, o)| (b.success, o.success)).unzip();
    Some(Pairs::of(&b, &o))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::{EpisodeMeta, Step};
    use crate::idle::Segment;

    fn step(k: u32, perturbed: bool, variance: Option<f64>) -> Step {
        Step {
            step: k,
            observation: vec![],
            action: vec![],
            predicted_action: None,
            joints: vec![],
            reward_stage: 0,
            idle: false,
            perturbed,
            paused: false,
            action_variance: variance,
            // Two coordinates whose mean is `variance`: 2v and 0.
            coordinate_variance: variance.map_or(vec![], |v| vec![2.0 * v, 0.0]),
        }
    }

    fn episode(seed: u64, success: bool, segments: Vec<Segment>, steps: Vec<Step>) -> Episode {
        let meta = EpisodeMeta {
            task: "t".into(),
            seed,
            initial_joints: vec![],
            initial_objects: vec![],
            policy: "p".into(),
            strategy: "pip".into(),
            params: "{}".into(),
            joint_names: vec![],
            control_hz: 50.0,
            success,
            max_reward: if success { 4 } else { 2 },
            end: if success { EndReason::Success } else { EndReason::MaxSteps },
            steps: steps.len() as u32,
            idle_segments: segments,
        };
        Episode { meta, steps, frames: vec![] }
    }

    /// Ten steps, idle in [3, 6); queries at 0 (0.4), 4 (0.1) and 8 (0.5); perturbed
    /// at 6, 7 (one perturbation) and 9 (another).
    #[test]
    fn episode_metrics_by_hand() {
        let steps = (0..10)
            .map(|k| {
                let variance = match k {
                    0 => Some(0.4),
                    4 => Some(0.1),
                    8 => Some(0.5),
                    _ => None,
                };
                step(k, matches!(k, 6 | 7 | 9), variance)
            })
            .collect();
        let m = EpisodeMetrics::of(&episode(3, false, vec![Segment { start: 3, end: 6 }], steps));
        assert_eq!((m.idle_segments, m.idle_steps, m.first_idle), (1, 3, Some(3)));
        assert_eq!((m.perturbations, m.perturbed_steps), (2, 3));
        assert_eq!(m.variance_idle, Mean { sum: 0.1, n: 1 });
        assert_eq!(m.variance_active.n, 2);
        assert!((m.variance_active.mean().unwrap() - 0.45).abs() < 1e-12);
        assert_eq!(m.by_coordinate.idle, [Mean { sum: 0.2, n: 1 }, Mean { sum: 0.0, n: 1 }]);
        assert_eq!(m.by_coordinate.active, [Mean { sum: 1.8, n: 2 }, Mean { sum: 0.0, n: 2 }]);
        assert!(m.idled());
    }

    /// Four episodes: two successes, two failures of which one idles.
    #[test]
    fn summary_by_hand() {
        let idle = vec![Segment { start: 0, end: 2 }];
        let eps = [
            episode(0, true, vec![], vec![step(0, false, Some(0.2))]),
            episode(1, true, idle.clone(), vec![step(0, false, Some(0.1)), step(1, false, Some(0.3))]),
            episode(2, false, idle, vec![step(0, false, Some(0.05))]),
            episode(3, false, vec![], vec![step(0, false, Some(0.6))]),
        ];
        let metrics: Vec<EpisodeMetrics> = eps.iter().map(EpisodeMetrics::of).collect();
        let s = Summary::of(&metrics, 0.9);
        assert_eq!((s.episodes, s.successes, s.failures, s.failures_idle), (4, 2, 2, 1));
        assert_eq!(s.failures_idle_share, Some(0.5));
        assert_eq!(s.episodes_idle, 2);
        // Idle queries: 0.1, 0.3, 0.05 (mean 0.15); active: 0.2, 0.6 (mean 0.4).
        assert!((s.variance_idle.unwrap() - 0.15).abs() < 1e-12);
        assert!((s.variance_active.unwrap() - 0.4).abs() < 1e-12);
        // Per coordinate: the first is twice those, the second 0 at every query.
        let close = |x: Option<f64>, want: f64| (x.unwrap() - want).abs() < 1e-12;
        let [first, second] = s.variance_by_coordinate[..] else { panic!("{:?}", s.variance_by_coordinate) };
        assert!(close(first.idle, 0.3) && close(first.active, 0.8), "{first:?}");
        assert!(close(second.idle, 0.0) && close(second.active, 0.0), "{second:?}");
        // An episode recorded before per-coordinate variances were kept adds nothing to them.
        let mut older = metrics[3].clone();
        older.by_coordinate = CoordinateMeans::default();
        let mixed = Summary::of(&[metrics[0].clone(), older], 0.9);
        assert!(close(mixed.variance_by_coordinate[0].active, 0.4), "{:?}", mixed.variance_by_coordinate);
        assert_eq!(s.interval, wilson(2, 4, 0.9));
        assert!((s.mean_steps - 1.25).abs() < 1e-12);
        let empty = Summary::of(&[], 0.9);
        assert_eq!((empty.episodes, empty.failures_idle_share, empty.variance_idle), (0, None, None));
    }

    #[test]
    fn pairing_needs_the_same_seeds() {
        let a: Vec<EpisodeMetrics> = [episode(0, true, vec![], vec![]), episode(1, false, vec![], vec![])]
            .iter()
            .map(EpisodeMetrics::of)
            .collect();
        let b: Vec<EpisodeMetrics> = [episode(0, false, vec![], vec![]), episode(1, true, vec![], vec![])]
            .iter()
            .map(EpisodeMetrics::of)
            .collect();
        assert_eq!(paired(&a, &b), Some(Pairs { n: 2, only_other: 1, only_base: 1, both: 0 }));
        assert_eq!(paired(&a, &b[..1]), None);
        let c: Vec<EpisodeMetrics> = [episode(5, true, vec![], vec![]), episode(1, true, vec![], vec![])]
            .iter()
            .map(EpisodeMetrics::of)
            .collect();
        assert_eq!(paired(&a, &c), None);
    }
}
