//! The distributed commands: `coordinator`, `worker`, `submit`, `status`, `results`,
//! and `run` (an embedded coordinator on a local database plus a local worker pool,
//! through the same gRPC code paths, for one machine and CI).

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use coordinator::results::{Results, render};
use coordinator::server::{Config, Coordinator, Tokens, bind, random_hex};
use flywheel_core::spec::{PolicyRef, Spec};
use proto::v1 as pb;
use proto::v1::control_client::ControlClient;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use worker::remote::{Auth, WorkerConfig};

/// Where to reach a coordinator, and with which token.
#[derive(Debug, clap::Args)]
pub struct Remote {
    /// Coordinator URL.
    #[arg(long, env = "FLYWHEEL_COORDINATOR", default_value = "http://127.0.0.1:50051")]
    coordinator: String,
    /// Bearer token (a worker token, or an admin token to submit and cancel).
    #[arg(long, env = "FLYWHEEL_TOKEN", hide_env_values = true)]
    token: String,
    /// CA certificate (PEM) that signed an https:// coordinator's certificate.
    #[arg(long, env = "FLYWHEEL_TLS_CA")]
    tls_ca: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct CoordinatorArgs {
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: String,
    /// Database file; default: DATA_DIR/flywheel.db (artifacts go next to it).
    #[arg(long)]
    db: Option<PathBuf>,
    /// Tokens that may submit and cancel (repeatable, or comma separated).
    #[arg(
        long,
        env = "FLYWHEEL_ADMIN_TOKENS",
        value_delimiter = ',',
        hide_env_values = true,
        required = true
    )]
    admin_token: Vec<String>,
    /// Tokens that may lease and report.
    #[arg(long, env = "FLYWHEEL_WORKER_TOKENS", value_delimiter = ',', hide_env_values = true)]
    worker_token: Vec<String>,
    /// Seconds a lease lives after the last heartbeat.
    #[arg(long, default_value_t = 30)]
    lease_ttl: u64,
    /// Serve TLS with this certificate chain (PEM); needs --tls-key.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The certificate's private key (PEM).
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct WorkerArgs {
    #[command(flatten)]
    remote: Remote,
    /// Simulations in parallel; default: one per CPU thread.
    #[arg(long)]
    slots: Option<usize>,
    /// Name shown by the coordinator; default: the host name.
    #[arg(long)]
    name: Option<String>,
    /// Policy cache; default: DATA_DIR/worker-cache.
    #[arg(long)]
    cache: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct SubmitArgs {
    #[command(flatten)]
    remote: Remote,
    /// Experiment spec (TOML).
    spec: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    #[command(flatten)]
    remote: Remote,
    /// Experiment id (or a prefix, or its name); default: list all.
    experiment: Option<String>,
    /// Follow progress until the experiment ends.
    #[arg(long)]
    watch: bool,
}

#[derive(Debug, clap::Args)]
pub struct ResultsArgs {
    #[command(flatten)]
    remote: Remote,
    experiment: String,
    #[arg(long, default_value = "table", value_parser = ["table", "csv", "json"])]
    format: String,
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Experiment spec (TOML).
    spec: PathBuf,
    /// Simulations in parallel; default: one per CPU thread.
    #[arg(long)]
    slots: Option<usize>,
    #[arg(long, default_value = "table", value_parser = ["table", "csv", "json"])]
    format: String,
}

type Control = ControlClient<InterceptedService<Channel, Auth>>;

async fn control(remote: &Remote) -> anyhow::Result<(Control, worker::remote::Client)> {
    let channel =
        worker::remote::connect(&remote.coordinator, remote.tls_ca.as_deref(), Duration::from_secs(10))
            .await
            .map_err(anyhow::Error::msg)?;
    let auth = Auth::new(&remote.token).map_err(anyhow::Error::msg)?;
    let control = ControlClient::with_interceptor(channel.clone(), auth);
    let workers = worker::remote::client(channel, &remote.token).map_err(anyhow::Error::msg)?;
    Ok((control, workers))
}

fn status_err(what: &str) -> impl FnOnce(tonic::Status) -> anyhow::Error + '_ {
    move |s| anyhow::anyhow!("{what}: {} ({:?})", s.message(), s.code())
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

/// Reads and validates a spec file, uploads its policies (bundles, by hash) and
/// returns the spec as the coordinator takes it.
async fn prepare_spec(path: &Path, workers: &mut worker::remote::Client) -> anyhow::Result<Spec> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("{}: cannot read the spec", path.display()))?;
    let mut spec = flywheel_core::spec::parse(&path.display().to_string(), &text)?;
    let base = path.parent().unwrap_or(Path::new("."));
    for (key, policy) in spec.policies.iter_mut() {
        if let PolicyRef::Path(p) = policy {
            let dir = base.join(&*p);
            let bundle = worker::policy::bundle(&dir)
                .with_context(|| format!("{}: policies.{key} = {p:?}", path.display()))?;
            // Check it loads and fits the task before anyone runs it.
            let loaded = worker::policy::Policy::load(&dir)?;
            if loaded.meta.task != spec.task {
                bail!(
                    "{}: policies.{key} = {p:?} is a policy for {}, the spec's task is {}",
                    path.display(),
                    loaded.meta.task,
                    spec.task
                );
            }
            let hash =
                worker::remote::upload(workers, bundle).await.map_err(status_err("uploading a policy"))?;
            *policy = PolicyRef::Artifact(hash);
        }
    }
    Ok(spec)
}

