//! Fault injection against the real coordinator on loopback: each test reproduces one
//! defect that an outside fault-injection run found (issue 13) and checks that
//! nothing recorded is lost and nothing bad is accepted.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::Ordering;
use std::time::Duration;

use coordinator::server::{Config, Coordinator, Tokens};
use flywheel_core::schedule::{ExperimentState, JobStatus};

use proto::v1 as pb;
use sqlx::Connection;
use sqlx::sqlite::SqliteConnection;
use tonic::Code;

use crate::cluster::{
    ADMIN, Running, WORKER, control, coordinator_process_at, fixture, register, spawn_worker, spec_text,
    start, start_config, submit, submit_spec, test_tokens, trial_report, wait_done, workers_client,
};
use crate::support::flywheel_bin;

/// Another connection holding SQLite's write lock: every write of the coordinator fails
/// with "database is locked" once its busy timeout passes, as it would with the disk
/// full or the file read-only for a moment, and succeeds again once it is dropped.
struct WriteLock(SqliteConnection);

impl WriteLock {
    async fn take(db: &Path) -> WriteLock {
        let mut conn = SqliteConnection::connect(&format!("sqlite://{}", db.display())).await.unwrap();
        sqlx::query("BEGIN EXCLUSIVE").execute(&mut conn).await.unwrap();
        WriteLock(conn)
    }

    async fn drop_it(mut self) {
        sqlx::query("ROLLBACK").execute(&mut self.0).await.unwrap();
        self.0.close().await.unwrap();
    }
}

/// An upload that announces `size` bytes and sends `first`, then waits (holding an
/// upload slot) until the sender is dropped.
async fn open_upload(
    url: &str,
    size: u64,
    first: Vec<u8>,
) -> (
    tokio::sync::mpsc::Sender<pb::ArtifactChunk>,
    tokio::task::JoinHandle<Result<tonic::Response<pb::ArtifactRef>, tonic::Status>>,
) {
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::ArtifactChunk>(4);
    let chunk =
        pb::ArtifactChunk { artifact: Some(pb::ArtifactRef { hash: "0".repeat(64), size }), data: first };
    tx.send(chunk).await.unwrap();
    let mut client = workers_client(url, WORKER).await;
    let upload =
        tokio::spawn(
            async move { client.upload_artifact(tokio_stream::wrappers::ReceiverStream::new(rx)).await },
        );
    (tx, upload)
}

/// A coordinator on `db` (lease TTL 60 s) with a 2-trial, 2-per-job experiment, a
/// registered worker, and the first job leased to it: (coordinator, experiment id,
/// worker client, worker id, job).
async fn one_leased_job(db: &Path) -> (Running, String, client::Worker, String, pb::Job) {
    let c = start(db, Duration::from_secs(60)).await;
    let (id, _) = submit(&c.url(), 2, 2).await;
    let mut w = workers_client(&c.url(), WORKER).await;
    let worker_id = register(&mut w, "one").await;
    let lease = pb::LeaseRequest { worker_id: worker_id.clone(), max_jobs: 1 };
    let job = w.lease(lease).await.unwrap().into_inner().jobs.remove(0);
    (c, id, w, worker_id, job)
}

/// A report whose commit fails is not counted: its retry after the disk recovers
/// records the trial (before, the retry was answered `recorded = false` and the
/// experiment ended with the trial missing, for good).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_write_leaves_the_trial_pending() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let (c, id, mut w, worker_id, job) = one_leased_job(&db).await;
    let report = |trial: u32| trial_report(&worker_id, &job, trial);

    let lock = WriteLock::take(&db).await;
    let failed = w.report(report(0)).await.unwrap_err();
    assert_eq!(failed.code(), Code::Internal, "{failed:?}");
    lock.drop_it().await;
    assert!(w.report(report(0)).await.unwrap().into_inner().recorded, "the retry records the trial");

    // The job's last trial, which also ends the job, fails once too.
    let lock = WriteLock::take(&db).await;
    assert_eq!(w.report(report(1)).await.unwrap_err().code(), Code::Internal);
    lock.drop_it().await;
    assert!(w.report(report(1)).await.unwrap().into_inner().recorded);
    assert!(!w.report(report(1)).await.unwrap().into_inner().recorded, "a duplicate after that");

    let episodes = c.coordinator.db().episodes(&id).await.unwrap();
    assert_eq!(episodes.iter().map(|e| (e.arm, e.trial)).collect::<Vec<_>>(), [(0, 0), (0, 1)]);
    let jobs = c.coordinator.db().jobs(&id).await.unwrap();
    let state = jobs.iter().find(|j| j.id == job.job_id).map(|j| j.state);
    assert_eq!(state, Some(JobStatus::Done));
    c.shutdown().await;
}

