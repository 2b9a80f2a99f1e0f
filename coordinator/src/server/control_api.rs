//! The `Control` service (submit, list, status, results, episodes, cancel) and the
//! status it computes from the jobs and recorded trials.

use std::collections::{BTreeMap, HashMap};
use std::time::Duration;

use flywheel_core::pipeline::JobKind;
use flywheel_core::pipeline::Stage;
use flywheel_core::published::{Provenance, RanOn};
use flywheel_core::results;
use flywheel_core::schedule::{ExperimentState, JobStatus, StageState, Wait};
use flywheel_core::sequential::{self, Anytime, Outcomes};
use flywheel_core::spec::Spec;
use proto::v1 as pb;
use tokio::sync::mpsc;
use tonic::Request;
use tonic::Response;
use tonic::Status;

use crate::db::TrialCounts;
use crate::db::now_unix_ms;
use crate::db::{ArmRow, EpisodeRow, ExperimentRow};

use super::{Coordinator, EpisodesStream, Role, StatusStream, internal, job_update, stored_spec};

/// Episodes per page of an `Episodes` reply: an `EpisodeRef` is under 300 bytes of
/// JSON, so a page stays well under `proto::MAX_MESSAGE_BYTES`.
const EPISODES_PER_PAGE: usize = 4096;

/// An episode listing as the JSON pages of an `Episodes` reply, `per_page` episodes
/// each: at least one page, empty for no episodes, so that a reply always says
/// something.
fn episode_pages(episodes: &[results::EpisodeRef], per_page: usize) -> serde_json::Result<Vec<String>> {
    if episodes.is_empty() {
        return Ok(vec!["[]".to_owned()]);
    }
    episodes.chunks(per_page).map(serde_json::to_string).collect()
}

/// Where each stage of `spec` stands, from its jobs and recorded trials; a stopped
/// evaluation counts the trials before its stopping point, and a stage whose queued
/// jobs no live worker may take says what it waits for (`waits`, by job id).
pub(super) fn stage_progress(
    spec: &Spec,
    jobs: &[crate::db::JobRow],
    progress: &[TrialCounts],
    anytime: &BTreeMap<(u32, u32), Anytime>,
    waits: &HashMap<u64, Wait>,
) -> Vec<(Stage, pb::StageProgress)> {
    let mut of_stage: HashMap<Stage, Vec<&crate::db::JobRow>> = HashMap::new();
    for j in jobs {
        let stage =
            JobKind::parse(&j.kind).and_then(|k| Stage::of_job(spec, k, j.arm, j.round, j.trial_start));
        if let Some(stage) = stage {
            of_stage.entry(stage).or_default().push(j);
        }
    }
    spec.stages()
        .into_iter()
        .map(|stage| {
            let jobs = of_stage.get(&stage).map(Vec::as_slice).unwrap_or_default();
            let state = StageState::of(&jobs.iter().map(|j| j.state).collect::<Vec<_>>());
            let stopped = match &stage {
                Stage::Eval { arm, round } => anytime.get(&(*arm, *round)).filter(|a| a.stop.is_some()),
                _ => None,
            };
            let (done, total, successes) = match (&stage, stopped) {
                // Trials in flight past a stopping point are recorded but not counted.
                (_, Some(a)) => (u64::from(a.trials), u64::from(a.trials), u64::from(a.successes)),
                (Stage::Eval { arm, round } | Stage::Collect { arm, round }, None) => {
                    let collect = matches!(stage, Stage::Collect { .. });
                    let (done, successes) = progress
                        .iter()
                        .find(|p| p.arm == *arm && p.round == *round && p.collect == collect)
                        .map_or((0, 0), |p| (p.done, p.successes));
                    (done, stage.units(spec), successes)
                }
                _ => {
                    let total = stage.units(spec);
                    (u64::from(state == StageState::Done) * total, total, 0)
                }
            };
            let reply = pb::StageProgress {
                name: stage.label(spec),
                kind: stage.kind_name().to_owned(),
                round: stage.round(),
                state: state.to_string(),
                done,
                total,
                successes,
                error: jobs
                    .iter()
                    .find_map(|j| j.last_error.clone().filter(|_| j.state == JobStatus::Failed))
                    .unwrap_or_default(),
                waiting: jobs.iter().find_map(|j| waits.get(&j.id)).map(Wait::to_string).unwrap_or_default(),
            };
            (stage, reply)
        })
        .collect()
}

