//! `flywheel bench coordinator`: one coordinator on loopback with a temp database,
//! driven by many simulated workers that lease and report as fast as they can. The
//! coordinator runs in this process by default, as its own `flywheel coordinator`
//! process with `--separate` (so that the simulated workers do not share its cores'
//! scheduler), or is any running one with `--connect URL --token ADMIN`. The
//! baseline, measured in the same run, is the database alone: the same rows written
//! straight through `Db::write_batch` in batches, without gRPC or scheduling.

use std::sync::Arc;
use std::time::{Duration, Instant};

use client::call;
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
    /// Reports per `ReportBatch` call in the batched closed-loop phase (the workers
    /// send a job's trials this many at a time), run after the same phase with single
    /// reports; 1 skips it.
    #[arg(long, default_value_t = 10)]
    report_batch: usize,
    /// Stop after this many seconds whatever is left.
    #[arg(long, default_value_t = 120)]
    limit: u64,
    /// Also run a paced phase: the workers together offer this many reports per
    /// second (each worker 1/N of it), to measure latency at a given load; 0 skips it.
    #[arg(long, default_value_t = 5000.0)]
    rate: f64,
    /// Run the coordinator as a separate `flywheel coordinator` process.
    #[arg(long, conflicts_with = "connect")]
    separate: bool,
    /// Drive this running coordinator instead (each phase submits its own experiment).
    #[arg(long, requires = "token")]
    connect: Option<String>,
    /// Admin token of --connect's coordinator.
    #[arg(long, env = "FLYWHEEL_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