/// A `ReportBatch` is answered report by report as `Report` would answer each (new,
/// duplicate within the batch, another job's unknown trial, another worker's report),
/// committed together: a failed commit fails the whole call and counts nothing, the
/// same batch sent again records each trial once and ends the job, and sent a third
/// time records nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_report_batch_is_recorded_together_and_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let (c, id, mut w, worker_id, job) = one_leased_job(&db).await;
    let mut unknown = trial_report(&worker_id, &job, 1);
    unknown.job_id = 999;
    let mut other = trial_report(&worker_id, &job, 0);
    other.worker_id = "someone-else".into();
    let batch = pb::ReportBatchRequest {
        worker_id: worker_id.clone(),
        reports: vec![
            trial_report(&worker_id, &job, 0),
            trial_report("", &job, 1),
            trial_report(&worker_id, &job, 0),
            unknown,
            other,
        ],
    };
    let lock = WriteLock::take(&db).await;
    let failed = w.report_batch(batch.clone()).await.unwrap_err();
    assert_eq!(failed.code(), Code::Internal, "{failed:?}");
    lock.drop_it().await;
    assert!(c.coordinator.db().episodes(&id).await.unwrap().is_empty(), "a failed commit counts nothing");

    let outcomes = w.report_batch(batch.clone()).await.unwrap().into_inner().outcomes;
    let got: Vec<(bool, bool)> = outcomes.iter().map(|o| (o.recorded, o.refused.is_empty())).collect();
    assert_eq!(
        got,
        [(true, true), (true, true), (false, true), (false, false), (false, false)],
        "{outcomes:?}"
    );
    assert!(outcomes[3].refused.contains("job 999 has no trial 1"), "{outcomes:?}");
    assert!(outcomes[4].refused.contains("someone-else"), "{outcomes:?}");
    let again = w.report_batch(batch).await.unwrap().into_inner().outcomes;
    assert!(again.iter().all(|o| !o.recorded), "sent again, nothing is recorded twice: {again:?}");

    let episodes = c.coordinator.db().episodes(&id).await.unwrap();
    assert_eq!(episodes.iter().map(|e| (e.arm, e.trial)).collect::<Vec<_>>(), [(0, 0), (0, 1)]);
    assert!(episodes.iter().all(|e| e.worker_id == worker_id));
    let jobs = c.coordinator.db().jobs(&id).await.unwrap();
    assert_eq!(jobs.iter().find(|j| j.id == job.job_id).map(|j| j.state), Some(JobStatus::Done));
    let too_many = pb::ReportBatchRequest {
        worker_id: worker_id.clone(),
        reports: vec![trial_report(&worker_id, &job, 0); coordinator::server::MAX_BATCH_REPORTS + 1],
    };
    assert_eq!(w.report_batch(too_many).await.unwrap_err().code(), Code::InvalidArgument);
    c.shutdown().await;
}

/// A job's output whose commit fails is not taken as done: the retried `Complete`
/// records it and the stages after it are planned.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_write_leaves_the_job_output_pending() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let c = start(&db, Duration::from_secs(60)).await;
    let spec = flywheel_core::spec::parse("faults.toml", DEMOS_THEN_TRAIN).unwrap();
    let reply = submit_spec(&c.url(), &spec).await.unwrap();
    let mut w = workers_client(&c.url(), WORKER).await;
    let worker_id = register(&mut w, "one").await;
    let lease = |worker_id: String| pb::LeaseRequest { worker_id, max_jobs: 8 };
    let jobs = w.lease(lease(worker_id.clone())).await.unwrap().into_inner().jobs;
    assert_eq!(jobs.len(), 1, "only the demos job can run first");
    let job = &jobs[0];
    assert!(matches!(job.work, Some(pb::job::Work::DemosJson(_))));
    // Any bytes will do as the output: nothing reads them before the train job runs.
    let output = client::upload(&mut w, b"demos".to_vec()).await.unwrap();
    let complete = || pb::CompleteRequest {
        worker_id: worker_id.clone(),
        job_id: job.job_id,
        attempt: job.attempt,
        output_artifact: output.clone(),
        report_json: "{}".into(),
        wall_ms: 5,
    };

    let lock = WriteLock::take(&db).await;
    assert_eq!(w.complete(complete()).await.unwrap_err().code(), Code::Internal);
    lock.drop_it().await;
    assert!(w.complete(complete()).await.unwrap().into_inner().recorded, "the retry records the output");
    let next = w.lease(lease(worker_id.clone())).await.unwrap().into_inner().jobs;
    assert!(
        matches!(next.as_slice(), [pb::Job { work: Some(pb::job::Work::TrainJson(_)), .. }]),
        "the train job it unlocks is planned: {next:?}"
    );
    let (stored, _) = c.coordinator.job_output(job.job_id).await.unwrap().expect("the output is stored");
    assert_eq!(stored, output);
    assert!(reply.created);
    c.shutdown().await;
}

