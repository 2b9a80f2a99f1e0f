//! The coordinator service: the `Worker` and `Control` gRPC services over one
//! in-memory [`Scheduler`] (the pure state machine of `flywheel_core::schedule`) and
//! the database, which a single writer task updates in group commits.
//!
//! Ordering that keeps accounting exactly once: a report is checked against the
//! scheduler (duplicates are acknowledged and dropped), written in the next group
//! commit (`INSERT OR IGNORE` on the trial's primary key), and acknowledged only once
//! committed. A coordinator restarted on the same database rebuilds the scheduler from
//! the jobs and recorded trials of every running experiment.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flywheel_core::bundle::{is_hash, sha256_hex};
use flywheel_core::job::FineTuneJob;
use flywheel_core::metrics::EpisodeMetrics;
use flywheel_core::pipeline::{self, Facts, JobKind, Stage, Work};
use flywheel_core::schedule::{
    Change, Job, JobState, Order, Policy, Progress, Recorded, Scheduler, plan_batches,
};
use flywheel_core::spec::{PolicyRef, Spec};
use proto::v1 as pb;
use sha2::Digest;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use crate::db::{
    ArmRow, Db, EpisodeRow, ExperimentRow, JobUpdate, NewJob, Progress as DbProgress, now_unix_ms,
};
use crate::results;

/// Largest message either side accepts (artifacts travel in chunks below this).
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;
/// Artifact chunk size.
pub const CHUNK_BYTES: usize = 1 << 20;

/// Who may call what.
#[derive(Debug, Clone, Default)]
pub struct Tokens {
    /// May lease, heartbeat, report and move artifacts, and read status and results.
    pub worker: Vec<String>,
    /// May also submit and cancel.
    pub admin: Vec<String>,
}

/// The shortest token a coordinator accepts, in bytes.
pub const MIN_TOKEN_BYTES: usize = 16;

