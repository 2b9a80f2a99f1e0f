//! Policies served over the policy service: the real `PolicyServer` (what `flywheel
//! serve-policy` runs) and hand-written servers that misbehave, on 127.0.0.1:0,
//! queried by the real client from simulation threads running real MuJoCo rollouts.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use flywheel_core::episode::{EndReason, Episode};
use flywheel_core::strategy::parse;
use proto::policy::v1 as pb;
use proto::policy::v1::policy_service_server::PolicyService;
use tokio::sync::oneshot;
use tonic::{Request, Response, Status};
use worker::policy::Policy;
use worker::remote::policy_server::PolicyServer;
use worker::remote::served::{Served, ServedConfig};
use worker::rollout::{RolloutConfig, rollout};
use worker::tasks::make_task;

use crate::support::assert_same_episode;

fn shipped_policy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policies/peg-slot-bc")
}

fn config(strategy: &str, max_steps: usize) -> RolloutConfig {
    RolloutConfig {
        max_steps: Some(max_steps),
        strategy: parse(strategy).unwrap(),
        ..RolloutConfig::open_loop(20)
    }
}

fn episode(policy: &Policy, seed: u64, config: &RolloutConfig) -> worker::Result<Episode> {
    let mut task = make_task("peg-slot", None).unwrap();
    rollout(task.as_mut(), policy, seed, config)
}

/// A server on `addr` (port 0: any), stopped by the sender it returns.
async fn serve<S: PolicyService>(
    service: S,
    addr: &str,
) -> (String, oneshot::Sender<()>, tokio::task::JoinHandle<()>) {
    let (listener, addr) = coordinator::server::bind(addr).await.unwrap();
    let (stop, stopped) = oneshot::channel::<()>();
    let server = tokio::spawn(async move {
        worker::remote::policy_server::serve(service, listener, async {
            let _ = stopped.await;
        })
        .await
        .unwrap();
    });
    (format!("http://{addr}"), stop, server)
}

/// The shipped policy behind the real server, on `addr`.
async fn serve_policy(addr: &str) -> (String, oneshot::Sender<()>, tokio::task::JoinHandle<()>) {
    serve(PolicyServer::new(Policy::load(&shipped_policy()).unwrap(), vec![]), addr).await
}

/// The shipped policy in process and behind its server gives the same episodes, bit
/// for bit, for every strategy that queries it (RND's sampling and its action scaling
/// included), with four threads' queries batched into shared calls; the episodes name
/// the policy by the id the server gave, which is the artifact's hash.
#[test]
fn a_served_policy_gives_the_in_process_episodes() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (url, stop, server) = rt.block_on(serve_policy("127.0.0.1:0"));
    let local = Policy::load(&shipped_policy()).unwrap();
    let served = Served::connect(&url, ServedConfig::default()).unwrap();
    assert_eq!(served.description().id, local.id());
    let strategies = ["base", "pip:sigma=0.9", "noise:probability=0.3", "rnd:samples=4"];
    std::thread::scope(|s| {
        let threads: Vec<_> = strategies
            .iter()
            .map(|strategy| {
                let served = Policy::served(served.clone());
                s.spawn(move || {
                    let c = config(strategy, 150);
                    (0..2).map(|seed| episode(&served, seed, &c).unwrap()).collect::<Vec<_>>()
                })
            })
            .collect();
        for (strategy, thread) in strategies.iter().zip(threads) {
            let c = config(strategy, 150);
            for (seed, got) in thread.join().unwrap().iter().enumerate() {
                let want = episode(&local, seed as u64, &c).unwrap();
                assert_same_episode(got, &want);
                assert_eq!(got.meta.policy, local.id(), "{strategy}");
            }
        }
    });
    let counters = served.counters();
    let (calls, observations) =
        (counters.calls.load(Ordering::Relaxed), counters.observations.load(Ordering::Relaxed));
    assert_eq!(observations, counters.asked.load(Ordering::Relaxed), "every query answered once");
    assert!(calls <= observations && calls > 0, "{calls} calls for {observations} observations");
    let _ = stop.send(());
    rt.block_on(server).unwrap();
}