const DEMOS_THEN_TRAIN: &str = r#"
name = "faults-pipeline"
task = "peg-slot"
seed = 5
trials = 2
batch = 2
max_steps = 40

[demos]
episodes = 2

[train.base]
epochs = 1
hidden = [8]
select_trials = 0

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }
"#;

/// A stored experiment whose spec this version refuses (here `trials = 4294967295,
/// batch = 1`, which an older version accepted and then aborted on planning, on every
/// start-up) fails alone at start-up with the reason; the other experiments run, and
/// status and the listing answer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stored_spec_beyond_the_bounds_fails_alone() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let c = start(&db, Duration::from_secs(60)).await;
    let (bad, _) = submit(&c.url(), 2, 2).await;
    let (good, _) = submit(&c.url(), 4, 2).await;
    c.shutdown().await;

    let mut conn = SqliteConnection::connect(&format!("sqlite://{}", db.display())).await.unwrap();
    let json: String = sqlx::query_scalar("SELECT spec_json FROM experiments WHERE id = ?")
        .bind(&bad)
        .fetch_one(&mut conn)
        .await
        .unwrap();
    let mut spec: serde_json::Value = serde_json::from_str(&json).unwrap();
    spec["trials"] = 4_294_967_295u32.into();
    spec["batch"] = 1.into();
    sqlx::query("UPDATE experiments SET spec_json = ? WHERE id = ?")
        .bind(spec.to_string())
        .bind(&bad)
        .execute(&mut conn)
        .await
        .unwrap();
    conn.close().await.unwrap();

    let c = start(&db, Duration::from_secs(60)).await;
    let list = control(&c.url(), WORKER).await.list_experiments(pb::ListRequest {}).await.unwrap();
    let of = |id: &str| list.get_ref().experiments.iter().find(|e| e.experiment_id == id).cloned().unwrap();
    let failed = of(&bad);
    assert_eq!(failed.state, "failed");
    assert!(failed.error.contains("trials = 4294967295: expected 1 to 1000000"), "{}", failed.error);
    assert_eq!(of(&good).state, "running");
    let mut w = workers_client(&c.url(), WORKER).await;
    let worker_id = register(&mut w, "one").await;
    let jobs = w.lease(pb::LeaseRequest { worker_id, max_jobs: 64 }).await.unwrap().into_inner().jobs;
    assert!(!jobs.is_empty() && jobs.iter().all(|j| j.experiment_id == good), "{jobs:?}");
    let results = control(&c.url(), WORKER)
        .await
        .results(pb::ResultsRequest { experiment_id: bad.clone() })
        .await
        .unwrap_err();
    assert_eq!(results.code(), Code::FailedPrecondition);
    c.shutdown().await;
}

/// Where the chaos test's processes are.
struct Chaos {
    db: PathBuf,
    dir: PathBuf,
    listen: String,
    coordinator: Child,
    workers: Vec<Child>,
    started_workers: usize,
}

impl Chaos {
    fn worker(&mut self, url: &str) -> Child {
        self.started_workers += 1;
        let n = self.started_workers;
        let log = std::fs::File::create(self.dir.join(format!("worker-{n}.log"))).unwrap();
        Command::new(flywheel_bin())
            .args(["worker", "--slots", "1", "--coordinator", url, "--token", WORKER])
            .arg("--cache")
            .arg(self.dir.join(format!("cache-{n}")))
            .stderr(log)
            .spawn()
            .unwrap()
    }

    fn restart_coordinator(&mut self) {
        kill(&mut self.coordinator);
        self.coordinator = coordinator_process_at(&self.db, &self.listen).0;
    }
}