/// The listing entry of an experiment: trials count every rollout stage.
pub(super) fn info(row: &ExperimentRow, stages: &[pb::StageProgress]) -> pb::ExperimentInfo {
    let rollouts = stages.iter().filter(|s| s.kind == "eval" || s.kind == "collect");
    let (done, total) = rollouts.fold((0, 0), |(d, t), s| (d + s.done, t + s.total));
    pb::ExperimentInfo {
        experiment_id: row.id.clone(),
        name: row.name.clone(),
        state: row.state.to_string(),
        trials_done: done,
        trials_total: total,
        created_unix_ms: row.created_unix_ms as u64,
        error: row.error.clone().unwrap_or_default(),
    }
}

#[tonic::async_trait]
impl pb::control_server::Control for Coordinator {
    async fn submit(&self, request: Request<pb::SubmitRequest>) -> Result<Response<pb::SubmitReply>, Status> {
        let req = self.admit(request, Role::Admin)?;
        let spec: Spec = serde_json::from_str(&req.spec_json)
            .map_err(|e| Status::invalid_argument(format!("{}: not a spec: {e}", req.origin)))?;
        if spec.confirms.is_some() {
            return Err(Status::invalid_argument(format!(
                "{}: a spec with `confirms` is made by the coordinator: use Confirm (`flywheel confirm`)",
                req.origin
            )));
        }
        let (experiment_id, created) = self.submit_spec(spec).await?;
        Ok(Response::new(pb::SubmitReply { experiment_id, created }))
    }

    async fn list_experiments(
        &self,
        request: Request<pb::ListRequest>,
    ) -> Result<Response<pb::ListReply>, Status> {
        self.authorize(&request, Role::Worker)?;
        let statuses = self.statuses().await?;
        let experiments = statuses.into_iter().map(|s| s.experiment.unwrap_or_default()).collect();
        Ok(Response::new(pb::ListReply { experiments }))
    }

    type StatusStream = StatusStream;

