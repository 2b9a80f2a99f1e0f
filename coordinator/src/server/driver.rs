//! Driving experiments through their pipelines: submit a spec, plan the stages its
//! finished jobs unlock (`advance`), and end what has ended (`settle`); and rebuilding a
//! running experiment from its stored jobs at start-up (`load`).

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::ops::Range;

use flywheel_core::bundle::sha256_hex;
use flywheel_core::job::FineTuneJob;
use flywheel_core::pipeline;
use flywheel_core::pipeline::Facts;
use flywheel_core::pipeline::JobKind;
use flywheel_core::pipeline::Stage;
use flywheel_core::pipeline::Work;
use flywheel_core::schedule::Change;
use flywheel_core::schedule::Job;
use flywheel_core::schedule::JobState;
use flywheel_core::schedule::Order;
use flywheel_core::schedule::Progress;
use flywheel_core::schedule::plan_batches;
use flywheel_core::schedule::{ExperimentState, JobStatus};
use flywheel_core::sequential;
use flywheel_core::sequential::Anytime;
use flywheel_core::spec::Spec;
use flywheel_core::spec::{DemoSource, PolicyRef};
use tonic::Status;

use crate::db::ArmRow;
use crate::db::ExperimentRow;
use crate::db::JobUpdate;
use crate::db::NewJob;
use crate::db::now_unix_ms;

use super::{Coordinator, JobEntry, Payload, Running};

pub(super) fn job_update(change: &Change, error: Option<String>) -> JobUpdate {
    let worker_id = match &change.state {
        JobState::Leased { worker, .. } => Some(worker.clone()),
        _ => None,
    };
    let last_error = match &change.state {
        JobState::Failed { reason } => Some(reason.clone()),
        _ => error,
    };
    JobUpdate {
        job: change.job,
        state: change.state.status(),
        attempt: change.attempt,
        worker_id,
        last_error,
        output: None,
    }
}

/// The key a stage's output is cached under: its kind and whole input.
pub(super) fn stage_key(kind: JobKind, payload: &str) -> String {
    sha256_hex(format!("{}\n{payload}", kind.name()).as_bytes())
}

/// The scheduler's hand-out order of a job of `stage`.
pub(super) fn order(seq: u64, stage: &Stage, spec: &Spec, trial_start: u32) -> Order {
    let (round, phase) = stage.priority();
    Order { experiment: seq, round, phase, trial_start, arm: stage.columns(spec).0 }
}

/// An experiment's stored spec, checked again: bounds may have come since it was
/// stored, and planning a spec that breaks them could exhaust memory.
pub(super) fn stored_spec(row: &ExperimentRow) -> Result<Spec, String> {
    let spec: Spec = serde_json::from_str(&row.spec_json).map_err(|e| format!("stored spec: {e}"))?;
    spec.check().map_err(|(_, message)| format!("stored spec: {message}"))?;
    Ok(spec)
}

