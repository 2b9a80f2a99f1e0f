//! Behaviour-cloning samples from episodes: observations paired with the chunk of
//! actions that followed, padded at the episode end and masked, plus the
//! normalisation statistics that travel with a policy.

use serde::{Deserialize, Serialize};

/// One episode's rows: `obs[t]` was seen, `actions[t]` executed.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub obs: Vec<Vec<f64>>,
    pub actions: Vec<Vec<f64>>,
    /// `imitate[t]`: whether `actions[t]` may be a training target. False where a
    /// perturbation (PIP's, a retreat) replaced the policy's action: that is the
    /// strategy's action, not behaviour to clone, and a chunk that straddles it is
    /// masked there. Empty means every step.
    pub imitate: Vec<bool>,
}

impl Trajectory {
    /// A trajectory whose every action is a target.
    pub fn new(obs: Vec<Vec<f64>>, actions: Vec<Vec<f64>>) -> Trajectory {
        Trajectory { obs, actions, imitate: Vec::new() }
    }

    /// Whether `actions[t]` may be a training target.
    pub fn imitates(&self, t: usize) -> bool {
        self.imitate.get(t).copied().unwrap_or(true)
    }
}

/// Keeps the steps whose action moved by at least `eps` (l2) from the previous kept
/// action: the pause-filtered baseline (the paper filters consecutive actions closer
/// than 0.0015). The first step is always kept.
pub fn filter_small_actions(trajectory: &Trajectory, eps: f64) -> Trajectory {
    let mut out = Trajectory::new(Vec::new(), Vec::new());
    for (t, (o, a)) in trajectory.obs.iter().zip(&trajectory.actions).enumerate() {
        let keep = out.actions.last().is_none_or(|prev: &Vec<f64>| l2(prev, a) >= eps);
        if keep {
            out.obs.push(o.clone());
            out.actions.push(a.clone());
            out.imitate.push(trajectory.imitates(t));
        }
    }
    out
}

pub fn l2(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt()
}

/// How many of `n` episodes a validation split holds out for a `fraction`: the share
/// rounded up, at least one when there are two or more episodes and the share is
/// positive, and never all of them.
pub fn held_out_count(n: usize, fraction: f64) -> usize {
    if n >= 2 && fraction > 0.0 { ((n as f64 * fraction).ceil() as usize).clamp(1, n - 1) } else { 0 }
}

/// Flat, row-major training arrays.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Samples {
    pub n: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub chunk: usize,
    /// `n * obs_dim`.
    pub obs: Vec<f32>,
    /// `n * chunk * act_dim`: the actions at t, t+1, ..., padded with the last action.
    pub actions: Vec<f32>,
    /// `n * chunk`: 1 where the action is real, 0 where it is padding.
    pub mask: Vec<f32>,
}

/// One sample per step of every trajectory.
pub fn chunk_samples(trajectories: &[Trajectory], chunk: usize) -> Samples {
    chunk_samples_where(trajectories, chunk, |_, _| true)
}

/// One sample per step `t` of trajectory `i` for which `keep(i, t)`; the chunk still
/// runs over the trajectory's following steps, kept or not. Padding and steps that
/// are not imitated ([`Trajectory::imitate`]) are masked out.
pub fn chunk_samples_where(
    trajectories: &[Trajectory],
    chunk: usize,
    keep: impl Fn(usize, usize) -> bool,
) -> Samples {
    let obs_dim = trajectories.iter().find_map(|t| t.obs.first()).map_or(0, Vec::len);
    let act_dim = trajectories.iter().find_map(|t| t.actions.first()).map_or(0, Vec::len);
    let mut s = Samples { obs_dim, act_dim, chunk, ..Samples::default() };
    for (index, trajectory) in trajectories.iter().enumerate() {
        let len = trajectory.actions.len();
        for t in (0..len).filter(|&t| keep(index, t)) {
            s.obs.extend(trajectory.obs[t].iter().map(|&x| x as f32));
            for i in 0..chunk {
                let real = t + i < len && trajectory.imitates(t + i);
                let a = &trajectory.actions[(t + i).min(len - 1)];
                s.actions.extend(a.iter().map(|&x| x as f32));
                s.mask.push(if real { 1.0 } else { 0.0 });
            }
            s.n += 1;
        }
    }
    s
}

