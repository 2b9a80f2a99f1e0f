//! `flywheel bench served`: rollouts on a policy behind the policy service against the
//! same rollouts in process, in the same run: what serving costs, and what batching
//! the threads' queries into shared calls wins back.

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context;
use flywheel_core::job::trial_seed;
use worker::policy::Policy;
use worker::pool::run_indexed;
use worker::remote::policy_server::PolicyServer;
use worker::remote::served::{Served, ServedConfig};
use worker::rollout::{RolloutConfig, rollout};
use worker::tasks::make_task;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[arg(long, default_value = "peg-slot")]
    task: String,
    /// The policy (an artifact directory), run in process and behind a server.
    #[arg(long)]
    policy: PathBuf,
    /// Measure against this server (serving the same policy) instead of one started
    /// in this process on loopback.
    #[arg(long)]
    server: Option<String>,
    /// Simulation threads; default: one per CPU thread.
    #[arg(long)]
    threads: Option<usize>,
    /// Episodes per measurement.
    #[arg(long, default_value_t = 40)]
    episodes: usize,
    #[arg(long, default_value_t = 200)]
    max_steps: usize,
    /// Actions executed per query.
    #[arg(long, default_value_t = 20)]
    open_loop: usize,
    /// Calls the shared connection has under way at once.
    #[arg(long, default_value_t = ServedConfig::default().max_in_flight)]
    max_in_flight: usize,
    /// Interleaved measurements of each way; the best of each is reported.
    #[arg(long, default_value_t = 3)]
    repeats: usize,
}

/// How the threads reach the policy.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Way {
    InProcess,
    /// One shared connection: queries queued during a call go in the next.
    Batched,
    /// A connection per thread, one query a call.
    Unbatched,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    worker::kernels::set_torch_threads(1);
    let threads = args.threads.unwrap_or_else(crate::default_threads);
    let runtime = crate::cluster::runtime()?;
    let (url, stop) = match &args.server {
        Some(url) => (url.clone(), None),
        None => {
            let server = PolicyServer::new(Policy::load(&args.policy)?, vec![]);
            let (listener, addr) = runtime.block_on(coordinator::server::bind("127.0.0.1:0"))?;
            let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
            runtime.spawn(server.serve(listener, async {
                let _ = stopped.await;
            }));
            (format!("http://{addr}"), Some(stop))
        }
    };
    let config =
        RolloutConfig { max_steps: Some(args.max_steps), ..RolloutConfig::open_loop(args.open_loop) };
    let connect = |max_batch, max_in_flight| {
        Served::connect(&url, ServedConfig { max_batch, max_in_flight, ..ServedConfig::default() })
            .map_err(anyhow::Error::msg)
    };
    let shared = connect(64, args.max_in_flight)?;
    let local_id = Policy::load(&args.policy)?.id().to_owned();
    if shared.description().id != local_id {
        anyhow::bail!("{url} serves {}, not --policy {local_id}", shared.description().id);
    }
    let measure = |way: Way| -> anyhow::Result<(f64, u64)> {
        let init = || -> worker::Result<_> {
            let policy = match way {
                Way::InProcess => Policy::load(&args.policy)?,
                Way::Batched => Policy::served(shared.clone()),
                Way::Unbatched => Policy::served(
                    connect(1, 1).map_err(|e| worker::Error::Served { message: e.to_string() })?,
                ),
            };
            Ok((make_task(&args.task, None)?, policy))
        };
        let started = Instant::now();
        let steps = run_indexed(
            args.episodes,
            threads,
            &init,
            &|(task, policy), i| {
                Ok(u64::from(rollout(task.as_mut(), policy, trial_seed(9, i as u32), &config)?.meta.steps))
            },
            &|_| {},
        )
        .with_context(|| format!("{way:?}"))?;
        Ok((args.episodes as f64 / started.elapsed().as_secs_f64(), steps.iter().sum()))
    };
    let mut best = [0.0f64; 3];
    let ways = [Way::InProcess, Way::Batched, Way::Unbatched];
    for _ in 0..args.repeats.max(1) {
        for (i, way) in ways.iter().enumerate() {
            let before = (
                shared.counters().calls.load(Ordering::Relaxed),
                shared.counters().observations.load(Ordering::Relaxed),
            );
            let (rate, _) = measure(*way)?;
            best[i] = best[i].max(rate);
            if *way == Way::Batched {
                let calls = shared.counters().calls.load(Ordering::Relaxed) - before.0;
                let observations = shared.counters().observations.load(Ordering::Relaxed) - before.1;
                eprintln!(
                    "bench served: batched: {observations} queries in {calls} calls ({:.2} a call)",
                    observations as f64 / calls.max(1) as f64
                );
            }
        }
    }
    let d = shared.description();
    println!(
        "{}: {} episodes of at most {} steps, open loop {}, {threads} threads, server {}{}",
        args.task,
        args.episodes,
        args.max_steps,
        args.open_loop,
        url,
        if stop.is_some() { " (in this process, loopback)" } else { "" }
    );
    println!(
        "  chunk {} x action {}, best of {} each; batched: one connection, at most {} calls at once",
        d.chunk,
        d.action_dim,
        args.repeats.max(1),
        args.max_in_flight
    );
    for (way, rate) in ways.iter().zip(best) {
        println!(
            "  {:<11} {rate:>8.2} episodes/s   {:.3} of in process",
            format!("{way:?}").to_lowercase(),
            rate / best[0]
        );
    }
    println!("  batched / unbatched: {:.3}", best[1] / best[2]);
    if let Some(stop) = stop {
        let _ = stop.send(());
    }
    drop(shared);
    runtime.shutdown_timeout(Duration::from_secs(1));
    Ok(())
}
