//! The distributed commands: `coordinator`, `worker`, `submit`, `status`, `results`,
//! and `run` (an embedded coordinator on a local database plus a local worker pool,
//! through the same gRPC code paths, for one machine and CI).

use flywheel_core::bundle::short;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use coordinator::server::{Config, Coordinator, Tokens, bind, random_hex};
use flywheel_core::results::{render, render_sweep};
use flywheel_core::schedule::ExperimentState;
use flywheel_core::spec::{DemoSource, PolicyRef, Spec};
use proto::v1 as pb;
use worker::remote::WorkerConfig;

use crate::rpc::results;
use crate::rpc::status_err;

/// Where to reach a coordinator, and with which token.
#[derive(Debug, clap::Args)]
pub struct Remote {
    /// Coordinator URL.
    #[arg(long, env = "FLYWHEEL_COORDINATOR", default_value = "http://127.0.0.1:50051")]
    pub(crate) coordinator: String,
    /// Bearer token (a worker token, or an admin token to submit and cancel).
    #[arg(long, env = "FLYWHEEL_TOKEN", hide_env_values = true)]
    pub(crate) token: String,
    /// CA certificate (PEM) that signed an https:// coordinator's certificate.
    #[arg(long, env = "FLYWHEEL_TLS_CA")]
    tls_ca: Option<PathBuf>,
}

/// A coordinator to read from: a remote one, or (without --coordinator) the data
/// directory's database through an embedded one, as `flywheel run` leaves it.
#[derive(Debug, clap::Args)]
pub struct ReadFrom {
    /// Coordinator URL; default: the data directory's database, read locally.
    #[arg(long, env = "FLYWHEEL_COORDINATOR")]
    coordinator: Option<String>,
    /// Bearer token for --coordinator.
    #[arg(long, env = "FLYWHEEL_TOKEN", hide_env_values = true)]
    token: Option<String>,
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
    /// Tokens that may submit and cancel (repeatable, or comma separated); at least 16
    /// bytes each. Prefer --admin-token-file: a command line is visible to every user
    /// of the machine (/proc/PID/cmdline).
    #[arg(long, env = "FLYWHEEL_ADMIN_TOKENS", value_delimiter = ',', hide_env_values = true)]
    admin_token: Vec<String>,
    /// A file of admin tokens, one per line (blank lines and `#` comments skipped).
    #[arg(long)]
    admin_token_file: Option<PathBuf>,
    /// Tokens that may lease and report.
    #[arg(long, env = "FLYWHEEL_WORKER_TOKENS", value_delimiter = ',', hide_env_values = true)]
    worker_token: Vec<String>,
    /// A file of worker tokens, one per line.
    #[arg(long)]
    worker_token_file: Option<PathBuf>,
    /// Seconds a lease lives after the last heartbeat.
    #[arg(long, default_value_t = 30)]
    lease_ttl: u64,
    /// Uploads in progress at once (each is streamed to disk); more are refused and
    /// retried by the workers.
    #[arg(long, default_value_t = 16)]
    max_uploads: usize,
    /// Largest artifact an upload may announce, in bytes.
    #[arg(long, default_value_t = 4 << 30)]
    max_upload_bytes: u64,
    /// Serve TLS with this certificate chain (PEM); needs --tls-key.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The certificate's private key (PEM).
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Also serve Prometheus metrics at ADDR/metrics (unauthenticated) and the dashboard
    /// at ADDR/ (with a token: ?token= once, or a bearer header) over plain HTTP (e.g.
    /// 127.0.0.1:9184): bind it to loopback or a network only its readers reach.
    #[arg(long, value_name = "ADDR")]
    http: Option<String>,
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
    /// For tests of placement: declare N CUDA devices instead of those libtorch sees
    /// (trainings still run on the CPU).
    #[arg(long, value_name = "N", hide = true)]
    declare_gpus: Option<u32>,
    /// Take rollouts and demonstrations only, never trainings or fine-tunes (a laptop
    /// lending its cores to evaluations).
    #[arg(long)]
    rollouts_only: bool,
}

#[derive(Debug, clap::Args)]
pub struct SubmitArgs {
    #[command(flatten)]
    remote: Remote,
    /// Experiment spec (TOML).
    spec: PathBuf,
    /// Only these points of the spec's sweep (0-based, comma separated), as `run`.
    #[arg(long, value_name = "INDICES", value_delimiter = ',')]
    points: Option<Vec<u32>>,
}

#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    #[command(flatten)]
    source: ReadFrom,
    /// Experiment id (or a prefix, or its name); default: list all.
    experiment: Option<String>,
    /// Follow progress until the experiment ends.
    #[arg(long)]
    watch: bool,
}

