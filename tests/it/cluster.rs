//! The coordinator on 127.0.0.1:0 with a temp SQLite file, real workers running real
//! MuJoCo episodes with a real TorchScript policy: completion, exactly-once
//! accounting under duplicates, late reports, expired leases, a killed worker process
//! and a coordinator restart; tokens; artifacts.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use coordinator::server::{Clock, Config, Coordinator, Tokens, bind};
use flywheel_core::metrics::{EpisodeMetrics, Summary};
use flywheel_core::schedule::ExperimentState;
use flywheel_core::spec::{PolicyRef, Spec};
use proto::v1 as pb;
use proto::v1::control_client::ControlClient;
use tokio::sync::oneshot;
use tonic::Code;
use worker::remote::{WorkerConfig, WorkerStats};

use crate::support::flywheel_bin;

pub(crate) const ADMIN: &str = "admin-secret-0123456789";
pub(crate) const WORKER: &str = "worker-secret-0123456789";

pub(crate) fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/scripted-policy")
}

pub(crate) fn spec_text(trials: u32, batch: u32, policy: &str) -> String {
    format!(
        r#"
name = "cluster-test"
task = "peg-slot"
seed = 11
trials = {trials}
batch = {batch}
max_steps = 40

[policies]
base = "{policy}"

[execution]
open_loop = 5

[[arms]]
name = "base"
policy = "base"
strategy = {{ name = "base" }}

[[arms]]
name = "pip"
policy = "base"
strategy = {{ name = "pip", sigma = 0.9 }}
"#
    )
}

/// The metrics of a made-up episode of trial `trial` of [`spec_text`]'s experiment.
pub(crate) fn metrics_json(trial: u32) -> String {
    let m = EpisodeMetrics {
        seed: flywheel_core::job::trial_seed(11, trial),
        success: trial == 0,
        steps: 40,
        max_reward: 1,
        end: flywheel_core::episode::EndReason::MaxSteps,
        idle_segments: 0,
        idle_steps: 0,
        first_idle: None,
        perturbations: 0,
        perturbed_steps: 0,
        variance_idle: Default::default(),
        variance_active: Default::default(),
        by_coordinate: Default::default(),
    };
    serde_json::to_string(&m).unwrap()
}

pub(crate) struct Running {
    pub(crate) coordinator: Coordinator,
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    server: tokio::task::JoinHandle<Result<(), coordinator::server::ServeError>>,
}

impl Running {
    pub(crate) fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Waits until the server stops by itself (without being told to).
    pub(crate) async fn stopped(self) -> Result<(), coordinator::server::ServeError> {
        self.server.await.unwrap()
    }

    /// Stops serving and waits until the database is let go, so that a coordinator
    /// started next on the same file is not refused as a second one.
    pub(crate) async fn shutdown(mut self) {
        let _ = self.stop.take().unwrap().send(());
        self.server.await.unwrap().unwrap();
        self.coordinator.close().await;
    }
}

pub(crate) async fn start(db: &Path, ttl: Duration) -> Running {
    start_with(db, ttl, None).await
}

async fn start_with(db: &Path, ttl: Duration, tls: Option<(PathBuf, PathBuf)>) -> Running {
    let mut config = Config::new(db, test_tokens());
    config.tls = tls;
    config.lease_ttl = ttl;
    config.heartbeat = ttl / 5;
    start_config(config).await
}

/// A coordinator with `config` on 127.0.0.1:0.
pub(crate) async fn start_config(config: Config) -> Running {
    let coordinator = Coordinator::open(config).await.unwrap();
    let (listener, addr) = bind("127.0.0.1:0").await.unwrap();
    let (stop, stopped) = oneshot::channel::<()>();
    let server = tokio::spawn(coordinator.clone().serve(listener, async {
        let _ = stopped.await;
    }));
    Running { coordinator, addr, stop: Some(stop), server }
}