/// A failing assertion must not leave processes behind (they hold the test's pipes).
impl Drop for Chaos {
    fn drop(&mut self) {
        kill(&mut self.coordinator);
        self.workers.iter_mut().for_each(kill);
    }
}

fn kill(child: &mut Child) {
    let _ = child.kill();
    let _ = child.wait();
}

/// What the results tables of two runs must share: everything but wall time.
fn table(results: &flywheel_core::results::Results) -> Vec<serde_json::Value> {
    results
        .rows
        .iter()
        .map(|r| serde_json::json!([r.name, r.round, r.summary, r.interval, r.vs_first, r.vs_previous]))
        .collect()
}

/// The bounded chaos test: a coordinator process and two worker processes run an
/// experiment that keeps every episode (an upload per trial), while the coordinator is
/// SIGKILLed and restarted three times and a worker twice, at points drawn from a
/// seeded generator. Every trial is recorded exactly once, the table equals an
/// uninterrupted run's, and no worker exits by itself (before, a coordinator restart
/// during an upload made workers exit: the upload was not retried).
#[test]
fn chaos_kills_lose_nothing_and_no_worker_exits() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let listen = format!("127.0.0.1:{port}");
    let (coordinator, url) = coordinator_process_at(&db, &listen);
    let mut chaos = Chaos {
        db: db.clone(),
        dir: dir.path().to_owned(),
        listen,
        coordinator,
        workers: vec![],
        started_workers: 0,
    };
    let (trials, batch) = (16, 2);
    let text = spec_text(trials, batch, &fixture().display().to_string())
        .replace("max_steps = 40", "max_steps = 40\nkeep = \"all\"");
    let spec_path = dir.path().join("chaos.toml");
    std::fs::write(&spec_path, &text).unwrap();
    let out = Command::new(flywheel_bin())
        .args(["submit", "--coordinator", &url, "--token", ADMIN])
        .arg(&spec_path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let id = String::from_utf8(out.stdout).unwrap().trim().to_owned();
    for _ in 0..2 {
        let w = chaos.worker(&url);
        chaos.workers.push(w);
    }

    let rt = tokio::runtime::Runtime::new().unwrap();
    let reader = rt.block_on(coordinator::db::Db::open(&db)).unwrap();
    let recorded = || rt.block_on(reader.episodes(&id)).unwrap().len();
    // Kill points: the coordinator (None) or worker i, once `at` episodes are in.
    let mut rng = flywheel_core::rng::Rng::new(13);
    let total = 2 * trials as usize;
    let mut at = 0;
    let mut plan = Vec::new();
    for target in [None, Some(0), None, Some(1), None] {
        at += 1 + (rng.next_u64() % (total as u64 / 6)) as usize;
        plan.push((at.min(total - 1), target));
    }
    eprintln!("chaos plan (episodes recorded, target): {plan:?}");
    let mut survived = (0, 0);
    for (at, target) in plan {
        while recorded() < at {
            assert!(chaos.coordinator.try_wait().unwrap().is_none(), "the coordinator exited");
            for (i, w) in chaos.workers.iter_mut().enumerate() {
                assert!(w.try_wait().unwrap().is_none(), "worker {i} exited by itself");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        match target {
            None => {
                chaos.restart_coordinator();
                survived.0 += 1;
            }
            Some(i) => {
                kill(&mut chaos.workers[i]);
                chaos.workers[i] = chaos.worker(&url);
                survived.1 += 1;
            }
        }
    }
    let state = || rt.block_on(reader.experiment(&id)).unwrap().unwrap().state;
    while state() == ExperimentState::Running {
        for (i, w) in chaos.workers.iter_mut().enumerate() {
            assert!(w.try_wait().unwrap().is_none(), "worker {i} exited by itself");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(state(), ExperimentState::Done);
    for (i, w) in chaos.workers.iter_mut().enumerate() {
        assert!(w.try_wait().unwrap().is_none(), "worker {i} exited by itself");
        kill(w);
    }
    kill(&mut chaos.coordinator);
    eprintln!("survived {} coordinator and {} worker SIGKILLs", survived.0, survived.1);

    let episodes = rt.block_on(reader.episodes(&id)).unwrap();
    let mut keys: Vec<(u32, u32)> = episodes.iter().map(|e| (e.arm, e.trial)).collect();
    keys.sort_unstable();
    let want: Vec<(u32, u32)> = (0..2).flat_map(|a| (0..trials).map(move |t| (a, t))).collect();
    assert_eq!(keys, want, "every trial exactly once");
    assert!(episodes.iter().all(|e| e.episode_artifact.is_some()), "every episode kept (keep = \"all\")");

    let chaotic = rt.block_on(async {
        let mut config = Config::new(&db, Tokens { worker: vec![], admin: vec![ADMIN.into()] });
        config.read_only = true;
        Coordinator::open(config).await.unwrap().results(&id).await.unwrap()
    });
    // The same experiment, uninterrupted, in process.
    let calm = rt.block_on(async {
        let db = dir.path().join("calm.db");
        let c = start(&db, Duration::from_secs(30)).await;
        let (calm_id, _) = submit(&c.url(), trials, batch).await;
        let (stop, handle) = spawn_worker(&c.url(), &dir.path().join("calm-cache"), 2);
        assert_eq!(wait_done(&c.url(), &calm_id, &[&handle]).await, "done");
        stop.store(true, Ordering::Relaxed);
        handle.await.unwrap().unwrap();
        let results = c.coordinator.results(&calm_id).await.unwrap();
        c.shutdown().await;
        results
    });
    assert_eq!(table(&chaotic), table(&calm), "the table of the interrupted run");
}

/// Tokens: an empty admin token (an unset `$ADMIN`) or an empty worker token (a
/// trailing comma) stops the coordinator at start-up with the reason; token files
/// work, so that tokens need not sit on the command line.
#[test]
fn empty_tokens_are_refused_and_token_files_work() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let start = |args: &[&str], env: &[(&str, &str)]| {
        Command::new(flywheel_bin())
            .args(["coordinator", "--listen", "127.0.0.1:0", "--db"])
            .arg(&db)
            .args(args)
            .envs(env.iter().copied())
            .output()
            .unwrap()
    };
    let out = start(&["--admin-token", ""], &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("admin token 1 of 1 is empty"), "{stderr}");
    let out = start(&["--admin-token", ADMIN], &[("FLYWHEEL_WORKER_TOKENS", &format!("{WORKER},"))]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("worker token 2 of 2 is empty"), "{stderr}");
    let out = start(&["--admin-token", "short"], &[]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("is 5 bytes: expected at least 16"));
    assert!(!db.exists(), "a refused start-up creates no database");

    let admin_file = dir.path().join("admin.tokens");
    std::fs::write(&admin_file, format!("# admins\n{ADMIN}\n\n")).unwrap();
    let worker_file = dir.path().join("worker.tokens");
    std::fs::write(&worker_file, format!("{WORKER}\n")).unwrap();
    let mut child = Command::new(flywheel_bin())
        .args(["coordinator", "--listen", "127.0.0.1:0", "--db"])
        .arg(&db)
        .arg("--admin-token-file")
        .arg(&admin_file)
        .arg("--worker-token-file")
        .arg(&worker_file)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stderr.take().unwrap()), &mut line)
        .unwrap();
    let url = format!("http://{}", line.split("listening on ").nth(1).unwrap().split(',').next().unwrap());
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut c = control(&url, ADMIN).await;
        assert!(c.list_experiments(pb::ListRequest {}).await.is_ok(), "the admin token from the file");
        let mut w = workers_client(&url, WORKER).await;
        assert!(w.register(pb::RegisterRequest { name: "w".into(), capabilities: None }).await.is_ok());
        let mut empty = control(&url, "").await;
        assert_eq!(
            empty.list_experiments(pb::ListRequest {}).await.unwrap_err().code(),
            Code::Unauthenticated
        );
    });
    kill(&mut child);
}