/// Per-dimension mean and standard deviation, for normalising observations and
/// actions. A dimension that is constant in the data (standard deviation under
/// [`CONSTANT_STD`]) is only centred, with scale 1, as diffusion_policy's and
/// robomimic's normalisers do: it carries nothing to learn from, and scaling it up
/// would turn any motion at run time into an input far outside the data (peg-slot's
/// peg quaternion is exactly constant in the demos; floored to 1e-2, a tumbling peg
/// read as 30-100 standard deviations and the policy answered with gripper targets 16x
/// past their range). A dimension that varies a little keeps ACT's floor
/// ([`STD_FLOOR`]): ALOHA's barely moving joints (std 0.004 rad) carry signal, and
/// centring them only took transfer cube's base policy from 20.7% to 3.0% (300 trials).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

/// Standard deviations below this (but not constant) are treated as this (ACT's clip).
pub const STD_FLOOR: f64 = 1e-2;

/// Dimensions whose standard deviation is below this are constant: centred only.
pub const CONSTANT_STD: f64 = 1e-4;

impl Normalizer {
    /// Fits to `rows` (each of the same length); an empty input gives an empty normalizer.
    pub fn fit<'a>(rows: impl IntoIterator<Item = &'a [f64]>) -> Normalizer {
        let mut n = 0usize;
        let mut sum: Vec<f64> = Vec::new();
        let mut sum_sq: Vec<f64> = Vec::new();
        for row in rows {
            if sum.is_empty() {
                sum = vec![0.0; row.len()];
                sum_sq = vec![0.0; row.len()];
            }
            for ((s, q), &x) in sum.iter_mut().zip(&mut sum_sq).zip(row) {
                *s += x;
                *q += x * x;
            }
            n += 1;
        }
        let n = n.max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = sum_sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| {
                let std = (q / n - m * m).max(0.0).sqrt();
                if std < CONSTANT_STD { 1.0 } else { std.max(STD_FLOOR) }
            })
            .collect();
        Normalizer { mean, std }
    }

    pub fn normalize(&self, x: &[f64], out: &mut [f32]) {
        for ((o, &v), (m, s)) in out.iter_mut().zip(x).zip(self.mean.iter().zip(&self.std)) {
            *o = ((v - m) / s) as f32;
        }
    }

    pub fn denormalize(&self, x: &[f32], out: &mut [f64]) {
        for ((o, &v), (m, s)) in out.iter_mut().zip(x).zip(self.mean.iter().zip(&self.std)) {
            *o = f64::from(v) * s + m;
        }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(actions: &[f64]) -> Trajectory {
        Trajectory::new(
            actions.iter().map(|&a| vec![a * 10.0]).collect(),
            actions.iter().map(|&a| vec![a]).collect(),
        )
    }

    /// A perturbed step is masked in every chunk that reaches it, its own included,
    /// and the filter carries the flags of the steps it keeps.
    #[test]
    fn perturbed_steps_are_never_targets() {
        let t = Trajectory { imitate: vec![true, false, true], ..traj(&[1.0, 2.0, 3.0]) };
        let s = chunk_samples(std::slice::from_ref(&t), 2);
        assert_eq!(s.n, 3);
        assert_eq!(s.mask, [1.0, 0.0, 0.0, 1.0, 1.0, 0.0]);
        let kept = filter_small_actions(&t, 1.5);
        assert_eq!(kept.actions, [vec![1.0], vec![3.0]]);
        assert_eq!(kept.imitate, [true, true]);
        let kept = filter_small_actions(&t, 0.5);
        assert_eq!(kept.imitate, [true, false, true]);
    }

    #[test]
    fn chunks_are_padded_with_the_last_action_and_masked() {
        let s = chunk_samples(&[traj(&[1.0, 2.0, 3.0])], 2);
        assert_eq!((s.n, s.obs_dim, s.act_dim, s.chunk), (3, 1, 1, 2));
        assert_eq!(s.obs, [10.0, 20.0, 30.0]);
        assert_eq!(s.actions, [1.0, 2.0, 2.0, 3.0, 3.0, 3.0]);
        assert_eq!(s.mask, [1.0, 1.0, 1.0, 1.0, 1.0, 0.0]);
    }

    #[test]
    fn selected_steps_keep_their_full_chunks() {
        let s = chunk_samples_where(&[traj(&[1.0, 2.0, 3.0]), traj(&[7.0, 8.0])], 2, |i, t| {
            (i, t) != (0, 0) && t != 1
        });
        assert_eq!(s.n, 2);
        assert_eq!(s.obs, [30.0, 70.0]);
        assert_eq!(s.actions, [3.0, 3.0, 7.0, 8.0]);
        assert_eq!(s.mask, [1.0, 0.0, 1.0, 1.0]);
    }

    #[test]
    fn samples_from_several_trajectories_do_not_mix() {
        let s = chunk_samples(&[traj(&[1.0]), traj(&[5.0, 6.0])], 3);
        assert_eq!(s.n, 3);
        assert_eq!(s.actions, [1.0, 1.0, 1.0, 5.0, 6.0, 6.0, 6.0, 6.0, 6.0]);
        assert_eq!(s.mask, [1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0]);
    }

    /// Steps whose action is within eps of the last kept action are dropped; a long
    /// crawl of small steps is kept once it has moved eps in total.
    #[test]
    fn small_actions_are_filtered_against_the_last_kept_one() {
        let t = traj(&[0.0, 0.0005, 0.001, 0.0016, 0.01, 0.0101]);
        let kept = filter_small_actions(&t, 0.0015);
        let actions: Vec<f64> = kept.actions.iter().map(|a| a[0]).collect();
        assert_eq!(actions, [0.0, 0.0016, 0.01]);
        assert_eq!(kept.obs.len(), 3);
        assert_eq!(filter_small_actions(&t, 0.0).actions.len(), 6);
    }

    #[test]
    fn held_out_counts_by_hand() {
        assert_eq!(held_out_count(100, 0.1), 10);
        assert_eq!(held_out_count(12, 0.1), 2, "1.2 rounds up");
        assert_eq!(held_out_count(2, 0.9), 1, "never all");
        assert_eq!(held_out_count(1, 0.5), 0, "one episode trains");
        assert_eq!(held_out_count(50, 0.0), 0);
    }

    #[test]
    fn normalizer_by_hand() {
        let rows = [vec![1.0, 5.0], vec![3.0, 5.0]];
        let n = Normalizer::fit(rows.iter().map(Vec::as_slice));
        assert_eq!(n.mean, [2.0, 5.0]);
        assert_eq!(n.std, [1.0, 1.0], "the constant dimension is centred only");
        let small = Normalizer::fit([[0.0], [0.01]].iter().map(|r| r.as_slice()));
        assert_eq!((small.mean[0], small.std[0]), (0.005, STD_FLOOR), "std 0.005 varies: floored");
        let tiny = Normalizer::fit([[0.0], [1e-5]].iter().map(|r| r.as_slice()));
        assert_eq!(tiny.std[0], 1.0, "std 5e-6 is constant: centred only");
        let mut out = [0.0f32; 2];
        n.normalize(&[3.0, 5.0], &mut out);
        assert_eq!(out, [1.0, 0.0]);
        let mut back = [0.0; 2];
        n.denormalize(&out, &mut back);
        assert_eq!(back, [3.0, 5.0]);
    }
}