pub(crate) async fn control(url: &str, token: &str) -> client::Control {
    client::control(client::connect(url, None, Duration::from_secs(5)).await.unwrap(), token).unwrap()
}

pub(crate) async fn workers_client(url: &str, token: &str) -> client::Worker {
    client::worker(client::connect(url, None, Duration::from_secs(5)).await.unwrap(), token).unwrap()
}

/// The tokens the test coordinators accept.
pub(crate) fn test_tokens() -> Tokens {
    Tokens { worker: vec![WORKER.into()], admin: vec![ADMIN.into()] }
}

/// Submits `spec` as an admin.
pub(crate) async fn submit_spec(url: &str, spec: &Spec) -> Result<pb::SubmitReply, tonic::Status> {
    let request =
        pb::SubmitRequest { spec_json: serde_json::to_string(spec).unwrap(), origin: "test".into() };
    Ok(control(url, ADMIN).await.submit(request).await?.into_inner())
}

/// `worker`'s report of `trial` of `job`, with the metrics of [`metrics_json`] and no
/// episode file.
pub(crate) fn trial_report(worker: &str, job: &pb::Job, trial: u32) -> pb::ReportRequest {
    pb::ReportRequest {
        worker_id: worker.to_owned(),
        job_id: job.job_id,
        attempt: job.attempt,
        trial,
        metrics_json: metrics_json(trial),
        episode_artifact: String::new(),
        wall_ms: 5,
    }
}

/// Registers a worker called `name`; returns its id.
pub(crate) async fn register(w: &mut client::Worker, name: &str) -> String {
    let request = pb::RegisterRequest { name: name.into(), capabilities: None };
    w.register(request).await.unwrap().into_inner().worker_id
}

/// Uploads the fixture policy and submits the spec; returns the experiment id.
pub(crate) async fn submit(url: &str, trials: u32, batch: u32) -> (String, Spec) {
    let mut w = workers_client(url, ADMIN).await;
    let hash = client::upload(&mut w, worker::policy::bundle(&fixture()).unwrap()).await.unwrap();
    let mut spec = flywheel_core::spec::parse("test.toml", &spec_text(trials, batch, "unused")).unwrap();
    spec.policies.insert("base".into(), PolicyRef::Artifact(hash));
    let reply = submit_spec(url, &spec).await.unwrap();
    assert!(reply.created);
    (reply.experiment_id, spec)
}

pub(crate) fn worker_config(url: &str, cache: &Path, slots: usize) -> WorkerConfig {
    WorkerConfig {
        url: url.to_owned(),
        token: WORKER.into(),
        name: "test".into(),
        slots,
        cache_dir: cache.to_path_buf(),
        assets: None,
        versions: ("test".into(), "3.17.0".into(), "2.13.0".into()),
        tls_ca: None,
        declared_gpus: None,
        rollouts_only: false,
    }
}

pub(crate) fn spawn_worker(
    url: &str,
    cache: &Path,
    slots: usize,
) -> (Arc<AtomicBool>, tokio::task::JoinHandle<Result<WorkerStats, String>>) {
    let stop = Arc::new(AtomicBool::new(false));
    let handle = tokio::spawn(worker::remote::run(worker_config(url, cache, slots), Arc::clone(&stop)));
    (stop, handle)
}