fn description(chunk: u32) -> pb::PolicyDescription {
    pb::PolicyDescription {
        protocol: proto::POLICY_PROTOCOL.into(),
        id: "test-server-v1".into(),
        task: "peg-slot".into(),
        state_dim: 17,
        action_dim: 4,
        chunk,
        distribution: true,
        cameras: vec![],
        max_batch: 0,
        action_mean: vec![],
        action_std: vec![],
    }
}

fn chunk(d: &pb::PolicyDescription, value: f64) -> pb::ActionChunk {
    let n = (d.chunk * d.action_dim) as usize;
    pb::ActionChunk { actions: vec![value; n], scale: vec![0.01; n] }
}

/// Queries that arrive while every call is under way go together in the next: with one
/// call at a time and the first held, three more queries queue up, and the second call
/// carries all three.
#[test]
fn queries_queued_during_a_call_share_the_next() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let gate = Faulty::new(Fault::HoldFirst, description(50));
    let (url, stop, server) = rt.block_on(serve(gate.clone(), "127.0.0.1:0"));
    let served = Served::connect(&url, ServedConfig { max_in_flight: 1, ..ServedConfig::default() }).unwrap();
    std::thread::scope(|s| {
        let first = s.spawn(|| served.infer(&[0.0; 17], vec![]));
        while gate.calls.lock().unwrap().is_empty() {
            std::thread::sleep(Duration::from_millis(5));
        }
        let rest: Vec<_> = (0..3).map(|_| s.spawn(|| served.infer(&[0.0; 17], vec![]))).collect();
        while served.counters().asked.load(Ordering::SeqCst) < 4 {
            std::thread::sleep(Duration::from_millis(5));
        }
        gate.release.notify_one();
        assert!(first.join().unwrap().is_ok());
        for r in rest {
            assert_eq!(r.join().unwrap().unwrap().loc.len(), 200);
        }
    });
    assert_eq!(*gate.calls.lock().unwrap(), vec![1, 3]);
    assert_eq!(served.counters().largest.load(Ordering::Relaxed), 3);
    let _ = stop.send(());
    rt.block_on(server).unwrap();
}

/// What a test server does wrong (or, for [`Fault::HoldFirst`], right but slowly).
#[derive(Clone, Copy, Debug)]
enum Fault {
    /// Answers right, but holds its first call until the test lets it go.
    HoldFirst,
    /// One chunk too many.
    ExtraChunk,
    /// Chunks of the wrong length.
    ShortChunk,
    /// NaN actions.
    NotANumber,
    /// No answer at all.
    Silent,
    /// Refuses with an error status.
    Refuse,
}

/// A test server: its description, its fault, and the observations of each call.
#[derive(Clone)]
struct Faulty {
    fault: Fault,
    description: pb::PolicyDescription,
    release: Arc<tokio::sync::Notify>,
    calls: Arc<std::sync::Mutex<Vec<usize>>>,
}

impl Faulty {
    fn new(fault: Fault, description: pb::PolicyDescription) -> Faulty {
        Faulty { fault, description, release: Arc::default(), calls: Arc::default() }
    }
}

