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
use flywheel_core::job::{DemosJob, FineTuneJob, RolloutJob, TrainJob, trial_seed};
use flywheel_core::metrics::EpisodeMetrics;
use proto::v1 as pb;
use tokio::sync::mpsc;

use crate::episode_file::read_from;
use crate::native::AssetsDir;
use crate::policy::finetune::fine_tune;
use crate::policy::{Policy, unbundle};
use crate::rollout::{RolloutConfig, rollout};
use crate::task::Task;
use crate::tasks::make_task;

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

/// A job on a slot thread.
struct SlotJob {
    job: pb::Job,
    work: Prepared,
    revoked: Arc<AtomicBool>,
}

impl SlotJob {
    /// Whether this job should stop now: revoked by the coordinator, or the worker is
    /// stopping.
    fn stopped(&self, stop: &AtomicBool) -> bool {
        self.revoked.load(Ordering::Relaxed) || stop.load(Ordering::Relaxed)
    }
}

enum Prepared {
    Rollout {
        rollout: RolloutJob,
        policy_dir: PathBuf,
    },
    /// The parent policy's directory and the episodes (artifact hash, MCAP bytes).
    FineTune {
        job: Box<FineTuneJob>,
        parent_dir: PathBuf,
        episodes: Vec<(String, Vec<u8>)>,
        /// The demo bundles, fetched (empty unless the round replays them).
        demos: Vec<Vec<u8>>,
        out: PathBuf,
    },
    Demos(DemosJob),
    /// The demo bundles, fetched.
    Train {
        job: TrainJob,
        demos: Vec<Vec<u8>>,
        out: PathBuf,
    },
}

/// What slot threads send back.
enum Event {
    Episode {
        job: u64,
        attempt: u32,
        trial: u32,
        metrics: EpisodeMetrics,
        episode: Option<Vec<u8>>,
        wall_ms: u64,
    },
    /// A job's output artifact (a demo bundle, a new policy's bundle) and report.
    Output {
        job: u64,
        attempt: u32,
        bundle: Vec<u8>,
        report_json: String,
        wall_ms: u64,
    },
    Finished {
        job: u64,
        attempt: u32,
        error: Option<String>,
        completed: bool,
    },
}

/// Runs one slot: jobs in, events out, one task instance per task name.
fn slot_thread(
    jobs: &std::sync::mpsc::Receiver<SlotJob>,
    events: &mpsc::UnboundedSender<Event>,
    assets: Option<&AssetsDir>,
    stop: &AtomicBool,
) {
    let mut tasks: HashMap<String, Box<dyn Task>> = HashMap::new();
    let mut policies: HashMap<PathBuf, Policy> = HashMap::new();
    while let Ok(slot) = jobs.recv() {
        let (id, attempt) = (slot.job.job_id, slot.job.attempt);
        // Trainings look between epochs: a draining worker gives the job back at once
        // (it is queued again as it was; nothing of it is checkpointed).
        let go_on = || {
            if slot.stopped(stop) { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
        };
        // A panic (libtorch refusing an allocation, a bug) fails this job with its
        // message; the slot, the worker and its other jobs go on.
        let run = || match &slot.work {
            Prepared::Rollout { rollout, policy_dir } => {
                run_job(&slot, rollout, policy_dir, &mut tasks, &mut policies, assets, stop, events)
            }
            Prepared::FineTune { job, parent_dir, episodes, demos, out } => {
                output(&slot, stop, events, || {
                    run_finetune(job, parent_dir, episodes, demos, out, assets, &go_on)
                })
            }
            Prepared::Demos(job) => output(&slot, stop, events, || run_demos(job, assets)),
            Prepared::Train { job, demos, out } => {
                output(&slot, stop, events, || run_train(job, demos, out, assets, &go_on))
            }
        };
        let result = caught(id, run);
        if result.as_ref().is_err_and(|e| e.contains(PANICKED)) {
            // What the panic left half-built is not reused.
            tasks.clear();
            policies.clear();
        }
        let (error, completed) = match result {
            Ok(completed) => (None, completed),
            Err(e) => (Some(e), false),
        };
        if events.send(Event::Finished { job: id, attempt, error, completed }).is_err() {
            break;
        }
    }
}

const PANICKED: &str = "panicked: ";

/// Runs job `id`'s work; a panic in it becomes the job's error, with its message.
fn caught(id: u64, run: impl FnOnce() -> Result<bool, String>) -> Result<bool, String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)).unwrap_or_else(|panic| {
        let message = match (panic.downcast_ref::<&str>(), panic.downcast_ref::<String>()) {
            (Some(s), _) => s,
            (_, Some(s)) => s.as_str(),
            _ => "(no message)",
        };
        Err(format!("job {id} {PANICKED}{message}"))
    })
}