impl Tokens {
    /// Refuses token sets that would let anyone in: no admin token, or a token that is
    /// empty, padded with whitespace or shorter than [`MIN_TOKEN_BYTES`] (an unset
    /// `$ADMIN` on a command line, a trailing comma in `FLYWHEEL_WORKER_TOKENS`).
    pub fn validate(&self) -> Result<(), String> {
        if self.admin.is_empty() {
            return Err("no admin token: give --admin-token or --admin-token-file".to_owned());
        }
        for (role, tokens) in [("admin", &self.admin), ("worker", &self.worker)] {
            for (i, token) in tokens.iter().enumerate() {
                let what = format!("{role} token {} of {}", i + 1, tokens.len());
                if token.trim().is_empty() {
                    return Err(format!("{what} is empty (an unset variable, or a stray comma?)"));
                }
                if token.trim() != token {
                    return Err(format!("{what} starts or ends with whitespace"));
                }
                if token.len() < MIN_TOKEN_BYTES {
                    return Err(format!(
                        "{what} is {} bytes: expected at least {MIN_TOKEN_BYTES} (e.g. `openssl rand -hex 16`)",
                        token.len()
                    ));
                }
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Worker,
    Admin,
}

/// Coordinator settings.
#[derive(Debug, Clone)]
pub struct Config {
    pub db_path: PathBuf,
    pub artifacts_dir: PathBuf,
    pub tokens: Tokens,
    pub lease_ttl: Duration,
    pub heartbeat: Duration,
    pub max_attempts: u32,
    /// Serve TLS with this certificate chain and private key (PEM files).
    pub tls: Option<(PathBuf, PathBuf)>,
    /// Serve the database for reading only (status, results, episodes, artifacts),
    /// without taking the writer's lock: every call that would change it is refused.
    pub read_only: bool,
    /// Uploads in progress at once; more are refused with RESOURCE_EXHAUSTED.
    pub max_uploads: usize,
    /// Largest artifact an upload may announce, in bytes.
    pub max_upload_bytes: u64,
}

impl Config {
    /// Defaults: artifacts next to the database, 30 s leases, heartbeats every 5 s,
    /// 3 attempts.
    pub fn new(db_path: &Path, tokens: Tokens) -> Config {
        let dir = db_path.parent().unwrap_or(Path::new(".")).join("artifacts");
        Config {
            db_path: db_path.to_path_buf(),
            artifacts_dir: dir,
            tokens,
            lease_ttl: Duration::from_secs(30),
            heartbeat: Duration::from_secs(5),
            max_attempts: 3,
            tls: None,
            read_only: false,
            max_uploads: 16,
            max_upload_bytes: 4 << 30,
        }
    }
}

/// A write for the group-commit task.
struct Write {
    episode: Option<EpisodeRow>,
    jobs: Vec<JobUpdate>,
    done: Option<oneshot::Sender<Result<(), String>>>,
}

/// What the coordinator keeps about a running experiment.
#[derive(Debug, Clone)]
struct Running {
    spec: Spec,
    seq: u64,
    /// The stage of each of its jobs.
    stages: HashMap<u64, Stage>,
    /// The output of each done demos, train and fine-tune stage.
    outputs: BTreeMap<Stage, String>,
}

impl Running {
    /// What the pipeline planner needs: stages created, done, and their outputs.
    fn facts(&self, scheduler: &Scheduler) -> Facts {
        let mut facts = Facts { outputs: self.outputs.clone(), ..Facts::default() };
        let mut open = BTreeSet::new();
        for (id, stage) in &self.stages {
            facts.created.insert(stage.clone());
            if scheduler.job(*id).is_none_or(|j| j.state != JobState::Done) {
                open.insert(stage.clone());
            }
        }
        facts.done = facts.created.difference(&open).cloned().collect();
        facts
    }
}

struct Inner {
    db: Db,
    config: Config,
    /// The exclusive lock on `DB.lock` a writing coordinator holds while it runs.
    _lock: Option<std::fs::File>,
    scheduler: Mutex<Scheduler>,
    experiments: Mutex<HashMap<String, Running>>,
    /// What each unfinished job runs, as handed to workers.
    payloads: Mutex<HashMap<u64, pb::job::Work>>,
    /// Held while planning new stages, so that two finishing jobs do not both create
    /// the stage they unlock.
    advancing: tokio::sync::Mutex<()>,
    writer: mpsc::Sender<Write>,
    /// Bumped on every recorded trial or state change; status streams watch it.
    progress: watch::Sender<u64>,
    /// Set when the database file under the open handle is gone: serving stops.
    gone: watch::Sender<Option<String>>,
    /// One permit per upload in progress.
    uploads: Arc<tokio::sync::Semaphore>,
    started: Instant,
}

/// A handle to a running coordinator; cheap to clone.
#[derive(Clone)]
pub struct Coordinator {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Coordinator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Coordinator").field("db", &self.inner.config.db_path).finish()
    }
}

fn internal(e: impl std::fmt::Display) -> Status {
    Status::internal(e.to_string())
}

fn job_update(change: &Change, error: Option<String>) -> JobUpdate {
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
        state: change.state.name(),
        attempt: change.attempt,
        worker_id,
        last_error,
        output: None,
    }
}

/// The work a job carries, from its kind and payload.
fn work_of(kind: JobKind, payload: String) -> pb::job::Work {
    match kind {
        JobKind::Rollout => pb::job::Work::RolloutJson(payload),
        JobKind::Demos => pb::job::Work::DemosJson(payload),
        JobKind::Train => pb::job::Work::TrainJson(payload),
        JobKind::FineTune => pb::job::Work::FinetuneJson(payload),
    }
}

/// The kind and payload of a job's work (the inverse of [`work_of`]).
fn unpack(work: &pb::job::Work) -> (JobKind, &str) {
    match work {
        pb::job::Work::RolloutJson(p) => (JobKind::Rollout, p),
        pb::job::Work::DemosJson(p) => (JobKind::Demos, p),
        pb::job::Work::TrainJson(p) => (JobKind::Train, p),
        pb::job::Work::FinetuneJson(p) => (JobKind::FineTune, p),
    }
}

/// The key a stage's output is cached under: its kind and whole input.
fn stage_key(kind: JobKind, payload: &str) -> String {
    sha256_hex(format!("{}\n{payload}", kind.name()).as_bytes())
}

/// The scheduler's hand-out order of a job of `stage`.
fn order(seq: u64, stage: &Stage, spec: &Spec, trial_start: u32) -> Order {
    let (round, phase) = stage.priority();
    Order { experiment: seq, round, phase, trial_start, arm: stage.columns(spec).0 }
}

/// An experiment's stored spec, checked again: bounds may have come since it was
/// stored, and planning a spec that breaks them could exhaust memory.
fn stored_spec(row: &ExperimentRow) -> Result<Spec, String> {
    let spec: Spec = serde_json::from_str(&row.spec_json).map_err(|e| format!("stored spec: {e}"))?;
    spec.check().map_err(|(_, message)| format!("stored spec: {message}"))?;
    Ok(spec)
}

/// A running experiment as stored: its spec (checked again, since bounds may have come
/// since it was stored), its jobs for the scheduler, and the work of those still queued.
#[allow(clippy::type_complexity)]
fn load(
    row: &ExperimentRow,
    rows: Vec<crate::db::JobRow>,
    recorded: &[(u32, u32, u32)],
) -> Result<(Running, Vec<Job>, Vec<(u64, pb::job::Work)>), String> {
    let spec = stored_spec(row)?;
    let mut running = Running { spec, seq: row.seq as u64, stages: HashMap::new(), outputs: BTreeMap::new() };
    let (mut jobs, mut work) = (Vec::new(), Vec::new());
    for j in rows {
        let corrupt = || format!("job {}: kind {:?} fits no stage", j.id, j.kind);
        let kind = JobKind::parse(&j.kind).ok_or_else(corrupt)?;
        let stage = Stage::of_job(&running.spec, kind, j.arm, j.round, j.trial_start).ok_or_else(corrupt)?;
        let mut job = Job {
            id: j.id,
            experiment: row.id.clone(),
            order: order(running.seq, &stage, &running.spec, j.trial_start),
            trial_end: j.trial_end,
            attempt: j.attempt,
            state: match j.state.as_str() {
                "done" => JobState::Done,
                "failed" => JobState::Failed { reason: j.last_error.clone().unwrap_or_default() },
                "cancelled" => JobState::Cancelled,
                _ => JobState::Queued,
            },
            recorded: Default::default(),
        };
        if kind == JobKind::Rollout {
            job.recorded = recorded
                .iter()
                .filter(|(a, r, t)| *a == j.arm && *r == j.round && job.trials().contains(t))
                .map(|(_, _, t)| *t)
                .collect();
        }
        match (&j.output_artifact, &job.state) {
            (Some(output), JobState::Done) => {
                running.outputs.insert(stage.clone(), output.clone());
            }
            _ if job.state == JobState::Queued => {
                let payload = match &j.payload_json {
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
                work.push((j.id, work_of(kind, payload)));
            }
            _ => {}
        }
        running.stages.insert(j.id, stage);
        jobs.push(job);
    }
    Ok((running, jobs, work))
}

impl Coordinator {
    /// Opens the database, rebuilds the scheduler from it and starts the writer and
    /// the lease-expiry tasks (on the current tokio runtime).
    pub async fn open(config: Config) -> crate::Result<Coordinator> {
        config.tokens.validate().map_err(crate::Error::Tokens)?;
        let lock = if config.read_only { None } else { Some(lock(&config.db_path)?) };
        let db = Db::open(&config.db_path).await?;
        std::fs::create_dir_all(&config.artifacts_dir).map_err(|e| crate::Error::Open {
            path: config.artifacts_dir.clone(),
            source: sqlx::Error::Io(e),
        })?;
        let policy =
            Policy { lease_ttl_ms: config.lease_ttl.as_millis() as u64, max_attempts: config.max_attempts };
        let mut scheduler = Scheduler::new(policy);
        let mut experiments = HashMap::new();
        let mut payloads = HashMap::new();
        let jobs = db.running_jobs().await?;
        let mut by_experiment: BTreeMap<String, Vec<crate::db::JobRow>> = BTreeMap::new();
        for job in jobs {
            by_experiment.entry(job.experiment_id.clone()).or_default().push(job);
        }
        for row in db.experiments().await?.into_iter().filter(|r| r.state == "running") {
            let jobs = by_experiment.remove(&row.id).unwrap_or_default();
            let recorded = db.recorded_trials(&row.id).await?;
            match load(&row, jobs, &recorded) {
                Ok((running, jobs, work)) => {
                    for job in jobs {
                        scheduler.insert(job);
                    }
                    payloads.extend(work);
                    experiments.insert(row.id.clone(), running);
                }
                // One experiment this version cannot run (a spec stored before a bound
                // existed, a corrupt row) fails with its reason; the others are served.
                Err(reason) if !config.read_only => {
                    db.fail_experiment(&row.id, &reason).await?;
                    db.record_event("experiment", &format!("{} failed at start-up: {reason}", row.id))
                        .await?;
                }
                Err(_) => {}
            }
        }
        let (writer, rx) = mpsc::channel(8192);
        let (progress, _) = watch::channel(0);
        let read_only = config.read_only;
        let uploads = Arc::new(tokio::sync::Semaphore::new(config.max_uploads.max(1)));
        let inner = Arc::new(Inner {
            db,
            config,
            _lock: lock,
            scheduler: Mutex::new(scheduler),
            experiments: Mutex::new(experiments),
            payloads: Mutex::new(payloads),
            advancing: tokio::sync::Mutex::new(()),
            writer,
            progress,
            gone: watch::channel(None).0,
            uploads,
            started: Instant::now(),
        });
        tokio::spawn(write_loop(inner.db.clone(), rx));
        if read_only {
            return Ok(Coordinator { inner });
        }
        let weak = Arc::downgrade(&inner);
        tokio::spawn(async move {
            let period = weak.upgrade().map(|i| i.config.lease_ttl / 4).unwrap_or(Duration::from_secs(1));
            let mut tick = tokio::time::interval(period.max(Duration::from_millis(10)));
            loop {
                tick.tick().await;
                let Some(inner) = weak.upgrade() else { break };
                if let Some(reason) =
                    inner._lock.as_ref().and_then(|f| database_gone(&inner.config.db_path, f))
                {
                    let _ = inner.gone.send(Some(reason));
                    break;
                }
                let coordinator = Coordinator { inner };
                coordinator.settle_ended().await;
                coordinator.expire_leases().await;
            }
        });
        let coordinator = Coordinator { inner };
        // Plan what the jobs done before the restart unlock, and end what has ended.
        coordinator.settle_all().await;
        Ok(coordinator)
    }

    pub fn db(&self) -> &Db {
        &self.inner.db
    }

    /// Serves both services on `listener` until `shutdown` resolves.
    pub async fn serve(
        self,
        listener: tokio::net::TcpListener,
        shutdown: impl Future<Output = ()> + Send,
    ) -> Result<(), ServeError> {
        let mut builder = tonic::transport::Server::builder();
        if let Some((cert, key)) = &self.inner.config.tls {
            let read =
                |p: &PathBuf| std::fs::read(p).map_err(|e| ServeError::Tls(format!("{}: {e}", p.display())));
            let identity = tonic::transport::Identity::from_pem(read(cert)?, read(key)?);
            builder = builder
                .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
                .map_err(|e| ServeError::Tls(format!("{} / {}: {e}", cert.display(), key.display())))?;
        }
        let mut gone = self.inner.gone.subscribe();
        let ended = self.inner.gone.subscribe();
        let worker = pb::worker_server::WorkerServer::new(self.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let control = pb::control_server::ControlServer::new(self)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
        let stop = async move {
            tokio::select! {
                () = shutdown => {}
                _ = gone.wait_for(Option::is_some) => {}
            }
        };
        builder.add_service(worker).add_service(control).serve_with_incoming_shutdown(incoming, stop).await?;
        match ended.borrow().clone() {
            Some(reason) => Err(ServeError::DatabaseGone(reason)),
            None => Ok(()),
        }
    }

    /// Refuses a call that would change the database of a read-only coordinator.
    fn writable(&self) -> Result<(), Status> {
        if self.inner.config.read_only {
            return Err(Status::failed_precondition(
                "this coordinator serves its database read-only: submit and run workers against the one that owns it",
            ));
        }
        Ok(())
    }

    fn authorize<T>(&self, request: &Request<T>, role: Role) -> Result<(), Status> {
        let header = request.metadata().get("authorization").and_then(|v| v.to_str().ok());
        let Some(token) = header.and_then(|h| h.strip_prefix("Bearer ")) else {
            return Err(Status::unauthenticated("missing bearer token (authorization: Bearer <token>)"));
        };
        let tokens = &self.inner.config.tokens;
        let admin = matches_any(&tokens.admin, token);
        let worker = matches_any(&tokens.worker, token);
        match role {
            Role::Admin if admin => Ok(()),
            Role::Admin if worker => Err(Status::permission_denied("this call needs an admin token")),
            Role::Worker if admin || worker => Ok(()),
            _ => Err(Status::unauthenticated("unknown token")),
        }
    }

    /// Queues a write and waits until the group commit holding it is done (with no
    /// episode and no jobs: until everything queued before it is committed).
    async fn commit(&self, episode: Option<EpisodeRow>, jobs: Vec<JobUpdate>) -> Result<(), Status> {
        let gone = || Status::unavailable("the coordinator is shutting down");
        let (tx, rx) = oneshot::channel();
        self.inner.writer.send(Write { episode, jobs, done: Some(tx) }).await.map_err(|_| gone())?;
        rx.await.map_err(|_| gone())?.map_err(internal)
    }

    async fn write(&self, jobs: Vec<JobUpdate>) {
        if !jobs.is_empty() {
            let _ = self.inner.writer.send(Write { episode: None, jobs, done: None }).await;
        }
    }

    async fn expire_leases(&self) {
        let changes = self.inner.scheduler.lock().expect("scheduler lock").expire(now_ms(&self.inner));
        if !changes.is_empty() {
            self.write(changes.iter().map(|c| job_update(c, None)).collect()).await;
            self.settle_all().await;
        }
    }

    /// Creates the jobs of every stage of `experiment_id` whose inputs are now done
    /// (outputs already cached from identical work are reused at once), until nothing
    /// more can start.
    async fn advance(&self, experiment_id: &str) -> Result<(), Status> {
        let _guard = self.inner.advancing.lock().await;
        loop {
            let (spec, planned) = {
                let scheduler = self.inner.scheduler.lock().expect("scheduler lock");
                let experiments = self.inner.experiments.lock().expect("experiments lock");
                let Some(running) = experiments.get(experiment_id) else { return Ok(()) };
                (running.spec.clone(), pipeline::next(&running.spec, &running.facts(&scheduler)))
            };
            if planned.is_empty() {
                return Ok(());
            }
            let mut jobs: Vec<(Stage, NewJob)> = Vec::new();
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
                };
                match p.work {
                    Work::Rollouts { job, trials } => {
                        let payload = serde_json::to_string(&job).expect("jobs serialise");
                        for batch in plan_batches(trials, spec.batch) {
                            jobs.push((p.stage.clone(), NewJob { trials: batch, ..single(payload.clone()) }));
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
                            let artifacts = self
                                .inner
                                .db
                                .episode_artifacts(experiment_id, arm, round, trials)
                                .await
                                .map_err(internal)?;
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
                    if let Some((artifact, report)) =
                        self.inner.db.stage_output(&key).await.map_err(internal)?
                        && self.artifact_path(&artifact).is_file()
                    {
                        job.output = Some((artifact, report));
                    }
                }
            }
            let new: Vec<NewJob> = jobs.iter().map(|(_, j)| j.clone()).collect();
            let ids = self.inner.db.insert_jobs(experiment_id, &new).await.map_err(internal)?;
            let mut scheduler = self.inner.scheduler.lock().expect("scheduler lock");
            let mut experiments = self.inner.experiments.lock().expect("experiments lock");
            let mut payloads = self.inner.payloads.lock().expect("payloads lock");
            let Some(running) = experiments.get_mut(experiment_id) else { return Ok(()) };
            for (id, (stage, job)) in ids.into_iter().zip(jobs) {
                let done = job.output.is_some();
                if let Some((artifact, _)) = job.output {
                    running.outputs.insert(stage.clone(), artifact);
                } else {
                    payloads.insert(id, work_of(stage.kind(), job.payload_json));
                }
                scheduler.insert(Job {
                    id,
                    experiment: experiment_id.to_owned(),
                    order: order(running.seq, &stage, &spec, job.trials.start),
                    trial_end: job.trials.end,
                    attempt: 0,
                    state: if done { JobState::Done } else { JobState::Queued },
                    recorded: Default::default(),
                });
                running.stages.insert(id, stage);
            }
        }
    }

    /// Settles the experiments all of whose jobs have ended: normally they were settled
    /// when their last job ended, unless marking them failed (a write error).
    async fn settle_ended(&self) {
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
    async fn settle_all(&self) {
        let ids: Vec<String> =
            self.inner.experiments.lock().expect("experiments lock").keys().cloned().collect();
        for id in ids {
            self.settle(&id).await;
        }
    }

    /// Plans what the ended jobs of `experiment_id` unlock, then marks it done when
    /// every stage is done, or failed when a job failed and nothing is left running.
    async fn settle(&self, experiment_id: &str) {
        if let Err(e) = self.advance(experiment_id).await {
            let _ =
                self.inner.db.record_event("pipeline", &format!("{experiment_id}: {}", e.message())).await;
        }
        let ended = {
            let scheduler = self.inner.scheduler.lock().expect("scheduler lock");
            let experiments = self.inner.experiments.lock().expect("experiments lock");
            experiments.get(experiment_id).and_then(|running| match scheduler.progress(experiment_id) {
                Progress::Running => None,
                Progress::Failed => Some("failed"),
                Progress::Done if pipeline::complete(&running.spec, &running.facts(&scheduler)) => {
                    Some("done")
                }
                // Every job ended yet stages are missing: a stage could not be planned.
                Progress::Done => Some("failed"),
            })
        };
        if let Some(state) = ended {
            // Wait for the writer to commit what came before.
            let _ = self.commit(None, vec![]).await;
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
    fn experiment_of(&self, job: u64) -> Option<String> {
        self.inner.scheduler.lock().expect("scheduler lock").job(job).map(|j| j.experiment.clone())
    }

    fn artifact_path(&self, hash: &str) -> PathBuf {
        self.inner.config.artifacts_dir.join(hash)
    }

    /// Stores an artifact given whole (for `flywheel run` and tests); returns its hash.
    pub async fn put_artifact(&self, bytes: &[u8]) -> crate::Result<String> {
        let hash = sha256_hex(bytes);
        let tmp = self.artifact_path(&hash).with_extension("partial");
        if !self.artifact_path(&hash).exists() {
            std::fs::write(&tmp, bytes)
                .map_err(|e| crate::Error::Open { path: tmp.clone(), source: sqlx::Error::Io(e) })?;
        }
        self.place_artifact(&tmp, &hash, bytes.len() as u64).await?;
        Ok(hash)
    }

    /// Moves the complete file `tmp` (content `hash`, `size` bytes) into the store,
    /// unless the artifact is there already, and records it.
    async fn place_artifact(&self, tmp: &Path, hash: &str, size: u64) -> crate::Result<()> {
        let path = self.artifact_path(hash);
        if !path.exists() {
            std::fs::rename(tmp, &path)
                .map_err(|e| crate::Error::Open { path: path.clone(), source: sqlx::Error::Io(e) })?;
        }
        self.inner.db.insert_artifact(hash, size).await?;
        Ok(())
    }

    /// Submits a validated spec whose given policies are artifacts already stored; its
    /// first stages are queued at once. The same spec again is the same experiment.
    pub async fn submit_spec(&self, spec: Spec) -> Result<(String, bool), Status> {
        self.writable()?;
        spec.check().map_err(|(_, message)| Status::invalid_argument(message))?;
        for (key, policy) in &spec.policies {
            match policy {
                PolicyRef::Artifact(hash) if self.artifact_path(hash).is_file() => {}
                PolicyRef::Artifact(hash) => {
                    return Err(Status::failed_precondition(format!(
                        "policies.{key}: artifact {hash} is not on the coordinator: upload it first"
                    )));
                }
                PolicyRef::Path(path) => {
                    return Err(Status::invalid_argument(format!(
                        "policies.{key} = {path:?} is a local path: submit uploads it and sends its hash"
                    )));
                }
            }
        }
        let id = spec.id();
        if self.inner.db.experiment(&id).await.map_err(internal)?.is_some() {
            return Ok((id, false));
        }
        let seq = self.inner.db.next_experiment_seq().await.map_err(internal)?;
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
                    None => format!("train:{}", arm.policy),
                },
            })
            .collect();
        let row = ExperimentRow {
            id: id.clone(),
            seq,
            name: spec.name.clone(),
            spec_json: serde_json::to_string(&spec).expect("specs serialise"),
            state: "running".to_owned(),
            created_unix_ms: now_unix_ms(),
            finished_unix_ms: None,
            error: None,
        };
        self.inner.db.insert_experiment(&row, &arms).await.map_err(internal)?;
        self.inner.experiments.lock().expect("experiments lock").insert(
            id.clone(),
            Running { spec, seq: seq as u64, stages: HashMap::new(), outputs: BTreeMap::new() },
        );
        let _ = self.inner.db.record_event("submitted", &id).await;
        self.settle(&id).await;
        Ok((id, true))
    }

    /// A completed job's output artifact and report.
    pub async fn job_output(&self, job: u64) -> crate::Result<Option<(String, String)>> {
        self.inner.db.job_output(job).await
    }

    async fn status_of(&self, id: &str) -> Result<pb::StatusReply, Status> {
        let row = self.experiment_row(id).await?;
        let Ok(spec) = stored_spec(&row) else {
            // Failed at start-up (its reason is in the row): nothing of it can be planned.
            return Ok(pb::StatusReply { experiment: Some(info(&row, &[])), ..Default::default() });
        };
        let jobs = self.inner.db.jobs(&row.id).await.map_err(internal)?;
        let progress = self.inner.db.progress(&row.id, spec.trials).await.map_err(internal)?;
        let staged = stage_progress(&spec, &jobs, &progress);
        let arms = staged
            .iter()
            .filter_map(|(stage, p)| match stage {
                Stage::Eval { arm, round } => Some(pb::ArmProgress {
                    arm: *arm,
                    name: spec.arms[*arm as usize].name.clone(),
                    round: *round,
                    done: p.done,
                    total: p.total,
                    successes: p.successes,
                }),
                _ => None,
            })
            .collect();
        let stages: Vec<pb::StageProgress> = staged.into_iter().map(|(_, p)| p).collect();
        let info = info(&row, &stages);
        let first = self.inner.db.first_episode_unix_ms(&row.id).await.map_err(internal)?;
        let last = if row.state == "running" {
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

    async fn experiment_row(&self, id: &str) -> Result<ExperimentRow, Status> {
        // A full id (what status streams poll with) is one indexed lookup.
        if let Some(row) = self.inner.db.experiment(id).await.map_err(internal)? {
            return Ok(row);
        }
        let rows = self.inner.db.experiments().await.map_err(internal)?;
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
        let arms = self.inner.db.arms(&row.id).await.map_err(internal)?;
        let episodes = self.inner.db.episodes(&row.id).await.map_err(internal)?;
        let jobs = self.inner.db.jobs(&row.id).await.map_err(internal)?;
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
        let mut results = results::compute(&row.id, &row.state, &spec, &arms, &episodes);
        results.policies = policies;
        Ok(results)
    }

    /// The recorded episodes of an experiment (by id, id prefix or name).
    pub async fn episodes(&self, id: &str, kept_only: bool) -> Result<Vec<results::EpisodeRef>, Status> {
        let row = self.experiment_row(id).await?;
        let episodes = self.inner.db.episodes(&row.id).await.map_err(internal)?;
        Ok(episodes
            .iter()
            .filter(|e| !kept_only || e.episode_artifact.is_some())
            .map(results::EpisodeRef::of)
            .collect())
    }
}

/// Where each stage of `spec` stands, from its jobs and recorded trials.
fn stage_progress(
    spec: &Spec,
    jobs: &[crate::db::JobRow],
    progress: &[DbProgress],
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
            let any = |state: &str| jobs.iter().any(|j| j.state == state);
            let state = if jobs.is_empty() {
                "waiting"
            } else if any("failed") {
                "failed"
            } else if any("cancelled") {
                "cancelled"
            } else if jobs.iter().all(|j| j.state == "done") {
                "done"
            } else if any("leased") {
                "running"
            } else {
                "queued"
            };
            let total = stage.units(spec);
            let (done, successes) = match &stage {
                Stage::Eval { arm, round } | Stage::Collect { arm, round } => {
                    let collect = matches!(stage, Stage::Collect { .. });
                    progress
                        .iter()
                        .find(|p| p.arm == *arm && p.round == *round && p.collect == collect)
                        .map_or((0, 0), |p| (p.done, p.successes))
                }
                _ => (u64::from(state == "done") * total, 0),
            };
            let reply = pb::StageProgress {
                name: stage.label(spec),
                kind: stage.kind_name().to_owned(),
                round: stage.round(),
                state: state.to_owned(),
                done,
                total,
                successes,
                error: jobs
                    .iter()
                    .find_map(|j| j.last_error.clone().filter(|_| j.state == "failed"))
                    .unwrap_or_default(),
            };
            (stage, reply)
        })
        .collect()
}

/// The listing entry of an experiment: trials count every rollout stage.
fn info(row: &ExperimentRow, stages: &[pb::StageProgress]) -> pb::ExperimentInfo {
    let rollouts = stages.iter().filter(|s| s.kind == "eval" || s.kind == "collect");
    let (done, total) = rollouts.fold((0, 0), |(d, t), s| (d + s.done, t + s.total));
    pb::ExperimentInfo {
        experiment_id: row.id.clone(),
        name: row.name.clone(),
        state: row.state.clone(),
        trials_done: done,
        trials_total: total,
        created_unix_ms: row.created_unix_ms as u64,
        error: row.error.clone().unwrap_or_default(),
    }
}

fn now_ms(inner: &Inner) -> u64 {
    inner.started.elapsed().as_millis() as u64
}

/// Whether `token` is one of `tokens`, in time that depends on neither which one nor
/// any token's length: SHA-256 digests (64 hex digits each) are compared, every one of them,
/// without stopping at the first difference.
fn matches_any(tokens: &[String], token: &str) -> bool {
    let given = sha256_hex(token.as_bytes());
    tokens.iter().fold(false, |found, t| {
        let want = sha256_hex(t.as_bytes());
        found | (want.bytes().zip(given.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0)
    })
}

/// The group-commit writer: drains what is queued, writes it in one transaction,
/// then acknowledges every write in it.
async fn write_loop(db: Db, mut rx: mpsc::Receiver<Write>) {
    let mut batch = Vec::new();
    while rx.recv_many(&mut batch, 1024).await > 0 {
        let episodes: Vec<EpisodeRow> = batch.iter_mut().filter_map(|w| w.episode.take()).collect();
        let jobs: Vec<JobUpdate> = batch.iter_mut().flat_map(|w| std::mem::take(&mut w.jobs)).collect();
        let result = db.write_batch(&episodes, &jobs).await.map_err(|e| e.to_string());
        if let Err(e) = &result {
            // Reports and outputs get the error back and are retried; lease, expiry and
            // release writes have no caller waiting, so the failure is said here (the
            // scheduler's state is rebuilt from the database at the next start).
            eprintln!(
                "coordinator: a group commit of {} episodes and {} job updates failed: {e}",
                episodes.len(),
                jobs.len()
            );
        }
        for w in batch.drain(..) {
            if let Some(done) = w.done {
                let _ = done.send(result.clone());
            }
        }
    }
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<pb::ArtifactChunk, Status>> + Send>>;
type StatusStream = Pin<Box<dyn Stream<Item = Result<pb::StatusReply, Status>> + Send>>;

#[tonic::async_trait]
impl pb::worker_server::Worker for Coordinator {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterReply>, Status> {
        self.authorize(&request, Role::Worker)?;
        self.writable()?;
        let req = request.into_inner();
        let caps = req.capabilities.unwrap_or_default();
        let id = format!("{}-{}", if req.name.is_empty() { "worker" } else { &req.name }, random_hex(6));
        let versions = caps
            .versions
            .map(|v| format!("flywheel {} mujoco {} libtorch {}", v.flywheel, v.mujoco, v.libtorch));
        self.inner
            .db
            .upsert_worker(
                &id,
                &req.name,
                caps.slots,
                caps.can_train,
                caps.has_gpu,
                &versions.unwrap_or_default(),
            )
            .await
            .map_err(internal)?;
        Ok(Response::new(pb::RegisterReply {
            worker_id: id,
            lease_ttl_ms: self.inner.config.lease_ttl.as_millis() as u64,
            heartbeat_ms: self.inner.config.heartbeat.as_millis() as u64,
        }))
    }

    async fn lease(&self, request: Request<pb::LeaseRequest>) -> Result<Response<pb::LeaseReply>, Status> {
        self.authorize(&request, Role::Worker)?;
        self.writable()?;
        let req = request.into_inner();
        if req.worker_id.is_empty() {
            return Err(Status::invalid_argument("worker_id is empty: register first"));
        }
        let (changes, jobs) = {
            let mut scheduler = self.inner.scheduler.lock().expect("scheduler lock");
            let (grants, changes) =
                scheduler.lease(&req.worker_id, req.max_jobs.min(256) as usize, now_ms(&self.inner));
            let experiments = self.inner.experiments.lock().expect("experiments lock");
            let payloads = self.inner.payloads.lock().expect("payloads lock");
            let (mut jobs, mut lost) = (Vec::new(), Vec::new());
            for g in &grants {
                let job = scheduler.job(g.job).and_then(|job| {
                    let running = experiments.get(&job.experiment)?;
                    let (arm, round) = running.stages.get(&g.job)?.columns(&running.spec);
                    Some(pb::Job {
                        job_id: g.job,
                        attempt: g.attempt,
                        experiment_id: job.experiment.clone(),
                        arm,
                        round,
                        trial_start: job.order.trial_start,
                        trial_end: job.trial_end,
                        work: Some(payloads.get(&g.job)?.clone()),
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
            (changes, jobs)
        };
        self.write(changes.iter().map(|c| job_update(c, None)).collect()).await;
        Ok(Response::new(pb::LeaseReply { jobs }))
    }

    async fn heartbeat(
        &self,
        request: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatReply>, Status> {
        self.authorize(&request, Role::Worker)?;
        let req = request.into_inner();
        let held: Vec<(u64, u32)> = req.held.iter().map(|h| (h.job_id, h.attempt)).collect();
        let revoked = self.inner.scheduler.lock().expect("scheduler lock").heartbeat(
            &req.worker_id,
            &held,
            now_ms(&self.inner),
        );
        Ok(Response::new(pb::HeartbeatReply {
            revoked: revoked
                .into_iter()
                .map(|(job_id, attempt)| pb::JobAttempt { job_id, attempt })
                .collect(),
        }))
    }

    async fn report(&self, request: Request<pb::ReportRequest>) -> Result<Response<pb::ReportReply>, Status> {
        self.authorize(&request, Role::Worker)?;
        self.writable()?;
        let req = request.into_inner();
        let metrics: EpisodeMetrics = serde_json::from_str(&req.metrics_json)
            .map_err(|e| Status::invalid_argument(format!("metrics_json: {e}")))?;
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
                .and_then(|(j, r)| Some((j, r.stages.get(&req.job_id)?, &r.spec)));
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
            (Recorded::Duplicate, _) => return Ok(Response::new(pb::ReportReply { recorded: false })),
            (Recorded::New { .. }, Some(job)) => job,
        };
        let row = EpisodeRow {
            experiment_id: experiment_id.clone(),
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
        let committed: Vec<JobUpdate> = change.iter().map(|c| job_update(c, None)).collect();
        self.commit(Some(row), committed).await?;
        let (recorded, done) =
            self.inner.scheduler.lock().expect("scheduler lock").record(req.job_id, req.trial);
        // Two reports of one trial can pass the check together: the row was written
        // once (INSERT OR IGNORE) and the later one is a duplicate.
        let Recorded::New { job_done } = recorded else {
            return Ok(Response::new(pb::ReportReply { recorded: false }));
        };
        if let Some(done) = done.filter(|d| change.as_ref() != Some(d)) {
            // Another trial of the job was committed in the meantime, so this one ended
            // it after all. Were this write lost, the restart would end the job anyway
            // (every trial of it is recorded).
            self.commit(None, vec![job_update(&done, None)]).await?;
        }
        self.inner.progress.send_modify(|p| *p += 1);
        if job_done {
            self.inner.payloads.lock().expect("payloads lock").remove(&req.job_id);
            self.settle(&experiment_id).await;
        }
        Ok(Response::new(pb::ReportReply { recorded: true }))
    }

    async fn complete(
        &self,
        request: Request<pb::CompleteRequest>,
    ) -> Result<Response<pb::ReportReply>, Status> {
        self.authorize(&request, Role::Worker)?;
        self.writable()?;
        let req = request.into_inner();
        if !is_hash(&req.output_artifact) || !self.artifact_path(&req.output_artifact).is_file() {
            return Err(Status::failed_precondition(format!(
                "output artifact {:?} is not on the coordinator: upload it first",
                req.output_artifact
            )));
        }
        let kind = self.inner.payloads.lock().expect("payloads lock").get(&req.job_id).map(|w| unpack(w).0);
        match kind {
            Some(JobKind::Rollout) => {
                return Err(Status::invalid_argument(format!(
                    "job {} is a rollout: report its trials instead",
                    req.job_id
                )));
            }
            Some(_) => {}
            None => {
                let done = self.inner.db.job_output(req.job_id).await.map_err(internal)?.is_some();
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
        self.commit(None, vec![update]).await?;
        if !matches!(
            self.inner.scheduler.lock().expect("scheduler lock").record(req.job_id, 0).0,
            Recorded::New { .. }
        ) {
            return Ok(Response::new(pb::ReportReply { recorded: false }));
        }
        let work = self.inner.payloads.lock().expect("payloads lock").remove(&req.job_id);
        if let Some(work) = work {
            let (kind, payload) = unpack(&work);
            let key = stage_key(kind, payload);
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
            && let Some(stage) = running.stages.get(&req.job_id).cloned()
        {
            running.outputs.insert(stage, req.output_artifact);
        }
        self.settle(&experiment_id).await;
        Ok(Response::new(pb::ReportReply { recorded: true }))
    }

    async fn release(
        &self,
        request: Request<pb::ReleaseRequest>,
    ) -> Result<Response<pb::ReleaseReply>, Status> {
        self.authorize(&request, Role::Worker)?;
        self.writable()?;
        let req = request.into_inner();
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
        }
        Ok(Response::new(pb::ReleaseReply {}))
    }

    type FetchArtifactStream = ChunkStream;

    async fn fetch_artifact(
        &self,
        request: Request<pb::ArtifactRef>,
    ) -> Result<Response<ChunkStream>, Status> {
        self.authorize(&request, Role::Worker)?;
        let hash = request.into_inner().hash;
        if !is_hash(&hash) {
            return Err(Status::invalid_argument(format!("{hash:?} is not a hex SHA-256")));
        }
        let bytes = tokio::fs::read(self.artifact_path(&hash))
            .await
            .map_err(|_| Status::not_found(format!("no artifact {hash}")))?;
        let size = bytes.len() as u64;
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
        self.authorize(&request, Role::Worker)?;
        self.writable()?;
        let Ok(_permit) = Arc::clone(&self.inner.uploads).try_acquire_owned() else {
            let mut status = Status::resource_exhausted(format!(
                "{} uploads are in progress, the most this coordinator takes at once (--max-uploads): retry later",
                self.inner.config.max_uploads
            ));
            // gRPC's retry pushback: this refusal passes, a size over the limit does not.
            status.metadata_mut().insert(proto::RETRY_PUSHBACK, "200".parse().expect("ascii"));
            return Err(status);
        };
        let mut stream = request.into_inner();
        let mut announced: Option<pb::ArtifactRef> = None;
        // Streamed to a file beside the artifacts, hashed as it arrives: an upload costs
        // the coordinator one chunk of memory, whatever its size.
        let partial =
            Partial(self.inner.config.artifacts_dir.join(format!(".upload-{}.partial", random_hex(8))));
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
        self.place_artifact(&partial.0, &hash, received).await.map_err(internal)?;
        Ok(Response::new(pb::ArtifactRef { hash, size: a.size }))
    }
}

/// An upload's temporary file, removed unless it was renamed into place.
struct Partial(PathBuf);

impl Drop for Partial {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

#[tonic::async_trait]
impl pb::control_server::Control for Coordinator {
    async fn submit(&self, request: Request<pb::SubmitRequest>) -> Result<Response<pb::SubmitReply>, Status> {
        self.authorize(&request, Role::Admin)?;
        let req = request.into_inner();
        let spec: Spec = serde_json::from_str(&req.spec_json)
            .map_err(|e| Status::invalid_argument(format!("{}: not a spec: {e}", req.origin)))?;
        let (experiment_id, created) = self.submit_spec(spec).await?;
        Ok(Response::new(pb::SubmitReply { experiment_id, created }))
    }

    async fn list_experiments(
        &self,
        request: Request<pb::ListRequest>,
    ) -> Result<Response<pb::ListReply>, Status> {
        self.authorize(&request, Role::Worker)?;
        let mut experiments = Vec::new();
        for row in self.inner.db.experiments().await.map_err(internal)? {
            experiments.push(self.status_of(&row.id).await?.experiment.unwrap_or_default());
        }
        Ok(Response::new(pb::ListReply { experiments }))
    }

    type StatusStream = StatusStream;

    async fn status(&self, request: Request<pb::StatusRequest>) -> Result<Response<StatusStream>, Status> {
        self.authorize(&request, Role::Worker)?;
        let req = request.into_inner();
        let first = self.status_of(&req.experiment_id).await?;
        let id = first.experiment.as_ref().map(|e| e.experiment_id.clone()).unwrap_or_default();
        let (tx, rx) = mpsc::channel(4);
        let this = self.clone();
        let mut progress = self.inner.progress.subscribe();
        tokio::spawn(async move {
            let mut last = first.clone();
            if tx.send(Ok(first)).await.is_err() || !req.follow {
                return;
            }
            loop {
                let ended = last.experiment.as_ref().is_some_and(|e| e.state != "running");
                if ended {
                    break;
                }
                // At most ten updates a second.
                tokio::time::sleep(Duration::from_millis(100)).await;
                if progress.changed().await.is_err() {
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
        self.authorize(&request, Role::Worker)?;
        let results = Coordinator::results(self, &request.into_inner().experiment_id).await?;
        Ok(Response::new(pb::ResultsReply {
            results_json: serde_json::to_string(&results).map_err(internal)?,
        }))
    }

    async fn episodes(
        &self,
        request: Request<pb::EpisodesRequest>,
    ) -> Result<Response<pb::EpisodesReply>, Status> {
        self.authorize(&request, Role::Worker)?;
        let req = request.into_inner();
        let episodes = Coordinator::episodes(self, &req.experiment_id, req.kept_only).await?;
        Ok(Response::new(pb::EpisodesReply {
            episodes_json: serde_json::to_string(&episodes).map_err(internal)?,
        }))
    }

    async fn cancel(&self, request: Request<pb::CancelRequest>) -> Result<Response<pb::CancelReply>, Status> {
        self.authorize(&request, Role::Admin)?;
        self.writable()?;
        let row = self.experiment_row(&request.into_inner().experiment_id).await?;
        if row.state != "running" {
            return Ok(Response::new(pb::CancelReply { cancelled: false }));
        }
        let changes = self.inner.scheduler.lock().expect("scheduler lock").cancel(&row.id);
        let _ = self.commit(None, changes.iter().map(|c| job_update(c, None)).collect()).await;
        self.inner.db.set_experiment_state(&row.id, "cancelled").await.map_err(internal)?;
        let running = self.inner.experiments.lock().expect("experiments lock").remove(&row.id);
        if let Some(running) = running {
            let mut payloads = self.inner.payloads.lock().expect("payloads lock");
            for id in running.stages.keys() {
                payloads.remove(id);
            }
        }
        self.inner.progress.send_modify(|p| *p += 1);
        Ok(Response::new(pb::CancelReply { cancelled: true }))
    }
}

/// Why serving stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("TLS: {0}")]
    Tls(String),
    #[error("stopped: {0}")]
    DatabaseGone(String),
    #[error("serving: {0}")]
    Transport(#[from] tonic::transport::Error),
}

/// Takes the exclusive lock of a database for this process: an OS lock (`flock`) on
/// the database file itself, so that a symlink, a hard link or a deleted side file
/// cannot let a second coordinator in (SQLite's own locks are `fcntl` locks, which
/// `flock` does not touch on local file systems).
fn lock(db: &Path) -> crate::Result<std::fs::File> {
    let open_err =
        |path: &Path, e| crate::Error::Open { path: path.to_path_buf(), source: sqlx::Error::Io(e) };
    if let Some(parent) = db.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| open_err(db, e))?;
    }
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(db)
        .map_err(|e| open_err(db, e))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(crate::Error::InUse { path: db.to_path_buf() }),
        Err(std::fs::TryLockError::Error(e)) => Err(open_err(db, e)),
    }
}

/// Why the database under a running coordinator is no longer the one it opened (its
/// file deleted, or replaced by another), if it is not.
fn database_gone(db: &Path, locked: &std::fs::File) -> Option<String> {
    use std::os::unix::fs::MetadataExt;
    let open = locked.metadata().ok()?;
    if open.nlink() == 0 {
        return Some(format!("{}: the database file was deleted under the coordinator", db.display()));
    }
    match std::fs::metadata(db) {
        Ok(now) if (now.dev(), now.ino()) == (open.dev(), open.ino()) => None,
        Ok(_) => Some(format!("{}: the database file was replaced under the coordinator", db.display())),
        Err(e) => Some(format!("{}: the database file is gone ({e})", db.display())),
    }
}

/// `n` random bytes as hex, from the kernel.
pub fn random_hex(n: usize) -> String {
    use std::io::Read;
    let mut bytes = vec![0u8; n];
    if let Ok(mut f) = std::fs::File::open("/dev/urandom") {
        let _ = f.read_exact(&mut bytes);
    }
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Binds `addr` and returns the listener with its actual address (port 0 picks one).
pub async fn bind(addr: &str) -> std::io::Result<(tokio::net::TcpListener, SocketAddr)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    Ok((listener, local))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tokens(admin: &[&str], worker: &[&str]) -> Tokens {
        let owned = |t: &[&str]| t.iter().map(|s| s.to_string()).collect();
        Tokens { admin: owned(admin), worker: owned(worker) }
    }

    /// An unset `$ADMIN`, a trailing comma, padding and short tokens are refused at
    /// start-up, each with what is wrong.
    #[test]
    fn weak_token_sets_are_refused() {
        let good = "0123456789abcdef";
        assert_eq!(tokens(&[good], &[good]).validate(), Ok(()));
        let err = |admin: &[&str], worker: &[&str]| tokens(admin, worker).validate().unwrap_err();
        assert_eq!(err(&[], &[good]), "no admin token: give --admin-token or --admin-token-file");
        assert_eq!(err(&[""], &[]), "admin token 1 of 1 is empty (an unset variable, or a stray comma?)");
        assert_eq!(
            err(&[good], &[good, " "]),
            "worker token 2 of 2 is empty (an unset variable, or a stray comma?)"
        );
        assert_eq!(err(&[&format!("{good} ")], &[]), "admin token 1 of 1 starts or ends with whitespace");
        assert_eq!(
            err(&[good], &["tok"]),
            "worker token 1 of 1 is 3 bytes: expected at least 16 (e.g. `openssl rand -hex 16`)"
        );
    }

    #[test]
    fn tokens_match_whole() {
        let set = ["0123456789abcdef".to_owned(), "fedcba9876543210".to_owned()];
        assert!(matches_any(&set, "fedcba9876543210"));
        assert!(!matches_any(&set, "fedcba987654321"));
        assert!(!matches_any(&set, "fedcba98765432100"));
        assert!(!matches_any(&set, ""));
        assert!(!matches_any(&[], "0123456789abcdef"));
    }
}