#[derive(Debug, clap::Args)]
pub struct ResultsArgs {
    #[command(flatten)]
    source: ReadFrom,
    /// Experiment id (or a prefix, or its name).
    experiment: String,
    #[arg(long, default_value = "table", value_parser = ["table", "csv", "json"])]
    format: String,
}

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    #[command(flatten)]
    source: ReadFrom,
    /// Experiment id (or a prefix, or its name).
    experiment: String,
    /// Directory for the figures (SVG and PNG) and the Markdown summary.
    #[arg(long)]
    out: PathBuf,
    /// Joint-motion figures (paper Fig. 2) to draw per arm of round 0.
    #[arg(long, default_value_t = 2)]
    episodes_per_arm: usize,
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
    /// Also write the report (figures and summary) to this directory.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Also serve the metrics and the dashboard over HTTP at ADDR while the run lasts
    /// (e.g. 127.0.0.1:9184); the address printed signs in with this run's token.
    #[arg(long, value_name = "ADDR")]
    http: Option<String>,
    /// Only these points of the spec's sweep (0-based, comma separated), with the ids
    /// they have in the whole sweep: one point run again, or a sweep run in parts.
    #[arg(long, value_name = "INDICES", value_delimiter = ',')]
    points: Option<Vec<u32>>,
}

pub(crate) async fn control(remote: &Remote) -> anyhow::Result<(client::Control, client::Worker)> {
    let channel = client::connect(&remote.coordinator, remote.tls_ca.as_deref(), Duration::from_secs(10))
        .await
        .map_err(anyhow::Error::msg)?;
    let control = client::control(channel.clone(), &remote.token).map_err(anyhow::Error::msg)?;
    let workers = client::worker(channel, &remote.token).map_err(anyhow::Error::msg)?;
    Ok((control, workers))
}

/// A coordinator served in this process on loopback, with a fresh admin token.
pub(crate) struct Embedded {
    coordinator: Coordinator,
    pub(crate) remote: Remote,
    stop: tokio::sync::oneshot::Sender<()>,
    server: tokio::task::JoinHandle<Result<(), coordinator::server::ServeError>>,
    http: Option<Http>,
}

/// The `--http` server (metrics and dashboard) of a coordinator of this process.
pub(crate) struct Http {
    pub(crate) addr: std::net::SocketAddr,
    stop: tokio::sync::oneshot::Sender<()>,
    server: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl Http {
    /// Serves `coordinator`'s metrics and dashboard on `at`.
    pub(crate) async fn start(coordinator: &Coordinator, at: &str) -> anyhow::Result<Http> {
        let (listener, addr) = bind(at).await.with_context(|| format!("--http: cannot listen on {at}"))?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(coordinator.clone().serve_http(listener, async {
            let _ = stopped.await;
        }));
        Ok(Http { addr, stop, server })
    }

    /// Where to point a scraper and a browser (the dashboard signs in with `?token=`).
    pub(crate) fn describe(&self) -> String {
        format!("metrics on http://{0}/metrics, dashboard on http://{0}/ (sign in with ?token=)", self.addr)
    }

    pub(crate) async fn close(self) -> anyhow::Result<()> {
        let _ = self.stop.send(());
        Ok(self.server.await??)
    }
}

impl Embedded {
    /// Opens DATA_DIR's database (to run experiments, or only to read it) and serves
    /// it on `127.0.0.1:0`, and its metrics and dashboard on `http` when given.
    pub(crate) async fn start(
        data_dir: &Path,
        read_only: bool,
        http: Option<&str>,
    ) -> anyhow::Result<Embedded> {
        let token = random_hex(16).context("an admin token for the embedded coordinator")?;
        let db = data_dir.join(coordinator::DB_FILE_NAME);
        let mut config = Config::new(&db, Tokens { worker: vec![], admin: vec![token.clone()] });
        config.read_only = read_only;
        config.metrics = http.is_some();
        let coordinator = Coordinator::open(config).await?;
        let http = match http {
            Some(at) => Some(Http::start(&coordinator, at).await?),
            None => None,
        };
        let (listener, addr) = bind("127.0.0.1:0").await?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(coordinator.clone().serve(listener, async {
            let _ = stopped.await;
        }));
        let remote = Remote { coordinator: format!("http://{addr}"), token, tls_ca: None };
        Ok(Embedded { coordinator, remote, stop, server, http })
    }

    /// A worker of this process for this coordinator.
    pub(crate) fn local_worker(
        &self,
        name: &str,
        slots: usize,
        cache_dir: PathBuf,
        assets: Option<worker::native::AssetsDir>,
    ) -> WorkerConfig {
        WorkerConfig {
            url: self.remote.coordinator.clone(),
            token: self.remote.token.clone(),
            name: name.to_owned(),
            slots,
            cache_dir,
            assets,
            versions: versions(),
            tls_ca: None,
            declared_gpus: None,
            rollouts_only: false,
        }
    }

    /// The dashboard's sign-in address, with this process's admin token.
    pub(crate) fn dashboard_login(&self) -> Option<String> {
        self.http.as_ref().map(|h| format!("http://{}/?token={}", h.addr, self.remote.token))
    }

