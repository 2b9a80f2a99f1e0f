//! A worker of a coordinator: registers, leases jobs for its free slots, runs their
//! trials on slot threads (one `Task` and its policies per thread), reports each
//! episode as it ends, heartbeats the leases it holds, and reconnects with backoff.
//! When told to stop it leases nothing more, lets each slot finish its episode, and
//! gives back the jobs it did not finish.
//!
//! This is the worker's one place that speaks protobuf; the connection, the token,
//! retries and artifact transfer are the `client` crate's.

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use client::{Worker, call, connect, fetch, transient, upload};
use flywheel_core::episode::Episode;
use flywheel_core::job::{DemosJob, FineTuneJob, RolloutJob, ServedPolicy, TrainJob, trial_seed};
use flywheel_core::metrics::EpisodeMetrics;
use flywheel_core::schedule::Capabilities;
use proto::v1 as pb;
use tokio::sync::mpsc;

use crate::episode_file::read_from;
use crate::native::AssetsDir;
use crate::policy::finetune::fine_tune;
use crate::policy::{Handle, Policy, cache_bundle};
use crate::remote::served::{Served, ServedConfig};
use crate::rollout::{RolloutConfig, rollout};
use crate::task::Task;
use crate::tasks::make_task;

pub mod policy_server;
pub mod served;
mod slots;

use slots::{EpisodeDone, Event, Prepared, SlotJob, slot_thread};

/// What a worker needs to know.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// `http://host:port` of the coordinator.
    pub url: String,
    pub token: String,
    pub name: String,
    pub slots: usize,
    /// Where fetched policies are cached, by hash.
    pub cache_dir: PathBuf,
    pub assets: Option<AssetsDir>,
    pub versions: (String, String, String),
    /// CA certificate (PEM) to verify an `https://` coordinator with.
    pub tls_ca: Option<PathBuf>,
    /// CUDA devices to declare instead of those libtorch sees: for tests of placement
    /// on machines without a GPU (the worker still trains on the CPU).
    pub declared_gpus: Option<u32>,
    /// Take rollouts and demonstrations only, never trainings or fine-tunes.
    pub rollouts_only: bool,
}

/// What this worker offers, as it registers: its slots, cores, CUDA devices (as
/// libtorch sees them, or as declared) and the memory available now.
pub fn capabilities(config: &WorkerConfig) -> Capabilities {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let cuda = config.declared_gpus.unwrap_or_else(|| u32::try_from(tch::Cuda::device_count()).unwrap_or(0));
    Capabilities {
        slots: config.slots.max(1) as u32,
        cores: u32::try_from(cores).unwrap_or(u32::MAX),
        cuda_devices: cuda,
        free_memory_bytes: available_memory().unwrap_or(0),
        can_train: !config.rollouts_only,
    }
}

/// `MemAvailable` from /proc/meminfo, in bytes (Linux); `None` where it is not there.
fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find_map(|l| l.strip_prefix("MemAvailable:"))?;
    let kib: u64 = line.trim().strip_suffix("kB")?.trim().parse().ok()?;
    Some(kib * 1024)
}

/// Counts of what a worker did, returned when it stops.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkerStats {
    pub jobs: u64,
    pub episodes: u64,
    /// Jobs completed with an output artifact (demos, trained and fine-tuned policies).
    pub outputs: u64,
    pub duplicates: u64,
    pub released: u64,
}

/// Fetches a policy bundle into the cache unless it is there; returns its directory.
async fn ensure_policy(client: &mut Worker, cache: &Path, hash: &str) -> Result<PathBuf, String> {
    let dir = cache.join("policies").join(hash);
    if dir.join(crate::policy::META_FILE).is_file() {
        return Ok(dir);
    }
    let bytes = fetch(client, hash).await?;
    cache_bundle(&bytes, hash, cache).map_err(|e| e.to_string())
}