/// Runs a job whose result is one artifact and sends it back; `Ok(false)` when it
/// stopped early (revoked, or the worker is stopping).
fn output(
    slot: &SlotJob,
    stop: &AtomicBool,
    events: &mpsc::UnboundedSender<Event>,
    run: impl FnOnce() -> Result<(Vec<u8>, String), String>,
) -> Result<bool, String> {
    let job = &slot.job;
    let started = Instant::now();
    let (bundle, report_json) = match run() {
        Ok(done) => done,
        Err(_) if slot.stopped(stop) => return Ok(false),
        Err(e) => return Err(e),
    };
    let event = Event::Output {
        job: job.job_id,
        attempt: job.attempt,
        bundle,
        report_json,
        wall_ms: started.elapsed().as_millis() as u64,
    };
    Ok(events.send(event).is_ok())
}

/// Fine-tunes; returns the new policy's bundle and the report.
fn run_finetune(
    job: &FineTuneJob,
    parent: &Path,
    episodes: &[(String, Vec<u8>)],
    demos: &[Vec<u8>],
    out: &Path,
    assets: Option<&AssetsDir>,
    go_on: &dyn Fn() -> ControlFlow<()>,
) -> Result<(Vec<u8>, String), String> {
    let config = &job.config;
    // The selection rollouts run the arm's evaluation, on a task of their own.
    let mut selection = match (&job.select, config.select_trials) {
        (Some(rollout), 1..) => {
            let task = make_task(&rollout.task, assets).map_err(|e| e.to_string())?;
            let config = RolloutConfig::for_job(rollout, task.spec().idle_epsilon);
            Some((task, config))
        }
        (None, 1..) => {
            return Err(format!("select_trials = {}: the job names no rollout", config.select_trials));
        }
        _ => None,
    };
    let select = selection.as_mut().map(|(task, config)| (task.as_mut() as &mut dyn Task, &*config));
    let episodes: Vec<(String, Episode)> = episodes
        .iter()
        .map(|(hash, bytes)| {
            Ok((hash.clone(), read_from(bytes, Path::new(hash)).map_err(|e| e.to_string())?))
        })
        .collect::<Result<_, String>>()?;
    let demos = successful_demos(demos)?;
    let _ = std::fs::remove_dir_all(out);
    let report = match fine_tune(parent, &episodes, &demos, config, select, out, &mut |_, _| go_on()) {
        Ok(report) => report,
        // A round whose rollouts teach the recipe nothing leaves the policy as it was.
        Err(crate::Error::NothingToLearn(reason)) => {
            let bundle = crate::policy::bundle(parent).map_err(|e| e.to_string())?;
            let report = serde_json::json!({ "unchanged": reason, "episodes": episodes.len() });
            return Ok((bundle, report.to_string()));
        }
        Err(e) => return Err(e.to_string()),
    };
    let bundle = crate::policy::bundle(out).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(out);
    Ok((bundle, serde_json::to_string(&report).expect("reports serialise")))
}

/// Records demonstrations; returns the bundle of the successful ones' MCAP files.
fn run_demos(job: &DemosJob, assets: Option<&AssetsDir>) -> Result<(Vec<u8>, String), String> {
    let demos = crate::demos::record_job(job, assets).map_err(|e| e.to_string())?;
    let report = serde_json::json!({ "kept": demos.files.len(), "discarded": demos.discarded });
    let bundle = flywheel_core::bundle::pack(&demos.files).map_err(|e| e.to_string())?;
    Ok((bundle, report.to_string()))
}