/// Over the wire, a policy may only be named by its content id: `/etc/passwd` or
/// `../flywheel.db` as an artifact is refused (it was accepted, which told an admin
/// whether a file exists on the coordinator, and the experiment could never run).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn artifacts_over_the_wire_are_content_ids_only() {
    let dir = tempfile::tempdir().unwrap();
    let c = start(&dir.path().join("flywheel.db"), Duration::from_secs(30)).await;
    for path in ["/etc/passwd", "../flywheel.db", "../../../../etc/hostname"] {
        let mut spec = flywheel_core::spec::parse("t.toml", &spec_text(2, 2, "unused")).unwrap();
        spec.policies.insert("base".into(), flywheel_core::spec::PolicyRef::Artifact(path.into()));
        let status = submit_spec(&c.url(), &spec).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{path}");
        assert!(status.message().contains("is not a 64-digit hex SHA-256"), "{}", status.message());
    }
    c.shutdown().await;
}

/// `close` returns once the database is let go: a coordinator opened on the same file
/// right after it is never refused as a second one, even while another handle of the
/// closed one was still committing when `close` was called (CI once restarted a
/// coordinator while its last commit still held the lock).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_closed_coordinator_lets_go_of_its_database() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let tokens = || Tokens { worker: vec![], admin: vec![ADMIN.into()] };
    for round in 0..10 {
        let c = Coordinator::open(Config::new(&db, tokens())).await.unwrap();
        let other = c.clone();
        let commits = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let counted = commits.clone();
        tokio::spawn(async move {
            for _ in 0..20 {
                other.flush().await;
                counted.fetch_add(1, Ordering::SeqCst);
            }
        });
        c.close().await;
        let commits = commits.load(Ordering::SeqCst);
        assert_eq!(commits, 20, "round {round}: close returned while another handle was still committing");
        let reopened = Coordinator::open(Config::new(&db, tokens())).await;
        assert!(reopened.is_ok(), "round {round}: {reopened:?}");
        reopened.unwrap().close().await;
    }
}