/// Runs a worker until `stop` is set (then drains) or the coordinator refuses it.
pub async fn run(config: WorkerConfig, stop: Arc<AtomicBool>) -> Result<WorkerStats, String> {
    crate::kernels::set_torch_threads(1);
    let channel = connect(&config.url, config.tls_ca.as_deref(), Duration::from_secs(60)).await?;
    let mut client = client::worker(channel, &config.token)?;
    let (worker_id, heartbeat) = register(&client, &config).await?;
    let (events_tx, mut events) = mpsc::unbounded_channel();
    let slots = start_slots(&config, &stop, &events_tx)?;
    let mut idle_slots: Vec<usize> = (0..slots.len()).collect();
    drop(events_tx);

    // Held jobs: id -> (attempt, slot, revoked flag).
    let held: Arc<std::sync::Mutex<Held>> = Arc::default();
    // Heartbeats run on their own task, so that an upload or a fetch in the loop below
    // (which can take long, and retries while the coordinator is away) never lets the
    // leases it holds lapse.
    let _beats = AbortOnDrop(tokio::spawn(heartbeats(
        client.clone(),
        worker_id.clone(),
        Arc::clone(&held),
        heartbeat,
    )));
    let held_now = || held.lock().expect("held lock");
    // Jobs whose result the coordinator refused, with its reason: given back failed.
    let mut failed: HashMap<u64, String> = HashMap::new();
    let mut stats = WorkerStats::default();
    let mut poll = Duration::from_millis(50);
    // One connection per policy server, shared by every slot, so that their queries
    // go in shared calls.
    let mut servers = Servers::default();
    loop {
        let stopping = stop.load(Ordering::Relaxed);
        if stopping && held_now().is_empty() {
            break;
        }
        if !stopping && !idle_slots.is_empty() {
            let inputs = Inputs { cache: &config.cache_dir, servers: &mut servers };
            let leased = lease(&mut client, inputs, &worker_id, &mut idle_slots, &held, &slots, &mut stats);
            poll = if leased.await? {
                Duration::from_millis(50)
            } else {
                (poll * 2).min(Duration::from_millis(500))
            };
        }
        let wait = if held_now().is_empty() { poll } else { Duration::from_millis(200) };
        let event = tokio::time::timeout(wait, events.recv()).await;
        let mut pending: Vec<Event> = match event {
            Ok(Some(e)) => vec![e],
            Ok(None) => break,
            Err(_) => continue,
        };
        while let Ok(e) = events.try_recv() {
            pending.push(e);
        }
        // The episodes first, reported in batches of what is pending (never waiting to
        // fill one, so a report is as prompt as before); a job's Finished comes after
        // its episodes from the same slot, so it still follows their reports.
        let (mut episodes, mut others) = (Vec::new(), Vec::new());
        for event in pending {
            match event {
                Event::Episode(finished) => episodes.push(finished),
                other => others.push(other),
            }
        }
        let mut episodes = episodes.into_iter().peekable();
        while episodes.peek().is_some() {
            let batch: Vec<EpisodeDone> = episodes.by_ref().take(REPORT_BATCH).collect();
            report_episodes(&mut client, &worker_id, batch, &mut stats, &held, &mut failed).await?;
        }
        for event in others {
            match event {
                Event::Episode(_) => unreachable!("episodes are reported above"),
                Event::Output { job, attempt, bundle, report_json, wall_ms } => {
                    let completed = async {
                        let output_artifact =
                            upload(&mut client, bundle).await.map_err(|s| refused("upload", &s))?;
                        let req = pb::CompleteRequest {
                            worker_id: worker_id.clone(),
                            job_id: job,
                            attempt,
                            output_artifact,
                            report_json,
                            wall_ms,
                        };
                        recorded("complete", &client, &req, |mut c, r| async move { c.complete(r).await })
                            .await
                    };
                    let done = completed.await;
                    let counter = &mut stats.outputs;
                    settle_result(done, counter, &mut stats.duplicates, &mut held_now(), &mut failed, job)?;
                }
                Event::Finished { job, attempt, error, completed } => {
                    let slot = held_now().remove(&job).map(|(_, slot, _)| slot);
                    if let Some(slot) = slot {
                        idle_slots.push(slot);
                    }
                    let error = failed.remove(&job).or(error);
                    if error.is_some() || !completed {
                        give_back(&client, &worker_id, job, attempt, error, &mut stats).await;
                    }
                }
            }
        }
    }
    Ok(stats)
}

