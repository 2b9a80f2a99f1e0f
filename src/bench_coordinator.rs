//! `flywheel bench coordinator`: one in-process coordinator on loopback with a temp
//! database, driven by many simulated workers that lease and report as fast as they
//! can. The baseline, measured in the same run, is the database alone: the same rows
//! written straight through `Db::write_batch` in batches, without gRPC or scheduling.

use std::sync::Arc;
use std::time::{Duration, Instant};

use coordinator::db::{Db, EpisodeRow};
use coordinator::server::{Config, Coordinator, Tokens, bind, random_hex};
use flywheel_core::episode::EndReason;
use flywheel_core::metrics::{EpisodeMetrics, Mean};
use flywheel_core::spec::{Arm, ExecutionSpec, IntervalKind, Keep, PolicyRef, Spec};
use flywheel_core::strategy::Strategy;
use proto::v1 as pb;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Simulated workers, each on its own connection.
    #[arg(long, default_value_t = 500)]
    workers: usize,
    /// Reports in all (trials of one arm).
    #[arg(long, default_value_t = 50_000)]
    reports: u32,
    /// Trials per job.
    #[arg(long, default_value_t = 10)]
    batch: u32,
    /// Stop after this many seconds whatever is left.
    #[arg(long, default_value_t = 120)]
    limit: u64,
}

fn metrics(trial: u32) -> EpisodeMetrics {
    EpisodeMetrics {
        seed: u64::from(trial),
        success: trial.is_multiple_of(3),
        steps: 400,
        max_reward: 3,
        end: EndReason::MaxSteps,
        idle_segments: 1,
        idle_steps: 40,
        first_idle: Some(100),
        perturbations: 1,
        perturbed_steps: 10,
        variance_idle: Mean { sum: 0.01, n: 2 },
        variance_active: Mean { sum: 0.3, n: 18 },
    }
}

#[derive(Debug, Default)]
struct Load {
    leases: u64,
    reports: u64,
    latencies_us: Vec<u64>,
}

async fn simulated_worker(url: String, token: String, deadline: Instant) -> Result<Load, String> {
    let channel = worker::remote::connect(&url, None, Duration::from_secs(30)).await?;
    let mut client = worker::remote::client(channel, &token)?;
    let id = client
        .register(pb::RegisterRequest { name: "bench".into(), capabilities: None })
        .await
        .map_err(|s| s.message().to_owned())?
        .into_inner()
        .worker_id;
    let mut load = Load::default();
    let json: Vec<String> =
        (0..3).map(|t| serde_json::to_string(&metrics(t)).expect("metrics serialise")).collect();
    while Instant::now() < deadline {
        let jobs = client
            .lease(pb::LeaseRequest { worker_id: id.clone(), max_jobs: 1 })
            .await
            .map_err(|s| s.message().to_owned())?
            .into_inner()
            .jobs;
        let Some(job) = jobs.into_iter().next() else { break };
        load.leases += 1;
        for trial in job.pending_trials {
            let started = Instant::now();
            client
                .report(pb::ReportRequest {
                    worker_id: id.clone(),
                    job_id: job.job_id,
                    attempt: job.attempt,
                    trial,
                    metrics_json: json[trial as usize % 3].clone(),
                    episode_artifact: String::new(),
                    wall_ms: 1,
                })
                .await
                .map_err(|s| s.message().to_owned())?;
            load.latencies_us.push(started.elapsed().as_micros() as u64);
            load.reports += 1;
        }
    }
    Ok(load)
}

fn percentile(sorted: &[u64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize] as f64 / 1000.0
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("flywheel-bench-{}", random_hex(6)));
    let result =
        tokio::runtime::Builder::new_multi_thread().enable_all().build()?.block_on(bench(args, &dir));
    let _ = std::fs::remove_dir_all(&dir);
    result
}