/// Where a phase's coordinator is.
enum Target {
    InProcess,
    Separate,
    Connect { url: String, token: String },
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
        by_coordinate: Default::default(),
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
    per_call: usize,
) -> Result<Load, String> {
    let channel = client::connect(&url, None, Duration::from_secs(30)).await?;
    let client = client::worker(channel, &token)?;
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
        for trials in job.pending_trials.chunks(per_call.max(1)) {
            if let Some(pace) = pace.as_mut() {
                pace.tick().await;
            }
            let started = Instant::now();
            let reports: Vec<pb::ReportRequest> = trials
                .iter()
                .map(|&trial| pb::ReportRequest {
                    worker_id: id.clone(),
                    job_id: job.job_id,
                    attempt: job.attempt,
                    trial,
                    metrics_json: serde_json::to_string(&metrics(trial)).expect("metrics serialise"),
                    episode_artifact: String::new(),
                    wall_ms: 1,
                })
                .collect();
            if per_call <= 1 {
                call(&client, &reports[0], |mut c, r| async move { c.report(r).await })
                    .await
                    .map_err(|s| format!("report: {} ({:?})", s.message(), s.code()))?;
            } else {
                let batch = pb::ReportBatchRequest { worker_id: id.clone(), reports };
                let reply = call(&client, &batch, |mut c, r| async move { c.report_batch(r).await })
                    .await
                    .map_err(|s| format!("report batch: {} ({:?})", s.message(), s.code()))?;
                if let Some(refused) = reply.get_ref().outcomes.iter().find(|o| !o.refused.is_empty()) {
                    return Err(format!("report batch: {}", refused.refused));
                }
            }
            // Every report of a call is acknowledged when the call returns.
            let latency = started.elapsed().as_micros() as u64;
            load.latencies_us.extend(std::iter::repeat_n(latency, trials.len()));
            load.reports += trials.len() as u64;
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
    let dir = std::env::temp_dir().join(format!("flywheel-bench-{}", random_hex(6)?));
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
    let target = match (&args.connect, &args.token, args.separate) {
        (Some(url), Some(token), _) => Target::Connect { url: url.clone(), token: token.clone() },
        (_, _, true) => Target::Separate,
        _ => Target::InProcess,
    };
    let where_ = match &target {
        Target::InProcess => "coordinator in this process".to_owned(),
        Target::Separate => "coordinator in its own process".to_owned(),
        Target::Connect { url, .. } => format!("coordinator at {url}"),
    };
    println!("{where_}, {} simulated workers in this process", args.workers);
    let closed = phase(args, &target, &dir.join("closed"), None, false, 1).await?;
    println!(
        "closed loop ({} workers reporting as fast as they can): {:.0} reports/s ({:.3} of the baseline), {:.0} leases/s, \
         report latency p50 {:.2} ms, p99 {:.2} ms; {} recorded{}",
        args.workers,
        closed.reports_per_s,
        closed.reports_per_s / baseline,
        closed.leases_per_s,
        closed.p50,
        closed.p99,
        closed.recorded,
        closed.mib_per_10k.map(|m| format!("; database {m:.2} MiB per 10k episodes")).unwrap_or_default()
    );
    if args.report_batch > 1 {
        let batched =
            phase(args, &target, &dir.join("closed-batched"), None, false, args.report_batch).await?;
        println!(
            "closed loop, {} reports per ReportBatch call: {:.0} reports/s ({:.3} of single reports, {:.3} of the \
             baseline), acknowledgement latency p50 {:.2} ms, p99 {:.2} ms; {} recorded",
            args.report_batch,
            batched.reports_per_s,
            batched.reports_per_s / closed.reports_per_s,
            batched.reports_per_s / baseline,
            batched.p50,
            batched.p99,
            batched.recorded
        );
    }
    if matches!(target, Target::InProcess) {
        // The same closed loop with the Prometheus metrics counted (`--http`), against
        // it without, in the order on, off, on (after the first off above): the drift
        // of a busy machine falls on both sides alike.
        let mut with = Vec::new();
        let mut without = vec![closed.reports_per_s];
        for (k, counted) in [true, false, true].into_iter().enumerate() {
            let dir = dir.join(format!("closed-{k}"));
            let p = phase(args, &target, &dir, None, counted, 1).await?;
            if counted { with.push(p.reports_per_s) } else { without.push(p.reports_per_s) }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        println!(
            "closed loop with metrics counted: {:.0} reports/s against {:.0} without ({:.3}; each the mean of 2 phases, alternated)",
            mean(&with),
            mean(&without),
            mean(&with) / mean(&without)
        );
    }
    if args.rate > 0.0 {
        let period = Duration::from_secs_f64(args.workers as f64 / args.rate);
        let paced = phase(args, &target, &dir.join("paced"), Some(period), false, 1).await?;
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
    /// Database size (in-process coordinators only).
    mib_per_10k: Option<f64>,
}

/// The bench experiment: one arm, `trials` trials, a policy that never runs.
fn bench_spec(trials: u32, batch: u32, policy: String, name: &str) -> Spec {
    Spec {
        name: name.into(),
        task: "peg-slot".into(),
        seed: 0,
        trials,
        confidence: 0.9,
        interval: IntervalKind::Wilson,
        paired_interval: Default::default(),
        batch,
        max_steps: None,
        keep: Keep::None,
        policies: [("p".to_owned(), PolicyRef::Artifact(policy))].into(),
        demos: None,
        train: Default::default(),
        rounds: None,
        stopping: None,
        placement: None,
        execution: ExecutionSpec::default(),
        idle: None,
        replicates: 1,
        sweep: None,
        confirm: None,
        confirms: None,
        arms: vec![Arm {
            name: "base".into(),
            policy: "p".into(),
            strategy: Strategy::Base,
            improve: None,
            replicate: None,
        }],
    }
}

/// A `flywheel coordinator` child on 127.0.0.1:0; killed on drop.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_coordinator(dir: &std::path::Path, token: &str) -> anyhow::Result<(Child, String)> {
    use std::io::BufRead;
    std::fs::create_dir_all(dir)?;
    let tokens = dir.join("admin.tokens");
    std::fs::write(&tokens, token)?;
    let mut child = std::process::Command::new(std::env::current_exe()?)
        .args(["coordinator", "--listen", "127.0.0.1:0", "--db"])
        .arg(dir.join("flywheel.db"))
        .arg("--admin-token-file")
        .arg(&tokens)
        .stderr(std::process::Stdio::piped())
        .spawn()?;
    let mut line = String::new();
    std::io::BufReader::new(child.stderr.take().expect("piped")).read_line(&mut line)?;
    let addr = line
        .split("listening on ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .ok_or_else(|| anyhow::anyhow!("the coordinator did not start: {line}"))?;
    Ok((Child(child), format!("http://{addr}")))
}

/// One coordinator on a fresh experiment under `args.workers` simulated workers.
async fn phase(
    args: &Args,
    target: &Target,
    dir: &std::path::Path,
    period: Option<Duration>,
    metrics: bool,
    per_call: usize,
) -> anyhow::Result<Phase> {
    let token = random_hex(16)?;
    let name = format!("bench-{}", random_hex(4)?);
    let mut in_process = None;
    let mut _child = None;
    let (url, token) = match target {
        Target::InProcess => {
            let db_path = dir.join("flywheel.db");
            let mut config = Config::new(&db_path, Tokens { worker: vec![], admin: vec![token.clone()] });
            config.metrics = metrics;
            let coordinator = Coordinator::open(config).await?;
            let (listener, addr) = bind("127.0.0.1:0").await?;
            let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
            let server = tokio::spawn(coordinator.clone().serve(listener, async {
                let _ = stopped.await;
            }));
            in_process = Some((coordinator, stop, server));
            (format!("http://{addr}"), token)
        }
        Target::Separate => {
            let (child, url) = spawn_coordinator(dir, &token)?;
            _child = Some(child);
            (url, token)
        }
        Target::Connect { url, token } => (url.clone(), token.clone()),
    };
    let channel = client::connect(&url, None, Duration::from_secs(30)).await.map_err(anyhow::Error::msg)?;
    let mut client = client::worker(channel.clone(), &token).map_err(anyhow::Error::msg)?;
    let policy = client::upload(&mut client, b"bench: no policy runs".to_vec()).await?;
    let spec = bench_spec(args.reports, args.batch, policy, &name);
    let mut control = client::control(channel, &token).map_err(anyhow::Error::msg)?;
    let id = control
        .submit(pb::SubmitRequest { spec_json: serde_json::to_string(&spec)?, origin: "bench".into() })
        .await?
        .into_inner()
        .experiment_id;
    let url = Arc::new(url);
    let deadline = Instant::now() + Duration::from_secs(args.limit);
    let started = Instant::now();
    let tasks: Vec<_> = (0..args.workers)
        .map(|i| {
            let phase = i as f64 / args.workers as f64;
            tokio::spawn(simulated_worker(url.to_string(), token.clone(), deadline, period, phase, per_call))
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
    let mut status =
        control.status(pb::StatusRequest { experiment_id: id.clone(), follow: false }).await?.into_inner();
    let recorded = status.message().await?.and_then(|s| s.experiment).map_or(0, |e| e.trials_done);
    let mut mib_per_10k = None;
    if let Some((coordinator, stop, server)) = in_process {
        let _ = stop.send(());
        server.await??;
        let size = coordinator.db().size_bytes();
        mib_per_10k = Some(size as f64 / 1048576.0 / (recorded.max(1) as f64 / 10_000.0));
    }
    total.latencies_us.sort_unstable();
    Ok(Phase {
        reports_per_s: total.reports as f64 / seconds,
        leases_per_s: total.leases as f64 / seconds,
        p50: percentile(&total.latencies_us, 0.5),
        p99: percentile(&total.latencies_us, 0.99),
        recorded,
        mib_per_10k,
    })
}

/// The baseline's rows need their experiment (foreign key).
async fn insert_baseline_experiment(db: &Db) -> anyhow::Result<()> {
    let row = coordinator::db::ExperimentRow {
        id: "baseline".into(),
        seq: 1,
        name: "baseline".into(),
        spec_json: "{}".into(),
        state: flywheel_core::schedule::ExperimentState::Running,
        created_unix_ms: 0,
        finished_unix_ms: None,
        error: None,
    };
    db.insert_experiment(&row, &[]).await?;
    Ok(())
}