/// A running experiment as stored: its spec (checked again, since bounds may have come
/// since it was stored) with its jobs' stages and the work of those still queued, and
/// its jobs for the scheduler.
pub(super) fn load(
    row: &ExperimentRow,
    rows: Vec<crate::db::JobRow>,
    recorded: &[(u32, u32, u32, bool)],
) -> Result<(Running, Vec<Job>), String> {
    let spec = stored_spec(row)?;
    let mut running = Running::new(spec, row.seq as u64);
    for &(arm, round, trial, success) in recorded {
        running.record_outcome(arm, round, trial, success);
    }
    let mut jobs = Vec::new();
    for j in rows {
        let corrupt = || format!("job {}: kind {:?} fits no stage", j.id, j.kind);
        let kind = JobKind::parse(&j.kind).ok_or_else(corrupt)?;
        let stage = Stage::of_job(&running.spec, kind, j.arm, j.round, j.trial_start).ok_or_else(corrupt)?;
        let mut job = Job {
            id: j.id,
            experiment: row.id.clone(),
            order: order(running.seq, &stage, &running.spec, j.trial_start),
            need: stage.need(&running.spec),
            trial_end: j.trial_end,
            attempt: j.attempt,
            // A lease does not outlive the coordinator that granted it: queued again.
            state: match j.state {
                JobStatus::Done => JobState::Done,
                JobStatus::Failed => JobState::Failed { reason: j.last_error.clone().unwrap_or_default() },
                JobStatus::Cancelled => JobState::Cancelled,
                JobStatus::Skipped => JobState::Skipped,
                JobStatus::Queued | JobStatus::Leased => JobState::Queued,
            },
            recorded: Default::default(),
        };
        if kind == JobKind::Rollout {
            job.recorded = recorded
                .iter()
                .filter(|(a, r, t, _)| *a == j.arm && *r == j.round && job.trials().contains(t))
                .map(|(_, _, t, _)| *t)
                .collect();
        }
        let mut payload = None;
        match (&j.output_artifact, &job.state) {
            (Some(output), JobState::Done) => {
                running.outputs.insert(stage.clone(), output.clone());
            }
            _ if job.state == JobState::Queued => {
                let json = match &j.payload_json {
                    Some(p) => p.clone(),
                    // A rollout stored before jobs carried payloads: its spec names
                    // artifacts only, so planning it needs no facts.
                    None => match pipeline::work(&running.spec, &Facts::default(), &stage) {
                        Some(Work::Rollouts { job, .. }) => {
                            serde_json::to_string(&job).expect("jobs serialise")
                        }
                        _ => return Err(corrupt()),
                    },
                };
                payload = Some(Payload { kind, json });
            }
            _ => {}
        }
        running.jobs.insert(j.id, JobEntry { stage, payload });
        jobs.push(job);
    }
    Ok((running, jobs))
}

impl Coordinator {
    /// Creates the jobs of every stage of `experiment_id` whose inputs are now done
    /// (outputs already cached from identical work are reused at once), until nothing
    /// more can start.
    ///
    /// A rollout job whose identical work (payload and trials) another experiment, or
    /// another round of this one, has done is made by copying that job's episodes
    /// (`Db::reusable_rollout`): the points of a sweep over keys that leave some
    /// rollouts unchanged (the stopping rule, the rounds' recipe) run those once, and a
    /// round that evaluates the same policy again does not run it again. Rollouts of a
    /// served policy are never copied: its answers are its server's, not the payload's.
    ///
    /// A stage whose identical work (kind, payload and trials) is being made by a
    /// running experiment right now (the points of a sweep share their demonstrations,
    /// trainings and rollouts) waits for it instead (`Running::waiting`): when that job
    /// ends, its output or episodes are reused, or, when it failed, this experiment
    /// makes its own.
    ///
    /// Returns whether it copied any episodes (they can stop an evaluation).
    pub(super) async fn advance(&self, experiment_id: &str) -> Result<bool, Status> {
        let _guard = self.inner.advancing.lock().await;
        let mut waiting = BTreeSet::new();
        let result = self.advance_planned(experiment_id, &mut waiting).await;
        if let Some(running) = self.inner.experiments.lock().expect("experiments lock").get_mut(experiment_id)
        {
            running.waiting = waiting;
        }
        result
    }