#[tonic::async_trait]
impl PolicyService for Faulty {
    async fn describe(
        &self,
        _: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::PolicyDescription>, Status> {
        Ok(Response::new(self.description.clone()))
    }
    async fn infer(&self, request: Request<pb::InferRequest>) -> Result<Response<pb::InferReply>, Status> {
        let n = request.get_ref().observations.len();
        let first = {
            let mut calls = self.calls.lock().unwrap();
            calls.push(n);
            calls.len() == 1
        };
        let d = &self.description;
        let chunks = match self.fault {
            Fault::HoldFirst => {
                if first {
                    self.release.notified().await;
                }
                vec![chunk(d, 0.0); n]
            }
            Fault::ExtraChunk => vec![chunk(d, 0.0); n + 1],
            Fault::ShortChunk => {
                vec![pb::ActionChunk { actions: vec![0.0; 7], scale: vec![0.01; 7] }; n]
            }
            Fault::NotANumber => vec![chunk(d, f64::NAN); n],
            Fault::Silent => std::future::pending().await,
            Fault::Refuse => return Err(Status::resource_exhausted("out of GPU memory")),
        };
        Ok(Response::new(pb::InferReply { chunks }))
    }
}

/// A server that answers the wrong number of chunks, chunks of the wrong length, an
/// error or nothing fails the episode's rollout with a message that names the server
/// and what it did, and the thread goes on to the next; NaN actions end the episode as
/// a failure with the reason, as a policy in process that predicts them does.
#[test]
fn a_misbehaving_server_is_named_and_nothing_panics() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let faults = [Fault::ExtraChunk, Fault::ShortChunk, Fault::NotANumber, Fault::Silent, Fault::Refuse];
    for fault in faults {
        let (url, stop, server) = rt.block_on(serve(Faulty::new(fault, description(50)), "127.0.0.1:0"));
        let served_config = ServedConfig { timeout: Duration::from_millis(300), ..ServedConfig::default() };
        let policy = Policy::served(Served::connect(&url, served_config).unwrap());
        let got = episode(&policy, 1, &config("base", 40));
        let prefix = format!("policy server {url}: Infer: ");
        match (fault, got) {
            (Fault::ExtraChunk, Err(e)) => {
                assert_eq!(e.to_string(), format!("{prefix}2 chunks for 1 observations"))
            }
            (Fault::ShortChunk, Err(e)) => assert_eq!(
                e.to_string(),
                format!("{prefix}chunk 0 has 7 action values, expected chunk 50 x action_dim 4 = 200")
            ),
            (Fault::NotANumber, Ok(e)) => assert_eq!(
                e.meta.end,
                EndReason::BadAction("the policy predicted a non-finite chunk at step 0".into())
            ),
            (Fault::Silent, Err(e)) => {
                assert_eq!(
                    e.to_string(),
                    format!("policy server {url}: Infer of 1 observations: no answer within 300ms")
                )
            }
            (Fault::Refuse, Err(e)) => {
                assert_eq!(
                    e.to_string(),
                    format!("{prefix}Some resource has been exhausted: out of GPU memory")
                )
            }
            (fault, got) => panic!("{fault:?}: {got:?}"),
        }
        // The same client is still usable: the next query gets the same answer.
        if !matches!(fault, Fault::NotANumber) {
            assert!(episode(&policy, 2, &config("base", 40)).is_err(), "{fault:?}");
        }
        let _ = stop.send(());
        rt.block_on(server).unwrap();
    }
    // A server that speaks another protocol, or describes a policy without a chunk, is
    // refused when the client connects.
    for (d, want) in [
        (
            pb::PolicyDescription { protocol: "openpi".into(), ..description(50) },
            "it speaks protocol \"openpi\"",
        ),
        (description(0), "chunk = 0"),
    ] {
        let (url, stop, server) = rt.block_on(serve(Faulty::new(Fault::Refuse, d), "127.0.0.1:0"));
        let e = Served::connect(&url, ServedConfig::default()).unwrap_err();
        assert!(e.starts_with(&format!("policy server {url}: Describe: ")) && e.contains(want), "{e}");
        let _ = stop.send(());
        rt.block_on(server).unwrap();
    }
    // Nobody listening: the connection's patience runs out with the address named.
    let e = Served::connect(
        "http://127.0.0.1:9",
        ServedConfig { patience: Duration::ZERO, ..ServedConfig::default() },
    )
    .unwrap_err();
    assert!(e.starts_with("cannot reach the policy server at http://127.0.0.1:9"), "{e}");
}

/// A server stopped in the middle of an episode and started again on the same
/// address: the client calls again until it answers, and the episodes are the ones
/// an uninterrupted server gives.
#[test]
fn a_restarted_server_loses_no_episode() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (url, stop, server) = rt.block_on(serve_policy("127.0.0.1:0"));
    let addr = url.trim_start_matches("http://").to_owned();
    let served = Served::connect(&url, ServedConfig::default()).unwrap();
    let policy = Policy::served(served.clone());
    let c = config("pip:sigma=0.9", 300);
    let restarts = AtomicU64::new(0);
    let episodes = std::thread::scope(|s| {
        let episodes = s.spawn(|| (0..2).map(|seed| episode(&policy, seed, &c).unwrap()).collect::<Vec<_>>());
        while served.counters().calls.load(Ordering::SeqCst) < 5 {
            assert!(!episodes.is_finished(), "the episodes ended before the server was stopped");
            std::thread::sleep(Duration::from_millis(2));
        }
        let _ = stop.send(());
        rt.block_on(server).unwrap();
        let (_, stop, server) = rt.block_on(serve_policy(&addr));
        restarts.fetch_add(1, Ordering::SeqCst);
        let episodes = episodes.join().unwrap();
        let _ = stop.send(());
        rt.block_on(server).unwrap();
        episodes
    });
    assert_eq!(restarts.load(Ordering::SeqCst), 1);
    let local = Policy::load(&shipped_policy()).unwrap();
    for (seed, got) in episodes.iter().enumerate() {
        assert_same_episode(got, &episode(&local, seed as u64, &c).unwrap());
    }
}