/// The successful demonstrations in demo bundles, named by their file in the bundle.
fn successful_demos(bundles: &[Vec<u8>]) -> Result<Vec<(String, Episode)>, String> {
    let mut episodes = Vec::new();
    for bundle in bundles {
        for (name, bytes) in flywheel_core::bundle::unpack(bundle).map_err(|e| e.to_string())? {
            let episode = read_from(&bytes, Path::new(&name)).map_err(|e| e.to_string())?;
            if episode.meta.success {
                episodes.push((name, episode));
            }
        }
    }
    Ok(episodes)
}

/// Trains a policy by BC on the successful demonstrations of the bundles; returns its
/// bundle and the training report.
fn run_train(
    job: &TrainJob,
    demos: &[Vec<u8>],
    out: &Path,
    assets: Option<&AssetsDir>,
    go_on: &dyn Fn() -> ControlFlow<()>,
) -> Result<(Vec<u8>, String), String> {
    let episodes = successful_demos(demos)?;
    let mut task = make_task(&job.task, assets).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(out);
    let select = RolloutConfig::base(&job.execution, job.max_steps, task.spec().idle_epsilon);
    let report =
        crate::policy::train::train_bc(task.as_mut(), &episodes, &job.config, &select, out, &mut |_| go_on())
            .map_err(|e| e.to_string())?;
    let bundle = crate::policy::bundle(out).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(out);
    Ok((bundle, serde_json::to_string(&report).expect("reports serialise")))
}