/// Waits for the experiment to end while `workers` can still make progress: a test
/// fails when every worker has exited with the experiment still running, not after a
/// wall-clock limit that a busy machine could miss.
pub(crate) async fn wait_done<T>(url: &str, id: &str, workers: &[&tokio::task::JoinHandle<T>]) -> String {
    loop {
        let list =
            control(url, WORKER).await.list_experiments(pb::ListRequest {}).await.unwrap().into_inner();
        let e = list.experiments.iter().find(|e| e.experiment_id == id).unwrap().clone();
        if e.state != "running" {
            return e.state;
        }
        assert!(
            workers.iter().any(|w| !w.is_finished()),
            "every worker exited, the experiment is still running: {e:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Every (arm, trial) is recorded exactly once, and the results table equals the
/// summaries recomputed from the episode rows.
pub(crate) async fn check_complete(coordinator: &Coordinator, id: &str, spec: &Spec) {
    let episodes = coordinator.db().episodes(id).await.unwrap();
    let mut keys: Vec<(u32, u32)> = episodes.iter().map(|e| (e.arm, e.trial)).collect();
    keys.sort_unstable();
    let want: Vec<(u32, u32)> = (0..2).flat_map(|a| (0..spec.trials).map(move |t| (a, t))).collect();
    assert_eq!(keys, want, "each trial of each arm exactly once");
    for e in &episodes {
        assert_eq!(
            e.metrics.seed,
            flywheel_core::job::trial_seed(spec.seed, e.trial),
            "trial seeds are shared"
        );
    }
    let results = coordinator.results(id).await.unwrap();
    for row in &results.rows {
        let metrics: Vec<EpisodeMetrics> =
            episodes.iter().filter(|e| e.arm == row.arm).map(|e| e.metrics.clone()).collect();
        assert_eq!(row.summary, Summary::of(&metrics, spec.confidence), "arm {}", row.name);
    }
}

/// Two in-process workers complete a two-arm experiment; the table matches the
/// recorded episodes; a re-submitted spec is the same experiment.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_complete_an_experiment() {
    let dir = tempfile::tempdir().unwrap();
    let c = start(&dir.path().join("db/flywheel.db"), Duration::from_secs(10)).await;
    let (id, spec) = submit(&c.url(), 6, 2).await;
    let (stop_a, a) = spawn_worker(&c.url(), &dir.path().join("cache-a"), 1);
    let (stop_b, b) = spawn_worker(&c.url(), &dir.path().join("cache-b"), 1);
    assert_eq!(wait_done(&c.url(), &id, &[&a, &b]).await, "done");
    stop_a.store(true, Ordering::Relaxed);
    stop_b.store(true, Ordering::Relaxed);
    let (a, b) = (a.await.unwrap().unwrap(), b.await.unwrap().unwrap());
    assert_eq!(a.episodes + b.episodes, 12, "{a:?} {b:?}");
    check_complete(&c.coordinator, &id, &spec).await;
    // The same spec again: no new experiment.
    let reply = submit_spec(&c.url(), &spec).await.unwrap();
    assert_eq!((reply.experiment_id.as_str(), reply.created), (id.as_str(), false));
    c.shutdown().await;
}

/// Missing, wrong and under-privileged tokens are refused and change nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let c = start(&dir.path().join("flywheel.db"), Duration::from_secs(10)).await;
    let spec = flywheel_core::spec::parse("t.toml", &spec_text(2, 1, "x")).unwrap();
    let request =
        || pb::SubmitRequest { spec_json: serde_json::to_string(&spec).unwrap(), origin: "t".into() };
    let channel = client::connect(&c.url(), None, Duration::from_secs(5)).await.unwrap();
    let status = ControlClient::new(channel.clone()).submit(request()).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
    let status = control(&c.url(), "wrong").await.submit(request()).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    let status = control(&c.url(), WORKER).await.submit(request()).await.unwrap_err();
    assert_eq!(status.code(), Code::PermissionDenied);
    let mut w = proto::v1::worker_client::WorkerClient::new(channel);
    let status = w.lease(pb::LeaseRequest { worker_id: "x".into(), max_jobs: 1 }).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    // An admin token with a local path in the spec: refused, naming the key.
    let status = control(&c.url(), ADMIN).await.submit(request()).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("policies.base"), "{}", status.message());
    assert!(c.coordinator.db().experiments().await.unwrap().is_empty());
    c.shutdown().await;
}