/// An experiment whose arms run a served policy, through the coordinator and a
/// two-slot worker, with the server stopped and started again after the first trials:
/// every trial is recorded once, and each episode's metrics are those of the same
/// experiment run on the policy's artifact.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_served_arm_runs_through_the_coordinator_across_a_server_restart() {
    use flywheel_core::spec::PolicyRef;

    use crate::cluster::{
        check_complete, spawn_worker, spec_text, start, submit_spec, wait_done, workers_client,
    };

    let (url, stop, server) = serve_policy("127.0.0.1:0").await;
    let addr = url.trim_start_matches("http://").to_owned();
    let id = Policy::load(&shipped_policy()).unwrap().id().to_owned();
    let dir = tempfile::tempdir().unwrap();
    let c = start(&dir.path().join("flywheel.db"), Duration::from_secs(10)).await;
    let mut spec = flywheel_core::spec::parse("served.toml", &spec_text(30, 2, "unused")).unwrap();
    spec.policies
        .insert("base".into(), PolicyRef::Served { url: url.clone(), id: Some(id.clone()), token_env: None });
    let served = submit_spec(&c.url(), &spec).await.unwrap().experiment_id;
    let (stop_worker, worker) = spawn_worker(&c.url(), &dir.path().join("cache"), 2);
    while c.coordinator.db().episodes(&served).await.unwrap().len() < 3 {
        assert!(!worker.is_finished(), "the worker exited");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let _ = stop.send(());
    server.await.unwrap();
    let before = c.coordinator.db().episodes(&served).await.unwrap().len();
    assert!(before < 60, "the experiment should not be finished yet ({before} of 60 episodes)");
    let (_, stop, server) = serve_policy(&addr).await;
    assert_eq!(wait_done(&c.url(), &served, &[&worker]).await, "done");
    check_complete(&c.coordinator, &served, &spec).await;

    // The same experiment on the artifact.
    let mut w = workers_client(&c.url(), crate::cluster::ADMIN).await;
    let hash = client::upload(&mut w, worker::policy::bundle(&shipped_policy()).unwrap()).await.unwrap();
    assert_eq!(hash, id, "the server names the policy by its artifact's hash");
    spec.policies.insert("base".into(), PolicyRef::Artifact(hash));
    let local = submit_spec(&c.url(), &spec).await.unwrap().experiment_id;
    assert_ne!(local, served);
    assert_eq!(wait_done(&c.url(), &local, &[&worker]).await, "done");
    stop_worker.store(true, Ordering::Relaxed);
    worker.await.unwrap().unwrap();
    let mut runs = Vec::new();
    for id in [&served, &local] {
        runs.push(metrics_by_trial(&c.coordinator, id).await);
    }
    assert_eq!(runs[0], runs[1]);
    let _ = stop.send(());
    server.await.unwrap();
    c.shutdown().await;
}

/// Each recorded episode's metrics, by (arm, trial).
async fn metrics_by_trial(
    coordinator: &coordinator::server::Coordinator,
    id: &str,
) -> Vec<((u32, u32), flywheel_core::metrics::EpisodeMetrics)> {
    let mut rows: Vec<_> = coordinator
        .db()
        .episodes(id)
        .await
        .unwrap()
        .into_iter()
        .map(|e| ((e.arm, e.trial), e.metrics))
        .collect();
    rows.sort_by_key(|(key, _)| *key);
    rows
}

