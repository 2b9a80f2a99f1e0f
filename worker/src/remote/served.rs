//! Policies served over the policy service (`proto/policy.proto`): a client that any
//! number of simulation threads query at once, batching what they ask into one `Infer`
//! call.
//!
//! The client owns a thread with its own single-threaded tokio runtime, so that it
//! works the same under a worker's runtime, a rayon-style pool or a plain `main`. A
//! query waits on a channel for its answer. Up to `max_in_flight` calls run at once;
//! while all of them are, the queries that arrive queue up and go together in the next
//! (at most `max_batch` of them), so batches grow with the load and a lone query waits
//! for nobody; `max_wait` makes a call wait that long for company, for servers that
//! run faster on bigger batches.
//!
//! Everything the server answers is checked before a simulation sees it: as many
//! chunks as observations, `chunk * action_dim` actions each, a scale per action when
//! the server said it has a distribution. A wrong answer, a refusal or no answer
//! within `timeout` fails the queries of that call with a message that names the
//! server and what it did; a server that is down or restarting is called again with
//! backoff for up to `patience` (inference is a pure function, so asking twice is
//! safe). Non-finite actions are passed on: the episode loop ends such an episode as a
//! failure with its reason, as it does for a policy run in process.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use proto::policy::v1 as pb;

use crate::policy::{CameraImage, Prediction};

/// How a client talks to its server.
#[derive(Debug, Clone)]
pub struct ServedConfig {
    /// Sent as `authorization: Bearer TOKEN` when given.
    pub token: Option<String>,
    /// Most observations in one call (a smaller `max_batch` from the server wins).
    pub max_batch: usize,
    /// Most calls under way at once; the queries that arrive while all are share the
    /// next one.
    pub max_in_flight: usize,
    /// How long a call waits for more queries before it goes (zero: it goes at once
    /// with what is queued).
    pub max_wait: Duration,
    /// How long one call may take before its queries fail.
    pub timeout: Duration,
    /// How long a server that cannot be reached is retried, at connection and per call.
    pub patience: Duration,
}

impl ServedConfig {
    /// The default settings, with the bearer token read from the environment variable
    /// `token_env` when one is named (a spec's `token_env`, read where the client runs).
    pub fn with_token_env(token_env: Option<&str>) -> Result<ServedConfig, String> {
        let token = token_env
            .map(|name| std::env::var(name).map_err(|e| format!("the bearer token's variable {name}: {e}")))
            .transpose()?;
        Ok(ServedConfig { token, ..ServedConfig::default() })
    }
}

impl Default for ServedConfig {
    fn default() -> ServedConfig {
        ServedConfig {
            token: None,
            max_batch: 64,
            max_in_flight: 4,
            max_wait: Duration::ZERO,
            timeout: Duration::from_secs(30),
            patience: Duration::from_secs(30),
        }
    }
}

/// The largest camera side a server may ask for, in pixels.
pub const MAX_CAMERA_SIDE: u32 = 2048;

/// What a server's `Describe` said, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Description {
    pub id: String,
    pub task: String,
    pub state_dim: usize,
    pub action_dim: usize,
    pub chunk: usize,
    pub distribution: bool,
    /// Cameras it wants: name, width, height.
    pub cameras: Vec<(String, u32, u32)>,
    /// 0: no limit.
    pub max_batch: usize,
    /// The policy's action normaliser (mean, std), when the server gave one.
    pub action_norm: Option<(Vec<f64>, Vec<f64>)>,
}