    async fn advance_planned(
        &self,
        experiment_id: &str,
        waiting: &mut BTreeSet<Stage>,
    ) -> Result<bool, Status> {
        let mut copied_any = false;
        loop {
            let (spec, planned) = {
                let scheduler = self.inner.scheduler.lock().expect("scheduler lock");
                let experiments = self.inner.experiments.lock().expect("experiments lock");
                let Some(running) = experiments.get(experiment_id) else { return Ok(copied_any) };
                (running.spec.clone(), pipeline::next(&running.spec, &running.facts(&scheduler)))
            };
            let planned: Vec<_> = planned.into_iter().filter(|p| !waiting.contains(&p.stage)).collect();
            if planned.is_empty() {
                return Ok(copied_any);
            }
            let mut jobs: Vec<(Stage, NewJob)> = Vec::new();
            // The rollout stages whose jobs an identical job (done or running) may stand for.
            let mut shared = BTreeSet::new();
            for p in planned {
                let (arm, round) = p.stage.columns(&spec);
                let kind = p.stage.kind();
                let single = |payload: String| NewJob {
                    kind: kind.name(),
                    arm,
                    round,
                    trials: 0..1,
                    payload_json: payload,
                    output: None,
                    reuse: None,
                };
                match p.work {
                    Work::Rollouts { job, trials } => {
                        let payload = serde_json::to_string(&job).expect("jobs serialise");
                        let shareable = job.served.is_none();
                        if shareable {
                            shared.insert(p.stage.clone());
                        }
                        for batch in plan_batches(trials, spec.batch) {
                            let at = (experiment_id, arm, round);
                            let reuse = if shareable {
                                self.inner.db.reusable_rollout(at, &payload, batch.clone()).await?
                            } else {
                                None
                            };
                            jobs.push((
                                p.stage.clone(),
                                NewJob { trials: batch, reuse, ..single(payload.clone()) },
                            ));
                        }
                    }
                    Work::Demos(d) => {
                        jobs.push((p.stage, single(serde_json::to_string(&d).expect("jobs serialise"))))
                    }
                    Work::Train(t) => {
                        jobs.push((p.stage, single(serde_json::to_string(&t).expect("jobs serialise"))))
                    }
                    Work::FineTune { parent, config, episodes_of, demos, select } => {
                        let mut episodes = Vec::new();
                        for (arm, round, trials) in episodes_of {
                            let artifacts =
                                self.inner.db.episode_artifacts(experiment_id, arm, round, trials).await?;
                            let kept: Option<Vec<String>> = artifacts.into_iter().collect();
                            episodes.extend(kept.ok_or_else(|| {
                                Status::internal(format!(
                                    "{}: a collected episode was not kept",
                                    p.stage.label(&spec)
                                ))
                            })?);
                        }
                        let job = FineTuneJob { parent, episodes, demos, config, select };
                        jobs.push((p.stage, single(serde_json::to_string(&job).expect("jobs serialise"))));
                    }
                }
            }
            for (stage, job) in &mut jobs {
                if stage.kind().has_output() {
                    let key = stage_key(stage.kind(), &job.payload_json);
                    if let Some((artifact, report)) = self.inner.db.stage_output(&key).await?
                        && self.artifact_path(&artifact).is_file()
                    {
                        job.output = Some((artifact, report));
                    }
                }
            }
            let elsewhere = self.made_elsewhere(&jobs, &shared);
            jobs.retain(|(stage, _)| {
                let wait = elsewhere.contains(stage);
                if wait {
                    waiting.insert(stage.clone());
                }
                !wait
            });
            let new: Vec<NewJob> = jobs.iter().map(|(_, j)| j.clone()).collect();
            let inserted = self.inner.db.insert_jobs(experiment_id, &new).await?;
            let mut reused: BTreeMap<Stage, (u64, u32)> = BTreeMap::new();
            {
                let mut scheduler = self.inner.scheduler.lock().expect("scheduler lock");
                let mut experiments = self.inner.experiments.lock().expect("experiments lock");
                let Some(running) = experiments.get_mut(experiment_id) else { return Ok(copied_any) };
                for (inserted, (stage, job)) in inserted.into_iter().zip(jobs) {
                    let id = inserted.id;
                    let done = job.output.is_some() || job.reuse.is_some();
                    if job.reuse.is_some() {
                        let (arm, round) = stage.columns(&spec);
                        for &(trial, success) in &inserted.copied {
                            running.record_outcome(arm, round, trial, success);
                        }
                        let count = reused.entry(stage.clone()).or_default();
                        count.0 += 1;
                        count.1 += inserted.copied.len() as u32;
                        copied_any = true;
                    }
                    let mut payload = None;
                    if let Some((artifact, _)) = job.output {
                        running.outputs.insert(stage.clone(), artifact);
                    } else if !done {
                        payload = Some(Payload { kind: stage.kind(), json: job.payload_json });
                    }
                    scheduler.insert(Job {
                        id,
                        experiment: experiment_id.to_owned(),
                        order: order(running.seq, &stage, &spec, job.trials.start),
                        need: stage.need(&spec),
                        trial_end: job.trials.end,
                        attempt: 0,
                        state: if done { JobState::Done } else { JobState::Queued },
                        recorded: Default::default(),
                    });
                    running.jobs.insert(id, JobEntry { stage, payload });
                }
            }
            for (stage, (jobs, trials)) in reused {
                let detail =
                    format!("{experiment_id} {}: {trials} trials of {jobs} jobs", stage.label(&spec));
                let _ = self.inner.db.record_event("reused", &detail).await;
            }
            if copied_any {
                self.inner.progress.send_modify(|p| *p += 1);
            }
        }
    }