/// One writing coordinator per database file, however it is named: a second one on
/// the same path, through a symlink or through a hard link is refused (before, the
/// lock was a side file, `DB.lock`, which none of these share). Deleting the database
/// file under a running coordinator stops it with the reason (before, it went on
/// acknowledging reports that were lost).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_coordinator_per_database_file() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    // A short lease TTL: the file is checked every TTL / 4.
    let c = start(&db, Duration::from_millis(400)).await;
    let link = dir.path().join("link.db");
    std::os::unix::fs::symlink(&db, &link).unwrap();
    let hard = dir.path().join("hard.db");
    std::fs::hard_link(&db, &hard).unwrap();
    for path in [&db, &link, &hard] {
        let tokens = Tokens { worker: vec![], admin: vec![ADMIN.into()] };
        let second = Coordinator::open(Config::new(path, tokens)).await;
        assert!(matches!(second, Err(coordinator::Error::InUse { .. })), "{}: {second:?}", path.display());
    }
    std::fs::remove_file(&db).unwrap();
    let stopped = tokio::time::timeout(Duration::from_secs(120), c.stopped()).await.expect("it stops");
    match stopped {
        Err(coordinator::server::ServeError::DatabaseGone(reason)) => {
            assert!(reason.contains("flywheel.db: the database file"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
}

/// A commit into a deleted database file is not acknowledged: the report that follows
/// the deletion (with the -wal and -shm files) is refused as unavailable with the reason,
/// the trial is not counted, and serving stops, well before the periodic check (every
/// lease TTL / 4, here 15 s) would have seen it. Before, it answered `recorded`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_report_is_acknowledged_into_a_deleted_database() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let (c, _, mut w, worker_id, job) = one_leased_job(&db).await;
    assert!(w.report(trial_report(&worker_id, &job, 0)).await.unwrap().into_inner().recorded);
    for suffix in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{suffix}", db.display()));
    }
    let refused = w.report(trial_report(&worker_id, &job, 1)).await.unwrap_err();
    assert_eq!(refused.code(), Code::Unavailable, "{refused:?}");
    assert!(refused.message().contains("the database file was deleted"), "{}", refused.message());
    let stopped = tokio::time::timeout(Duration::from_secs(120), c.stopped()).await.expect("it stops");
    assert!(matches!(stopped, Err(coordinator::server::ServeError::DatabaseGone(_))), "{stopped:?}");
}

/// Leases, heartbeats, reports, outputs and releases must name a worker that
/// registered with this coordinator's database; an id that never did is refused with
/// `failed_precondition`, naming it, and records nothing (before, a report from it was
/// recorded with a provenance naming a worker that does not exist). A worker restored
/// from the database after a restart is known.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unknown_worker_id_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let (c, id, mut w, worker_id, job) = one_leased_job(&db).await;
    let stranger = "ghost-000000000000";
    let refused = |status: tonic::Status| {
        assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
        assert!(
            status.message().contains(stranger) && status.message().contains("not registered"),
            "{status:?}"
        );
    };
    refused(w.lease(pb::LeaseRequest { worker_id: stranger.into(), max_jobs: 1 }).await.unwrap_err());
    refused(
        w.heartbeat(pb::HeartbeatRequest { worker_id: stranger.into(), held: vec![] }).await.unwrap_err(),
    );
    refused(w.report(trial_report(stranger, &job, 0)).await.unwrap_err());
    let release = pb::ReleaseRequest {
        worker_id: stranger.into(),
        job_id: job.job_id,
        attempt: job.attempt,
        error: String::new(),
    };
    refused(w.release(release).await.unwrap_err());
    let complete = pb::CompleteRequest {
        worker_id: stranger.into(),
        job_id: job.job_id,
        attempt: job.attempt,
        output_artifact: "0".repeat(64),
        report_json: "{}".into(),
        wall_ms: 1,
    };
    refused(w.complete(complete).await.unwrap_err());
    assert!(c.coordinator.db().episodes(&id).await.unwrap().is_empty(), "nothing recorded");
    // The registered worker's report of the same trial is recorded, also after a restart.
    assert!(w.report(trial_report(&worker_id, &job, 0)).await.unwrap().into_inner().recorded);
    c.shutdown().await;
    let c = start(&db, Duration::from_secs(60)).await;
    let mut w = workers_client(&c.url(), WORKER).await;
    assert!(w.report(trial_report(&worker_id, &job, 1)).await.unwrap().into_inner().recorded);
    let trials: Vec<u32> = c.coordinator.db().episodes(&id).await.unwrap().iter().map(|e| e.trial).collect();
    assert_eq!(trials, [0, 1]);
    c.shutdown().await;
}