async fn bench(args: &Args, dir: &std::path::Path) -> anyhow::Result<()> {
    // Baseline: the database alone.
    let baseline_rows = args.reports.min(20_000);
    let db = Db::open(&dir.join("baseline/flywheel.db")).await?;
    let rows: Vec<EpisodeRow> = (0..baseline_rows)
        .map(|t| EpisodeRow {
            experiment_id: "baseline".into(),
            arm: 0,
            round: 0,
            trial: t,
            metrics: metrics(t),
            job_id: u64::from(t / args.batch),
            attempt: 0,
            worker_id: "bench".into(),
            wall_ms: 1,
            episode_artifact: None,
        })
        .collect();
    insert_baseline_experiment(&db).await?;
    let started = Instant::now();
    for chunk in rows.chunks(500) {
        db.write_batch(chunk, &[]).await?;
    }
    let baseline = f64::from(baseline_rows) / started.elapsed().as_secs_f64();
    db.close().await;

    let token = random_hex(16);
    let db_path = dir.join("flywheel.db");
    let coordinator =
        Coordinator::open(Config::new(&db_path, Tokens { worker: vec![], admin: vec![token.clone()] }))
            .await?;
    let policy = coordinator.put_artifact(b"bench: no policy runs").await?;
    let spec = Spec {
        name: "bench".into(),
        task: "peg-slot".into(),
        seed: 0,
        trials: args.reports,
        confidence: 0.9,
        interval: IntervalKind::Wilson,
        batch: args.batch,
        max_steps: None,
        keep: Keep::None,
        policies: [("p".to_owned(), PolicyRef::Artifact(policy))].into(),
        execution: ExecutionSpec::default(),
        idle: None,
        arms: vec![Arm { name: "base".into(), policy: "p".into(), strategy: Strategy::Base }],
    };
    let (id, _) = coordinator.submit_spec(spec).await.map_err(|s| anyhow::anyhow!("{}", s.message()))?;
    let (listener, addr) = bind("127.0.0.1:0").await?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(coordinator.clone().serve(listener, async {
        let _ = stopped.await;
    }));
    let url = Arc::new(format!("http://{addr}"));
    let deadline = Instant::now() + Duration::from_secs(args.limit);
    let started = Instant::now();
    let tasks: Vec<_> = (0..args.workers)
        .map(|_| tokio::spawn(simulated_worker(url.to_string(), token.clone(), deadline)))
        .collect();
    let mut total = Load::default();
    for t in tasks {
        let load = t.await?.map_err(anyhow::Error::msg)?;
        total.leases += load.leases;
        total.reports += load.reports;
        total.latencies_us.extend(load.latencies_us);
    }
    let seconds = started.elapsed().as_secs_f64();
    let _ = stop.send(());
    server.await??;
    let recorded = coordinator.db().episodes(&id).await?.len() as u64;
    let size = coordinator.db().size_bytes();
    total.latencies_us.sort_unstable();
    let reports_per_s = total.reports as f64 / seconds;
    println!(
        "coordinator: {} workers, {} reports ({} recorded), {} leases in {seconds:.1} s",
        args.workers, total.reports, recorded, total.leases
    );
    println!(
        "  {:.0} reports/s, {:.0} leases/s; report latency p50 {:.2} ms, p99 {:.2} ms",
        reports_per_s,
        total.leases as f64 / seconds,
        percentile(&total.latencies_us, 0.5),
        percentile(&total.latencies_us, 0.99)
    );
    println!(
        "  baseline (database alone, batches of 500): {baseline:.0} rows/s; ratio {:.3}",
        reports_per_s / baseline
    );
    println!(
        "  database {:.1} MiB, {:.2} MiB per 10k episodes",
        size as f64 / 1048576.0,
        size as f64 / 1048576.0 / (recorded.max(1) as f64 / 10_000.0)
    );
    Ok(())
}

/// The baseline's rows need their experiment (foreign key).
async fn insert_baseline_experiment(db: &Db) -> anyhow::Result<()> {
    let row = coordinator::db::ExperimentRow {
        id: "baseline".into(),
        seq: 1,
        name: "baseline".into(),
        spec_json: "{}".into(),
        state: "running".into(),
        created_unix_ms: 0,
    };
    db.insert_experiment(&row, &[], &[]).await?;
    Ok(())
}
