//! The `Worker` service: register, lease, heartbeat, report, complete, release, and
//! artifacts in chunks both ways. Every handler authorises first; those that change
//! the database check that this coordinator may write it.

use std::sync::Arc;

use flywheel_core::bundle::is_hash;
use flywheel_core::metrics::EpisodeMetrics;
use flywheel_core::pipeline::JobKind;
use flywheel_core::schedule::{Capabilities, Change, Recorded};
use proto::v1 as pb;
use sha2::Digest;
use tonic::Request;
use tonic::Response;
use tonic::Status;

use crate::db::EpisodeRow;
use crate::db::JobUpdate;
use crate::db::WorkerRow;

use super::metrics::ReportOutcome;
use super::wire::capabilities;
use super::{
    CHUNK_BYTES, ChunkStream, Coordinator, Partial, Payload, Role, internal, job_update, now_ms, random_hex,
    stage_key, work_of,
};

/// The most reports one `ReportBatch` may carry.
pub const MAX_BATCH_REPORTS: usize = 256;

/// A report as checked against the scheduler.
enum Checked {
    /// Its trial is recorded already: acknowledged, not recorded again.
    Duplicate,
    New(Box<NewReport>),
}

/// A new trial's row, and the job's change when this trial ends the job.
struct NewReport {
    row: EpisodeRow,
    change: Option<Change>,
}

/// What is counted of a committed report once its row is durable.
struct Counted {
    experiment_id: String,
    arm: u32,
    round: u32,
    job_id: u64,
    trial: u32,
    success: bool,
    end: flywheel_core::episode::EndReason,
}

impl Coordinator {
    /// Refuses a worker id that never registered with this coordinator or with an
    /// earlier one on its database: leases, reports and outputs name a real worker in
    /// the provenance (a late report of an expired lease still names one).
    fn registered(&self, worker_id: &str) -> Result<(), Status> {
        if worker_id.is_empty() {
            return Err(Status::invalid_argument("worker_id is empty: register first"));
        }
        if !self.inner.scheduler.lock().expect("scheduler lock").is_registered(worker_id) {
            return Err(Status::failed_precondition(format!(
                "worker {worker_id:?} is not registered with this coordinator's database: register first"
            )));
        }
        Ok(())
    }

    /// Checks a report and the trial it names against the scheduler: a duplicate, or
    /// the row to commit (with the job's change if this trial ends it). A report the
    /// coordinator cannot take is refused with the reason.
    fn check_report(&self, req: pb::ReportRequest) -> Result<Checked, Status> {
        let metrics: EpisodeMetrics = serde_json::from_str(&req.metrics_json)
            .map_err(|e| Status::invalid_argument(format!("metrics_json: {e}")))?;
        let coordinates = metrics.by_coordinate.coordinates();
        if coordinates > flywheel_core::limits::ACTION_COORDINATES {
            return Err(Status::invalid_argument(format!(
                "metrics_json: variances of {coordinates} action coordinates: expected at most {}",
                flywheel_core::limits::ACTION_COORDINATES
            )));
        }
        if !req.episode_artifact.is_empty() && !is_hash(&req.episode_artifact) {
            return Err(Status::invalid_argument("episode_artifact is not a hex SHA-256"));
        }
        // Checked, committed, then recorded: the scheduler counts the trial only once
        // the row is durable, so a failed write (disk full, a locked file) leaves it
        // pending and the worker's retry records it.
        let (checked, change, job) = {
            let scheduler = self.inner.scheduler.lock().expect("scheduler lock");
            let experiments = self.inner.experiments.lock().expect("experiments lock");
            let stage = scheduler
                .job(req.job_id)
                .and_then(|j| Some((j, experiments.get(&j.experiment)?)))
                .and_then(|(j, r)| Some((j, &r.jobs.get(&req.job_id)?.stage, &r.spec)));
            match stage {
                Some((_, stage, spec))
                    if stage.kind() == JobKind::Rollout
                        && metrics.seed != flywheel_core::job::trial_seed(spec.seed, req.trial) =>
                {
                    return Err(Status::invalid_argument(format!(
                        "metrics.seed {} is not trial {}'s episode seed {}",
                        metrics.seed,
                        req.trial,
                        flywheel_core::job::trial_seed(spec.seed, req.trial)
                    )));
                }
                Some((job, stage, spec)) if stage.kind() == JobKind::Rollout => {
                    let (arm, round) = stage.columns(spec);
                    let (checked, change) = scheduler.check(req.job_id, req.trial);
                    (checked, change, Some((job.experiment.clone(), arm, round)))
                }
                _ => (Recorded::Unknown, None, None),
            }
        };
        let (experiment_id, arm, round) = match (checked, job) {
            (Recorded::Unknown, _) | (_, None) => {
                return Err(Status::not_found(format!("job {} has no trial {}", req.job_id, req.trial)));
            }
            (Recorded::Duplicate, _) => {
                self.inner.metrics.reported(ReportOutcome::Duplicate, None);
                return Ok(Checked::Duplicate);
            }
            (Recorded::New { .. }, Some(job)) => job,
        };
        let row = EpisodeRow {
            experiment_id,
            arm,
            round,
            trial: req.trial,
            metrics,
            job_id: req.job_id,
            attempt: req.attempt,
            worker_id: req.worker_id,
            wall_ms: req.wall_ms,
            episode_artifact: (!req.episode_artifact.is_empty()).then_some(req.episode_artifact),
        };
        Ok(Checked::New(Box::new(NewReport { row, change })))
    }

