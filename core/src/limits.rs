//! Upper bounds on every count and size that a spec, a job or a flag can ask for.
//!
//! A count is never trusted as an allocation size: before these bounds, `trials =
//! 4294967295, batch = 1` made the coordinator plan four billion jobs and abort on
//! every start-up with that experiment in its database. Each bound is far above what
//! the paper's experiments need (thousands of trials, 50-step chunks, MLPs of a few
//! hundred units) and low enough that planning and allocating it is cheap. The README
//! lists them ("Limits").

/// Trials per arm, rollouts collected per round, and held-out selection trials.
pub const TRIALS: u32 = 1_000_000;
/// Scripted demonstrations of an experiment.
pub const DEMOS: u32 = 1_000_000;
/// Jobs one stage is split into (`trials / batch`, `episodes / batch`): the planner
/// stores each job, so this bounds its work and memory whatever the counts.
pub const JOBS_PER_STAGE: u32 = 100_000;
/// Steps of an episode (`max_steps`), of a pause or of a perturbation.
pub const STEPS: u32 = 100_000;
/// Actions of a chunk, of an open loop, of an idle window.
pub const CHUNK: u32 = 1_000;
/// Training and fine-tuning epochs.
pub const EPOCHS: u32 = 10_000;
/// Samples of a training batch; steps of a learning-rate warmup.
pub const TRAIN_BATCH: u32 = 65_536;
pub const WARMUP_STEPS: u32 = 10_000_000;
/// Width of a hidden layer (BC and RND networks), and their depth.
pub const WIDTH: u32 = 8_192;
pub const LAYERS: usize = 16;
/// Candidate actions RND scores per query.
pub const RND_SAMPLES: u32 = 1_024;
/// Action coordinates of a reported episode's per-coordinate variances (ALOHA has 14).
pub const ACTION_COORDINATES: usize = 256;
/// Improvement rounds, arms and early-stopping patience.
pub const ROUNDS: u32 = 100;
pub const ARMS: usize = 1_000;

/// `value` within `min..=max`, or a message that names the key, the value and the range.
pub fn count(key: &str, value: u64, min: u64, max: u64) -> Result<(), String> {
    if (min..=max).contains(&value) {
        return Ok(());
    }
    let range = if value < min && min == 1 { "at least 1".to_owned() } else { format!("{min} to {max}") };
    Err(format!("{key} = {value}: expected {range}"))
}

/// How many jobs `units` split into batches of `batch` make, checked against
/// [`JOBS_PER_STAGE`].
pub fn jobs(what: &str, units: u32, batch: u32) -> Result<(), String> {
    let jobs = units.div_ceil(batch.max(1));
    if jobs > JOBS_PER_STAGE {
        return Err(format!(
            "{what} = {units} in batches of {batch} is {jobs} jobs: expected at most {JOBS_PER_STAGE} per stage (raise batch)"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_name_key_value_and_range() {
        assert_eq!(count("trials", 5, 1, 10), Ok(()));
        assert_eq!(count("trials", 0, 1, 10), Err("trials = 0: expected at least 1".to_owned()));
        assert_eq!(count("trials", 11, 1, 10), Err("trials = 11: expected 1 to 10".to_owned()));
        assert_eq!(count("samples", 1, 2, 9), Err("samples = 1: expected 2 to 9".to_owned()));
    }

    /// 4,294,967,295 trials in batches of 1 were four billion jobs; 1,000,000 in
    /// batches of 10 are the most a stage may have.
    #[test]
    fn jobs_per_stage_are_bounded() {
        assert_eq!(jobs("trials", 1_000_000, 10), Ok(()));
        assert_eq!(
            jobs("trials", 1_000_000, 9),
            Err("trials = 1000000 in batches of 9 is 111112 jobs: expected at most 100000 per stage (raise batch)"
                .to_owned())
        );
        assert!(jobs("trials", u32::MAX, 1).is_err());
    }
}