async fn submit(control: &mut Control, spec: &Spec, origin: &Path) -> anyhow::Result<(String, bool)> {
    let reply = control
        .submit(pb::SubmitRequest {
            spec_json: serde_json::to_string(spec)?,
            origin: origin.display().to_string(),
        })
        .await
        .map_err(status_err("submit"))?
        .into_inner();
    Ok((reply.experiment_id, reply.created))
}

async fn results(control: &mut Control, id: &str) -> anyhow::Result<Results> {
    let reply = control
        .results(pb::ResultsRequest { experiment_id: id.to_owned() })
        .await
        .map_err(status_err("results"))?;
    Ok(serde_json::from_str(&reply.into_inner().results_json)?)
}

fn progress_line(s: &pb::StatusReply, started: Instant) -> String {
    let e = s.experiment.clone().unwrap_or_default();
    let arms: Vec<String> = s.arms.iter().map(|a| format!("{} {}/{}", a.name, a.done, a.total)).collect();
    let elapsed = started.elapsed().as_secs_f64().max(1e-3);
    let rate = e.trials_done as f64 / elapsed;
    let eta = if rate > 0.0 { (e.trials_total - e.trials_done) as f64 / rate } else { f64::NAN };
    format!(
        "{} {}: {}/{} trials ({}), {rate:.1} episodes/s, ETA {eta:.0} s",
        e.name,
        e.state,
        e.trials_done,
        e.trials_total,
        arms.join(", ")
    )
}

/// Follows an experiment's status stream, printing progress, until it ends.
async fn watch(control: &mut Control, id: &str, quiet: bool) -> anyhow::Result<String> {
    let mut stream = control
        .status(pb::StatusRequest { experiment_id: id.to_owned(), follow: true })
        .await
        .map_err(status_err("status"))?
        .into_inner();
    let tty = std::io::stderr().is_terminal();
    let started = Instant::now();
    let mut state = String::new();
    while let Some(s) = stream.message().await.map_err(status_err("status"))? {
        state = s.experiment.as_ref().map(|e| e.state.clone()).unwrap_or_default();
        if !quiet {
            if tty {
                eprint!("\r{}   ", progress_line(&s, started));
            } else if state != "running" {
                eprintln!("{}", progress_line(&s, started));
            }
        }
    }
    if tty && !quiet {
        eprintln!();
    }
    Ok(state)
}

pub fn coordinator(args: &CoordinatorArgs, data_dir: &Path) -> anyhow::Result<()> {
    let db = args.db.clone().unwrap_or_else(|| data_dir.join(coordinator::DB_FILE_NAME));
    let tokens = Tokens { worker: args.worker_token.clone(), admin: args.admin_token.clone() };
    let mut config = Config::new(&db, tokens);
    config.lease_ttl = Duration::from_secs(args.lease_ttl.max(1));
    config.heartbeat = config.lease_ttl / 6;
    config.tls = args.tls_cert.clone().zip(args.tls_key.clone());
    runtime()?.block_on(async {
        let coordinator = Coordinator::open(config).await?;
        let (listener, addr) =
            bind(&args.listen).await.with_context(|| format!("cannot listen on {}", args.listen))?;
        eprintln!("coordinator: listening on {addr}, database {}", db.display());
        let shutdown = async {
            let _ = tokio::signal::ctrl_c().await;
            eprintln!("coordinator: stopping");
        };
        coordinator.serve(listener, shutdown).await?;
        anyhow::Ok(())
    })
}

fn versions() -> (String, String, String) {
    (
        env!("CARGO_PKG_VERSION").to_owned(),
        worker::native::mujoco_version().to_owned(),
        worker::native::libtorch_version().unwrap_or_else(|_| "unknown".into()),
    )
}

fn host_name() -> String {
    std::fs::read_to_string("/etc/hostname").map(|s| s.trim().to_owned()).unwrap_or_else(|_| "worker".into())
}

pub fn worker(args: &WorkerArgs, data_dir: &Path, assets: Option<&Path>) -> anyhow::Result<()> {
    let config = WorkerConfig {
        url: args.remote.coordinator.clone(),
        token: args.remote.token.clone(),
        name: args.name.clone().unwrap_or_else(host_name),
        slots: args.slots.unwrap_or_else(crate::default_threads),
        cache_dir: args.cache.clone().unwrap_or_else(|| data_dir.join("worker-cache")),
        assets: crate::explicit_assets(assets)?,
        versions: versions(),
        tls_ca: args.remote.tls_ca.clone(),
    };
    let stop = Arc::new(AtomicBool::new(false));
    runtime()?.block_on(async {
        let flag = Arc::clone(&stop);
        tokio::spawn(async move {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending().await } } => {}
            }
            eprintln!("worker: stopping: finishing the episodes under way, giving back the rest");
            flag.store(true, Ordering::Relaxed);
        });
        eprintln!("worker: {} slots, coordinator {}", config.slots, config.url);
        let stats = worker::remote::run(config, stop).await.map_err(anyhow::Error::msg)?;
        eprintln!(
            "worker: {} jobs, {} episodes recorded, {} duplicates, {} jobs given back",
            stats.jobs, stats.episodes, stats.duplicates, stats.released
        );
        anyhow::Ok(())
    })
}