/// By hand over the wire: a duplicate report is acknowledged and ignored; a lease
/// left without heartbeats expires and goes out again with attempt + 1; the late
/// report of the expired attempt does not double count; uploads are verified.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicates_late_reports_and_expiry() {
    let dir = tempfile::tempdir().unwrap();
    // A long TTL on a manual clock: the lease cannot expire under a slow machine, and
    // expires exactly when the test moves the clock past it.
    let ttl = Duration::from_secs(60);
    let clock = Clock::manual();
    let mut config = Config::new(&dir.path().join("flywheel.db"), test_tokens());
    (config.lease_ttl, config.heartbeat, config.clock) = (ttl, ttl / 5, clock.clone());
    let c = start_config(config).await;
    let (id, _) = submit(&c.url(), 2, 2).await;
    let mut w = workers_client(&c.url(), WORKER).await;
    let register = |name: &str| pb::RegisterRequest { name: name.into(), capabilities: None };
    let w1 = w.register(register("one")).await.unwrap().into_inner().worker_id;
    let w2 = w.register(register("two")).await.unwrap().into_inner().worker_id;
    let job =
        w.lease(pb::LeaseRequest { worker_id: w1.clone(), max_jobs: 1 }).await.unwrap().into_inner().jobs;
    assert_eq!(job.len(), 1);
    let job = job[0].clone();
    assert_eq!((job.arm, job.trial_start, job.trial_end, job.attempt), (0, 0, 2, 0));
    let report = |worker: &str, attempt: u32, trial: u32| pb::ReportRequest {
        worker_id: worker.into(),
        job_id: job.job_id,
        attempt,
        trial,
        metrics_json: metrics_json(trial),
        episode_artifact: String::new(),
        wall_ms: 5,
    };
    assert!(w.report(report(&w1, 0, 0)).await.unwrap().into_inner().recorded);
    assert!(!w.report(report(&w1, 0, 0)).await.unwrap().into_inner().recorded, "duplicate");
    let bad =
        w.report(pb::ReportRequest { metrics_json: "{".into(), ..report(&w1, 0, 1) }).await.unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    // A report whose episode seed is not its trial's is refused.
    let wrong_seed =
        w.report(pb::ReportRequest { metrics_json: metrics_json(0), ..report(&w1, 0, 1) }).await.unwrap_err();
    assert_eq!(wrong_seed.code(), Code::InvalidArgument);
    assert!(wrong_seed.message().contains("is not trial 1's episode seed"), "{}", wrong_seed.message());
    // No heartbeat: after the TTL the job is leased again, trial 1 still pending.
    clock.advance(ttl);
    let again =
        w.lease(pb::LeaseRequest { worker_id: w2.clone(), max_jobs: 4 }).await.unwrap().into_inner().jobs;
    let again = again.iter().find(|j| j.job_id == job.job_id).expect("the expired job goes out again");
    assert_eq!((again.attempt, again.pending_trials.clone()), (1, vec![1]));
    let revoked = w
        .heartbeat(pb::HeartbeatRequest {
            worker_id: w1.clone(),
            held: vec![pb::JobAttempt { job_id: job.job_id, attempt: 0 }],
        })
        .await
        .unwrap()
        .into_inner()
        .revoked;
    assert_eq!(revoked.len(), 1, "the old holder is told to stop");
    assert!(w.report(report(&w2, 1, 1)).await.unwrap().into_inner().recorded);
    assert!(!w.report(report(&w1, 0, 1)).await.unwrap().into_inner().recorded, "late report ignored");
    let episodes = c.coordinator.db().episodes(&id).await.unwrap();
    assert_eq!(
        episodes.iter().map(|e| (e.arm, e.trial, e.attempt)).collect::<Vec<_>>(),
        [(0, 0, 0), (0, 1, 1)]
    );

    // Uploads: a wrong announced hash is data loss and stores nothing.
    let chunk = pb::ArtifactChunk {
        artifact: Some(pb::ArtifactRef { hash: "0".repeat(64), size: 3 }),
        data: b"abc".to_vec(),
    };
    let status = w.upload_artifact(tokio_stream::iter(vec![chunk])).await.unwrap_err();
    assert_eq!(status.code(), Code::DataLoss);
    let big = pb::ArtifactChunk {
        artifact: Some(pb::ArtifactRef { hash: "0".repeat(64), size: 1 << 40 }),
        data: vec![],
    };
    assert_eq!(
        w.upload_artifact(tokio_stream::iter(vec![big])).await.unwrap_err().code(),
        Code::ResourceExhausted
    );
    assert!(!dir.path().join("artifacts").join("0".repeat(64)).exists());
    c.shutdown().await;
}