    /// Commits the rows of checked reports in one group commit (with the job changes
    /// they bring), then counts each trial: whether each was recorded (false: another
    /// report of it, in this batch or in flight beside it, was recorded first).
    async fn record_reports(&self, new: Vec<NewReport>) -> Result<Vec<bool>, Status> {
        let committed: Vec<JobUpdate> =
            new.iter().filter_map(|n| n.change.as_ref()).map(|c| job_update(c, None)).collect();
        let (rows, changes): (Vec<EpisodeRow>, Vec<Option<Change>>) =
            new.into_iter().map(|n| (n.row, n.change)).unzip();
        let keys: Vec<Counted> = rows
            .iter()
            .map(|r| Counted {
                experiment_id: r.experiment_id.clone(),
                arm: r.arm,
                round: r.round,
                job_id: r.job_id,
                trial: r.trial,
                success: r.metrics.success,
                end: r.metrics.end.clone(),
            })
            .collect();
        let started = std::time::Instant::now();
        self.commit(rows, committed).await?;
        let commit_time = started.elapsed();
        let mut recorded = Vec::with_capacity(keys.len());
        let (mut later, mut ended) = (Vec::new(), Vec::new());
        for (key, change) in keys.iter().zip(&changes) {
            let (counted, done) =
                self.inner.scheduler.lock().expect("scheduler lock").record(key.job_id, key.trial);
            // Two reports of one trial can pass the check together: the row was written
            // once (INSERT OR IGNORE) and the later one is a duplicate.
            let Recorded::New { job_done } = counted else {
                self.inner.metrics.reported(ReportOutcome::Duplicate, None);
                recorded.push(false);
                continue;
            };
            self.inner.metrics.reported(ReportOutcome::Recorded, Some((key.success, &key.end, commit_time)));
            if let Some(running) =
                self.inner.experiments.lock().expect("experiments lock").get_mut(&key.experiment_id)
            {
                running.record_outcome(key.arm, key.round, key.trial, key.success);
            }
            if let Some(done) = done.filter(|d| change.as_ref() != Some(d)) {
                // Another trial of the job was committed in the meantime (or in this
                // batch), so this one ended it after all. Were this write lost, the
                // restart would end the job anyway (every trial of it is recorded).
                later.push(job_update(&done, None));
            }
            self.inner.progress.send_modify(|p| *p += 1);
            if job_done {
                self.with_job(key.job_id, |job| job.payload = None);
                ended.push(key.experiment_id.clone());
            }
            recorded.push(true);
        }
        if !later.is_empty() {
            self.commit(vec![], later).await?;
        }
        ended.dedup();
        let any_ended = !ended.is_empty();
        for experiment_id in ended {
            self.settle(&experiment_id).await;
        }
        if any_ended {
            // Another experiment may wait for these rollouts, to copy them.
            self.settle_waiting().await;
        }
        Ok(recorded)
    }
}

#[tonic::async_trait]
impl pb::worker_server::Worker for Coordinator {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterReply>, Status> {
        let req = self.admit_write(request, Role::Worker)?;
        let id = format!(
            "{}-{}",
            if req.name.is_empty() { "worker" } else { &req.name },
            random_hex(6).map_err(internal)?
        );
        let versions = req
            .capabilities
            .as_ref()
            .and_then(|c| c.versions.as_ref())
            .map(|v| format!("flywheel {} mujoco {} libtorch {}", v.flywheel, v.mujoco, v.libtorch));
        let row = WorkerRow {
            id: id.clone(),
            name: req.name,
            capabilities: req.capabilities.as_ref().map_or(Capabilities::UNDECLARED, capabilities),
            versions: versions.unwrap_or_default(),
        };
        self.inner.db.upsert_worker(&row).await?;
        let detail = format!("{id}: {}", row.capabilities);
        self.inner.db.record_event("worker", &detail).await?;
        let now = now_ms(&self.inner);
        self.inner.scheduler.lock().expect("scheduler lock").register(&id, row.capabilities, now);
        Ok(Response::new(pb::RegisterReply {
            worker_id: id,
            lease_ttl_ms: self.inner.config.lease_ttl.as_millis() as u64,
            heartbeat_ms: self.inner.config.heartbeat.as_millis() as u64,
        }))
    }

