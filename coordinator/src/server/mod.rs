//! The coordinator service: the `Worker` and `Control` gRPC services over one
//! in-memory [`Scheduler`] (the pure state machine of `flywheel_core::schedule`) and
//! the database, which a single writer task updates in group commits.
//!
//! Ordering that keeps accounting exactly once: a report is checked against the
//! scheduler (duplicates are acknowledged and dropped), written in the next group
//! commit (`INSERT OR IGNORE` on the trial's primary key), and acknowledged only once
//! committed. A coordinator restarted on the same database rebuilds the scheduler from
//! the jobs and recorded trials of every running experiment.

use flywheel_core::bundle::short;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use flywheel_core::pipeline::{Facts, Stage};
use flywheel_core::schedule::{ExperimentState, Policy, Scheduler};
use flywheel_core::sequential::Outcomes;
use flywheel_core::spec::Spec;
use proto::v1 as pb;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::Stream;
use tonic::Status;

use crate::db::{Db, EpisodeRow, JobUpdate};

mod artifacts;
mod auth;
mod clock;
mod confirm;
mod control_api;
mod dashboard;
mod driver;
mod metrics;
mod wire;
mod worker_api;

use artifacts::{Partial, database_gone, lock};
use auth::Role;
pub use auth::{MIN_TOKEN_BYTES, Tokens};
pub use clock::Clock;
pub use confirm::Confirmed;
use driver::{job_update, load, stage_key, stored_spec};
use wire::{internal, work_of};
pub use worker_api::MAX_BATCH_REPORTS;

pub use proto::{CHUNK_BYTES, MAX_MESSAGE_BYTES};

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
    /// Lease deadlines are measured on it: the real clock, or a manual one in tests.
    pub clock: Clock,
    /// Count the Prometheus metrics (`serve_http`'s `/metrics`); off, they stay 0.
    pub metrics: bool,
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
            clock: Clock::monotonic(),
            metrics: false,
        }
    }
}

/// A write for the group-commit task.
struct Write {
    episodes: Vec<EpisodeRow>,
    jobs: Vec<JobUpdate>,
    done: Option<oneshot::Sender<Result<(), WriteError>>>,
}

/// Why a group commit was not acknowledged.
#[derive(Debug, Clone)]
enum WriteError {
    /// The transaction failed (disk full, a locked file): the caller retries.
    Failed(String),
    /// The database path no longer names the file the coordinator has open: nothing
    /// is acknowledged from then on, and serving stops with this reason.
    Gone(String),
}

impl From<WriteError> for Status {
    fn from(e: WriteError) -> Status {
        match e {
            WriteError::Failed(e) => internal(e),
            WriteError::Gone(reason) => Status::unavailable(format!("the coordinator stopped: {reason}")),
        }
    }
}

/// What the coordinator keeps about a running experiment.
#[derive(Debug, Clone)]
struct Running {
    spec: Spec,
    seq: u64,
    /// Each of its jobs (their lease state is the scheduler's).
    jobs: HashMap<u64, JobEntry>,
    /// The output of each done demos, train and fine-tune stage.
    outputs: BTreeMap<Stage, String>,
    /// The recorded outcomes of its evaluation trials, for the stopping rule.
    outcomes: Outcomes,
    /// Stages planned but not created: another running experiment's job is making the
    /// same work (`Coordinator::advance`). While any wait, the experiment runs.
    waiting: BTreeSet<Stage>,
}

impl Running {
    fn new(spec: Spec, seq: u64) -> Running {
        Running {
            spec,
            seq,
            jobs: HashMap::new(),
            outputs: BTreeMap::new(),
            outcomes: Outcomes::new(),
            waiting: BTreeSet::new(),
        }
    }

    /// Keeps a recorded trial's outcome when it is an evaluation trial.
    fn record_outcome(&mut self, arm: u32, round: u32, trial: u32, success: bool) {
        self.outcomes.record(&self.spec, arm, round, trial, success);
    }

    /// What the pipeline planner needs: stages created, done, and their outputs.
    fn facts(&self, scheduler: &Scheduler) -> Facts {
        let mut facts = Facts { outputs: self.outputs.clone(), ..Facts::default() };
        let mut open = BTreeSet::new();
        for (id, job) in &self.jobs {
            facts.created.insert(job.stage.clone());
            if scheduler.job(*id).is_none_or(|j| !j.state.finished()) {
                open.insert(job.stage.clone());
            }
        }
        facts.done = facts.created.difference(&open).cloned().collect();
        facts
    }
}