impl Description {
    /// Checks a `Describe` answer from the server at `url`.
    pub fn from_wire(url: &str, d: pb::PolicyDescription) -> Result<Description, String> {
        let bad = |what: String| Err(format!("policy server {url}: Describe: {what}"));
        if d.protocol != proto::POLICY_PROTOCOL {
            return bad(format!(
                "it speaks protocol {:?}; this flywheel speaks {:?}",
                d.protocol,
                proto::POLICY_PROTOCOL
            ));
        }
        if d.id.trim().is_empty() {
            return bad("an empty id (it must name the weights, e.g. their content hash)".to_owned());
        }
        for (name, value) in [("state_dim", d.state_dim), ("action_dim", d.action_dim), ("chunk", d.chunk)] {
            if value == 0 {
                return bad(format!("{name} = 0"));
            }
        }
        let mut cameras: Vec<(String, u32, u32)> = Vec::with_capacity(d.cameras.len());
        for c in &d.cameras {
            if c.name.trim().is_empty() || cameras.iter().any(|(name, _, _)| name == &c.name) {
                return bad(format!("camera {:?}: an empty or repeated name", c.name));
            }
            if !(1..=MAX_CAMERA_SIDE).contains(&c.width) || !(1..=MAX_CAMERA_SIDE).contains(&c.height) {
                return bad(format!(
                    "camera {:?} of {} x {} pixels: expected 1 to {MAX_CAMERA_SIDE} a side",
                    c.name, c.width, c.height
                ));
            }
            cameras.push((c.name.clone(), c.width, c.height));
        }
        let image_bytes: usize = cameras.iter().map(|(_, w, h)| (*w as usize) * (*h as usize) * 3).sum();
        if image_bytes > proto::MAX_MESSAGE_BYTES / 2 {
            return bad(format!(
                "its cameras take {image_bytes} bytes an observation; at most {} fit a call",
                proto::MAX_MESSAGE_BYTES / 2
            ));
        }
        let action_norm = match (d.action_mean.len(), d.action_std.len()) {
            (0, 0) => None,
            (m, s) if m == d.action_dim as usize && s == m => {
                if d.action_std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
                    return bad("an action_std that is not positive".to_owned());
                }
                Some((d.action_mean, d.action_std))
            }
            (m, s) => {
                return bad(format!(
                    "action_mean has {m} and action_std {s} values; expected action_dim ({}) each, or none",
                    d.action_dim
                ));
            }
        };
        Ok(Description {
            id: d.id,
            task: d.task,
            state_dim: d.state_dim as usize,
            action_dim: d.action_dim as usize,
            chunk: d.chunk as usize,
            distribution: d.distribution,
            cameras,
            max_batch: d.max_batch as usize,
            action_norm,
        })
    }
}

/// How much a client has asked, for benchmarks and tests.
#[derive(Debug, Default)]
pub struct Counters {
    /// Queries asked (answered or not).
    pub asked: AtomicU64,
    /// `Infer` calls answered.
    pub calls: AtomicU64,
    /// Observations in them.
    pub observations: AtomicU64,
    /// The most observations in one call.
    pub largest: AtomicU64,
}

struct Query {
    state: Vec<f64>,
    images: Vec<CameraImage>,
    reply: std::sync::mpsc::SyncSender<Result<Prediction, String>>,
}

/// A connection to a policy server; cheap to clone, and every clone shares one
/// batching queue.
#[derive(Clone)]
pub struct Served {
    shared: Arc<Shared>,
}

struct Shared {
    url: String,
    description: Description,
    queries: tokio::sync::mpsc::UnboundedSender<Query>,
    counters: Arc<Counters>,
}

impl std::fmt::Debug for Served {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Served")
            .field("url", &self.shared.url)
            .field("id", &self.shared.description.id)
            .finish()
    }
}