/// A worker told to stop during a training gives the job back at the next epoch,
/// queued again as it was (before, drain waited for the whole training: 101 s past
/// SIGTERM, beyond the usual grace periods).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_draining_worker_gives_back_its_training_at_the_next_epoch() {
    let dir = tempfile::tempdir().unwrap();
    let c = start(&dir.path().join("flywheel.db"), Duration::from_secs(60)).await;
    // A training far longer than any test: only the drain can end it.
    let text = DEMOS_THEN_TRAIN.replace("epochs = 1", "epochs = 10000");
    let spec = flywheel_core::spec::parse("drain.toml", &text).unwrap();
    let reply = submit_spec(&c.url(), &spec).await.unwrap();
    let (stop, handle) = spawn_worker(&c.url(), &dir.path().join("cache"), 1);
    let train_state = || async {
        let jobs = c.coordinator.db().jobs(&reply.experiment_id).await.unwrap();
        jobs.iter().find(|j| j.kind == "train").map(|j| (j.state, j.attempt))
    };
    while train_state().await.is_none_or(|(state, _)| state != JobStatus::Leased) {
        assert!(!handle.is_finished(), "the worker exited before leasing the training");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    stop.store(true, Ordering::Relaxed);
    let stats = tokio::time::timeout(Duration::from_secs(120), handle)
        .await
        .expect("the worker stops at the next epoch, not after 10000")
        .unwrap()
        .unwrap();
    assert_eq!(stats.released, 1, "{stats:?}");
    // Given back without an error: queued again, the attempt not counted.
    let mut state = train_state().await;
    while state.as_ref().is_some_and(|(s, _)| *s == JobStatus::Leased) {
        tokio::time::sleep(Duration::from_millis(20)).await;
        state = train_state().await;
    }
    assert_eq!(state, Some((JobStatus::Queued, 0)));
    c.shutdown().await;
}