/// Leases a job for each idle slot and sends each to its slot, prepared (its policy and
/// inputs fetched); one that cannot be prepared is given back failed. Whether any job
/// was granted.
async fn lease(
    client: &mut Worker,
    inputs: Inputs<'_>,
    worker_id: &str,
    idle_slots: &mut Vec<usize>,
    held: &std::sync::Mutex<Held>,
    slots: &[std::sync::mpsc::Sender<SlotJob>],
    stats: &mut WorkerStats,
) -> Result<bool, String> {
    let req = pb::LeaseRequest { worker_id: worker_id.to_owned(), max_jobs: idle_slots.len() as u32 };
    let granted = call(client, &req, |mut c, r| async move { c.lease(r).await })
        .await
        .map_err(|s| format!("lease: {}", s.message()))?
        .into_inner()
        .jobs;
    let any = !granted.is_empty();
    let held_now = || held.lock().expect("held lock");
    for job in granted {
        stats.jobs += 1;
        let slot = idle_slots.pop().expect("leased no more than the idle slots");
        let revoked = Arc::new(AtomicBool::new(false));
        held_now().insert(job.job_id, (job.attempt, slot, Arc::clone(&revoked)));
        match prepare(client, inputs.cache, inputs.servers, &job, slot).await {
            Ok(work) => {
                let _ = slots[slot].send(SlotJob { job, work, revoked });
            }
            Err(error) => {
                held_now().remove(&job.job_id);
                idle_slots.push(slot);
                give_back(client, worker_id, job.job_id, job.attempt, Some(error), stats).await;
            }
        }
    }
    Ok(any)
}

/// Registers with the coordinator: the worker's id and the heartbeat period it asks for.
async fn register(client: &Worker, config: &WorkerConfig) -> Result<(String, Duration), String> {
    let caps = capabilities(config);
    let register = pb::RegisterRequest {
        name: config.name.clone(),
        capabilities: Some(pb::Capabilities {
            slots: caps.slots,
            can_train: caps.can_train,
            versions: Some(pb::Versions {
                flywheel: config.versions.0.clone(),
                mujoco: config.versions.1.clone(),
                libtorch: config.versions.2.clone(),
            }),
            cores: caps.cores,
            cuda_devices: caps.cuda_devices,
            free_memory_bytes: caps.free_memory_bytes,
        }),
    };
    let reply = call(client, &register, |mut c, r| async move { c.register(r).await })
        .await
        .map_err(|s| format!("register with {}: {}", config.url, s.message()))?
        .into_inner();
    Ok((reply.worker_id, Duration::from_millis(reply.heartbeat_ms.max(50))))
}

/// Starts `config.slots` (at least one) slot threads, each sending its events to
/// `events`; returns the senders of their jobs.
fn start_slots(
    config: &WorkerConfig,
    stop: &Arc<AtomicBool>,
    events: &mpsc::UnboundedSender<Event>,
) -> Result<Vec<std::sync::mpsc::Sender<SlotJob>>, String> {
    let mut slots = Vec::new();
    for i in 0..config.slots.max(1) {
        let (tx, rx) = std::sync::mpsc::channel::<SlotJob>();
        let events = events.clone();
        let assets = config.assets.clone();
        let stop = Arc::clone(stop);
        std::thread::Builder::new()
            .name(format!("slot-{i}"))
            .spawn(move || slot_thread(&rx, &events, assets.as_ref(), &stop))
            .map_err(|e| format!("cannot start a slot thread: {e}"))?;
        slots.push(tx);
    }
    Ok(slots)
}

/// The most episodes one `ReportBatch` carries (the coordinator takes up to
/// `MAX_BATCH_REPORTS`, 256): what a crash can lose unacknowledged is at most one batch
/// per worker, and every report in it is sent again by the retry or the next lease.
const REPORT_BATCH: usize = 64;

/// Uploads the kept episodes of `batch` and reports all of it in one `ReportBatch`
/// (one group commit on the coordinator), settling each episode's outcome as a single
/// report's. A coordinator without `ReportBatch` gets the reports one by one.
async fn report_episodes(
    client: &mut Worker,
    worker_id: &str,
    batch: Vec<EpisodeDone>,
    stats: &mut WorkerStats,
    held: &std::sync::Mutex<Held>,
    failed: &mut HashMap<u64, String>,
) -> Result<(), String> {
    // `held` is locked only to settle, never across an await: the heartbeat task reads it.
    let mut settle = |result: Result<bool, Refused>, job: u64| {
        let held = &mut held.lock().expect("held lock");
        settle_result(result, &mut stats.episodes, &mut stats.duplicates, held, failed, job)
    };
    let mut reports = Vec::with_capacity(batch.len());
    for EpisodeDone { job, attempt, trial, metrics, episode, wall_ms } in batch {
        let episode_artifact = match episode {
            Some(bytes) => match upload(client, bytes).await {
                Ok(hash) => hash,
                Err(status) => {
                    settle(Err(refused("upload", &status)), job)?;
                    continue;
                }
            },
            None => String::new(),
        };
        reports.push(pb::ReportRequest {
            worker_id: worker_id.to_owned(),
            job_id: job,
            attempt,
            trial,
            metrics_json: serde_json::to_string(&metrics).expect("metrics serialise"),
            episode_artifact,
            wall_ms,
        });
    }
    if reports.is_empty() {
        return Ok(());
    }
    let request = pb::ReportBatchRequest { worker_id: worker_id.to_owned(), reports };
    let results: Vec<Result<bool, Refused>> =
        match call(client, &request, |mut c, r| async move { c.report_batch(r).await }).await {
            Ok(reply) => reply
                .into_inner()
                .outcomes
                .into_iter()
                .map(|o| {
                    if o.refused.is_empty() {
                        Ok(o.recorded)
                    } else {
                        Err(Refused::Job(format!("report: {}", o.refused)))
                    }
                })
                .collect(),
            Err(status) if status.code() == tonic::Code::Unimplemented => {
                let mut results = Vec::new();
                for report in &request.reports {
                    results.push(
                        recorded("report", client, report, |mut c, r| async move { c.report(r).await }).await,
                    );
                }
                results
            }
            Err(status) => request.reports.iter().map(|_| Err(refused("report", &status))).collect(),
        };
    if results.len() != request.reports.len() {
        return Err(format!(
            "report: the coordinator answered {} outcomes for {} reports",
            results.len(),
            request.reports.len()
        ));
    }
    for (report, result) in request.reports.iter().zip(results) {
        settle(result, report.job_id)?;
    }
    Ok(())
}