    /// The stages of `jobs` (to be created) with a job that is neither cached nor
    /// copied and whose identical work (kind, payload and trials) a job of a running
    /// experiment is doing now: outputs, and the rollouts of the `shared` stages.
    fn made_elsewhere(&self, jobs: &[(Stage, NewJob)], shared: &BTreeSet<Stage>) -> BTreeSet<Stage> {
        let wanted: Vec<(&Stage, &NewJob)> = jobs
            .iter()
            .filter(|(s, j)| {
                j.output.is_none() && j.reuse.is_none() && (s.kind().has_output() || shared.contains(s))
            })
            .map(|(s, j)| (s, j))
            .collect();
        if wanted.is_empty() {
            return BTreeSet::new();
        }
        let scheduler = self.inner.scheduler.lock().expect("scheduler lock");
        let experiments = self.inner.experiments.lock().expect("experiments lock");
        // This experiment's own open jobs count too (a later round evaluating the
        // policy an earlier round is evaluating still), never of the same stage: a
        // stage's jobs are created together, and these are not created yet.
        let open: HashSet<(JobKind, &str, Range<u32>)> = experiments
            .values()
            .flat_map(|running| &running.jobs)
            .filter_map(|(id, entry)| {
                let job = scheduler.job(*id).filter(|j| !j.state.finished())?;
                let payload = entry.payload.as_ref()?;
                Some((payload.kind, payload.json.as_str(), job.trials()))
            })
            .collect();
        wanted
            .into_iter()
            .filter(|(stage, job)| {
                open.contains(&(stage.kind(), job.payload_json.as_str(), job.trials.clone()))
            })
            .map(|(stage, _)| stage.clone())
            .collect()
    }

    /// Settles the experiments that wait for another's stage (after a job with an
    /// output ended: done, they reuse it; failed, they make their own).
    pub(super) async fn settle_waiting(&self) {
        let ids: Vec<String> = {
            let experiments = self.inner.experiments.lock().expect("experiments lock");
            experiments.iter().filter(|(_, r)| !r.waiting.is_empty()).map(|(id, _)| id.clone()).collect()
        };
        for id in ids {
            self.settle(&id).await;
        }
    }

    /// Settles the experiments all of whose jobs have ended: normally they were settled
    /// when their last job ended, unless marking them failed (a write error).
    pub(super) async fn settle_ended(&self) {
        let ended: Vec<String> = {
            let scheduler = self.inner.scheduler.lock().expect("scheduler lock");
            let experiments = self.inner.experiments.lock().expect("experiments lock");
            experiments.keys().filter(|id| scheduler.progress(id) != Progress::Running).cloned().collect()
        };
        for id in ended {
            self.settle(&id).await;
        }
    }

    /// Settles every running experiment (after a restart, or lease expiries).
    pub(super) async fn settle_all(&self) {
        let ids: Vec<String> =
            self.inner.experiments.lock().expect("experiments lock").keys().cloned().collect();
        for id in ids {
            self.settle(&id).await;
        }
    }

