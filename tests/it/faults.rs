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
    let worker_id = w
        .register(pb::RegisterRequest { name: "one".into(), capabilities: None })
        .await
        .unwrap()
        .into_inner()
        .worker_id;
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