    async fn lease(&self, request: Request<pb::LeaseRequest>) -> Result<Response<pb::LeaseReply>, Status> {
        let req = self.admit_write(request, Role::Worker)?;
        self.registered(&req.worker_id)?;
        let (expired, changes, jobs) = {
            let mut scheduler = self.inner.scheduler.lock().expect("scheduler lock");
            let now = now_ms(&self.inner);
            // Leases past their deadline go back to the queue first (under the same lock),
            // so that what this call hands out does not wait for the next expiry tick.
            let expired = scheduler.expire(now);
            let (grants, changes) = scheduler.lease(&req.worker_id, req.max_jobs.min(256) as usize, now);
            self.inner.metrics.expired(expired.len());
            self.inner.metrics.leased(grants.len());
            let experiments = self.inner.experiments.lock().expect("experiments lock");
            let (mut jobs, mut lost) = (Vec::new(), Vec::new());
            for g in &grants {
                let job = scheduler.job(g.job).and_then(|job| {
                    let running = experiments.get(&job.experiment)?;
                    let entry = running.jobs.get(&g.job)?;
                    let payload = entry.payload.as_ref()?;
                    let (arm, round) = entry.stage.columns(&running.spec);
                    Some(pb::Job {
                        job_id: g.job,
                        attempt: g.attempt,
                        experiment_id: job.experiment.clone(),
                        arm,
                        round,
                        trial_start: job.order.trial_start,
                        trial_end: job.trial_end,
                        work: Some(work_of(payload.kind, payload.json.clone())),
                        pending_trials: g.pending.clone(),
                    })
                });
                match job {
                    Some(job) => jobs.push(job),
                    None => lost.push(g),
                }
            }
            // A job leased without its work (a bug) fails with that reason instead of
            // staying leased to a worker that never heard of it.
            let mut changes = changes;
            for g in lost {
                let reason = "the coordinator has no work for this job (a bug: please report it)";
                changes.extend(scheduler.release(&req.worker_id, g.job, g.attempt, Some(reason.to_owned())));
            }
            (expired, changes, jobs)
        };
        self.write(expired.iter().chain(&changes).map(|c| job_update(c, None)).collect()).await;
        if !expired.is_empty() {
            // A job past its attempts fails its experiment.
            self.settle_all().await;
        }
        Ok(Response::new(pb::LeaseReply { jobs }))
    }

