//! Confirmations (`flywheel_core::confirm`): an ended experiment's policies run again
//! as an experiment of their own on a fresh trial seed, and what an experiment's
//! results show of them (its claims checked, the size of the search it came from).
//! The decisions are the core's; this module reads the database for them.

use flywheel_core::bundle::short;
use std::collections::{BTreeMap, BTreeSet};

use flywheel_core::confirm::{self, Confirmation, Evaluated, Searched};
use flywheel_core::job::{RolloutJob, SELECT_STREAM};
use flywheel_core::pipeline::{JobKind, Stage};
use flywheel_core::results::{self, Results};
use flywheel_core::schedule::ExperimentState;
use flywheel_core::spec::{PolicyRef, Spec};
use tonic::Status;

use super::Coordinator;
use super::driver::stored_spec;
use crate::db::{EpisodeRow, ExperimentRow};

/// A confirmation as [`Coordinator::confirm`] made or found it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Confirmed {
    pub experiment_id: String,
    /// False when it was there already (the same confirmation submitted again).
    pub created: bool,
    pub index: u32,
    pub seed: u64,
}

/// Every stored experiment whose spec still reads, with it, in submission order.
async fn stored(coordinator: &Coordinator) -> Result<Vec<(ExperimentRow, Spec)>, Status> {
    Ok(coordinator
        .inner
        .db
        .experiments()
        .await?
        .into_iter()
        .filter_map(|row| {
            let spec = serde_json::from_str::<Spec>(&row.spec_json).ok()?;
            Some((row, spec))
        })
        .collect())
}

impl Coordinator {
    /// Confirms experiment `id` (by id, id prefix or name) on `trials` fresh trials per
    /// policy (default: its `[confirm]` trials, else its own): each arm's policy of each
    /// round with its strategy, as a new experiment on the next confirmation seed.
    pub async fn confirm(&self, id: &str, trials: Option<u32>) -> Result<Confirmed, Status> {
        let row = self.experiment_row(id).await?;
        if row.state == ExperimentState::Running {
            return Err(Status::failed_precondition(format!(
                "experiment {} is still running: confirm it once it ended",
                short(&row.id)
            )));
        }
        let spec = stored_spec(&row).map_err(|e| Status::failed_precondition(format!("{}: {e}", row.id)))?;
        self.confirm_spec(&row.id, &spec, trials, false).await
    }

    /// The confirmation of experiment `id` (`spec`); with `once`, the one it has when
    /// it has one (the `[confirm]` stage, which runs once).
    pub(super) async fn confirm_spec(
        &self,
        id: &str,
        spec: &Spec,
        trials: Option<u32>,
        once: bool,
    ) -> Result<Confirmed, Status> {
        if let Some(c) = &spec.confirms {
            return Err(Status::invalid_argument(format!(
                "experiment {} is a confirmation (of {}): confirm that one again instead",
                short(id),
                short(&c.experiment)
            )));
        }
        // One at a time, so that two confirmations never draw the same index.
        let _one = self.inner.confirming.lock().await;
        let all = stored(self).await?;
        let trials = trials.or(spec.confirm.map(|c| c.trials)).unwrap_or(spec.trials);
        // `[confirm]` runs once; `flywheel confirm` again after an interruption resumes
        // the confirmation it left running (the same trials), and otherwise draws anew.
        if let Some((row, c)) = all.iter().find(|(row, s)| {
            s.confirms.as_ref().is_some_and(|c| c.experiment == id)
                && (once || (row.state == ExperimentState::Running && s.trials == trials))
        }) {
            let index = c.confirms.as_ref().map_or(0, |c| c.index);
            return Ok(Confirmed { experiment_id: row.id.clone(), created: false, index, seed: c.seed });
        }
        let done = all.iter().filter(|(_, s)| s.confirms.is_some()).count() as u32;
        let mut used: BTreeSet<u64> = BTreeSet::from([SELECT_STREAM]);
        for (_, s) in &all {
            used.insert(s.seed);
            used.extend(s.demos.as_ref().map(|d| d.seed));
        }
        let (index, seed) = confirm::allocate(done, &used);
        let evaluated = self.evaluated(id, spec).await?;
        let confirmation = confirm::confirmation_spec(spec, id, &evaluated, trials, index, seed)
            .map_err(|e| Status::failed_precondition(format!("experiment {}: {e}", short(id))))?;
        let (experiment_id, created) = self.submit_spec(confirmation).await?;
        let _ =
            self.inner.db.record_event("confirm", &format!("{id} by {experiment_id} (index {index})")).await;
        Ok(Confirmed { experiment_id, created, index, seed })
    }

