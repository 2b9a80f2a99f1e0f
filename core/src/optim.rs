//! The arithmetic of a BC training run, as pure functions: the learning-rate schedule,
//! the EMA decay, and which checkpoint is kept.
//!
//! Each follows a published recipe (see `../shared/LEARNING-ANCHORS.md`):
//! - warmup then cosine decay, stepped per batch: diffusion_policy
//!   (`lr_scheduler: cosine`, `lr_warmup_steps: 500`, over `len(loader) * num_epochs`);
//! - the EMA decay `1 - (1 + step / inv_gamma)^-power`, clamped to `[0, max]`:
//!   diffusion_policy's `EMAModel` (inv_gamma 1, power 3/4, max 0.9999);
//! - the checkpoint with the best rollout success on held-out start states: robomimic
//!   (`save.on_best_rollout_success_rate`) and diffusion_policy (`checkpoint.topk` by
//!   `test_mean_score`), not the last iterate nor the lowest validation loss, because the
//!   validation NLL of a chunked Laplace head does not see what the task sees.

/// The learning rate at optimiser step `step` (0-based) of `total`: linear warmup from
/// `peak / warmup` to `peak` over the first `warmup` steps, then a half cosine from
/// `peak` to 0 at `total`. A warmup longer than the run is cut to the run.
pub fn warmup_cosine(step: u64, warmup: u64, total: u64, peak: f64) -> f64 {
    let total = total.max(1);
    let warmup = warmup.min(total);
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let decay_steps = (total - warmup).max(1);
    let progress = ((step - warmup) as f64 / decay_steps as f64).min(1.0);
    peak * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// The EMA decay after optimiser step `step` (1-based: the number of updates so far),
/// with inv_gamma 1: `1 - (1 + step)^-power`, clamped to `[0, max]`. `power` 0 keeps no
/// average (decay 0: the average is the live weights).
pub fn ema_decay(step: u64, power: f64, max: f64) -> f64 {
    if power <= 0.0 {
        return 0.0;
    }
    (1.0 - (1.0 + step as f64).powf(-power)).clamp(0.0, max)
}

/// One evaluated checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Checkpoint {
    pub epoch: u32,
    /// Successes on the held-out start states.
    pub successes: u32,
    pub trials: u32,
    /// Validation NLL of the same weights (nats per executed action), when there was a
    /// validation split.
    pub val_loss: Option<f64>,
}

/// The index of the checkpoint to keep: the most successes; among equals the lowest
/// validation loss; among those the latest (the most trained). `None` for no candidates.
pub fn best_checkpoint(candidates: &[Checkpoint]) -> Option<usize> {
    let key = |c: &Checkpoint| c.val_loss.unwrap_or(f64::INFINITY);
    let mut best: Option<usize> = None;
    for (i, c) in candidates.iter().enumerate() {
        let better = match best {
            None => true,
            Some(b) => {
                let b = &candidates[b];
                c.successes > b.successes || (c.successes == b.successes && key(c) <= key(b))
            }
        };
        if better {
            best = Some(i);
        }
    }
    best
}

/// How sure a fine-tune must be that a checkpoint beats its parent before it replaces
/// it: a one-sided 95% normal bound on the paired gain (McNemar's statistic,
/// `gain / sqrt(discordant)`). The most successful of several candidates is an
/// optimistic pick: on peg-slot's quickstart a round kept a checkpoint with 29 held-out
/// successes against its parent's 27 and lost 7 points on the evaluation trials.
pub const REPLACE_Z: f64 = 1.645;

/// The index of the checkpoint a fine-tune keeps, given each one's outcomes on the same
/// held-out start states, the parent's first: among the checkpoints whose paired gain
/// over the parent is at least `z * sqrt(discordant pairs)`, the one with the most
/// successes (the earliest of equals); the parent when none is. `None` for no
/// candidates.
pub fn kept_over_parent(outcomes: &[Vec<bool>], z: f64) -> Option<usize> {
    let parent = outcomes.first()?;
    let successes = |o: &[bool]| o.iter().filter(|&&s| s).count();
    let mut kept = 0;
    for (i, candidate) in outcomes.iter().enumerate().skip(1) {
        let won = candidate.iter().zip(parent).filter(|&(&c, &p)| c && !p).count() as f64;
        let lost = candidate.iter().zip(parent).filter(|&(&c, &p)| !c && p).count() as f64;
        let significant = won - lost > 0.0 && won - lost >= z * (won + lost).sqrt();
        if significant && successes(candidate) > successes(&outcomes[kept]) {
            kept = i;
        }
    }
    Some(kept)
}