    /// Skips the jobs of every evaluation that the stopping rule stopped, from their
    /// first trial at or past its stopping point on (a job across the point runs on:
    /// its trials before it count). Jobs in flight past it run to their end; their
    /// trials are recorded and the results leave them out.
    pub(super) async fn stop_evaluations(&self, experiment_id: &str) {
        let (changes, stopped) = {
            let mut scheduler = self.inner.scheduler.lock().expect("scheduler lock");
            let mut experiments = self.inner.experiments.lock().expect("experiments lock");
            let Some(running) = experiments.get_mut(experiment_id) else { return };
            if running.spec.stop_rule(0).is_none() {
                return;
            }
            let evaluations = sequential::evaluate(&running.spec, &running.outcomes);
            let mut changes = Vec::new();
            let mut stopped = BTreeMap::new();
            for (id, entry) in &mut running.jobs {
                let Stage::Eval { arm, round } = entry.stage else { continue };
                let Some(anytime @ Anytime { trials, stop: Some(_), .. }) = evaluations.get(&(arm, round))
                else {
                    continue;
                };
                if scheduler.job(*id).is_some_and(|j| j.order.trial_start >= *trials)
                    && let Some(change) = scheduler.skip(*id)
                {
                    entry.payload = None;
                    changes.push(change);
                    let why = anytime.stopped(|a| running.spec.arm_name(a)).unwrap_or_default();
                    stopped.insert(entry.stage.label(&running.spec), why);
                }
            }
            (changes, stopped)
        };
        if changes.is_empty() {
            return;
        }
        self.write(changes.iter().map(|c| job_update(c, None)).collect()).await;
        for (stage, why) in stopped {
            let _ = self.inner.db.record_event("stopped", &format!("{experiment_id} {stage}: {why}")).await;
        }
    }

    /// Skips what the stopping rule no longer needs, plans what the ended jobs of
    /// `experiment_id` unlock, then marks it done when every stage is done, or failed
    /// when a job failed and nothing is left running.
    ///
    /// Episodes copied from another experiment's jobs can stop an evaluation and end
    /// stages at once, so it goes round again until nothing is copied.
    pub(super) async fn settle(&self, experiment_id: &str) {
        loop {
            self.stop_evaluations(experiment_id).await;
            match self.advance(experiment_id).await {
                Ok(true) => continue,
                Ok(false) => break,
                Err(e) => {
                    let detail = format!("{experiment_id}: {}", e.message());
                    let _ = self.inner.db.record_event("pipeline", &detail).await;
                    break;
                }
            }
        }
        let ended = {
            let scheduler = self.inner.scheduler.lock().expect("scheduler lock");
            let experiments = self.inner.experiments.lock().expect("experiments lock");
            experiments.get(experiment_id).and_then(|running| {
                let state = match scheduler.progress(experiment_id) {
                    Progress::Running => None,
                    // A stage it needs is being made by another experiment.
                    _ if !running.waiting.is_empty() => None,
                    Progress::Failed => Some(ExperimentState::Failed),
                    Progress::Done if pipeline::complete(&running.spec, &running.facts(&scheduler)) => {
                        Some(ExperimentState::Done)
                    }
                    // Every job ended yet stages are missing: a stage could not be planned.
                    Progress::Done => Some(ExperimentState::Failed),
                };
                // The spec is copied only for an experiment that ends with `[confirm]`.
                state.map(|s| (s, running.spec.confirm.is_some().then(|| running.spec.clone())))
            })
        };
        if let Some((state, confirm)) = ended {
            // `[confirm]`, the last stage: submitted before the experiment reads done, so
            // that whoever waits for it finds its confirmation there. A confirmation that
            // cannot be made is an event; the experiment's own results stand.
            if let (ExperimentState::Done, Some(spec)) = (state, confirm)
                && let Err(e) = Box::pin(self.confirm_spec(experiment_id, &spec, None, true)).await
            {
                let detail = format!("{experiment_id}: [confirm]: {}", e.message());
                let _ = self.inner.db.record_event("confirm", &detail).await;
            }
            // Wait for the writer to commit what came before.
            let _ = self.commit(vec![], vec![]).await;
            match self.inner.db.set_experiment_state(experiment_id, state).await {
                Ok(()) => {
                    self.inner.experiments.lock().expect("experiments lock").remove(experiment_id);
                    let _ =
                        self.inner.db.record_event("experiment", &format!("{experiment_id} {state}")).await;
                }
                // It stays running in memory; the lease-expiry tick settles it again.
                Err(e) => eprintln!("coordinator: marking {experiment_id} {state} failed (retried): {e}"),
            }
        }
        self.inner.progress.send_modify(|p| *p += 1);
    }