    pub(crate) async fn close(self) -> anyhow::Result<()> {
        if let Some(http) = self.http {
            http.close().await?;
        }
        let _ = self.stop.send(());
        self.server.await??;
        // The server is done with its handles: wait until the database is let go.
        self.coordinator.close().await;
        Ok(())
    }
}

/// `data_dir` when it holds a database (what commands without --coordinator read).
fn local_db(data_dir: &Path) -> anyhow::Result<&Path> {
    let db = data_dir.join(coordinator::DB_FILE_NAME);
    if !db.is_file() {
        bail!(
            "{}: no database here: give --coordinator URL, or the --data-dir `flywheel run` used",
            db.display()
        );
    }
    Ok(data_dir)
}

/// Connects to the source's coordinator, starting the embedded one when none is named.
pub(crate) async fn open_source(
    source: &ReadFrom,
    data_dir: &Path,
) -> anyhow::Result<(client::Control, client::Worker, Option<Embedded>)> {
    match &source.coordinator {
        Some(url) => {
            let Some(token) = source.token.clone() else {
                bail!("--coordinator {url} needs --token (or FLYWHEEL_TOKEN)");
            };
            let remote = Remote { coordinator: url.clone(), token, tls_ca: source.tls_ca.clone() };
            let (control, workers) = control(&remote).await?;
            Ok((control, workers, None))
        }
        None => {
            let embedded = Embedded::start(local_db(data_dir)?, true, None).await?;
            let (control, workers) = control(&embedded.remote).await?;
            Ok((control, workers, Some(embedded)))
        }
    }
}

pub(crate) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

/// Reads and checks the spec at `path`: its points (one, unless it has a `[sweep]`),
/// and its text (which later errors point into).
pub(crate) fn read_spec(path: &Path) -> anyhow::Result<(Vec<Spec>, String)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("{}: cannot read the spec", path.display()))?;
    Ok((flywheel_core::spec::parse_points(&path.display().to_string(), &text)?, text))
}

/// [`read_spec`], keeping only the sweep's points `wanted` when given (`--points`).
fn read_points(path: &Path, wanted: Option<&[u32]>) -> anyhow::Result<(Vec<Spec>, String)> {
    let (specs, text) = read_spec(path)?;
    match wanted {
        None => Ok((specs, text)),
        Some(wanted) => Ok((
            flywheel_core::spec::select_points(specs, wanted)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?,
            text,
        )),
    }
}

/// What the points name by local path, bundled before anything is sent or opened:
/// (the path as written, its bundle) for each policy and each `[demos] from`.
struct LocalBundles {
    policies: Vec<(String, Vec<u8>)>,
    demos: Vec<(String, Vec<u8>)>,
}

/// The points' local policies and recorded demonstrations, each bundled and checked
/// once ([`local_policies`], [`local_demos`]).
fn local_bundles(
    specs: &[Spec],
    text: &str,
    path: &Path,
    assets: Option<&worker::native::AssetsDir>,
) -> anyhow::Result<LocalBundles> {
    Ok(LocalBundles {
        policies: local_policies(specs, text, path)?,
        demos: local_demos(specs, text, path, assets)?,
    })
}

/// The recorded demonstrations the points' `[demos] from` name by path, each read,
/// checked against the point's task (every episode of it, at least one successful) and
/// bundled once: a directory of MCAP episodes as they are, a LeRobot v3.0 dataset
/// (a directory with `meta/info.json`) converted as `flywheel import` does with its
/// default features.
fn local_demos(
    specs: &[Spec],
    text: &str,
    path: &Path,
    assets: Option<&worker::native::AssetsDir>,
) -> anyhow::Result<Vec<(String, Vec<u8>)>> {
    let base = path.parent().unwrap_or(Path::new("."));
    let mut bundles: Vec<(String, Vec<u8>)> = Vec::new();
    for spec in specs {
        let Some(DemoSource::Path(p)) = spec.demos.as_ref().and_then(|d| d.from.as_ref()) else { continue };
        if bundles.iter().any(|(q, _)| q == p) {
            continue;
        }
        let (line, col) = flywheel_core::spec::demos_from_position(text).unwrap_or((1, 1));
        let at = format!("{}:{line}:{col}: demos.from = {p:?}", path.display());
        let files = demo_files(&base.join(p), &spec.task, assets).with_context(|| at.clone())?;
        bundles.push((p.clone(), flywheel_core::bundle::pack(&files).with_context(|| at.clone())?));
    }
    Ok(bundles)
}

/// The demonstration files of `dir` for `task`: (file name, MCAP bytes), in name order.
fn demo_files(
    dir: &Path,
    task: &str,
    assets: Option<&worker::native::AssetsDir>,
) -> anyhow::Result<Vec<(String, Vec<u8>)>> {
    let mut files = Vec::new();
    let mut successes = 0;
    if dir.join("meta/info.json").is_file() {
        let task = worker::tasks::make_task(task, assets)?;
        for (name, episode) in
            crate::import::read_dataset(dir, task.spec(), &crate::import::Features::LEROBOT)?.episodes
        {
            let mut bytes = std::io::Cursor::new(Vec::new());
            worker::episode_file::write_to(&mut bytes, Path::new(&name), &episode)?;
            successes += usize::from(episode.meta.success);
            files.push((name, bytes.into_inner()));
        }
    } else {
        // Each file read once: parsed to check it, its bytes bundled as they are.
        for (name, file) in crate::train::episode_files(dir)? {
            let bytes = std::fs::read(&file).with_context(|| format!("{}: cannot read", file.display()))?;
            let episode = worker::episode_file::read_from(&bytes, &file)?;
            if episode.meta.task != task {
                bail!("{}: an episode of {}, the spec's task is {task}", file.display(), episode.meta.task);
            }
            successes += usize::from(episode.meta.success);
            files.push((name, bytes));
        }
    }
    if successes == 0 {
        bail!(
            "{}: no successful demonstrations among {} episodes (MCAP files or a LeRobot v3.0 dataset)",
            dir.display(),
            files.len()
        );
    }
    Ok(files)
}