/// Cancel needs an admin token; it ends the experiment, its queued jobs are not
/// leased any more and a holder's next heartbeat is told to stop.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_stops_an_experiment() {
    let dir = tempfile::tempdir().unwrap();
    let c = start(&dir.path().join("flywheel.db"), Duration::from_secs(30)).await;
    let (id, _) = submit(&c.url(), 4, 1).await;
    let mut w = workers_client(&c.url(), WORKER).await;
    let me = w
        .register(pb::RegisterRequest { name: "x".into(), capabilities: None })
        .await
        .unwrap()
        .into_inner()
        .worker_id;
    let held =
        w.lease(pb::LeaseRequest { worker_id: me.clone(), max_jobs: 1 }).await.unwrap().into_inner().jobs;
    let cancel = || pb::CancelRequest { experiment_id: id[..10].to_owned() };
    let denied = control(&c.url(), WORKER).await.cancel(cancel()).await.unwrap_err();
    assert_eq!(denied.code(), Code::PermissionDenied);
    assert!(control(&c.url(), ADMIN).await.cancel(cancel()).await.unwrap().into_inner().cancelled);
    assert!(!control(&c.url(), ADMIN).await.cancel(cancel()).await.unwrap().into_inner().cancelled, "once");
    let more =
        w.lease(pb::LeaseRequest { worker_id: me.clone(), max_jobs: 8 }).await.unwrap().into_inner().jobs;
    assert!(more.is_empty());
    let held = vec![pb::JobAttempt { job_id: held[0].job_id, attempt: 0 }];
    let revoked =
        w.heartbeat(pb::HeartbeatRequest { worker_id: me, held }).await.unwrap().into_inner().revoked;
    assert_eq!(revoked.len(), 1);
    assert_eq!(c.coordinator.db().experiment(&id).await.unwrap().unwrap().state, ExperimentState::Cancelled);
    c.shutdown().await;
}