    /// The policies experiment `id` evaluated, per arm and round, as its evaluation
    /// jobs name them (a fine-tune that kept its parent evaluates the parent).
    async fn evaluated(&self, id: &str, spec: &Spec) -> Result<Vec<Evaluated>, Status> {
        let mut evaluated = Vec::new();
        for job in self.inner.db.jobs(id).await? {
            let Some(kind) = JobKind::parse(&job.kind) else { continue };
            let Some(Stage::Eval { arm, round }) =
                Stage::of_job(spec, kind, job.arm, job.round, job.trial_start)
            else {
                continue;
            };
            let Some(payload) = job.payload_json.as_deref() else { continue };
            let rollout: RolloutJob = serde_json::from_str(payload)
                .map_err(|e| Status::internal(format!("job {}: stored rollout: {e}", job.id)))?;
            let policy = match &rollout.served {
                // A served policy is named by its server's id, which the spec pinned.
                Some(_) => spec
                    .policies
                    .values()
                    .find(|p| matches!(p, PolicyRef::Served { id: Some(i), .. } if *i == rollout.policy))
                    .cloned()
                    .ok_or_else(|| {
                        Status::internal(format!(
                            "job {}: served policy {} is not in the spec",
                            job.id, rollout.policy
                        ))
                    })?,
                None => PolicyRef::Artifact(rollout.policy),
            };
            evaluated.push(Evaluated { arm, round, policy });
        }
        Ok(evaluated)
    }

    /// `results` with the experiment's confirmations (their claims checked) and, for
    /// an experiment that is not itself a confirmation, how many were run on the same
    /// evaluation trials before it.
    pub(super) async fn with_confirmations(
        &self,
        row: &ExperimentRow,
        spec: &Spec,
        results: &mut Results,
    ) -> Result<(), Status> {
        let all = stored(self).await?;
        if spec.confirms.is_none() {
            let mut policies: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
            for (experiment, policy) in self.inner.db.round0_policies().await? {
                policies.entry(experiment).or_default().insert(policy);
            }
            let searched: Vec<Searched> = all
                .iter()
                .map(|(r, s)| Searched {
                    experiment_id: r.id.clone(),
                    seq: r.seq,
                    task: s.task.clone(),
                    seed: s.seed,
                    policies: policies.remove(&r.id).unwrap_or_default(),
                    confirmation: s.confirms.is_some(),
                })
                .collect();
            if let Some(this) = searched.iter().find(|s| s.experiment_id == row.id) {
                results.searched_before = Some(confirm::searched_before(this, &searched));
            }
        }
        for (c_row, c_spec) in
            all.iter().filter(|(_, s)| s.confirms.as_ref().is_some_and(|c| c.experiment == row.id))
        {
            let trials: Vec<results::Trial> =
                self.inner.db.episodes(&c_row.id).await?.into_iter().map(EpisodeRow::into_trial).collect();
            let claims = confirm::claims(spec, results, c_spec, &trials);
            results.confirmations.push(Confirmation {
                experiment_id: c_row.id.clone(),
                index: c_spec.confirms.as_ref().map_or(0, |c| c.index),
                seed: c_spec.seed,
                state: c_row.state.to_string(),
                trials: c_spec.trials,
                claims,
            });
        }
        Ok(())
    }
}