/// The policies the points name by local path, each bundled and loaded once (it must
/// fit the task): (the path as written, its bundle).
fn local_policies(specs: &[Spec], text: &str, path: &Path) -> anyhow::Result<Vec<(String, Vec<u8>)>> {
    let base = path.parent().unwrap_or(Path::new("."));
    let mut bundles: Vec<(String, Vec<u8>)> = Vec::new();
    for spec in specs {
        for (key, policy) in &spec.policies {
            let PolicyRef::Path(p) = policy else { continue };
            if bundles.iter().any(|(q, _)| q == p) {
                continue;
            }
            let dir = base.join(p);
            let (line, col) = flywheel_core::spec::policy_position(text, key).unwrap_or((1, 1));
            let at = format!("{}:{line}:{col}: policies.{key} = {p:?}", path.display());
            let bundle = worker::policy::bundle(&dir).with_context(|| at.clone())?;
            let loaded = worker::policy::Policy::load(&dir).with_context(|| at.clone())?;
            if loaded.meta.task != spec.task {
                bail!("{at} is a policy for {}, the spec's task is {}", loaded.meta.task, spec.task);
            }
            if !loaded.has_distribution() {
                for arm in spec.arms.iter().filter(|a| &a.policy == key) {
                    let needs = if arm.improve.is_some() {
                        "improve"
                    } else if spec.execution.sample {
                        "execution.sample"
                    } else if matches!(arm.strategy, flywheel_core::strategy::Strategy::Rnd { .. }) {
                        "rnd"
                    } else {
                        continue;
                    };
                    bail!("{at} returns actions only, and arm {:?}'s {needs} needs a distribution", arm.name);
                }
            }
            bundles.push((p.clone(), bundle));
        }
    }
    Ok(bundles)
}

/// Asks each policy server the points name what it serves (`Describe`), checks it
/// against the spec (its task; the id the spec gives, if any; a distribution for the
/// arms that sample) and pins its id in every point, so that the experiment's id names
/// the weights and workers refuse a server that changed them.
fn pin_served(specs: &mut [Spec], text: &str, path: &Path) -> anyhow::Result<()> {
    let mut described: Vec<(String, worker::remote::served::Description)> = Vec::new();
    for spec in specs.iter_mut() {
        for (key, policy) in spec.policies.iter_mut() {
            let PolicyRef::Served { url, id, token_env } = policy else { continue };
            let (line, col) = flywheel_core::spec::policy_position(text, key).unwrap_or((1, 1));
            let at = format!("{}:{line}:{col}: policies.{key}", path.display());
            if !described.iter().any(|(u, _)| u == url) {
                let config = worker::remote::served::ServedConfig::with_token_env(token_env.as_deref())
                    .map_err(|e| anyhow::anyhow!("{at}: {e}"))?;
                let served = worker::remote::served::Served::connect(url, config)
                    .map_err(|e| anyhow::anyhow!("{at}: {e}"))?;
                described.push((url.clone(), served.description().clone()));
            }
            let d = &described.iter().find(|(u, _)| u == url).expect("described above").1;
            if d.task != spec.task {
                bail!(
                    "{at}: the server at {url} serves a policy for {}, the spec's task is {}",
                    d.task,
                    spec.task
                );
            }
            if let Some(given) = id.as_ref().filter(|given| **given != d.id) {
                bail!("{at}: the spec says id = {given:?}, the server at {url} serves {:?}", d.id);
            }
            *id = Some(d.id.clone());
        }
        for arm in &spec.arms {
            let Some(PolicyRef::Served { url, .. }) = spec.policies.get(&arm.policy) else { continue };
            let d = &described.iter().find(|(u, _)| u == url).expect("described above").1;
            let samples = spec.execution.sample
                || matches!(arm.strategy, flywheel_core::strategy::Strategy::Rnd { .. });
            if samples && !d.distribution {
                bail!(
                    "{}: arm {:?}: {} needs a policy with a distribution; the server at {url} returns actions only",
                    path.display(),
                    arm.name,
                    if spec.execution.sample { "execution.sample" } else { "rnd" }
                );
            }
        }
    }
    Ok(())
}