pub fn submit_cmd(args: &SubmitArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let (mut control, mut workers) = control(&args.remote).await?;
        let spec = prepare_spec(&args.spec, &mut workers).await?;
        let (id, created) = submit(&mut control, &spec, &args.spec).await?;
        println!("{id}");
        if !created {
            eprintln!("submit: the same spec was submitted before: experiment {id}");
        }
        anyhow::Ok(())
    })
}

pub fn status(args: &StatusArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let (mut control, _) = control(&args.remote).await?;
        match &args.experiment {
            None => {
                let list = control
                    .list_experiments(pb::ListRequest {})
                    .await
                    .map_err(status_err("list"))?
                    .into_inner();
                for e in list.experiments {
                    println!(
                        "{}  {:<9}  {}/{} trials  {}",
                        &e.experiment_id[..12],
                        e.state,
                        e.trials_done,
                        e.trials_total,
                        e.name
                    );
                }
            }
            Some(id) if args.watch => {
                watch(&mut control, id, false).await?;
            }
            Some(id) => {
                let mut stream = control
                    .status(pb::StatusRequest { experiment_id: id.clone(), follow: false })
                    .await
                    .map_err(status_err("status"))?
                    .into_inner();
                if let Some(s) = stream.message().await.map_err(status_err("status"))? {
                    println!("{}", progress_line(&s, Instant::now()));
                }
            }
        }
        anyhow::Ok(())
    })
}

pub fn results_cmd(args: &ResultsArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let (mut control, _) = control(&args.remote).await?;
        let r = results(&mut control, &args.experiment).await?;
        print!("{}", render(&r, &args.format).map_err(anyhow::Error::msg)?);
        anyhow::Ok(())
    })
}

/// `flywheel run`: the embedded coordinator on DATA_DIR/flywheel.db, listening on
/// loopback with fresh tokens, and a local worker with `--slots` slots. Re-running
/// the same spec resumes it: finished trials are kept, the rest run.
pub fn run(args: &RunArgs, data_dir: &Path, assets: Option<&Path>) -> anyhow::Result<()> {
    let token = random_hex(16);
    let db = data_dir.join(coordinator::DB_FILE_NAME);
    let config = Config::new(&db, Tokens { worker: vec![], admin: vec![token.clone()] });
    let slots = args.slots.unwrap_or_else(crate::default_threads);
    let assets = crate::explicit_assets(assets)?;
    runtime()?.block_on(async {
        let coordinator = Coordinator::open(config).await?;
        let (listener, addr) = bind("127.0.0.1:0").await?;
        let (stop_server, server_stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(coordinator.clone().serve(listener, async {
            let _ = server_stopped.await;
        }));
        let url = format!("http://{addr}");
        let remote = Remote { coordinator: url.clone(), token: token.clone(), tls_ca: None };
        let (mut control, mut workers) = control(&remote).await?;
        let spec = prepare_spec(&args.spec, &mut workers).await?;
        let started = Instant::now();
        let (id, created) = submit(&mut control, &spec, &args.spec).await?;
        eprintln!(
            "run: experiment {} ({}), {} arms x {} trials, {slots} slots, database {}",
            &id[..12],
            if created { "new" } else { "resumed" },
            spec.arms.len(),
            spec.trials,
            db.display()
        );
        let stop = Arc::new(AtomicBool::new(false));
        let worker_config = WorkerConfig {
            url,
            token,
            name: "local".into(),
            slots,
            cache_dir: data_dir.join("worker-cache"),
            assets,
            versions: versions(),
            tls_ca: None,
        };
        let worker = tokio::spawn(worker::remote::run(worker_config, Arc::clone(&stop)));
        let state = watch(&mut control, &id, false).await?;
        stop.store(true, Ordering::Relaxed);
        let stats = worker.await?.map_err(anyhow::Error::msg)?;
        let r = results(&mut control, &id).await?;
        let _ = stop_server.send(());
        server.await??;
        let episodes: u64 = r.rows.iter().map(|row| row.summary.episodes).sum();
        print!("{}", render(&r, &args.format).map_err(anyhow::Error::msg)?);
        let seconds = started.elapsed().as_secs_f64();
        eprintln!(
            "run: {state}: {} episodes this run in {seconds:.1} s ({:.1} episodes/s); {episodes} recorded in all",
            stats.episodes,
            stats.episodes as f64 / seconds
        );
        if state != "done" {
            bail!("experiment {id} ended {state}");
        }
        anyhow::Ok(())
    })
}
