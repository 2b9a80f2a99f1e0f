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
use worker::remote::call;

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
    /// Also run a paced phase: the workers together offer this many reports per
    /// second (each worker 1/N of it), to measure latency at a given load; 0 skips it.
    #[arg(long, default_value_t = 5000.0)]
    rate: f64,
}

fn metrics(trial: u32) -> EpisodeMetrics {
    EpisodeMetrics {
        // The bench experiment's seed is 0; the coordinator checks that a report's seed
        // is its trial's.
        seed: flywheel_core::job::trial_seed(0, trial),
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

/// One simulated worker; paced ones start at `phase` (a fraction of the period) so that
/// the workers' reports spread evenly instead of arriving in synchronised bursts.
async fn simulated_worker(
    url: String,
    token: String,
    deadline: Instant,
    period: Option<Duration>,
    phase: f64,
) -> Result<Load, String> {
    let channel = worker::remote::connect(&url, None, Duration::from_secs(30)).await?;
    let client = worker::remote::client(channel, &token)?;
    let register = pb::RegisterRequest { name: "bench".into(), capabilities: None };
    let id = call(&client, &register, |mut c, r| async move { c.register(r).await })
        .await
        .map_err(|s| format!("register: {}", s.message()))?
        .into_inner()
        .worker_id;
    let mut load = Load::default();
    if let Some(p) = period {
        tokio::time::sleep(p.mul_f64(phase)).await;
    }
    let mut pace = period.map(|p| {
        let mut i = tokio::time::interval(p);
        i.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        i
    });
    while Instant::now() < deadline {
        // Retried on transport errors as real workers do.
        let lease = pb::LeaseRequest { worker_id: id.clone(), max_jobs: 1 };
        let jobs = call(&client, &lease, |mut c, r| async move { c.lease(r).await })
            .await
            .map_err(|s| format!("lease: {}", s.message()))?
            .into_inner()
            .jobs;
        let Some(job) = jobs.into_iter().next() else { break };
        load.leases += 1;
        for trial in job.pending_trials {
            if let Some(pace) = pace.as_mut() {
                pace.tick().await;
            }
            let started = Instant::now();
            let report = pb::ReportRequest {
                worker_id: id.clone(),
                job_id: job.job_id,
                attempt: job.attempt,
                trial,
                metrics_json: serde_json::to_string(&metrics(trial)).expect("metrics serialise"),
                episode_artifact: String::new(),
                wall_ms: 1,
            };
            call(&client, &report, |mut c, r| async move { c.report(r).await })
                .await
                .map_err(|s| format!("report: {} ({:?})", s.message(), s.code()))?;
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

    println!("baseline (database alone, batches of 500): {baseline:.0} rows/s");
    let closed = phase(args, &dir.join("closed"), None).await?;
    println!(
        "closed loop ({} workers reporting as fast as they can): {:.0} reports/s ({:.3} of the baseline), {:.0} leases/s, \
         report latency p50 {:.2} ms, p99 {:.2} ms; {} recorded; database {:.2} MiB per 10k episodes",
        args.workers,
        closed.reports_per_s,
        closed.reports_per_s / baseline,
        closed.leases_per_s,
        closed.p50,
        closed.p99,
        closed.recorded,
        closed.mib_per_10k
    );
    if args.rate > 0.0 {
        let period = Duration::from_secs_f64(args.workers as f64 / args.rate);
        let paced = phase(args, &dir.join("paced"), Some(period)).await?;
        println!(
            "paced ({} workers offering {:.0} reports/s together): {:.0} reports/s, report latency p50 {:.2} ms, p99 {:.2} ms",
            args.workers, args.rate, paced.reports_per_s, paced.p50, paced.p99
        );
    }
    Ok(())
}

struct Phase {
    reports_per_s: f64,
    leases_per_s: f64,
    p50: f64,
    p99: f64,
    recorded: u64,
    mib_per_10k: f64,
}

/// One coordinator on a fresh database under `args.workers` simulated workers.
async fn phase(args: &Args, dir: &std::path::Path, period: Option<Duration>) -> anyhow::Result<Phase> {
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
        demos: None,
        train: Default::default(),
        rounds: None,
        execution: ExecutionSpec::default(),
        idle: None,
        replicates: 1,
        arms: vec![Arm {
            name: "base".into(),
            policy: "p".into(),
            strategy: Strategy::Base,
            improve: None,
            replicate: None,
        }],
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
        .map(|i| {
            let phase = i as f64 / args.workers as f64;
            tokio::spawn(simulated_worker(url.to_string(), token.clone(), deadline, period, phase))
        })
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
    Ok(Phase {
        reports_per_s: total.reports as f64 / seconds,
        leases_per_s: total.leases as f64 / seconds,
        p50: percentile(&total.latencies_us, 0.5),
        p99: percentile(&total.latencies_us, 0.99),
        recorded,
        mib_per_10k: size as f64 / 1048576.0 / (recorded.max(1) as f64 / 10_000.0),
    })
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
        finished_unix_ms: None,
        error: None,
    };
    db.insert_experiment(&row, &[]).await?;
    Ok(())
}