/// An improvement round over the wire: the arm's collection episodes are kept as
/// artifacts, a worker leases the fine-tune stage the coordinator plans from them
/// (PMPO, idle segments found again per step so the short failures have some), trains,
/// uploads the new policy and completes it; the coordinator records the policy, which
/// loads and names its parent, and evaluates it in round 1.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn improvement_rounds_fine_tune_over_the_wire() {
    let dir = tempfile::tempdir().unwrap();
    let c = start(&dir.path().join("flywheel.db"), Duration::from_secs(30)).await;
    let mut w = workers_client(&c.url(), ADMIN).await;
    let parent = client::upload(&mut w, worker::policy::bundle(&fixture()).unwrap()).await.unwrap();
    let pip = r#"strategy = { name = "pip", sigma = 0.9 }"#;
    let improve = r#"improve = { recipe = "pmpo", redetect = { epsilon = 10.0, t = 3 } }"#;
    let text = spec_text(1, 1, "unused").replace(pip, &format!("{pip}\n{improve}"))
        + "\n[rounds]\ncount = 1\nrollouts = 2\nepochs = 2\nbatch = 64\nselect_trials = 2\n";
    let mut spec = flywheel_core::spec::parse("test.toml", &text).unwrap();
    spec.policies.insert("base".into(), PolicyRef::Artifact(parent.clone()));
    let (id, created) = c.coordinator.submit_spec(spec).await.unwrap();
    assert!(created);
    let (stop, handle) = spawn_worker(&c.url(), &dir.path().join("cache"), 1);
    assert_eq!(wait_done(&c.url(), &id, &[&handle]).await, "done");
    stop.store(true, Ordering::Relaxed);
    let stats = handle.await.unwrap().unwrap();
    // Round 0: 1 trial per arm and 2 collected by pip; round 1: pip's 1 trial.
    assert_eq!((stats.episodes, stats.outputs), (5, 1), "{stats:?}");
    let jobs = c.coordinator.db().jobs(&id).await.unwrap();
    let ft = jobs.iter().find(|j| j.kind == "finetune").expect("a fine-tune job");
    assert_eq!((ft.arm, ft.round, ft.state.as_str()), (1, 1, "done"));
    let (policy, report) = c.coordinator.job_output(ft.id).await.unwrap().expect("the fine-tune's output");
    let report: serde_json::Value = serde_json::from_str(&report).unwrap();
    assert_eq!(report["losses"].as_array().unwrap().len(), 2, "{report}");
    assert!(report["rejected"].as_u64().unwrap() > 0, "{report}");
    let bytes = client::fetch(&mut w, &policy).await.unwrap();
    let out = dir.path().join("tuned");
    worker::policy::unbundle(&bytes, &out).unwrap();
    let tuned = worker::policy::Policy::load(&out).unwrap();
    assert_eq!(tuned.id(), policy, "the policy id is its bundle's hash");
    assert_eq!(tuned.meta.parent.as_deref(), Some(parent.as_str()));
    // The parent and both epochs were rolled out, from the held-out start states, with
    // the arm's own strategy.
    let checkpoints = report["checkpoints"].as_array().unwrap();
    let epochs: Vec<u64> = checkpoints.iter().map(|c| c["epoch"].as_u64().unwrap()).collect();
    assert_eq!(epochs, [0, 1, 2], "{report}");
    assert!(checkpoints.iter().all(|c| c["trials"] == 2), "{report}");
    let selection = &tuned.meta.recipe["selection"];
    assert_eq!(selection["rollout"]["strategy"]["name"], "pip", "{selection}");
    assert_eq!(selection["selected"]["epoch"], report["kept_epoch"], "{selection}");
    // Round 1 ran the new policy on the evaluation trial; collection kept its episodes.
    let episodes = c.coordinator.db().episodes(&id).await.unwrap();
    let of = |arm, round| episodes.iter().filter(|e| e.arm == arm && e.round == round).count();
    assert_eq!((of(0, 0), of(1, 0), of(1, 1), of(0, 1)), (1, 3, 1, 0));
    assert!(episodes.iter().filter(|e| e.trial >= 1).all(|e| e.episode_artifact.is_some()));
    c.shutdown().await;
}

/// With a certificate the coordinator speaks TLS only: a client that trusts the CA
/// gets through, a plain-text one does not, and https without a CA is refused with
/// what to pass.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_with_certificate_files() {
    let dir = tempfile::tempdir().unwrap();
    let tls = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tls");
    let c = start_with(
        &dir.path().join("flywheel.db"),
        Duration::from_secs(10),
        Some((tls.join("server.pem"), tls.join("server.key"))),
    )
    .await;
    let url = format!("https://localhost:{}", c.addr.port());
    let channel = client::connect(&url, Some(&tls.join("ca.pem")), Duration::from_secs(5)).await.unwrap();
    let mut control = client::control(channel, WORKER).unwrap();
    assert!(control.list_experiments(pb::ListRequest {}).await.unwrap().into_inner().experiments.is_empty());
    let plain = client::connect(&c.url(), None, Duration::from_millis(300)).await;
    if let Ok(channel) = plain {
        let mut control = client::control(channel, WORKER).unwrap();
        assert!(
            control.list_experiments(pb::ListRequest {}).await.is_err(),
            "plain text must not get through"
        );
    }
    let err = client::connect(&url, None, Duration::from_secs(1)).await.unwrap_err();
    assert!(err.contains("--tls-ca"), "{err}");
    c.shutdown().await;
}