/// Runs a job's pending trials; `Ok(false)` when it stopped early (revoked, stopping).
#[allow(clippy::too_many_arguments)]
fn run_job(
    slot: &SlotJob,
    r: &RolloutJob,
    policy_dir: &Path,
    tasks: &mut HashMap<String, Box<dyn Task>>,
    policies: &mut HashMap<PathBuf, Policy>,
    assets: Option<&AssetsDir>,
    stop: &AtomicBool,
    events: &mpsc::UnboundedSender<Event>,
) -> Result<bool, String> {
    if !tasks.contains_key(&r.task) {
        tasks.insert(r.task.clone(), make_task(&r.task, assets).map_err(|e| e.to_string())?);
    }
    let task = tasks.get_mut(&r.task).expect("inserted");
    if !policies.contains_key(policy_dir) {
        policies.insert(policy_dir.to_path_buf(), Policy::load(policy_dir).map_err(|e| e.to_string())?);
    }
    let policy = &policies[policy_dir];
    let config = RolloutConfig::for_job(r, task.spec().idle_epsilon);
    for &trial in &slot.job.pending_trials {
        if slot.stopped(stop) {
            return Ok(false);
        }
        let started = Instant::now();
        let episode =
            rollout(task.as_mut(), policy, trial_seed(r.seed, trial), &config).map_err(|e| e.to_string())?;
        let metrics = EpisodeMetrics::of(&episode);
        let bytes = if r.keep.keeps(episode.meta.success) {
            let mut buf = std::io::Cursor::new(Vec::new());
            crate::episode_file::write_to(&mut buf, Path::new("episode.mcap"), &episode)
                .map_err(|e| e.to_string())?;
            Some(buf.into_inner())
        } else {
            None
        };
        let event = Event::Episode {
            job: slot.job.job_id,
            attempt: slot.job.attempt,
            trial,
            metrics,
            episode: bytes,
            wall_ms: started.elapsed().as_millis() as u64,
        };
        if events.send(event).is_err() {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Fetches a policy bundle into the cache unless it is there; returns its directory.
async fn ensure_policy(client: &mut Worker, cache: &Path, hash: &str) -> Result<PathBuf, String> {
    let dir = cache.join("policies").join(hash);
    if dir.join(crate::policy::META_FILE).is_file() {
        return Ok(dir);
    }
    let bytes = fetch(client, hash).await?;
    let tmp = cache.join("policies").join(format!("{hash}.partial"));
    let _ = std::fs::remove_dir_all(&tmp);
    unbundle(&bytes, &tmp).map_err(|e| e.to_string())?;
    std::fs::rename(&tmp, &dir)
        .or_else(|e| if dir.is_dir() { Ok(()) } else { Err(e) })
        .map_err(|e| e.to_string())?;
    Ok(dir)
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
    loop {
        let stopping = stop.load(Ordering::Relaxed);
        if stopping && held_now().is_empty() {
            break;
        }
        if !stopping && !idle_slots.is_empty() {
            let leased =
                lease(&mut client, &config.cache_dir, &worker_id, &mut idle_slots, &held, &slots, &mut stats);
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
        for event in pending {
            match event {
                Event::Episode { job, attempt, trial, metrics, episode, wall_ms } => {
                    let episode_artifact = match episode {
                        Some(bytes) => upload(&mut client, bytes).await.map_err(|s| refused("upload", &s)),
                        None => Ok(String::new()),
                    };
                    let done = match episode_artifact {
                        Ok(episode_artifact) => {
                            let req = pb::ReportRequest {
                                worker_id: worker_id.clone(),
                                job_id: job,
                                attempt,
                                trial,
                                metrics_json: serde_json::to_string(&metrics).expect("metrics serialise"),
                                episode_artifact,
                                wall_ms,
                            };
                            recorded("report", &client, &req, |mut c, r| async move { c.report(r).await })
                                .await
                        }
                        Err(refusal) => Err(refusal),
                    };
                    let counter = &mut stats.episodes;
                    settle_result(done, counter, &mut stats.duplicates, &mut held_now(), &mut failed, job)?;
                }
                Event::Output { job, attempt, bundle, report_json, wall_ms } => {
                    let done = match upload(&mut client, bundle).await.map_err(|s| refused("upload", &s)) {
                        Ok(output_artifact) => {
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
                        }
                        Err(refusal) => Err(refusal),
                    };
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
    cache: &Path,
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
        match prepare(client, cache, &job, slot).await {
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
    let register = pb::RegisterRequest {
        name: config.name.clone(),
        capabilities: Some(pb::Capabilities {
            slots: config.slots as u32,
            can_train: false,
            has_gpu: false,
            versions: Some(pb::Versions {
                flywheel: config.versions.0.clone(),
                mujoco: config.versions.1.clone(),
                libtorch: config.versions.2.clone(),
            }),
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

/// Fetches what a leased job needs (policies, episodes) and says what to run.
async fn prepare(client: &mut Worker, cache: &Path, job: &pb::Job, slot: usize) -> Result<Prepared, String> {
    match &job.work {
        Some(pb::job::Work::RolloutJson(json)) => {
            let rollout: RolloutJob =
                serde_json::from_str(json).map_err(|e| format!("job {}: rollout_json: {e}", job.job_id))?;
            rollout.strategy.validate().map_err(|e| format!("job {}: {e}", job.job_id))?;
            let policy_dir = ensure_policy(client, cache, &rollout.policy).await?;
            Ok(Prepared::Rollout { rollout, policy_dir })
        }
        Some(pb::job::Work::FinetuneJson(json)) => {
            let ft: FineTuneJob =
                serde_json::from_str(json).map_err(|e| format!("job {}: finetune_json: {e}", job.job_id))?;
            ft.config.validate().map_err(|e| format!("job {}: {e}", job.job_id))?;
            if let Some(select) = &ft.select {
                select.strategy.validate().map_err(|e| format!("job {}: select: {e}", job.job_id))?;
            }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A panic in a job's work (libtorch refusing an allocation, a bug) is that job's
    /// failure, with the panic's message; the slot thread goes on.
    #[test]
    fn a_panicking_job_fails_with_its_message() {
        assert_eq!(caught(7, || Ok(true)), Ok(true));
        assert_eq!(caught(7, || Err("no".into())), Err("no".into()));
        let got = caught(7, || panic!("cannot allocate {} bytes", 1u64 << 40));
        assert_eq!(got, Err("job 7 panicked: cannot allocate 1099511627776 bytes".into()));
        assert_eq!(caught(8, || std::panic::panic_any(3u8)), Err("job 8 panicked: (no message)".into()));
    }
}
