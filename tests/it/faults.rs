//! Fault injection against the real coordinator on loopback: each test reproduces one
//! defect that an outside fault-injection run found (issue 13) and checks that
//! nothing recorded is lost and nothing bad is accepted.

use std::path::Path;
use std::time::Duration;

use proto::v1 as pb;
use sqlx::Connection;
use sqlx::sqlite::SqliteConnection;
use tonic::Code;

use crate::cluster::{ADMIN, WORKER, control, metrics_json, start, submit, workers_client};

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

/// A report whose commit fails is not counted: its retry after the disk recovers
/// records the trial (before, the retry was answered `recorded = false` and the
/// experiment ended with the trial missing, for good).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_write_leaves_the_trial_pending() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flywheel.db");
    let c = start(&db, Duration::from_secs(60)).await;
    let (id, _) = submit(&c.url(), 2, 2).await;
    let mut w = workers_client(&c.url(), WORKER).await;
    let worker_id = w
        .register(pb::RegisterRequest { name: "one".into(), capabilities: None })
        .await
        .unwrap()
        .into_inner()
        .worker_id;
    let jobs = w.lease(pb::LeaseRequest { worker_id: worker_id.clone(), max_jobs: 1 }).await.unwrap();
    let job = jobs.into_inner().jobs.remove(0);
    let report = |trial: u32| pb::ReportRequest {
        worker_id: worker_id.clone(),
        job_id: job.job_id,
        attempt: job.attempt,
        trial,
        metrics_json: metrics_json(trial),
        episode_artifact: String::new(),
        wall_ms: 5,
    };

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
    let state = jobs.iter().find(|j| j.id == job.job_id).map(|j| j.state.clone());
    assert_eq!(state.as_deref(), Some("done"));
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
    let reply = control(&c.url(), ADMIN)
        .await
        .submit(pb::SubmitRequest { spec_json: serde_json::to_string(&spec).unwrap(), origin: "test".into() })
        .await
        .unwrap()
        .into_inner();
    let mut w = workers_client(&c.url(), WORKER).await;
    let worker_id = w
        .register(pb::RegisterRequest { name: "one".into(), capabilities: None })
        .await
        .unwrap()
        .into_inner()
        .worker_id;
    let lease = |worker_id: String| pb::LeaseRequest { worker_id, max_jobs: 8 };
    let jobs = w.lease(lease(worker_id.clone())).await.unwrap().into_inner().jobs;
    assert_eq!(jobs.len(), 1, "only the demos job can run first");
    let job = &jobs[0];
    assert!(matches!(job.work, Some(pb::job::Work::DemosJson(_))));
    // Any bytes will do as the output: nothing reads them before the train job runs.
    let output = worker::remote::upload(&mut w, b"demos".to_vec()).await.unwrap();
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