/// A coordinator stopped mid-experiment and restarted on the same database resumes:
/// the trials recorded before are kept, the rest run, none twice.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_coordinator_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let c = start(&db, Duration::from_secs(10)).await;
    let (id, spec) = submit(&c.url(), 8, 1).await;
    let (stop, handle) = spawn_worker(&c.url(), &dir.path().join("cache"), 1);
    // Let a few trials land, then stop the worker and the coordinator.
    while c.coordinator.db().episodes(&id).await.unwrap().len() < 3 {
        assert!(!handle.is_finished(), "the worker exited before 3 trials were in");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    stop.store(true, Ordering::Relaxed);
    handle.await.unwrap().unwrap();
    let before = c.coordinator.db().episodes(&id).await.unwrap().len();
    assert!(before < 16, "the experiment should not be finished yet ({before} episodes)");
    c.shutdown().await;

    let c = start(&db, Duration::from_secs(10)).await;
    let (stop, handle) = spawn_worker(&c.url(), &dir.path().join("cache"), 2);
    assert_eq!(wait_done(&c.url(), &id, &[&handle]).await, "done");
    stop.store(true, Ordering::Relaxed);
    let stats = handle.await.unwrap().unwrap();
    assert_eq!(stats.episodes as usize, 16 - before, "{stats:?}");
    check_complete(&c.coordinator, &id, &spec).await;
    c.shutdown().await;
}

/// Reads `listening on ADDR` from a coordinator process's stderr.
fn coordinator_process(db: &Path) -> (Child, String) {
    coordinator_process_at(db, "127.0.0.1:0")
}

/// A coordinator process listening on `listen` (a fixed port, to restart it where its
/// workers look for it); returns it and its URL.
pub(crate) fn coordinator_process_at(db: &Path, listen: &str) -> (Child, String) {
    let mut child = Command::new(flywheel_bin())
        .args([
            "coordinator",
            "--listen",
            listen,
            "--lease-ttl",
            "2",
            "--admin-token",
            ADMIN,
            "--worker-token",
            WORKER,
        ])
        .arg("--db")
        .arg(db)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let line = lines.next().unwrap().unwrap();
    let addr = line.split("listening on ").nth(1).and_then(|s| s.split(',').next()).unwrap().to_owned();
    std::thread::spawn(move || for _ in lines {});
    (child, format!("http://{addr}"))
}