/// Uploads are streamed to a file as they arrive (three unfinished uploads had taken
/// the coordinator from 140 MiB to 911 MiB), at most `max_uploads` at once, none
/// over `max_upload_bytes`; the excess is refused with RESOURCE_EXHAUSTED, and an
/// abandoned upload leaves no file behind.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploads_stream_to_disk_and_are_capped() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = test_tokens();
    let mut config = Config::new(&dir.path().join("flywheel.db"), tokens);
    config.max_uploads = 1;
    config.max_upload_bytes = 1 << 20;
    let c = start_config(config).await;
    let artifacts = dir.path().join("artifacts");
    let partials = || {
        std::fs::read_dir(&artifacts)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".partial"))
            .map(|e| e.metadata().unwrap().len())
            .collect::<Vec<u64>>()
    };
    // An upload left open after its first 1000 of 4000 bytes.
    let (tx, pending) = open_upload(&c.url(), 4000, vec![7; 1000]).await;
    while partials() != [1000] {
        assert!(!pending.is_finished(), "the open upload ended early");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // A second upload meanwhile is refused: one at a time here.
    let mut w = workers_client(&c.url(), WORKER).await;
    let small = |size: u64| pb::ArtifactChunk {
        artifact: Some(pb::ArtifactRef { hash: "0".repeat(64), size }),
        data: vec![],
    };
    let refused = w.upload_artifact(tokio_stream::iter(vec![small(0)])).await.unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    // A worker's upload retries that refusal (it carries a retry pushback) until the
    // slot frees.
    let mut later = workers_client(&c.url(), WORKER).await;
    let retried = tokio::spawn(async move { client::upload(&mut later, b"later".to_vec()).await });
    // Abandoned: its file goes, and the next upload is taken.
    drop(tx);
    let status = pending.await.unwrap().unwrap_err();
    assert_eq!(status.code(), Code::DataLoss, "{status:?}");
    let hash = retried.await.unwrap().expect("the retried upload goes through");
    assert_eq!(std::fs::read(artifacts.join(&hash)).unwrap(), b"later");
    assert!(partials().is_empty(), "an abandoned upload leaves no file");
    let too_big = w.upload_artifact(tokio_stream::iter(vec![small(2 << 20)])).await.unwrap_err();
    assert_eq!(too_big.code(), Code::ResourceExhausted);
    assert!(
        too_big.message().contains("over this coordinator's limit of 1048576 bytes"),
        "{}",
        too_big.message()
    );
    let hash = client::upload(&mut w, b"fits".to_vec()).await.unwrap();
    assert_eq!(std::fs::read(artifacts.join(&hash)).unwrap(), b"fits");
    c.shutdown().await;
}

/// Heartbeats go on while a worker's upload waits (here, for the coordinator's one
/// upload slot, held by someone else for several lease TTLs): its lease does not
/// lapse and no job is re-run (heartbeats were sent from the loop that uploads).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn heartbeats_go_on_during_a_long_upload() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = test_tokens();
    let mut config = Config::new(&dir.path().join("flywheel.db"), tokens);
    let ttl = Duration::from_millis(600);
    (config.lease_ttl, config.heartbeat, config.max_uploads) = (ttl, ttl / 5, 1);
    let c = start_config(config).await;
    // Hold the only upload slot.
    let (tx, held) = open_upload(&c.url(), 10, vec![]).await;
    let mut w = workers_client(&c.url(), WORKER).await;
    let hash = client::upload(&mut w, worker::policy::bundle(&fixture()).unwrap());
    // That upload waits too: release the slot for it, then take it again.
    drop(tx);
    let _ = held.await;
    let hash = hash.await.unwrap();
    let (tx, held) = open_upload(&c.url(), 10, vec![]).await;

    let text = spec_text(2, 2, "unused").replace("max_steps = 40", "max_steps = 40\nkeep = \"all\"");
    let mut spec = flywheel_core::spec::parse("t.toml", &text).unwrap();
    spec.policies.insert("base".into(), flywheel_core::spec::PolicyRef::Artifact(hash));
    let id = submit_spec(&c.url(), &spec).await.unwrap().experiment_id;
    let (stop, handle) = spawn_worker(&c.url(), &dir.path().join("cache"), 1);
    // The worker leases a job, runs its first episode and waits to upload it.
    let leased = || async {
        let jobs = c.coordinator.db().jobs(&id).await.unwrap();
        jobs.iter().filter(|j| j.state == JobStatus::Leased).map(|j| (j.id, j.attempt)).collect::<Vec<_>>()
    };
    while leased().await.is_empty() {
        assert!(!handle.is_finished());
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let first = leased().await;
    // Five lease TTLs: without heartbeats the lease would have expired (attempt 1).
    tokio::time::sleep(5 * ttl).await;
    assert_eq!(leased().await, first, "the lease is renewed while the upload waits");
    assert!(c.coordinator.db().episodes(&id).await.unwrap().is_empty(), "nothing uploaded yet");
    drop(tx);
    let _ = held.await;
    assert_eq!(wait_done(&c.url(), &id, &[&handle]).await, "done");
    stop.store(true, Ordering::Relaxed);
    handle.await.unwrap().unwrap();
    let jobs = c.coordinator.db().jobs(&id).await.unwrap();
    assert!(jobs.iter().all(|j| j.attempt == 0), "no job was run twice: {jobs:?}");
    c.shutdown().await;
}