/// Whether checkpoints are evaluated after `epoch` (1-based) of `epochs`: every `every`
/// epochs and always after the last.
pub fn evaluates_after(epoch: u32, epochs: u32, every: u32) -> bool {
    epoch == epochs || (every > 0 && epoch.is_multiple_of(every))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_then_cosine_by_hand() {
        // 4 warmup steps of a 12-step run at peak 1: 0.25, 0.5, 0.75, 1, then
        // 0.5 (1 + cos(pi k / 8)) for k = 0..8.
        let lr: Vec<f64> = (0..12).map(|s| warmup_cosine(s, 4, 12, 1.0)).collect();
        assert_eq!(&lr[..4], &[0.25, 0.5, 0.75, 1.0]);
        assert_eq!(lr[4], 1.0);
        assert!((lr[6] - 0.5 * (1.0 + (std::f64::consts::PI / 4.0).cos())).abs() < 1e-15);
        assert!((lr[8] - 0.5).abs() < 1e-15, "half way down: {}", lr[8]);
        assert!(lr.windows(2).skip(4).all(|w| w[1] < w[0]), "{lr:?}");
        assert_eq!(warmup_cosine(12, 4, 12, 1.0), 0.0);
        assert_eq!(warmup_cosine(50, 4, 12, 1.0), 0.0, "past the end stays at 0");
    }

    #[test]
    fn a_warmup_longer_than_the_run_is_cut_to_it() {
        assert_eq!(warmup_cosine(0, 10, 2, 2.0), 1.0);
        assert_eq!(warmup_cosine(1, 10, 2, 2.0), 2.0);
        assert_eq!(warmup_cosine(0, 0, 0, 3.0), 3.0, "no warmup starts at the peak");
    }

    #[test]
    fn ema_decay_by_hand() {
        // 1 - 2^-0.75 after the first update; diffusion_policy's docstring: power 3/4
        // reaches 0.999 at about 10k steps.
        assert!((ema_decay(1, 0.75, 0.9999) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-15);
        assert!((ema_decay(10_000, 0.75, 0.9999) - 0.999).abs() < 1e-4);
        assert_eq!(ema_decay(u64::MAX / 2, 0.75, 0.9999), 0.9999, "clamped");
        assert_eq!(ema_decay(0, 0.75, 0.9999), 0.0, "no update yet: the live weights");
        assert_eq!(ema_decay(500, 0.0, 0.9999), 0.0, "power 0 keeps no average");
    }

    fn c(epoch: u32, successes: u32, val_loss: Option<f64>) -> Checkpoint {
        Checkpoint { epoch, successes, trials: 10, val_loss }
    }

    #[test]
    fn the_most_successful_checkpoint_is_kept_then_the_lowest_loss_then_the_latest() {
        assert_eq!(best_checkpoint(&[]), None);
        let runs = [c(5, 3, Some(-1.0)), c(10, 7, Some(-2.0)), c(15, 6, Some(-3.0))];
        assert_eq!(best_checkpoint(&runs), Some(1));
        let tie = [c(5, 7, Some(-1.0)), c(10, 7, Some(-2.0)), c(15, 7, Some(-1.5))];
        assert_eq!(best_checkpoint(&tie), Some(1));
        let equal = [c(5, 7, None), c(10, 7, None)];
        assert_eq!(best_checkpoint(&equal), Some(1), "the latest of equals");
    }

    fn outcomes(successes: &[usize]) -> Vec<bool> {
        (0..10).map(|i| successes.contains(&i)).collect()
    }

    #[test]
    fn a_fine_tune_replaces_its_parent_only_with_a_significantly_better_checkpoint() {
        assert_eq!(kept_over_parent(&[], REPLACE_Z), None);
        let parent = outcomes(&[0, 1, 2]);
        // +2 with no loss: 2 >= 1.645 * sqrt(2) = 2.33 fails; +3 with no loss: 3 >= 2.85.
        let plus_two = outcomes(&[0, 1, 2, 3, 4]);
        let plus_three = outcomes(&[0, 1, 2, 3, 4, 5]);
        assert_eq!(kept_over_parent(&[parent.clone(), plus_two.clone()], REPLACE_Z), Some(0));
        assert_eq!(
            kept_over_parent(&[parent.clone(), plus_two.clone(), plus_three.clone()], REPLACE_Z),
            Some(2)
        );
        // +3 net from 4 won and 1 lost: 3 >= 1.645 * sqrt(5) = 3.68 fails.
        let churned = outcomes(&[1, 2, 3, 4, 5, 6]);
        assert_eq!(kept_over_parent(&[parent.clone(), churned], REPLACE_Z), Some(0));
        // Among significant ones, the most successes; the earliest of equals.
        let plus_four = outcomes(&[0, 1, 2, 3, 4, 5, 6]);
        let again = plus_four.clone();
        assert_eq!(kept_over_parent(&[parent.clone(), plus_three, plus_four, again], REPLACE_Z), Some(2));
        assert_eq!(kept_over_parent(&[parent.clone(), parent.clone()], 0.0), Some(0), "ties keep the parent");
        assert_eq!(kept_over_parent(&[parent, plus_two], 0.0), Some(1), "z 0: any gain");
    }

    #[test]
    fn evaluation_epochs() {
        let at: Vec<u32> = (1..=12).filter(|&e| evaluates_after(e, 12, 5)).collect();
        assert_eq!(at, [5, 10, 12]);
        let at: Vec<u32> = (1..=3).filter(|&e| evaluates_after(e, 3, 0)).collect();
        assert_eq!(at, [3]);
    }
}