    async fn heartbeat(
        &self,
        request: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatReply>, Status> {
        let req = self.admit(request, Role::Worker)?;
        self.registered(&req.worker_id)?;
        let held: Vec<(u64, u32)> = req.held.iter().map(|h| (h.job_id, h.attempt)).collect();
        let now = now_ms(&self.inner);
        let revoked =
            self.inner.scheduler.lock().expect("scheduler lock").heartbeat(&req.worker_id, &held, now);
        self.inner.metrics.renewed(held.len() - revoked.len());
        Ok(Response::new(pb::HeartbeatReply {
            revoked: revoked
                .into_iter()
                .map(|(job_id, attempt)| pb::JobAttempt { job_id, attempt })
                .collect(),
        }))
    }

    async fn report(&self, request: Request<pb::ReportRequest>) -> Result<Response<pb::ReportReply>, Status> {
        let req = self.admit_write(request, Role::Worker)?;
        self.registered(&req.worker_id)?;
        let recorded = match self.check_report(req)? {
            Checked::Duplicate => false,
            Checked::New(new) => self.record_reports(vec![*new]).await?[0],
        };
        Ok(Response::new(pb::ReportReply { recorded }))
    }

    async fn report_batch(
        &self,
        request: Request<pb::ReportBatchRequest>,
    ) -> Result<Response<pb::ReportBatchReply>, Status> {
        let req = self.admit_write(request, Role::Worker)?;
        self.registered(&req.worker_id)?;
        if req.reports.len() > MAX_BATCH_REPORTS {
            return Err(Status::invalid_argument(format!(
                "a batch of {} reports: at most {MAX_BATCH_REPORTS}",
                req.reports.len()
            )));
        }
        // Checked one by one, as Report would check each; the new ones are committed
        // together, so a failed commit fails the call and counts none of them.
        let mut outcomes = vec![pb::ReportOutcome::default(); req.reports.len()];
        let mut new = Vec::new();
        for (i, mut report) in req.reports.into_iter().enumerate() {
            if !report.worker_id.is_empty() && report.worker_id != req.worker_id {
                outcomes[i].refused =
                    format!("report {i} names worker {:?}, the batch {:?}", report.worker_id, req.worker_id);
                continue;
            }
            report.worker_id.clone_from(&req.worker_id);
            match self.check_report(report) {
                Ok(Checked::Duplicate) => {}
                Ok(Checked::New(report)) => new.push((i, *report)),
                Err(status) => outcomes[i].refused = status.message().to_owned(),
            }
        }
        let (at, new): (Vec<usize>, Vec<NewReport>) = new.into_iter().unzip();
        let recorded = if new.is_empty() { vec![] } else { self.record_reports(new).await? };
        for (i, recorded) in at.into_iter().zip(recorded) {
            outcomes[i].recorded = recorded;
        }
        Ok(Response::new(pb::ReportBatchReply { outcomes }))
    }

    async fn complete(
        &self,
        request: Request<pb::CompleteRequest>,
    ) -> Result<Response<pb::ReportReply>, Status> {
        let req = self.admit_write(request, Role::Worker)?;
        self.registered(&req.worker_id)?;
        if !is_hash(&req.output_artifact) || !self.artifact_path(&req.output_artifact).is_file() {
            return Err(Status::failed_precondition(format!(
                "output artifact {:?} is not on the coordinator: upload it first",
                req.output_artifact
            )));
        }
        let kind = self.with_job(req.job_id, |job| job.payload.as_ref().map(|p| p.kind)).flatten();
        match kind {
            Some(JobKind::Rollout) => {
                return Err(Status::invalid_argument(format!(
                    "job {} is a rollout: report its trials instead",
                    req.job_id
                )));
            }
            Some(_) => {}
            None => {
                let done = self.inner.db.job_output(req.job_id).await?.is_some();
                if done {
                    return Ok(Response::new(pb::ReportReply { recorded: false }));
                }
                return Err(Status::not_found(format!("job {} has no output to complete", req.job_id)));
            }
        }
        // As for reports: the output is committed before the scheduler counts the job done.
        let (checked, change) = self.inner.scheduler.lock().expect("scheduler lock").check(req.job_id, 0);
        let change = match (checked, change) {
            (Recorded::New { .. }, Some(change)) => change,
            (Recorded::Duplicate, _) => return Ok(Response::new(pb::ReportReply { recorded: false })),
            _ => return Err(Status::not_found(format!("job {} cannot be completed", req.job_id))),
        };
        let mut update = job_update(&change, None);
        update.output = Some((req.output_artifact.clone(), req.report_json.clone()));
        self.commit(vec![], vec![update]).await?;
        if !matches!(
            self.inner.scheduler.lock().expect("scheduler lock").record(req.job_id, 0).0,
            Recorded::New { .. }
        ) {
            return Ok(Response::new(pb::ReportReply { recorded: false }));
        }
        let payload = self.with_job(req.job_id, |job| job.payload.take()).flatten();
        if let Some(Payload { kind, json }) = payload {
            let key = stage_key(kind, &json);
            let _ = self
                .inner
                .db
                .put_stage_output(&key, kind.name(), &req.output_artifact, &req.report_json)
                .await;
        }
        let Some(experiment_id) = self.experiment_of(req.job_id) else {
            return Ok(Response::new(pb::ReportReply { recorded: true }));
        };
        if let Some(running) =
            self.inner.experiments.lock().expect("experiments lock").get_mut(&experiment_id)
            && let Some(stage) = running.jobs.get(&req.job_id).map(|job| job.stage.clone())
        {
            running.outputs.insert(stage, req.output_artifact);
        }
        self.settle(&experiment_id).await;
        self.settle_waiting().await;
        Ok(Response::new(pb::ReportReply { recorded: true }))
    }

    async fn release(
        &self,
        request: Request<pb::ReleaseRequest>,
    ) -> Result<Response<pb::ReleaseReply>, Status> {
        let req = self.admit_write(request, Role::Worker)?;
        self.registered(&req.worker_id)?;
        let error = (!req.error.is_empty()).then_some(req.error);
        let change = self.inner.scheduler.lock().expect("scheduler lock").release(
            &req.worker_id,
            req.job_id,
            req.attempt,
            error.clone(),
        );
        if let Some(change) = change {
            self.write(vec![job_update(&change, error)]).await;
            if let Some(experiment_id) = self.experiment_of(req.job_id) {
                self.settle(&experiment_id).await;
            }
            if change.state.finished() {
                self.settle_waiting().await;
            }
        }
        Ok(Response::new(pb::ReleaseReply {}))
    }

    type FetchArtifactStream = ChunkStream;

    async fn fetch_artifact(
        &self,
        request: Request<pb::ArtifactRef>,
    ) -> Result<Response<ChunkStream>, Status> {
        let hash = self.admit(request, Role::Worker)?.hash;
        if !is_hash(&hash) {
            return Err(Status::invalid_argument(format!("{hash:?} is not a hex SHA-256")));
        }
        let bytes = tokio::fs::read(self.artifact_path(&hash))
            .await
            .map_err(|_| Status::not_found(format!("no artifact {hash}")))?;
        let size = bytes.len() as u64;
        self.inner.metrics.artifact_out(size);
        let chunks: Vec<Result<pb::ArtifactChunk, Status>> = bytes
            .chunks(CHUNK_BYTES)
            .enumerate()
            .map(|(i, c)| {
                Ok(pb::ArtifactChunk {
                    artifact: (i == 0).then(|| pb::ArtifactRef { hash: hash.clone(), size }),
                    data: c.to_vec(),
                })
            })
            .collect();
        let chunks = if chunks.is_empty() {
            vec![Ok(pb::ArtifactChunk { artifact: Some(pb::ArtifactRef { hash, size: 0 }), data: vec![] })]
        } else {
            chunks
        };
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }

    async fn upload_artifact(
        &self,
        request: Request<tonic::Streaming<pb::ArtifactChunk>>,
    ) -> Result<Response<pb::ArtifactRef>, Status> {
        let mut stream = self.admit_write(request, Role::Worker)?;
        let Ok(_permit) = Arc::clone(&self.inner.uploads).try_acquire_owned() else {
            let mut status = Status::resource_exhausted(format!(
                "{} uploads are in progress, the most this coordinator takes at once (--max-uploads): retry later",
                self.inner.config.max_uploads
            ));
            // gRPC's retry pushback: this refusal passes, a size over the limit does not.
            status.metadata_mut().insert(proto::RETRY_PUSHBACK, "200".parse().expect("ascii"));
            return Err(status);
        };
        let mut announced: Option<pb::ArtifactRef> = None;
        // Streamed to a file beside the artifacts, hashed as it arrives: an upload costs
        // the coordinator one chunk of memory, whatever its size.
        let partial = Partial(
            self.inner
                .config
                .artifacts_dir
                .join(format!(".upload-{}.partial", random_hex(8).map_err(internal)?)),
        );
        let io = |e: std::io::Error| Status::internal(format!("{}: {e}", partial.0.display()));
        let mut file = tokio::fs::File::create(&partial.0).await.map_err(io)?;
        let mut hasher = sha2::Sha256::new();
        let mut received = 0u64;
        while let Some(chunk) = stream.message().await? {
            if let Some(a) = chunk.artifact {
                if announced.is_some() {
                    return Err(Status::invalid_argument("artifact announced twice in one upload"));
                }
                if a.size > self.inner.config.max_upload_bytes {
                    return Err(Status::resource_exhausted(format!(
                        "artifact of {} bytes is over this coordinator's limit of {} bytes (--max-upload-bytes)",
                        a.size, self.inner.config.max_upload_bytes
                    )));
                }
                announced = Some(a);
            }
            let Some(a) = &announced else {
                return Err(Status::invalid_argument("the first chunk must announce the hash and size"));
            };
            received += chunk.data.len() as u64;
            if received > a.size {
                return Err(Status::invalid_argument(format!("more than the announced {} bytes", a.size)));
            }
            hasher.update(&chunk.data);
            tokio::io::AsyncWriteExt::write_all(&mut file, &chunk.data).await.map_err(io)?;
        }
        let a = announced.ok_or_else(|| Status::invalid_argument("empty upload"))?;
        let hash = format!("{:x}", hasher.finalize());
        if received != a.size || hash != a.hash {
            return Err(Status::data_loss(format!(
                "upload does not match its announcement: {received} bytes with hash {hash}, announced {} bytes {}",
                a.size, a.hash
            )));
        }
        file.sync_all().await.map_err(io)?;
        drop(file);
        self.place_artifact(&partial.0, &hash, received).await?;
        self.inner.metrics.artifact_in(received);
        Ok(Response::new(pb::ArtifactRef { hash, size: a.size }))
    }
}