impl Served {
    /// Connects to the server at `url` and asks what it serves; the client's thread
    /// runs until the last clone is dropped.
    pub fn connect(url: &str, config: ServedConfig) -> Result<Served, String> {
        let (ready, started) = std::sync::mpsc::sync_channel(1);
        let (queries, incoming) = tokio::sync::mpsc::unbounded_channel();
        let counters = Arc::new(Counters::default());
        let thread_url = url.to_owned();
        let thread_counters = counters.clone();
        std::thread::Builder::new()
            .name("policy-client".to_owned())
            .spawn(move || {
                let runtime = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                    Ok(runtime) => runtime,
                    Err(e) => {
                        let _ = ready.send(Err(format!("policy client: cannot start its runtime: {e}")));
                        return;
                    }
                };
                runtime.block_on(async move {
                    let opened = open(&thread_url, &config).await;
                    let (client, description) = match opened {
                        Ok(opened) => opened,
                        Err(e) => {
                            let _ = ready.send(Err(e));
                            return;
                        }
                    };
                    let _ = ready.send(Ok(description.clone()));
                    let batcher =
                        Batcher { url: thread_url, client, description, config, counters: thread_counters };
                    batcher.run(incoming).await;
                });
            })
            .map_err(|e| format!("policy client: cannot start its thread: {e}"))?;
        let description =
            started.recv().map_err(|_| format!("policy server {url}: the client thread died"))??;
        Ok(Served { shared: Arc::new(Shared { url: url.to_owned(), description, queries, counters }) })
    }

    pub fn url(&self) -> &str {
        &self.shared.url
    }

    pub fn description(&self) -> &Description {
        &self.shared.description
    }

    pub fn counters(&self) -> &Counters {
        &self.shared.counters
    }

    /// One chunk for `state` (the task's units), in action units; waits for the answer.
    pub fn infer(&self, state: &[f64], images: Vec<CameraImage>) -> Result<Prediction, String> {
        let d = &self.shared.description;
        let sizes: Vec<(&str, u32, u32, usize)> =
            images.iter().map(|i| (i.camera.as_str(), i.width, i.height, i.rgb.len())).collect();
        let want: Vec<(&str, u32, u32, usize)> = d
            .cameras
            .iter()
            .map(|(n, w, h)| (n.as_str(), *w, *h, (*w as usize) * (*h as usize) * 3))
            .collect();
        if sizes != want {
            return Err(format!(
                "policy server {}: images {sizes:?} (camera, width, height, bytes) for a policy that asks for {want:?}",
                self.shared.url
            ));
        }
        if state.len() != d.state_dim {
            return Err(format!(
                "policy server {}: a state of {} values for a policy of state_dim {}",
                self.shared.url,
                state.len(),
                d.state_dim
            ));
        }
        let (reply, answer) = std::sync::mpsc::sync_channel(1);
        let gone = || format!("policy server {}: the client thread stopped", self.shared.url);
        self.shared.counters.asked.fetch_add(1, Ordering::Relaxed);
        self.shared.queries.send(Query { state: state.to_vec(), images, reply }).map_err(|_| gone())?;
        answer.recv().map_err(|_| gone())?
    }
}

async fn open(url: &str, config: &ServedConfig) -> Result<(client::Policy, Description), String> {
    let channel = client::connect_to("policy server", url, None, config.patience).await?;
    let mut client = client::policy(channel, config.token.as_deref())?;
    let reply = tokio::time::timeout(config.timeout, client.describe(pb::DescribeRequest {}))
        .await
        .map_err(|_| format!("policy server {url}: Describe: no answer within {:?}", config.timeout))?
        .map_err(|s| format!("policy server {url}: Describe: {}: {}", s.code(), s.message()))?;
    Ok((client, Description::from_wire(url, reply.into_inner())?))
}

struct Batcher {
    url: String,
    client: client::Policy,
    description: Description,
    config: ServedConfig,
    counters: Arc<Counters>,
}

impl Batcher {
    async fn run(self, mut incoming: tokio::sync::mpsc::UnboundedReceiver<Query>) {
        // A call stays within the message limit: as many observations as their images
        // (and states) fit in half of it.
        let d = &self.description;
        let per_observation = 16
            + 8 * d.state_dim
            + d.cameras
                .iter()
                .map(|(name, w, h)| 32 + name.len() + (*w as usize) * (*h as usize) * 3)
                .sum::<usize>();
        let fit = (proto::MAX_MESSAGE_BYTES / 2 / per_observation).max(1);
        let limit = match d.max_batch {
            0 => self.config.max_batch,
            server => server.min(self.config.max_batch),
        }
        .clamp(1, fit);
        let calls = Arc::new(tokio::sync::Semaphore::new(self.config.max_in_flight.max(1)));
        let this = Arc::new(self);
        loop {
            // While every call is under way, the queries that arrive wait here together.
            let Ok(permit) = calls.clone().acquire_owned().await else { break };
            let mut batch = Vec::with_capacity(limit);
            if incoming.recv_many(&mut batch, limit).await == 0 {
                break;
            }
            if !this.config.max_wait.is_zero() && batch.len() < limit {
                let until = tokio::time::Instant::now() + this.config.max_wait;
                while batch.len() < limit {
                    match tokio::time::timeout_at(until, incoming.recv()).await {
                        Ok(Some(query)) => batch.push(query),
                        _ => break,
                    }
                }
            }
            let call = this.clone();
            tokio::spawn(async move {
                let answers = call.call(&batch).await;
                match answers {
                    Ok(predictions) => {
                        for (query, prediction) in batch.into_iter().zip(predictions) {
                            let _ = query.reply.send(Ok(prediction));
                        }
                    }
                    Err(message) => {
                        for query in batch {
                            let _ = query.reply.send(Err(message.clone()));
                        }
                    }
                }
                drop(permit);
            });
        }
    }