/// Sends a report or a completion (retried as [`call`] does): whether it was recorded
/// (false: a duplicate), or why it was refused.
async fn recorded<Req, F, Fut>(what: &str, client: &Worker, request: &Req, method: F) -> Result<bool, Refused>
where
    Req: Clone,
    F: Fn(Worker, Req) -> Fut,
    Fut: Future<Output = Result<tonic::Response<pb::ReportReply>, tonic::Status>>,
{
    call(client, request, method).await.map(|reply| reply.get_ref().recorded).map_err(|s| refused(what, &s))
}

/// A task that ends with its owner.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

type Held = HashMap<u64, (u32, usize, Arc<AtomicBool>)>;

/// Why a result did not reach the coordinator.
enum Refused {
    /// Still failing after [`RETRY_PATIENCE`]: the worker stops.
    Unreachable(String),
    /// The coordinator refused it (a bad artifact, metrics it cannot store): that job
    /// fails with the reason, and the worker goes on with the others.
    Job(String),
}

fn refused(what: &str, status: &tonic::Status) -> Refused {
    let message = format!("{what}: {}", status.message());
    if transient(status) { Refused::Unreachable(message) } else { Refused::Job(message) }
}

/// Renews the leases in `held` every `period` until the worker ends, and raises the
/// revoked flag of each job the coordinator says this worker no longer holds. A failed
/// heartbeat is not retried: the next one is due soon.
async fn heartbeats(client: Worker, worker_id: String, held: Arc<std::sync::Mutex<Held>>, period: Duration) {
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let jobs: Vec<pb::JobAttempt> = held
            .lock()
            .expect("held lock")
            .iter()
            .map(|(&job_id, (attempt, ..))| pb::JobAttempt { job_id, attempt: *attempt })
            .collect();
        if jobs.is_empty() {
            continue;
        }
        let req = pb::HeartbeatRequest { worker_id: worker_id.clone(), held: jobs };
        if let Ok(reply) = client.clone().heartbeat(req).await {
            let held = held.lock().expect("held lock");
            for r in reply.into_inner().revoked {
                if let Some((_, _, flag)) = held.get(&r.job_id).filter(|(attempt, ..)| *attempt == r.attempt)
                {
                    flag.store(true, Ordering::Relaxed);
                }
            }
        }
    }
}

/// Counts a result the coordinator took (`recorded` when new, `duplicates` when it
/// had it already); a refused one fails its job; an unreachable coordinator stops the
/// worker.
fn settle_result(
    result: Result<bool, Refused>,
    recorded: &mut u64,
    duplicates: &mut u64,
    held: &mut Held,
    failed: &mut HashMap<u64, String>,
    job: u64,
) -> Result<(), String> {
    match result {
        Ok(true) => *recorded += 1,
        Ok(false) => *duplicates += 1,
        Err(Refused::Unreachable(e)) => return Err(e),
        Err(Refused::Job(e)) => fail_held(held, failed, job, e),
    }
    Ok(())
}

/// Stops a held job whose result was refused; it is given back with `error` when its
/// slot finishes.
fn fail_held(held: &mut Held, failed: &mut HashMap<u64, String>, job: u64, error: String) {
    if let Some((_, _, revoked)) = held.get(&job) {
        revoked.store(true, Ordering::Relaxed);
    }
    failed.entry(job).or_insert(error);
}