/// Uploads the `bundles` ([`local_bundles`]) and names them in every point by their
/// artifact ids instead of their paths.
async fn upload_bundles(
    specs: &mut [Spec],
    bundles: LocalBundles,
    workers: &mut client::Worker,
) -> anyhow::Result<()> {
    for (path, bundle) in bundles.policies {
        let hash = client::upload(workers, bundle).await.map_err(status_err("uploading a policy"))?;
        for policy in specs.iter_mut().flat_map(|s| s.policies.values_mut()) {
            if *policy == PolicyRef::Path(path.clone()) {
                *policy = PolicyRef::Artifact(hash.clone());
            }
        }
    }
    for (path, bundle) in bundles.demos {
        let hash = client::upload(workers, bundle).await.map_err(status_err("uploading demonstrations"))?;
        for from in specs.iter_mut().filter_map(|s| s.demos.as_mut()?.from.as_mut()) {
            if *from == DemoSource::Path(path.clone()) {
                *from = DemoSource::Artifact(hash.clone());
            }
        }
    }
    Ok(())
}

pub(crate) async fn submit(
    control: &mut client::Control,
    spec: &Spec,
    origin: &Path,
) -> anyhow::Result<(String, bool)> {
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

/// Follows an experiment's status stream, drawing progress, until it ends.
pub(crate) async fn watch(control: &mut client::Control, id: &str, quiet: bool) -> anyhow::Result<String> {
    let mut stream = control
        .status(pb::StatusRequest { experiment_id: id.to_owned(), follow: true })
        .await
        .map_err(status_err("status"))?
        .into_inner();
    let mut bars = (!quiet).then(|| crate::progress::Bars::new(std::io::stderr().is_terminal()));
    let mut state = String::new();
    while let Some(s) = stream.message().await.map_err(status_err("status"))? {
        state = s.experiment.as_ref().map(|e| e.state.clone()).unwrap_or_default();
        if let Some(bars) = bars.as_mut() {
            bars.update(&s);
        }
    }
    if let Some(bars) = bars {
        bars.finish();
    }
    Ok(state)
}

/// What a worker does on a first signal, `flywheel worker`'s and `flywheel run`'s.
const STOPPING: &str = "finishing the episodes under way (trainings stop at the next epoch), giving back the \
                        rest; a second signal stops now";

/// SIGINT and SIGTERM (systemd stop, pod deletion, scancel, `kill`) as one source:
/// the first asks a process to stop gracefully, the next to stop now. Made before the
/// work starts, so that no signal between two waits is missed.
pub(crate) struct Interrupts {
    term: Option<tokio::signal::unix::Signal>,
}

impl Interrupts {
    pub(crate) fn new() -> Interrupts {
        Interrupts { term: tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok() }
    }

    /// The next SIGINT or SIGTERM.
    pub(crate) async fn next(&mut self) {
        let term = async {
            match self.term.as_mut() {
                Some(t) => {
                    t.recv().await;
                }
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            () = term => {}
        }
    }
}

pub fn coordinator(args: &CoordinatorArgs, data_dir: &Path) -> anyhow::Result<()> {
    let db = args.db.clone().unwrap_or_else(|| data_dir.join(coordinator::DB_FILE_NAME));
    let with_file = |given: &[String], file: &Option<PathBuf>| -> anyhow::Result<Vec<String>> {
        let mut tokens = given.to_vec();
        if let Some(path) = file {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            tokens.extend(token_lines(&text));
        }
        Ok(tokens)
    };
    let tokens = Tokens {
        worker: with_file(&args.worker_token, &args.worker_token_file)?,
        admin: with_file(&args.admin_token, &args.admin_token_file)?,
    };
    let mut config = Config::new(&db, tokens);
    config.lease_ttl = Duration::from_secs(args.lease_ttl.max(1));
    config.heartbeat = config.lease_ttl / 6;
    config.tls = args.tls_cert.clone().zip(args.tls_key.clone());
    config.max_uploads = args.max_uploads.max(1);
    config.max_upload_bytes = args.max_upload_bytes;
    config.metrics = args.http.is_some();
    runtime()?.block_on(async {
        let coordinator = Coordinator::open(config).await?;
        let (listener, addr) =
            bind(&args.listen).await.with_context(|| format!("cannot listen on {}", args.listen))?;
        eprintln!("coordinator: listening on {addr}, database {}", db.display());
        let http = match &args.http {
            Some(at) => {
                let http = Http::start(&coordinator, at).await?;
                eprintln!("coordinator: {}", http.describe());
                Some(http)
            }
            None => None,
        };
        // SIGTERM (systemd stop, pod deletion, scancel) and SIGINT drain the same way:
        // no new calls, those under way are answered for up to DRAIN (a `status
        // --watch` stream would hold the exit forever), then every queued write is
        // committed and the process exits 0.
        const DRAIN: Duration = Duration::from_secs(10);
        let (signalled, drain) = tokio::sync::oneshot::channel::<()>();
        let mut interrupts = Interrupts::new();
        let shutdown = async move {
            interrupts.next().await;
            eprintln!("coordinator: stopping: answering the calls under way, then committing what is queued");
            let _ = signalled.send(());
        };
        let serve = coordinator.clone().serve(listener, shutdown);
        tokio::select! {
            served = serve => served?,
            () = async {
                let _ = drain.await;
                tokio::time::sleep(DRAIN).await;
            } => eprintln!("coordinator: calls still open after {} s (status streams): closing them", DRAIN.as_secs()),
        }
        if let Some(http) = http {
            http.close().await.context("the metrics and dashboard server")?;
        }
        // The queue is committed first; a connection cut at DRAIN may still hold a
        // handle, and then exiting lets go of the database all the same.
        let _ = tokio::time::timeout(DRAIN, coordinator.close()).await;
        eprintln!("coordinator: stopped; every acknowledged report is in {}", db.display());
        anyhow::Ok(())
    })
}

/// The tokens of a token file: one per line, surrounding whitespace trimmed, blank lines
/// and `#` comments skipped.
fn token_lines(text: &str) -> impl Iterator<Item = String> + '_ {
    text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(str::to_owned)
}

fn versions() -> (String, String, String) {
    (
        crate::VERSION.to_owned(),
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
        declared_gpus: args.declare_gpus,
        rollouts_only: args.rollouts_only,
    };
    let stop = Arc::new(AtomicBool::new(false));
    runtime()?.block_on(async {
        let flag = Arc::clone(&stop);
        let mut interrupts = Interrupts::new();
        tokio::spawn(async move {
            interrupts.next().await;
            eprintln!("worker: stopping: {STOPPING}");
            flag.store(true, Ordering::Relaxed);
            interrupts.next().await;
            eprintln!("worker: stopping now: the leases of unfinished jobs expire");
            std::process::exit(130);
        });
        eprintln!("worker: {}, coordinator {}", worker::remote::capabilities(&config), config.url);
        let stats = worker::remote::run(config, stop).await.map_err(anyhow::Error::msg)?;
        eprintln!(
            "worker: {} jobs, {} episodes recorded, {} duplicates, {} jobs given back",
            stats.jobs, stats.episodes, stats.duplicates, stats.released
        );
        anyhow::Ok(())
    })
}

pub fn submit_cmd(args: &SubmitArgs) -> anyhow::Result<()> {
    let (mut specs, text) = read_points(&args.spec, args.points.as_deref())?;
    let bundles = local_bundles(&specs, &text, &args.spec, None)?;
    pin_served(&mut specs, &text, &args.spec)?;
    runtime()?.block_on(async {
        let (mut control, mut workers) = control(&args.remote).await?;
        upload_bundles(&mut specs, bundles, &mut workers).await?;
        // A sweep's points: one experiment each, one id a line.
        for spec in &specs {
            let (id, created) = submit(&mut control, spec, &args.spec).await?;
            println!("{id}");
            if !created {
                eprintln!("submit: the same spec was submitted before: experiment {id} ({})", spec.name);
            }
        }
        anyhow::Ok(())
    })
}

pub fn status(args: &StatusArgs, data_dir: &Path) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let (mut control, _, embedded) = open_source(&args.source, data_dir).await?;
        match &args.experiment {
            None => {
                let list = control
                    .list_experiments(pb::ListRequest {})
                    .await
                    .map_err(status_err("list"))?
                    .into_inner();
                for e in list.experiments {
                    println!(
                        "{}  {:<9}  {}/{} episodes  {}{}",
                        short(&e.experiment_id),
                        e.state,
                        e.trials_done,
                        e.trials_total,
                        e.name,
                        if e.error.is_empty() { String::new() } else { format!("  ({})", e.error) }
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
                    println!("{}", crate::progress::summary(&s));
                }
            }
        }
        if let Some(e) = embedded {
            e.close().await?;
        }
        anyhow::Ok(())
    })
}