    /// One `Infer` call for the queries of `batch`, retried while the server cannot be
    /// reached.
    async fn call(&self, batch: &[Query]) -> Result<Vec<Prediction>, String> {
        let image = |i: &CameraImage| pb::Image {
            camera: i.camera.clone(),
            width: i.width,
            height: i.height,
            rgb: i.rgb.clone(),
        };
        let request = pb::InferRequest {
            observations: batch
                .iter()
                .map(|q| pb::Observation {
                    state: q.state.clone(),
                    images: q.images.iter().map(image).collect(),
                })
                .collect(),
            policy_id: self.description.id.clone(),
        };
        let asked = batch.len();
        let url = &self.url;
        let started = Instant::now();
        let mut delay = Duration::from_millis(100);
        let reply = loop {
            let call =
                tokio::time::timeout(self.config.timeout, self.client.clone().infer(request.clone())).await;
            match call {
                Ok(Ok(reply)) => break reply.into_inner(),
                Ok(Err(s)) if client::transient(&s) && started.elapsed() < self.config.patience => {
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(2));
                }
                Ok(Err(s)) => {
                    return Err(format!("policy server {url}: Infer: {}: {}", s.code(), s.message()));
                }
                Err(_) => {
                    return Err(format!(
                        "policy server {url}: Infer of {asked} observations: no answer within {:?}",
                        self.config.timeout
                    ));
                }
            }
        };
        let predictions = check_reply(&self.description, asked, reply)
            .map_err(|what| format!("policy server {url}: Infer: {what}"))?;
        self.counters.calls.fetch_add(1, Ordering::Relaxed);
        self.counters.observations.fetch_add(asked as u64, Ordering::Relaxed);
        self.counters.largest.fetch_max(asked as u64, Ordering::Relaxed);
        Ok(predictions)
    }
}

