//! `flywheel bench run`: what the orchestration costs. Episodes/s of an evaluation
//! stage through `flywheel run`'s path (embedded coordinator, gRPC, SQLite, a local
//! worker pool, kept failures uploaded as artifacts) against `flywheel rollout`'s
//! in-process pool (failures serialised to MCAP in memory), with the same policy,
//! strategy, trial seeds and slots, measured in the same process one after the other.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::Context;
use flywheel_core::job::{RolloutJob, trial_seed};
use flywheel_core::metrics::EpisodeMetrics;
use flywheel_core::schedule::ExperimentState;
use flywheel_core::spec::{Arm, ExecutionSpec, IntervalKind, Keep, PolicyRef, Spec};
use flywheel_core::strategy::Strategy;
use proto::v1 as pb;
use worker::policy::Policy;
use worker::pool::run_indexed;
use worker::rollout::{RolloutConfig, rollout};
use worker::tasks::make_task;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[arg(long, default_value = "peg-slot")]
    task: String,
    /// The policy to roll out (a directory flywheel built).
    #[arg(long)]
    policy: PathBuf,
    /// Strategy, as `flywheel rollout --strategy` takes it.
    #[arg(long, default_value = "base", value_parser = crate::rollout::parse_strategy)]
    strategy: Strategy,
    #[arg(long, default_value_t = 200)]
    episodes: u32,
    /// Trials per job on the coordinator's side.
    #[arg(long, default_value_t = 10)]
    batch: u32,
    /// Simulations in parallel on both sides; default: one per CPU thread.
    #[arg(long)]
    slots: Option<usize>,
    /// Alternating measurements of each side; the fastest of each counts.
    #[arg(long, default_value_t = 2)]
    repeats: usize,
}

fn job(args: &Args, policy: String) -> RolloutJob {
    RolloutJob {
        task: args.task.clone(),
        policy,
        strategy: args.strategy.clone(),
        execution: ExecutionSpec::default(),
        idle: None,
        max_steps: None,
        seed: 2_000_000,
        served: None,
        keep: Keep::Failures,
    }
}

/// `flywheel rollout`'s path: the pool, one task and policy per thread.
fn in_process(args: &Args, slots: usize, assets: Option<&worker::native::AssetsDir>) -> anyhow::Result<f64> {
    let job = job(args, String::new());
    let probe = make_task(&args.task, assets)?;
    let config = RolloutConfig::for_job(&job, probe.spec().idle_epsilon);
    drop(probe);
    let init = || Ok((make_task(&args.task, assets)?, Policy::load(&args.policy)?));
    let started = Instant::now();
    let metrics = run_indexed(
        args.episodes as usize,
        slots,
        &init,
        &|(task, policy), i| {
            let episode = rollout(task.as_mut(), policy, trial_seed(job.seed, i as u32), &config)?;
            if job.keep.keeps(episode.meta.success) {
                let mut buf = std::io::Cursor::new(Vec::new());
                worker::episode_file::write_to(&mut buf, Path::new("episode.mcap"), &episode)?;
                std::hint::black_box(buf);
            }
            Ok(EpisodeMetrics::of(&episode))
        },
        &|_| {},
    )?;
    anyhow::ensure!(metrics.len() == args.episodes as usize, "the pool lost episodes");
    Ok(f64::from(args.episodes) / started.elapsed().as_secs_f64())
}

/// `flywheel run`'s path, timed from submission to the experiment's end.
async fn orchestrated(
    args: &Args,
    slots: usize,
    assets: Option<worker::native::AssetsDir>,
    dir: &Path,
) -> anyhow::Result<f64> {
    let embedded = crate::cluster::Embedded::start(dir, false, None).await?;
    let (mut control, mut workers) = crate::cluster::control(&embedded.remote).await?;
    let bundle = worker::policy::bundle(&args.policy)?;
    let hash = client::upload(&mut workers, bundle).await.map_err(crate::rpc::status_err("upload"))?;
    let job = job(args, hash.clone());
    let spec = Spec {
        name: "bench-run".into(),
        task: args.task.clone(),
        seed: job.seed,
        trials: args.episodes,
        confidence: 0.9,
        interval: IntervalKind::Wilson,
        paired_interval: Default::default(),
        batch: args.batch,
        max_steps: None,
        keep: job.keep,
        policies: [("policy".to_owned(), PolicyRef::Artifact(hash))].into(),
        demos: None,
        train: Default::default(),
        rounds: None,
        stopping: None,
        placement: None,
        execution: job.execution,
        idle: None,
        replicates: 1,
        sweep: None,
        confirm: None,
        confirms: None,
        arms: vec![Arm {
            name: "arm".into(),
            policy: "policy".into(),
            strategy: job.strategy,
            improve: None,
            replicate: None,
        }],
    };
    let stop = Arc::new(AtomicBool::new(false));
    let config = embedded.local_worker("bench", slots, dir.join("worker-cache"), assets);
    // The worker is up before the clock starts, as one on a cluster would be; fetching
    // the policy counts.
    let worker = tokio::spawn(worker::remote::run(config, Arc::clone(&stop)));
    let started = Instant::now();
    let (id, _) = crate::cluster::submit(&mut control, &spec, Path::new("bench")).await?;
    let state = crate::cluster::watch(&mut control, &id, true).await?;
    let seconds = started.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    let stats = worker.await?.map_err(anyhow::Error::msg)?;
    let list = control.list_experiments(pb::ListRequest {}).await?.into_inner();
    let recorded = list.experiments.iter().find(|e| e.experiment_id == id).map_or(0, |e| e.trials_done);
    embedded.close().await?;
    anyhow::ensure!(
        state == ExperimentState::Done.as_str() && recorded == u64::from(args.episodes),
        "ended {state}, {recorded} recorded"
    );
    anyhow::ensure!(stats.episodes == u64::from(args.episodes), "the worker ran {} episodes", stats.episodes);
    Ok(f64::from(args.episodes) / seconds)
}

pub fn run(args: &Args, assets: Option<&Path>) -> anyhow::Result<()> {
    let assets = crate::explicit_assets(assets)?;
    let slots = args.slots.unwrap_or_else(crate::default_threads);
    worker::kernels::set_torch_threads(1);
    Policy::load(&args.policy).with_context(|| format!("--policy {}", args.policy.display()))?;
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let (mut base, mut orch) = (0.0f64, 0.0f64);
    for i in 0..args.repeats.max(1) {
        let b = in_process(args, slots, assets.as_ref())?;
        let dir =
            std::env::temp_dir().join(format!("flywheel-bench-run-{}", coordinator::server::random_hex(6)?));
        let o = runtime.block_on(orchestrated(args, slots, assets.clone(), &dir));
        let _ = std::fs::remove_dir_all(&dir);
        let o = o?;
        eprintln!("bench run: repeat {i}: rollout {b:.2} episodes/s, run {o:.2} episodes/s");
        base = base.max(b);
        orch = orch.max(o);
    }
    println!(
        "{}: {} episodes of {}, {slots} slots: flywheel rollout {base:.2} episodes/s, flywheel run {orch:.2} \
         episodes/s, ratio {:.3}",
        args.task,
        args.episodes,
        args.strategy.label(),
        orch / base
    );
    Ok(())
}