pub fn results_cmd(args: &ResultsArgs, data_dir: &Path) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let (mut control, _, embedded) = open_source(&args.source, data_dir).await?;
        let text = match results(&mut control, &args.experiment).await {
            Ok(r) => render(&r, &args.format).map_err(anyhow::Error::msg)?,
            // Not an experiment: the points of a sweep of that name, as one table.
            Err(e) => match sweep_results(&mut control, &args.experiment).await? {
                Some(points) => render_sweep(&points, &args.format).map_err(anyhow::Error::msg)?,
                None => return Err(e),
            },
        };
        print!("{text}");
        if let Some(e) = embedded {
            e.close().await?;
        }
        anyhow::Ok(())
    })
}

/// The results of every point of the sweep named `name`, in point order; `None` when
/// no experiment is a point of it.
pub(crate) async fn sweep_results(
    control: &mut client::Control,
    name: &str,
) -> anyhow::Result<Option<Vec<flywheel_core::results::Results>>> {
    let list = control.list_experiments(pb::ListRequest {}).await.map_err(status_err("list"))?.into_inner();
    let prefix = format!("{name}-p");
    let mut points = Vec::new();
    for e in list.experiments {
        let is_point = e
            .name
            .strip_prefix(&prefix)
            .is_some_and(|i| !i.is_empty() && i.bytes().all(|b| b.is_ascii_digit()));
        if !is_point {
            continue;
        }
        let r = results(control, &e.experiment_id).await?;
        if r.sweep.as_ref().is_some_and(|s| s.sweep == name) {
            points.push(r);
        }
    }
    points.sort_by_key(|r| r.sweep.as_ref().map(|s| s.index));
    Ok((!points.is_empty()).then_some(points))
}