/// The shipped policy's Laplace location alone, traced into a module that returns
/// actions only (`[B, chunk, act_dim]`), in `dir`.
fn actions_only(dir: &Path) -> PathBuf {
    let shipped = shipped_policy();
    let module = tch::CModule::load(shipped.join("policy.pt")).unwrap();
    let example = tch::Tensor::zeros([1, 17], (tch::Kind::Float, tch::Device::Cpu));
    let traced = tch::CModule::create_by_tracing("ActionsOnly", "forward", &[example], &mut |x| {
        vec![module.forward_ts(&[&x[0]]).unwrap().select(1, 0)]
    })
    .unwrap();
    let out = dir.join("actions-only");
    std::fs::create_dir_all(&out).unwrap();
    traced.save(out.join("policy.pt")).unwrap();
    let mut meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shipped.join("policy.json")).unwrap()).unwrap();
    meta["source"] = serde_json::json!({ "kind": "scripted" });
    std::fs::write(out.join("policy.json"), meta.to_string()).unwrap();
    out
}

/// A module that returns actions only runs base and PIP with the actions of the
/// Laplace policy it was cut from, records no variance (the results read "-"), is
/// refused by RND, sampling and fine-tuning with the reason, and behind a server gives
/// the same episodes as in process.
#[test]
fn an_actions_only_policy_runs_where_it_can_and_says_where_it_cannot() {
    let dir = tempfile::tempdir().unwrap();
    let path = actions_only(dir.path());
    let policy = Policy::load(&path).unwrap();
    assert!(!policy.has_distribution());
    let laplace = Policy::load(&shipped_policy()).unwrap();
    for strategy in ["base", "pip:sigma=0.9"] {
        let c = config(strategy, 150);
        let (got, want) = (episode(&policy, 3, &c).unwrap(), episode(&laplace, 3, &c).unwrap());
        assert_eq!(got.meta.end, want.meta.end, "{strategy}");
        for (g, w) in got.steps.iter().zip(&want.steps) {
            assert_eq!((&g.action, &g.joints), (&w.action, &w.joints), "{strategy}: step {}", w.step);
            assert_eq!((g.action_variance, g.coordinate_variance.len()), (None, 0), "step {}", g.step);
        }
    }
    let e = episode(&policy, 3, &config("rnd:samples=4", 10)).unwrap_err().to_string();
    assert!(e.ends_with("rnd needs a policy with a distribution (a Laplace scale per action); this one returns actions only"), "{e}");
    let sampled = RolloutConfig { sample: true, ..config("base", 10) };
    let e = episode(&policy, 3, &sampled).unwrap_err().to_string();
    assert!(e.contains("sampling (--sample, execution.sample) needs a policy with a distribution"), "{e}");
    let ft = worker::policy::finetune::fine_tune(
        &path,
        &[],
        &[],
        &crate::policy::config(flywheel_core::job::Recipe::Bc),
        None,
        &dir.path().join("ft"),
        &mut |_, _| std::ops::ControlFlow::Continue(()),
    );
    let e = ft.unwrap_err().to_string();
    assert!(e.ends_with("this policy returns actions only; fine-tuning (BC's and PMPO's Laplace likelihood) needs a distribution"), "{e}");

    let rt = tokio::runtime::Runtime::new().unwrap();
    let (url, stop, task) =
        rt.block_on(serve(PolicyServer::new(Policy::load(&path).unwrap(), vec![]), "127.0.0.1:0"));
    let served = Served::connect(&url, ServedConfig::default()).unwrap();
    assert!(!served.description().distribution);
    let remote = Policy::served(served);
    let c = config("pip:sigma=0.9", 150);
    assert_same_episode(&episode(&remote, 4, &c).unwrap(), &episode(&policy, 4, &c).unwrap());
    let _ = stop.send(());
    rt.block_on(task).unwrap();
}