/// One job of a running experiment, beside its lease state in the scheduler: the
/// stage it belongs to, and what it runs until it is done.
#[derive(Debug, Clone)]
struct JobEntry {
    stage: Stage,
    payload: Option<Payload>,
}

/// What a job runs: its kind and the core's serde JSON of its job (`RolloutJob`,
/// `DemosJob`, ...), which the stage cache keys on and `wire::work_of` hands out.
#[derive(Debug, Clone)]
struct Payload {
    kind: flywheel_core::pipeline::JobKind,
    json: String,
}

struct Inner {
    db: Db,
    config: Config,
    /// The database file a writing coordinator opened and `flock`ed (none when
    /// read-only), shared with the writer.
    db_file: Option<Arc<Locked>>,
    scheduler: Mutex<Scheduler>,
    experiments: Mutex<HashMap<String, Running>>,
    /// Held while planning new stages, so that two finishing jobs do not both create
    /// the stage they unlock.
    advancing: tokio::sync::Mutex<()>,
    /// Held while a confirmation draws its index and seed.
    confirming: tokio::sync::Mutex<()>,
    writer: mpsc::Sender<Write>,
    /// Bumped on every recorded trial or state change; status streams watch it.
    progress: watch::Sender<u64>,
    /// Set when the database file under the open handle is gone: serving stops.
    gone: watch::Sender<Option<String>>,
    /// Closed once the writer has made its last commit and let go of the lock (see
    /// [`Coordinator::close`]).
    released: watch::Receiver<()>,
    /// Set when serving stops (a signal, or the database gone): status streams end.
    stopping: watch::Sender<bool>,
    /// One permit per upload in progress.
    uploads: Arc<tokio::sync::Semaphore>,
    metrics: metrics::Metrics,
    /// The dashboard's sign-ins.
    sessions: dashboard::Sessions,
}

impl Inner {
    /// Why the database path no longer names the file this coordinator opened and
    /// locked, if it does not (never for a read-only coordinator, which writes nothing).
    fn database_gone(&self) -> Option<String> {
        self.db_file.as_ref().and_then(|f| f.gone())
    }
}

/// The database file as a writing coordinator opened and `flock`ed it. The coordinator
/// and its writer each hold it, so the lock is let go only once both are done: never
/// while a commit decided by this coordinator may still land.
struct Locked {
    path: PathBuf,
    file: std::fs::File,
}