pub fn report_cmd(args: &ReportArgs, data_dir: &Path) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let (mut control, mut workers, embedded) = open_source(&args.source, data_dir).await?;
        let r = results(&mut control, &args.experiment).await?;
        let kept = crate::rpc::episodes(&mut control, &r.experiment_id, true).await?;
        let files = crate::report::write(&mut workers, &r, &kept, &args.out, args.episodes_per_arm).await?;
        for f in files {
            println!("{}", f.display());
        }
        if let Some(e) = embedded {
            e.close().await?;
        }
        anyhow::Ok(())
    })
}

/// Follows `ids` to their end, each experiment then its `[confirm]` confirmation (which
/// the coordinator submits as the experiment's last stage), while a worker of this
/// process runs their jobs; returns their states. A first signal finishes what the
/// worker is doing, gives the rest back, closes the database and exits 130 (the same
/// command resumes); a second exits at once.
async fn locally(
    embedded: Embedded,
    worker_config: WorkerConfig,
    control: &mut client::Control,
    ids: &[String],
    who: &str,
) -> anyhow::Result<(Embedded, Vec<String>, worker::remote::WorkerStats)> {
    let stop = Arc::new(AtomicBool::new(false));
    let mut interrupts = Interrupts::new();
    let worker = tokio::spawn(worker::remote::run(worker_config, Arc::clone(&stop)));
    let follow = async {
        let mut states = Vec::new();
        for id in ids {
            let mut state = watch(control, id, false).await?;
            if state == ExperimentState::Done.as_str() {
                for c in results(control, id).await?.confirmations {
                    if c.state == ExperimentState::Running.as_str() {
                        eprintln!(
                            "{who}: confirming {} on {} fresh trials per policy (experiment {})",
                            short(id),
                            c.trials,
                            short(&c.experiment_id)
                        );
                        let ended = watch(control, &c.experiment_id, false).await?;
                        if ended != ExperimentState::Done.as_str() {
                            state = format!("done, its confirmation {} {ended}", short(&c.experiment_id));
                        }
                    }
                }
            }
            states.push(state);
        }
        anyhow::Ok(states)
    };
    let states = tokio::select! {
        states = follow => Some(states?),
        () = interrupts.next() => None,
    };
    stop.store(true, Ordering::Relaxed);
    if states.is_none() {
        eprintln!("{who}: stopping: {STOPPING}");
        let who = who.to_owned();
        tokio::spawn(async move {
            interrupts.next().await;
            eprintln!("{who}: stopping now: the unfinished jobs run again on the next run");
            std::process::exit(130);
        });
    }
    let stats = worker.await?.map_err(anyhow::Error::msg)?;
    let Some(states) = states else {
        // Stopped before the end: what the worker was doing is finished and recorded,
        // its other jobs given back; the database closed, the same command resumes.
        embedded.close().await?;
        eprintln!(
            "{who}: stopped after {} episodes and {} training jobs this run; the same command resumes",
            stats.episodes, stats.outputs
        );
        std::process::exit(130);
    };
    Ok((embedded, states, stats))
}

#[derive(Debug, clap::Args)]
pub struct ConfirmArgs {
    #[command(flatten)]
    source: ReadFrom,
    /// Experiment id (or a prefix, or its name).
    experiment: String,
    /// Fresh trials per policy; default: the spec's `[confirm] trials`, else its `trials`.
    #[arg(long)]
    trials: Option<u32>,
    /// Simulations in parallel, on the data directory's database (with --coordinator,
    /// the cluster's workers run it); default: one per CPU thread.
    #[arg(long)]
    slots: Option<usize>,
    #[arg(long, default_value = "table", value_parser = ["table", "csv", "json"])]
    format: String,
}

/// `flywheel confirm`: an ended experiment's policies run again on fresh trials (the
/// database's next confirmation seed) as an experiment of their own, then the
/// experiment's table with each claim beside its confirmation. On the data directory's
/// database a local worker runs it; with --coordinator the cluster's workers do, and
/// this follows it.
pub fn confirm_cmd(args: &ConfirmArgs, data_dir: &Path, assets: Option<&Path>) -> anyhow::Result<()> {
    let assets = crate::explicit_assets(assets)?;
    runtime()?.block_on(async {
        // On the data directory's database the confirmation runs here, else on the
        // cluster's workers.
        let embedded = match &args.source.coordinator {
            Some(_) => None,
            None => Some(Embedded::start(local_db(data_dir)?, false, None).await?),
        };
        let mut control = match &embedded {
            Some(e) => control(&e.remote).await?.0,
            None => open_source(&args.source, data_dir).await?.0,
        };
        let c = control
            .confirm(pb::ConfirmRequest {
                experiment_id: args.experiment.clone(),
                trials: args.trials.unwrap_or(0),
            })
            .await
            .map_err(status_err("confirm"))?
            .into_inner();
        eprintln!(
            "confirm: experiment {} ({}), confirmation {} on seed {:#x}",
            short(&c.experiment_id),
            if c.created { "new" } else { "submitted before" },
            c.index,
            c.seed
        );
        let ids = std::slice::from_ref(&c.experiment_id);
        let (embedded, state) = match embedded {
            Some(embedded) => {
                let slots = args.slots.unwrap_or_else(crate::default_threads);
                let worker_config =
                    embedded.local_worker("local", slots, data_dir.join("worker-cache"), assets);
                let (embedded, states, _) =
                    locally(embedded, worker_config, &mut control, ids, "confirm").await?;
                (Some(embedded), states.into_iter().next().unwrap_or_default())
            }
            None => (None, watch(&mut control, &c.experiment_id, false).await?),
        };
        if state != ExperimentState::Done.as_str() {
            bail!("confirmation {} ended {state}: `flywheel status` shows why", short(&c.experiment_id));
        }
        let r = results(&mut control, &args.experiment).await?;
        print!("{}", render(&r, &args.format).map_err(anyhow::Error::msg)?);
        if let Some(e) = embedded {
            e.close().await?;
        }
        anyhow::Ok(())
    })
}