/// The Python reference server (`examples/policy_server.py`, numpy and grpcio from the
/// setup's venv) serves the shipped policy: it names it by the artifact's id (it
/// hashes the bundle as flywheel does), and its actions and scales agree with
/// libtorch's to float32 rounding along a real episode's states.
#[test]
fn the_python_reference_server_agrees_with_the_policy_in_process() {
    use std::io::BufRead;

    let python = crate::support::venv_python();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/policy_server.py");
    /// Kills the server however the test ends.
    struct Server(std::process::Child);
    impl Drop for Server {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut child = std::process::Command::new(python)
        .arg(script)
        .arg("--policy")
        .arg(shipped_policy())
        .args(["--listen", "127.0.0.1:0"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let _server = Server(child);
    let mut lines = std::io::BufReader::new(stderr).lines();
    let line = lines.next().expect("a line from the server").unwrap();
    let addr = line
        .split("listening on ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .unwrap_or_else(|| panic!("{line}"));
    let served = Served::connect(&format!("http://{addr}"), ServedConfig::default()).unwrap();
    let local = Policy::load(&shipped_policy()).unwrap();
    assert_eq!(served.description().id, local.id());
    let remote = Policy::served(served);
    let want = episode(&local, 2, &config("base", 200)).unwrap();
    // Differences in the policy's own units (normalised actions: O(1) values, where
    // float32 rounds at about 1e-7).
    let std = &local.meta.act_norm.std;
    let mut worst = 0.0f64;
    for step in want.steps.iter().step_by(20) {
        let (a, b) = (local.predict(&step.observation).unwrap(), remote.predict(&step.observation).unwrap());
        let pairs = a.loc.iter().zip(&b.loc).chain(a.scale.iter().zip(&b.scale));
        for (i, (x, y)) in pairs.enumerate() {
            worst = worst.max((x - y).abs() / std[i % std.len()]);
        }
    }
    assert!(worst < 1e-4, "the largest difference is {worst:e} action standard deviations");
    eprintln!("python reference server: the largest difference is {worst:.1e} action standard deviations");
}

/// A small convolutional policy that sees peg-slot's `overview` camera at 32 x 24: each
/// action is the hand's joints moved by 0.01 tanh(CNN(image)), so what it does depends
/// on the pixels. It keeps what it was shown.
#[derive(Clone)]
struct Seeing {
    net: Arc<std::sync::Mutex<tch::nn::Sequential>>,
    _weights: Arc<tch::nn::VarStore>,
    seen: Arc<std::sync::Mutex<Vec<Seen>>>,
}

/// An image a [`Seeing`] server was shown: width, height, bytes, mean pixel, hash.
type Seen = (u32, u32, usize, f64, u64);

impl Seeing {
    fn new() -> Seeing {
        use tch::nn::{self, Module};
        tch::manual_seed(7);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let root = vs.root();
        let conv = nn::ConvConfig { stride: 2, ..Default::default() };
        let net = nn::seq()
            .add(nn::conv2d(&root / "conv", 3, 4, 5, conv))
            .add_fn(|x| x.relu().adaptive_avg_pool2d([1, 1]).flatten(1, -1))
            .add(nn::linear(&root / "head", 4, 40, Default::default()));
        let _ = net.forward(&tch::Tensor::zeros([1, 3, 24, 32], (tch::Kind::Float, tch::Device::Cpu)));
        Seeing { net: Arc::new(std::sync::Mutex::new(net)), _weights: Arc::new(vs), seen: Arc::default() }
    }
}

#[tonic::async_trait]
impl PolicyService for Seeing {
    async fn describe(
        &self,
        _: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::PolicyDescription>, Status> {
        Ok(Response::new(pb::PolicyDescription {
            cameras: vec![pb::CameraRequest { name: "overview".into(), width: 32, height: 24 }],
            id: "seeing-cnn-v1".into(),
            ..description(10)
        }))
    }
    async fn infer(&self, request: Request<pb::InferRequest>) -> Result<Response<pb::InferReply>, Status> {
        use std::hash::{Hash, Hasher};
        use tch::nn::Module;
        let mut chunks = Vec::new();
        for o in &request.get_ref().observations {
            let [image] = o.images.as_slice() else {
                return Err(Status::invalid_argument("one image expected"));
            };
            let mean = image.rgb.iter().map(|&b| f64::from(b)).sum::<f64>() / image.rgb.len().max(1) as f64;
            let mut hasher = std::collections::hash_map::DefaultHasher::new();
            image.rgb.hash(&mut hasher);
            self.seen.lock().unwrap().push((
                image.width,
                image.height,
                image.rgb.len(),
                mean,
                hasher.finish(),
            ));
            if image.rgb.len() != 32 * 24 * 3 {
                return Err(Status::invalid_argument(format!("{} bytes", image.rgb.len())));
            }
            let pixels = tch::Tensor::from_slice(&image.rgb)
                .to_kind(tch::Kind::Float)
                .view([24, 32, 3])
                .permute([2, 0, 1])
                .unsqueeze(0)
                / 255.0;
            let out: Vec<f32> =
                Vec::try_from(self.net.lock().unwrap().forward(&pixels).tanh().flatten(0, -1)).unwrap();
            let actions = (0..40).map(|i| o.state[i % 4] + 0.01 * f64::from(out[i])).collect();
            chunks.push(pb::ActionChunk { actions, scale: vec![0.01; 40] });
        }
        Ok(Response::new(pb::InferReply { chunks }))
    }
}

/// A policy that sees runs end to end through the coordinator: its server asks for a
/// camera, the workers render it at each query (real offscreen frames that change as
/// the scene moves), every trial is recorded once, and the same spec run again gives
/// the same metrics (the renders are deterministic). A policy asking for a camera the
/// task lacks is refused with the task's cameras named.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_seeing_policy_runs_on_rendered_cameras_through_the_coordinator() {
    use flywheel_core::spec::PolicyRef;

    use crate::cluster::{check_complete, spawn_worker, spec_text, start, submit_spec, wait_done};

    let seeing = Seeing::new();
    let (url, stop, server) = serve(seeing.clone(), "127.0.0.1:0").await;
    let dir = tempfile::tempdir().unwrap();
    let c = start(&dir.path().join("flywheel.db"), Duration::from_secs(10)).await;
    let policy = PolicyRef::Served { url: url.clone(), id: Some("seeing-cnn-v1".into()), token_env: None };
    let mut runs = Vec::new();
    let (stop_worker, worker) = spawn_worker(&c.url(), &dir.path().join("cache"), 2);
    for name in ["seeing-a", "seeing-b"] {
        let text = spec_text(4, 2, "unused").replace("cluster-test", name);
        let mut spec = flywheel_core::spec::parse("seeing.toml", &text).unwrap();
        spec.policies.insert("base".into(), policy.clone());
        let id = submit_spec(&c.url(), &spec).await.unwrap().experiment_id;
        assert_eq!(wait_done(&c.url(), &id, &[&worker]).await, "done");
        check_complete(&c.coordinator, &id, &spec).await;
        runs.push(metrics_by_trial(&c.coordinator, &id).await);
    }
    stop_worker.store(true, Ordering::Relaxed);
    worker.await.unwrap().unwrap();
    assert_eq!(runs[0], runs[1], "the same spec on the same renders gives the same metrics");
    let seen = seeing.seen.lock().unwrap().clone();
    assert!(seen.len() >= 16, "{} images", seen.len());
    assert!(seen.iter().all(|&(w, h, bytes, _, _)| (w, h, bytes) == (32, 24, 32 * 24 * 3)));
    assert!(seen.iter().all(|&(_, _, _, mean, _)| mean > 1.0 && mean < 254.0), "blank frames");
    let distinct: std::collections::HashSet<u64> = seen.iter().map(|s| s.4).collect();
    assert!(distinct.len() > 1, "every frame was the same");

    // A camera the task does not have.
    let mut task = make_task("peg-slot", None).unwrap();
    let wrong = Faulty::new(
        Fault::Refuse,
        pb::PolicyDescription {
            cameras: vec![pb::CameraRequest { name: "wrist".into(), width: 8, height: 8 }],
            ..description(10)
        },
    );
    let (wrong_url, wrong_stop, wrong_server) = serve(wrong, "127.0.0.1:0").await;
    let e = tokio::task::spawn_blocking(move || {
        let policy = Policy::served(Served::connect(&wrong_url, ServedConfig::default()).unwrap());
        rollout(task.as_mut(), &policy, 1, &config("base", 10)).unwrap_err().to_string()
    })
    .await
    .unwrap();
    assert!(e.ends_with("the policy asks for camera \"wrist\"; peg-slot's cameras are overview"), "{e}");
    let _ = wrong_stop.send(());
    wrong_server.await.unwrap();
    let _ = stop.send(());
    server.await.unwrap();
    c.shutdown().await;
}