impl Locked {
    /// Why `path` no longer names the locked file, if it does not.
    fn gone(&self) -> Option<String> {
        database_gone(&self.path, &self.file)
    }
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

fn now_ms(inner: &Inner) -> u64 {
    inner.config.clock.now_ms()
}

/// The group-commit writer: drains what is queued, writes it in one transaction,
/// then acknowledges every write in it, but only once it knows that the database path
/// still names the file it has open (`inner`'s lock, an `fstat` and a `stat` a commit):
/// a commit into a deleted or replaced file is answered with the reason, serving stops,
/// and every later write is refused unwritten.
async fn write_loop(
    db: Db,
    mut rx: mpsc::Receiver<Write>,
    file: Option<Arc<Locked>>,
    gone: watch::Sender<Option<String>>,
    released: watch::Sender<()>,
) {
    let mut batch = Vec::new();
    while rx.recv_many(&mut batch, 1024).await > 0 {
        // Once the file is gone (found by a commit or by the periodic check), nothing
        // more is written.
        let stopped = gone.borrow().clone();
        let result = match stopped {
            Some(reason) => Err(WriteError::Gone(reason)),
            None => {
                let episodes: Vec<EpisodeRow> =
                    batch.iter_mut().flat_map(|w| std::mem::take(&mut w.episodes)).collect();
                let jobs: Vec<JobUpdate> =
                    batch.iter_mut().flat_map(|w| std::mem::take(&mut w.jobs)).collect();
                let written = db.write_batch(&episodes, &jobs).await;
                match (written, file.as_ref().and_then(|f| f.gone())) {
                    (_, Some(reason)) => {
                        eprintln!(
                            "coordinator: {reason}: a group commit of {} episodes and {} job updates went \
                             into the unlinked file and is not acknowledged; serving stops",
                            episodes.len(),
                            jobs.len()
                        );
                        let _ = gone.send(Some(reason.clone()));
                        Err(WriteError::Gone(reason))
                    }
                    (Err(e), None) => {
                        // Reports and outputs get the error back and are retried; lease,
                        // expiry and release writes have no caller waiting, so the failure
                        // is said here (the scheduler's state is rebuilt from the database
                        // at the next start).
                        eprintln!(
                            "coordinator: a group commit of {} episodes and {} job updates failed: {e}",
                            episodes.len(),
                            jobs.len()
                        );
                        Err(WriteError::Failed(e.to_string()))
                    }
                    (Ok(()), None) => Ok(()),
                }
            }
        };
        for w in batch.drain(..) {
            if let Some(done) = w.done {
                let _ = done.send(result.clone());
            }
        }
    }
    // Every sender is gone, so the coordinator is: close the database, then let go of
    // the lock, then say so.
    db.close().await;
    drop(file);
    drop(released);
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<pb::ArtifactChunk, Status>> + Send>>;
type EpisodesStream = Pin<Box<dyn Stream<Item = Result<pb::EpisodesReply, Status>> + Send>>;
type StatusStream = Pin<Box<dyn Stream<Item = Result<pb::StatusReply, Status>> + Send>>;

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

/// `n` random bytes as hex, from the kernel (`/dev/urandom`): for tokens, worker ids
/// and temporary names, which must be unpredictable and unique, so never from a
/// seeded stream (`flywheel_core::rng` is for episodes). An error when the kernel
/// cannot give them; never zeros.
pub fn random_hex(n: usize) -> std::io::Result<String> {
    use std::io::Read;
    let mut bytes = vec![0u8; n];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Binds `addr` and returns the listener with its actual address (port 0 picks one).
pub async fn bind(addr: &str) -> std::io::Result<(tokio::net::TcpListener, SocketAddr)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    Ok((listener, local))
}

impl Coordinator {
    /// Opens the database, rebuilds the scheduler from it and starts the writer and
    /// the lease-expiry tasks (on the current tokio runtime).
    pub async fn open(config: Config) -> crate::Result<Coordinator> {
        config.tokens.validate().map_err(crate::Error::Tokens)?;
        let locked = match config.read_only {
            true => None,
            false => Some(Arc::new(Locked { path: config.db_path.clone(), file: lock(&config.db_path)? })),
        };
        let db = Db::open(&config.db_path).await?;
        std::fs::create_dir_all(&config.artifacts_dir).map_err(|source| crate::Error::Io {
            path: config.artifacts_dir.clone(),
            action: "cannot create the artifact store",
            source,
        })?;
        let policy =
            Policy { lease_ttl_ms: config.lease_ttl.as_millis() as u64, max_attempts: config.max_attempts };
        let mut scheduler = Scheduler::new(policy);
        let mut experiments = HashMap::new();
        let jobs = db.running_jobs().await?;
        let mut by_experiment: BTreeMap<String, Vec<crate::db::JobRow>> = BTreeMap::new();
        for job in jobs {
            by_experiment.entry(job.experiment_id.clone()).or_default().push(job);
        }
        for row in db.experiments().await?.into_iter().filter(|r| r.state == ExperimentState::Running) {
            let jobs = by_experiment.remove(&row.id).unwrap_or_default();
            let recorded = db.recorded_trials(&row.id).await?;
            match load(&row, jobs, &recorded) {
                Ok((running, jobs)) => {
                    for job in jobs {
                        scheduler.insert(job);
                    }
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
        for worker in db.workers().await? {
            scheduler.restore(&worker.id, worker.capabilities, config.clock.now_ms());
        }
        let (writer, rx) = mpsc::channel(8192);
        let (progress, _) = watch::channel(0);
        let (gone, _) = watch::channel(None);
        let (release, released) = watch::channel(());
        let read_only = config.read_only;
        let metrics = config.metrics;
        let uploads = Arc::new(tokio::sync::Semaphore::new(config.max_uploads.max(1)));
        let inner = Arc::new(Inner {
            db,
            config,
            db_file: locked.clone(),
            scheduler: Mutex::new(scheduler),
            experiments: Mutex::new(experiments),
            advancing: tokio::sync::Mutex::new(()),
            confirming: tokio::sync::Mutex::new(()),
            writer,
            progress,
            gone: gone.clone(),
            released,
            stopping: watch::channel(false).0,
            uploads,
            metrics: metrics::Metrics::new(metrics),
            sessions: dashboard::Sessions::default(),
        });
        tokio::spawn(write_loop(inner.db.clone(), rx, locked, gone, release));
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
                if let Some(reason) = inner.database_gone() {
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
        let stopping = self.inner.stopping.clone();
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
            // Status streams end now, so that graceful shutdown does not wait on them.
            let _ = stopping.send(true);
        };
        builder.add_service(worker).add_service(control).serve_with_incoming_shutdown(incoming, stop).await?;
        match ended.borrow().clone() {
            Some(reason) => Err(ServeError::DatabaseGone(reason)),
            None => Ok(()),
        }
    }

    /// Serves `/metrics` (Prometheus text format) and the dashboard (`dashboard`) over
    /// HTTP/1 on `listener` until `shutdown` resolves. `/metrics` is unauthenticated,
    /// like most exporters; the dashboard needs a token. Plain HTTP: bind it to loopback
    /// or a network only the scraper and the people reading it reach.
    pub async fn serve_http(
        self,
        listener: tokio::net::TcpListener,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        let app = axum::Router::new()
            .route(
                "/metrics",
                axum::routing::get(
                    |axum::extract::State(c): axum::extract::State<Coordinator>,
                     headers: axum::http::HeaderMap| async move {
                        // OpenMetrics for scrapers that ask for it (Prometheus does),
                        // the classic text format otherwise.
                        let open = headers
                            .get(axum::http::header::ACCEPT)
                            .and_then(|a| a.to_str().ok())
                            .is_some_and(|a| a.contains("application/openmetrics-text"));
                        let text = c.metrics_text();
                        let (kind, body) = if open {
                            ("application/openmetrics-text; version=1.0.0; charset=utf-8", text)
                        } else {
                            ("text/plain; version=0.0.4; charset=utf-8", metrics::classic(&text))
                        };
                        ([(axum::http::header::CONTENT_TYPE, kind)], body)
                    },
                ),
            )
            .merge(dashboard::routes(self.clone()))
            .with_state(self);
        axum::serve(listener, app).with_graceful_shutdown(shutdown).await
    }

    /// The metrics as Prometheus scrapes them.
    pub fn metrics_text(&self) -> String {
        let now = now_ms(&self.inner);
        let (queued, live_slots): (Vec<(String, &'static str)>, Vec<u32>) = {
            let scheduler = self.inner.scheduler.lock().expect("scheduler lock");
            let experiments = self.inner.experiments.lock().expect("experiments lock");
            let queued = scheduler
                .jobs()
                .filter(|j| j.state == flywheel_core::schedule::JobState::Queued)
                .filter_map(|j| {
                    let kind = experiments.get(&j.experiment)?.jobs.get(&j.id)?.stage.kind_name();
                    Some((short(&j.experiment).to_owned(), kind))
                })
                .collect();
            (queued, scheduler.live_workers(now).map(|(_, w)| w.capabilities.slots).collect())
        };
        self.inner.metrics.render(&queued, &live_slots)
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

    /// Queues a write and waits until the group commit holding it is done (with no
    /// episodes and no jobs: until everything queued before it is committed).
    async fn commit(&self, episodes: Vec<EpisodeRow>, jobs: Vec<JobUpdate>) -> Result<(), Status> {
        let gone = || Status::unavailable("the coordinator is shutting down");
        let (tx, rx) = oneshot::channel();
        self.inner.writer.send(Write { episodes, jobs, done: Some(tx) }).await.map_err(|_| gone())?;
        Ok(rx.await.map_err(|_| gone())??)
    }

    /// Waits until every write queued so far is committed (before exiting).
    pub async fn flush(&self) {
        if let Err(e) = self.commit(vec![], vec![]).await {
            eprintln!("coordinator: the last group commit failed: {}", e.message());
        }
    }

    /// Commits what is queued, drops this handle and waits until the database is let
    /// go: once every other handle is dropped too (a stopped `serve` drops its own),
    /// the writer makes its last commit, closes the database and releases the lock,
    /// so a coordinator opened on the same file after this returns is never refused
    /// as a second one, and never reads a state that a commit still in flight changes.
    pub async fn close(self) {
        self.flush().await;
        let mut released = self.inner.released.clone();
        drop(self);
        while released.changed().await.is_ok() {}
    }

    async fn write(&self, jobs: Vec<JobUpdate>) {
        if !jobs.is_empty() {
            let _ = self.inner.writer.send(Write { episodes: vec![], jobs, done: None }).await;
        }
    }

    async fn expire_leases(&self) {
        let changes = self.inner.scheduler.lock().expect("scheduler lock").expire(now_ms(&self.inner));
        self.inner.metrics.expired(changes.len());
        if !changes.is_empty() {
            self.write(changes.iter().map(|c| job_update(c, None)).collect()).await;
            self.settle_all().await;
        }
    }
}