    /// The experiment a job belongs to.
    pub(super) fn experiment_of(&self, job: u64) -> Option<String> {
        self.inner.scheduler.lock().expect("scheduler lock").job(job).map(|j| j.experiment.clone())
    }

    /// Applies `f` to the entry of `job` in its running experiment (`None` when the
    /// job is unknown or its experiment has ended).
    pub(super) fn with_job<T>(&self, job: u64, f: impl FnOnce(&mut JobEntry) -> T) -> Option<T> {
        let experiment = self.experiment_of(job)?;
        let mut experiments = self.inner.experiments.lock().expect("experiments lock");
        experiments.get_mut(&experiment)?.jobs.get_mut(&job).map(f)
    }

    /// Submits a validated spec whose given policies are artifacts already stored; its
    /// first stages are queued at once. The same spec again is the same experiment.
    pub async fn submit_spec(&self, spec: Spec) -> Result<(String, bool), Status> {
        self.writable()?;
        spec.check().map_err(|(_, message)| Status::invalid_argument(message))?;
        // A given artifact (a policy, recorded demonstrations) must be stored already.
        let stored = |field: &str, hash: &str| {
            if self.artifact_path(hash).is_file() {
                Ok(())
            } else {
                Err(Status::failed_precondition(format!(
                    "{field}: artifact {hash} is not on the coordinator: upload it first"
                )))
            }
        };
        for (key, policy) in &spec.policies {
            match policy {
                PolicyRef::Artifact(hash) => stored(&format!("policies.{key}"), hash)?,
                PolicyRef::Path(path) => {
                    return Err(Status::invalid_argument(format!(
                        "policies.{key} = {path:?} is a local path: submit uploads it and sends its hash"
                    )));
                }
                PolicyRef::Served { id: Some(_), .. } => {}
                PolicyRef::Served { url, id: None, .. } => {
                    return Err(Status::invalid_argument(format!(
                        "policies.{key}: the policy served at {url} has no id: submit asks the server (Describe) and \
                         pins it"
                    )));
                }
            }
        }
        match spec.demos.as_ref().and_then(|d| d.from.as_ref()) {
            Some(DemoSource::Artifact(hash)) => stored("demos.from", hash)?,
            Some(DemoSource::Path(path)) => {
                return Err(Status::invalid_argument(format!(
                    "demos.from = {path:?} is a local path: submit bundles and uploads it and sends its hash"
                )));
            }
            None => {}
        }
        let id = spec.id();
        if self.inner.db.experiment(&id).await?.is_some() {
            return Ok((id, false));
        }
        let seq = self.inner.db.next_experiment_seq().await?;
        let arms: Vec<ArmRow> = spec
            .arms
            .iter()
            .enumerate()
            .map(|(i, arm)| ArmRow {
                arm: i as u32,
                name: arm.name.clone(),
                strategy_json: serde_json::to_string(&arm.strategy).expect("strategies serialise"),
                policy_artifact: match &spec.policies.get(&arm.policy) {
                    Some(PolicyRef::Artifact(h)) => h.clone(),
                    Some(PolicyRef::Path(p)) => p.clone(),
                    Some(PolicyRef::Served { url, id, .. }) => {
                        format!("served:{}@{url}", id.as_deref().unwrap_or_default())
                    }
                    None => format!("train:{}", arm.policy),
                },
            })
            .collect();
        let row = ExperimentRow {
            id: id.clone(),
            seq,
            name: spec.name.clone(),
            spec_json: serde_json::to_string(&spec).expect("specs serialise"),
            state: ExperimentState::Running,
            created_unix_ms: now_unix_ms(),
            finished_unix_ms: None,
            error: None,
        };
        self.inner.db.insert_experiment(&row, &arms).await?;
        self.inner
            .experiments
            .lock()
            .expect("experiments lock")
            .insert(id.clone(), Running::new(spec, seq as u64));
        let _ = self.inner.db.record_event("submitted", &id).await;
        self.settle(&id).await;
        Ok((id, true))
    }

    /// A completed job's output artifact and report.
    pub async fn job_output(&self, job: u64) -> crate::Result<Option<(String, String)>> {
        self.inner.db.job_output(job).await
    }
}