/// Checks an `Infer` answer to `asked` observations against the description; a
/// policy without a distribution gets zero scales.
fn check_reply(d: &Description, asked: usize, reply: pb::InferReply) -> Result<Vec<Prediction>, String> {
    if reply.chunks.len() != asked {
        return Err(format!("{} chunks for {asked} observations", reply.chunks.len()));
    }
    let n = d.chunk * d.action_dim;
    reply
        .chunks
        .into_iter()
        .enumerate()
        .map(|(i, c)| {
            if c.actions.len() != n {
                return Err(format!(
                    "chunk {i} has {} action values, expected chunk {} x action_dim {} = {n}",
                    c.actions.len(),
                    d.chunk,
                    d.action_dim
                ));
            }
            let scale = match (d.distribution, c.scale.len()) {
                (true, len) if len == n => c.scale,
                (true, len) => {
                    return Err(format!("chunk {i} has {len} scales, expected one per action value ({n})"));
                }
                (false, 0) => vec![0.0; n],
                (false, len) => {
                    return Err(format!(
                        "chunk {i} has {len} scales from a policy that said it has no distribution"
                    ));
                }
            };
            Ok(Prediction { loc: c.actions, scale })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn description(distribution: bool) -> Description {
        Description {
            id: "p".into(),
            task: "peg-slot".into(),
            state_dim: 3,
            action_dim: 2,
            chunk: 2,
            distribution,
            cameras: vec![],
            max_batch: 0,
            action_norm: None,
        }
    }

    fn chunk(actions: usize, scale: usize) -> pb::ActionChunk {
        pb::ActionChunk { actions: vec![0.5; actions], scale: vec![0.1; scale] }
    }

    /// Each way an answer can be wrong is named; a right one passes through, and a
    /// deterministic policy's chunks get zero scales.
    #[test]
    fn replies_are_checked_against_the_description() {
        let reply = |chunks| pb::InferReply { chunks };
        let err = |d, asked, chunks| check_reply(&d, asked, reply(chunks)).unwrap_err();
        assert_eq!(err(description(true), 2, vec![chunk(4, 4)]), "1 chunks for 2 observations");
        assert_eq!(
            err(description(true), 1, vec![chunk(3, 4)]),
            "chunk 0 has 3 action values, expected chunk 2 x action_dim 2 = 4"
        );
        assert_eq!(
            err(description(true), 2, vec![chunk(4, 4), chunk(4, 0)]),
            "chunk 1 has 0 scales, expected one per action value (4)"
        );
        assert_eq!(
            err(description(false), 1, vec![chunk(4, 4)]),
            "chunk 0 has 4 scales from a policy that said it has no distribution"
        );
        let ok = check_reply(&description(false), 1, reply(vec![chunk(4, 0)])).unwrap();
        assert_eq!(ok, vec![Prediction { loc: vec![0.5; 4], scale: vec![0.0; 4] }]);
        let ok = check_reply(&description(true), 1, reply(vec![chunk(4, 4)])).unwrap();
        assert_eq!(ok[0].scale, vec![0.1; 4]);
    }

    /// A description with another protocol, no id, a zero size or cameras is refused
    /// with what is wrong and the server's address.
    #[test]
    fn descriptions_are_checked() {
        let good = pb::PolicyDescription {
            protocol: proto::POLICY_PROTOCOL.into(),
            id: "sha256:ab".into(),
            task: "peg-slot".into(),
            state_dim: 3,
            action_dim: 2,
            chunk: 2,
            distribution: true,
            cameras: vec![],
            max_batch: 0,
            action_mean: vec![],
            action_std: vec![],
        };
        assert_eq!(Description::from_wire("u", good.clone()).unwrap().chunk, 2);
        let err = |d| Description::from_wire("http://h:1", d).unwrap_err();
        assert_eq!(
            err(pb::PolicyDescription { protocol: "v0".into(), ..good.clone() }),
            "policy server http://h:1: Describe: it speaks protocol \"v0\"; this flywheel speaks \"flywheel.policy.v1\""
        );
        assert!(err(pb::PolicyDescription { id: " ".into(), ..good.clone() }).contains("an empty id"));
        assert!(err(pb::PolicyDescription { chunk: 0, ..good.clone() }).ends_with("chunk = 0"));
        let norm = |mean: Vec<f64>, std: Vec<f64>| pb::PolicyDescription {
            action_mean: mean,
            action_std: std,
            ..good.clone()
        };
        assert_eq!(
            Description::from_wire("u", norm(vec![0.0, 1.0], vec![1.0, 2.0])).unwrap().action_norm,
            Some((vec![0.0, 1.0], vec![1.0, 2.0]))
        );
        assert!(err(norm(vec![0.0], vec![1.0])).contains("action_mean has 1 and action_std 1 values"));
        assert!(err(norm(vec![0.0, 0.0], vec![1.0, 0.0])).contains("not positive"));
        let camera = |name: &str, width, height| pb::CameraRequest { name: name.into(), width, height };
        let seeing = |cameras| pb::PolicyDescription { cameras, ..good.clone() };
        let d = Description::from_wire("u", seeing(vec![camera("top", 64, 48), camera("wrist", 32, 32)]))
            .unwrap();
        assert_eq!(d.cameras, vec![("top".to_owned(), 64, 48), ("wrist".to_owned(), 32, 32)]);
        assert!(err(seeing(vec![camera("top", 64, 48), camera("top", 8, 8)])).contains("repeated name"));
        assert!(err(seeing(vec![camera("top", 0, 48)])).contains("of 0 x 48 pixels: expected 1 to 2048"));
        assert!(err(seeing(vec![camera("a", 2048, 2048)])).contains("bytes an observation; at most 2097152"));
    }
}