    async fn status(&self, request: Request<pb::StatusRequest>) -> Result<Response<StatusStream>, Status> {
        let req = self.admit(request, Role::Worker)?;
        let first = self.status_of(&req.experiment_id).await?;
        let id = first.experiment.as_ref().map(|e| e.experiment_id.clone()).unwrap_or_default();
        let (tx, rx) = mpsc::channel(4);
        let this = self.clone();
        let mut progress = self.inner.progress.subscribe();
        let mut stopping = self.inner.stopping.subscribe();
        tokio::spawn(async move {
            let mut last = first.clone();
            if tx.send(Ok(first)).await.is_err() || !req.follow {
                return;
            }
            loop {
                let ended =
                    last.experiment.as_ref().is_some_and(|e| e.state != ExperimentState::Running.as_str());
                if ended {
                    break;
                }
                // At most ten updates a second.
                tokio::time::sleep(Duration::from_millis(100)).await;
                let stopped = tokio::select! {
                    changed = progress.changed() => {
                        if changed.is_err() {
                            break;
                        }
                        false
                    }
                    _ = stopping.wait_for(|s| *s) => true,
                };
                if stopped {
                    let stopped = "the coordinator is stopping: follow the experiment again once it is back";
                    let _ = tx.send(Err(Status::unavailable(stopped))).await;
                    break;
                }
                match this.status_of(&id).await {
                    Ok(s) if s != last => {
                        last = s.clone();
                        if tx.send(Ok(s)).await.is_err() {
                            break;
                        }
                    }
                    Ok(_) => {}
                    Err(e) => {
                        let _ = tx.send(Err(e)).await;
                        break;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn results(
        &self,
        request: Request<pb::ResultsRequest>,
    ) -> Result<Response<pb::ResultsReply>, Status> {
        let experiment_id = self.admit(request, Role::Worker)?.experiment_id;
        let results = Coordinator::results(self, &experiment_id).await?;
        Ok(Response::new(pb::ResultsReply {
            results_json: serde_json::to_string(&results).map_err(internal)?,
        }))
    }

    type EpisodesStream = EpisodesStream;

    async fn episodes(
        &self,
        request: Request<pb::EpisodesRequest>,
    ) -> Result<Response<EpisodesStream>, Status> {
        let req = self.admit(request, Role::Worker)?;
        let episodes = Coordinator::episodes(self, &req.experiment_id, req.kept_only).await?;
        let pages = episode_pages(&episodes, EPISODES_PER_PAGE).map_err(internal)?;
        let replies: Vec<Result<pb::EpisodesReply, Status>> =
            pages.into_iter().map(|episodes_json| Ok(pb::EpisodesReply { episodes_json })).collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(replies))))
    }

    async fn provenance(
        &self,
        request: Request<pb::ProvenanceRequest>,
    ) -> Result<Response<pb::ProvenanceReply>, Status> {
        let experiment_id = self.admit(request, Role::Worker)?.experiment_id;
        let provenance = Coordinator::provenance(self, &experiment_id).await?;
        Ok(Response::new(pb::ProvenanceReply {
            provenance_json: serde_json::to_string(&provenance).map_err(internal)?,
        }))
    }

    async fn confirm(
        &self,
        request: Request<pb::ConfirmRequest>,
    ) -> Result<Response<pb::ConfirmReply>, Status> {
        let req = self.admit(request, Role::Admin)?;
        let c =
            Coordinator::confirm(self, &req.experiment_id, (req.trials > 0).then_some(req.trials)).await?;
        Ok(Response::new(pb::ConfirmReply {
            experiment_id: c.experiment_id,
            created: c.created,
            index: c.index,
            seed: c.seed,
        }))
    }

    async fn cancel(&self, request: Request<pb::CancelRequest>) -> Result<Response<pb::CancelReply>, Status> {
        let experiment_id = self.admit_write(request, Role::Admin)?.experiment_id;
        let row = self.experiment_row(&experiment_id).await?;
        if row.state != ExperimentState::Running {
            return Ok(Response::new(pb::CancelReply { cancelled: false }));
        }
        let changes = self.inner.scheduler.lock().expect("scheduler lock").cancel(&row.id);
        let _ = self.commit(vec![], changes.iter().map(|c| job_update(c, None)).collect()).await;
        self.inner.db.set_experiment_state(&row.id, ExperimentState::Cancelled).await?;
        self.inner.experiments.lock().expect("experiments lock").remove(&row.id);
        self.inner.progress.send_modify(|p| *p += 1);
        Ok(Response::new(pb::CancelReply { cancelled: true }))
    }
}

impl Coordinator {
    pub(super) async fn status_of(&self, id: &str) -> Result<pb::StatusReply, Status> {
        let row = self.experiment_row(id).await?;
        let Ok(spec) = stored_spec(&row) else {
            // Failed at start-up (its reason is in the row): nothing of it can be planned.
            return Ok(pb::StatusReply { experiment: Some(info(&row, &[])), ..Default::default() });
        };
        let jobs = self.inner.db.jobs(&row.id).await?;
        let progress = self.inner.db.progress(&row.id, spec.first_collection_trial()).await?;
        let mut outcomes = Outcomes::new();
        if spec.stop_rule(0).is_some() {
            for (arm, round, trial, success) in self.inner.db.recorded_trials(&row.id).await? {
                outcomes.record(&spec, arm, round, trial, success);
            }
        }
        let anytime = sequential::evaluate(&spec, &outcomes);
        let waits = self.waits(&jobs);
        let staged = stage_progress(&spec, &jobs, &progress, &anytime, &waits);
        let arms = staged
            .iter()
            .filter_map(|(stage, p)| match stage {
                Stage::Eval { arm, round } => {
                    let a = anytime.get(&(*arm, *round));
                    Some(pb::ArmProgress {
                        arm: *arm,
                        name: spec.arms[*arm as usize].name.clone(),
                        round: *round,
                        done: p.done,
                        total: p.total,
                        successes: p.successes,
                        anytime_json: a
                            .map(|a| serde_json::to_string(a).expect("serialises"))
                            .unwrap_or_default(),
                        stopped: a.and_then(|a| a.stopped(|b| spec.arm_name(b))).unwrap_or_default(),
                    })
                }
                _ => None,
            })
            .collect();
        let stages: Vec<pb::StageProgress> = staged.into_iter().map(|(_, p)| p).collect();
        let info = info(&row, &stages);
        let first = self.inner.db.first_episode_unix_ms(&row.id).await?;
        let last = if row.state == ExperimentState::Running {
            now_unix_ms()
        } else {
            row.finished_unix_ms.unwrap_or(now_unix_ms())
        };
        let seconds = first.map_or(0.0, |f| (last - f) as f64 / 1e3);
        Ok(pb::StatusReply {
            episodes_per_second: if seconds > 0.0 { info.trials_done as f64 / seconds } else { 0.0 },
            experiment: Some(info),
            arms,
            workers: self.inner.scheduler.lock().expect("scheduler lock").active_workers() as u32,
            stages,
        })
    }

    /// Every experiment's status, in submission order.
    pub(super) async fn statuses(&self) -> Result<Vec<pb::StatusReply>, Status> {
        let mut statuses = Vec::new();
        for row in self.inner.db.experiments().await? {
            statuses.push(self.status_of(&row.id).await?);
        }
        Ok(statuses)
    }

    /// What each of `jobs` that is queued waits for, where no live worker may take it.
    pub(super) fn waits(&self, jobs: &[crate::db::JobRow]) -> HashMap<u64, Wait> {
        let now = super::now_ms(&self.inner);
        let queued = jobs.iter().filter(|j| j.state == JobStatus::Queued).map(|j| j.id);
        self.inner.scheduler.lock().expect("scheduler lock").waits(queued, now)
    }

    pub(super) async fn experiment_row(&self, id: &str) -> Result<ExperimentRow, Status> {
        // A full id (what status streams poll with) is one indexed lookup.
        if let Some(row) = self.inner.db.experiment(id).await? {
            return Ok(row);
        }
        let rows = self.inner.db.experiments().await?;
        let matches: Vec<ExperimentRow> =
            rows.into_iter().filter(|r| r.id == id || r.id.starts_with(id) || r.name == id).collect();
        match matches.len() {
            1 => Ok(matches.into_iter().next().expect("one")),
            0 => Err(Status::not_found(format!("no experiment {id:?}"))),
            n => {
                Err(Status::invalid_argument(format!("{id:?} matches {n} experiments: give more of the id")))
            }
        }
    }

    /// The results of an experiment (by id, id prefix or name).
    pub async fn results(&self, id: &str) -> Result<results::Results, Status> {
        let row = self.experiment_row(id).await?;
        let spec = stored_spec(&row)
            .map_err(|reason| Status::failed_precondition(format!("experiment {}: {reason}", row.id)))?;
        let arms = self.inner.db.arms(&row.id).await?;
        let episodes = self.inner.db.episodes(&row.id).await?;
        let jobs = self.inner.db.jobs(&row.id).await?;
        // In pipeline order, whatever order the jobs ended in.
        let order = spec.stages();
        let mut made: Vec<(usize, String, String)> = jobs
            .iter()
            .filter(|j| j.kind == JobKind::Train.name() || j.kind == JobKind::FineTune.name())
            .filter_map(|j| {
                let stage = Stage::of_job(&spec, JobKind::parse(&j.kind)?, j.arm, j.round, j.trial_start)?;
                let at = order.iter().position(|s| *s == stage).unwrap_or(usize::MAX);
                Some((at, stage.label(&spec), j.output_artifact.clone()?))
            })
            .collect();
        made.sort();
        let policies = made.into_iter().map(|(_, stage, hash)| (stage, hash)).collect();
        let arms: Vec<results::Arm> = arms.into_iter().map(ArmRow::into_arm).collect();
        let trials: Vec<results::Trial> = episodes.into_iter().map(EpisodeRow::into_trial).collect();
        let mut results = results::compute(&row.id, row.state, &spec, &arms, &trials);
        results.policies = policies;
        self.with_confirmations(&row, &spec, &mut results).await?;
        Ok(results)
    }

    /// Where an experiment's numbers came from (by id, id prefix or name): the workers
    /// that ran its jobs as they registered, its times, its episodes' wall time.
    pub async fn provenance(&self, id: &str) -> Result<Provenance, Status> {
        let row = self.experiment_row(id).await?;
        let mut ran: HashMap<String, u64> = HashMap::new();
        for job in self.inner.db.jobs(&row.id).await? {
            if let Some(worker) = job.worker_id {
                *ran.entry(worker).or_default() += 1;
            }
        }
        let totals = self.inner.db.episode_totals(&row.id).await?;
        let workers = self
            .inner
            .db
            .workers()
            .await?
            .into_iter()
            .filter_map(|w| {
                let jobs = ran.get(&w.id).copied()?;
                Some(RanOn {
                    name: w.name,
                    versions: w.versions,
                    slots: w.capabilities.slots,
                    cores: w.capabilities.cores,
                    cuda_devices: w.capabilities.cuda_devices,
                    free_memory_bytes: w.capabilities.free_memory_bytes,
                    jobs,
                })
            })
            .collect();
        Ok(Provenance {
            experiment_id: row.id,
            created_unix_ms: row.created_unix_ms,
            finished_unix_ms: row.finished_unix_ms,
            episodes: totals.episodes,
            reused_episodes: totals.reused,
            episode_wall_ms: totals.wall_ms,
            workers,
        })
    }

    /// The recorded episodes of an experiment (by id, id prefix or name).
    pub async fn episodes(&self, id: &str, kept_only: bool) -> Result<Vec<results::EpisodeRef>, Status> {
        let row = self.experiment_row(id).await?;
        let episodes = self.inner.db.episodes(&row.id).await?;
        Ok(episodes
            .into_iter()
            .filter(|e| !kept_only || e.episode_artifact.is_some())
            .map(EpisodeRow::into_ref)
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use flywheel_core::metrics::EpisodeMetrics;
    use flywheel_core::results::{EpisodeRef, Trial};

    use super::episode_pages;

    #[test]
    fn episode_pages_concatenate_to_the_listing() {
        let episodes: Vec<EpisodeRef> = (0..5)
            .map(|t| {
                let metrics = EpisodeMetrics::outcome(u64::from(t), t % 2 == 0, 10);
                EpisodeRef::of(&Trial { arm: 0, round: 0, trial: t, metrics, wall_ms: 1 }, None)
            })
            .collect();
        let pages = episode_pages(&episodes, 2).unwrap();
        assert_eq!(pages.len(), 3);
        let back: Vec<EpisodeRef> =
            pages.iter().flat_map(|p| serde_json::from_str::<Vec<EpisodeRef>>(p).unwrap()).collect();
        assert_eq!(back, episodes);
        assert_eq!(episode_pages(&episodes, 5).unwrap().len(), 1);
        assert_eq!(episode_pages(&[], 2).unwrap(), ["[]"]);
    }
}