/// Where a worker finds what its jobs need: the artifact cache and its connections
/// to policy servers.
struct Inputs<'a> {
    cache: &'a Path,
    servers: &'a mut Servers,
}

/// A worker's policy servers, by URL.
type Servers = HashMap<String, Served>;

/// The server a rollout job names, connected once per worker; refused unless it still
/// serves the policy the experiment was submitted with.
async fn ensure_served(servers: &mut Servers, served: &ServedPolicy, id: &str) -> Result<Served, String> {
    let connection = match servers.get(&served.url) {
        Some(connection) => connection.clone(),
        None => {
            let config = ServedConfig::with_token_env(served.token_env.as_deref())
                .map_err(|e| format!("policy server {}: {e} on this worker", served.url))?;
            let url = served.url.clone();
            let connection = tokio::task::spawn_blocking(move || Served::connect(&url, config))
                .await
                .map_err(|e| format!("policy server {}: connecting: {e}", served.url))??;
            servers.insert(served.url.clone(), connection.clone());
            connection
        }
    };
    let serves = &connection.description().id;
    if serves != id {
        // Asked again next time: the server may be serving the right weights by then.
        servers.remove(&served.url);
        return Err(format!(
            "policy server {}: it serves {serves}, and this experiment was submitted with {id}",
            served.url
        ));
    }
    Ok(connection)
}

/// Fetches what a leased job needs (policies, episodes) and says what to run.
async fn prepare(
    client: &mut Worker,
    cache: &Path,
    servers: &mut Servers,
    job: &pb::Job,
    slot: usize,
) -> Result<Prepared, String> {
    match &job.work {
        Some(pb::job::Work::RolloutJson(json)) => {
            // Reading a job checks its strategy and idle detector (flywheel_core::strategy).
            let rollout: RolloutJob =
                serde_json::from_str(json).map_err(|e| format!("job {}: rollout_json: {e}", job.job_id))?;
            let policy = match &rollout.served {
                Some(served) => Handle::Served(ensure_served(servers, served, &rollout.policy).await?),
                None => Handle::Dir(ensure_policy(client, cache, &rollout.policy).await?),
            };
            Ok(Prepared::Rollout { rollout, policy })
        }
        Some(pb::job::Work::FinetuneJson(json)) => {
            let ft: FineTuneJob =
                serde_json::from_str(json).map_err(|e| format!("job {}: finetune_json: {e}", job.job_id))?;
            ft.config.validate().map_err(|e| format!("job {}: {e}", job.job_id))?;
            let parent_dir = ensure_policy(client, cache, &ft.parent).await?;
            let mut episodes = Vec::with_capacity(ft.episodes.len());
            for hash in &ft.episodes {
                episodes.push((hash.clone(), fetch(client, hash).await?));
            }
            let mut demos = Vec::with_capacity(ft.demos.len());
            for hash in &ft.demos {
                demos.push(fetch(client, hash).await?);
            }
            let out = cache.join(format!("finetune-{slot}"));
            Ok(Prepared::FineTune { job: Box::new(ft), parent_dir, episodes, demos, out })
        }
        Some(pb::job::Work::DemosJson(json)) => {
            let demos: DemosJob =
                serde_json::from_str(json).map_err(|e| format!("job {}: demos_json: {e}", job.job_id))?;
            Ok(Prepared::Demos(demos))
        }
        Some(pb::job::Work::TrainJson(json)) => {
            let train: TrainJob =
                serde_json::from_str(json).map_err(|e| format!("job {}: train_json: {e}", job.job_id))?;
            train.config.validate().map_err(|e| format!("job {}: {e}", job.job_id))?;
            let mut demos = Vec::with_capacity(train.demos.len());
            for hash in &train.demos {
                demos.push(fetch(client, hash).await?);
            }
            Ok(Prepared::Train { job: train, demos, out: cache.join(format!("train-{slot}")) })
        }
        None => Err(format!("job {} carries no work", job.job_id)),
    }
}

async fn give_back(
    client: &Worker,
    worker_id: &str,
    job_id: u64,
    attempt: u32,
    error: Option<String>,
    stats: &mut WorkerStats,
) {
    stats.released += 1;
    let req = pb::ReleaseRequest {
        worker_id: worker_id.to_owned(),
        job_id,
        attempt,
        error: error.unwrap_or_default(),
    };
    let _ = call(client, &req, |mut c, r| async move { c.release(r).await }).await;
}