fn worker_process(url: &str, cache: &Path) -> Child {
    Command::new(flywheel_bin())
        .args(["worker", "--slots", "1", "--coordinator", url, "--token", WORKER])
        .arg("--cache")
        .arg(cache)
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// The issue's done-when, with processes: a coordinator, two workers, `flywheel
/// submit`; one worker is killed (SIGKILL) mid-run; the other finishes; `flywheel
/// results` shows every trial exactly once.
#[test]
fn processes_survive_a_killed_worker() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let (mut coordinator, url) = coordinator_process(&db);
    let spec = dir.path().join("spec.toml");
    std::fs::write(&spec, spec_text(10, 1, &fixture().display().to_string())).unwrap();
    let out = Command::new(flywheel_bin())
        .args(["submit", "--coordinator", &url, "--token", ADMIN])
        .arg(&spec)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let id = String::from_utf8(out.stdout).unwrap().trim().to_owned();
    let mut victim = worker_process(&url, &dir.path().join("cache-a"));
    let mut survivor = worker_process(&url, &dir.path().join("cache-b"));
    // Kill the first worker once some trials are in.
    let results = |format: &str| {
        Command::new(flywheel_bin())
            .args(["results", "--coordinator", &url, "--token", WORKER, "--format", format, &id])
            .output()
            .unwrap()
    };
    loop {
        let r: serde_json::Value = serde_json::from_slice(&results("json").stdout).unwrap();
        let done: u64 = r["rows"]
            .as_array()
            .unwrap()
            .iter()
            .map(|row| row["summary"]["episodes"].as_u64().unwrap())
            .sum();
        if done >= 4 {
            break;
        }
        for (name, worker) in [("victim", &mut victim), ("survivor", &mut survivor)] {
            assert!(worker.try_wait().unwrap().is_none(), "the {name} worker exited before 4 trials were in");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    victim.kill().unwrap();
    victim.wait().unwrap();
    let status = Command::new(flywheel_bin())
        .args(["status", "--watch", "--coordinator", &url, "--token", WORKER, &id])
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let table = results("table");
    let text = String::from_utf8_lossy(&table.stdout);
    assert!(text.contains("base  0      10/10") && text.contains("pip   0      10/10"), "{text}");
    let _ = survivor.kill();
    let _ = survivor.wait();
    let _ = coordinator.kill();
    let _ = coordinator.wait();
    // Straight from the database: twenty rows, one per (arm, trial).
    let rt = tokio::runtime::Runtime::new().unwrap();
    let rows = rt.block_on(async {
        let db = coordinator::db::Db::open(&db).await.unwrap();
        db.episodes(&id).await.unwrap()
    });
    let mut keys: Vec<(u32, u32)> = rows.iter().map(|e| (e.arm, e.trial)).collect();
    keys.dedup();
    assert_eq!(keys.len(), 20);
}

/// SIGTERM (systemd stop, pod deletion) drains a coordinator process: it answers what is
/// under way, commits, says so and exits 0, even with a `status --watch` stream open;
/// restarted on the same database it has every acknowledged report, once (before, only
/// SIGINT was handled and SIGTERM killed it without a word).
#[test]
fn a_sigtermed_coordinator_exits_cleanly_and_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let (mut coordinator, url) = coordinator_process(&db);
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    let (id, mut watcher) = rt.block_on(async {
        let (id, _) = submit(&url, 4, 2).await;
        let mut w = workers_client(&url, WORKER).await;
        let worker_id = register(&mut w, "one").await;
        let lease = pb::LeaseRequest { worker_id: worker_id.clone(), max_jobs: 1 };
        let job = w.lease(lease).await.unwrap().into_inner().jobs.remove(0);
        for trial in [job.trial_start, job.trial_start + 1] {
            assert!(w.report(trial_report(&worker_id, &job, trial)).await.unwrap().into_inner().recorded);
        }
        // A follower of the unfinished experiment keeps a stream open through the stop.
        let watcher = Command::new(flywheel_bin())
            .args(["status", "--watch", "--coordinator", &url, "--token", WORKER, &id])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        (id, watcher)
    });
    let term = Command::new("kill").args(["-TERM", &coordinator.id().to_string()]).status().unwrap();
    assert!(term.success());
    // Bounded by the drain (10 s) and a generous margin for a loaded machine.
    let mut status = None;
    for _ in 0..1200 {
        status = coordinator.try_wait().unwrap();
        if status.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let status = status.expect("the coordinator exits after SIGTERM");
    assert!(status.success(), "SIGTERM: {status:?}");
    let _ = watcher.kill();
    let _ = watcher.wait();

    let (mut again, url) = coordinator_process(&db);
    let episodes =
        rt.block_on(async { client::episodes(&mut control(&url, WORKER).await, &id, false).await.unwrap() });
    assert_eq!(episodes.iter().map(|e| (e.arm, e.trial)).collect::<Vec<_>>(), [(0, 0), (0, 1)]);
    again.kill().unwrap();
    again.wait().unwrap();
}