/// `flywheel run`: the embedded coordinator on DATA_DIR/flywheel.db, listening on
/// loopback with a fresh token, and a local worker with `--slots` slots, through the
/// same gRPC paths as a cluster. Every stage of the spec's pipeline runs here; a
/// sweep's points are submitted together (they share identical stages) and followed in
/// order. Re-running the same spec resumes it: finished stages and trials are kept,
/// the rest run.
pub fn run(args: &RunArgs, data_dir: &Path, assets: Option<&Path>) -> anyhow::Result<()> {
    let slots = args.slots.unwrap_or_else(crate::default_threads);
    let assets = crate::explicit_assets(assets)?;
    // A spec that does not parse, or names a policy or demonstrations that do not
    // load, touches no database.
    let (mut specs, text) = read_points(&args.spec, args.points.as_deref())?;
    let bundles = local_bundles(&specs, &text, &args.spec, assets.as_ref())?;
    pin_served(&mut specs, &text, &args.spec)?;
    runtime()?.block_on(async {
        let embedded = Embedded::start(data_dir, false, args.http.as_deref()).await?;
        if let Some(login) = embedded.dashboard_login() {
            eprintln!("run: dashboard on {login} (metrics on /metrics)");
        }
        let (mut control, mut workers) = control(&embedded.remote).await?;
        upload_bundles(&mut specs, bundles, &mut workers).await?;
        let started = Instant::now();
        let mut ids = Vec::new();
        for spec in &specs {
            let (id, created) = submit(&mut control, spec, &args.spec).await?;
            let stages = spec.stages();
            eprintln!(
                "run: experiment {} ({}{}), {} stages: {} arms x {} trials{}, {slots} slots, database {}",
                short(&id),
                if created { "new" } else { "resumed" },
                spec.sweep.as_ref().map_or(String::new(), |p| format!(
                    ", sweep point {} of {}: {}",
                    p.index,
                    p.points,
                    p.describe()
                )),
                stages.len(),
                spec.arms.len(),
                spec.trials,
                match &spec.rounds {
                    Some(r) => format!(", {} rounds of {} rollouts", r.count, r.rollouts),
                    None => String::new(),
                },
                embedded.coordinator.db().path().display()
            );
            ids.push(id);
        }
        let worker_config = embedded.local_worker("local", slots, data_dir.join("worker-cache"), assets);
        let (embedded, states, stats) = locally(embedded, worker_config, &mut control, &ids, "run").await?;
        let mut all = Vec::new();
        for id in &ids {
            let r = results(&mut control, id).await?;
            if let Some(dir) = &args.report {
                // A sweep's reports go to one folder per point.
                let dir = match &r.sweep {
                    Some(point) => dir.join(format!("p{}", point.index)),
                    None => dir.clone(),
                };
                let kept = crate::rpc::episodes(&mut control, &r.experiment_id, true).await?;
                let files = crate::report::write(&mut workers, &r, &kept, &dir, 2).await?;
                eprintln!("run: report in {} ({} files)", dir.display(), files.len());
            }
            all.push(r);
        }
        match all.as_slice() {
            [one] if one.sweep.is_none() => {
                print!("{}", render(one, &args.format).map_err(anyhow::Error::msg)?)
            }
            points => print!("{}", render_sweep(points, &args.format).map_err(anyhow::Error::msg)?),
        }
        embedded.close().await?;
        let episodes: u64 = all.iter().flat_map(|r| &r.rows).map(|row| row.summary.episodes).sum();
        let seconds = started.elapsed().as_secs_f64();
        let done = ExperimentState::Done.as_str();
        // The first point that did not end done, else done.
        let state = states.iter().map(String::as_str).find(|s| *s != done).unwrap_or(done);
        eprintln!(
            "run: {state}: {} episodes and {} training jobs this run in {seconds:.1} s ({:.2} episodes/s); \
             {episodes} evaluation episodes recorded in all",
            stats.episodes,
            stats.outputs,
            stats.episodes as f64 / seconds
        );
        for (id, state) in ids.iter().zip(&states) {
            if state != ExperimentState::Done.as_str() {
                bail!(
                    "experiment {id} ended {state}: `flywheel status {}` shows which stage failed",
                    short(id)
                );
            }
        }
        anyhow::Ok(())
    })
}
