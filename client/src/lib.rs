//! The client side of flywheel's gRPC services, shared by workers, the command line
//! and the tests: connecting (with TLS and backoff), the bearer token on every call,
//! retrying transient failures, the message-size limits, and artifact upload and
//! fetch with their hash checks.

use std::path::Path;
use std::time::{Duration, Instant};

use flywheel_core::bundle::sha256_hex;
use flywheel_core::results::EpisodeRef;
use proto::policy::v1::policy_service_client::PolicyServiceClient;
use proto::v1 as pb;
use proto::v1::control_client::ControlClient;
use proto::v1::worker_client::WorkerClient;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

/// A `Worker` service client carrying a bearer token.
pub type Worker = WorkerClient<InterceptedService<Channel, Auth>>;
/// A `Control` service client carrying a bearer token.
pub type Control = ControlClient<InterceptedService<Channel, Auth>>;

/// A `PolicyService` client, with the bearer token when the server wants one.
pub type Policy = PolicyServiceClient<InterceptedService<Channel, Auth>>;

/// Adds the bearer token to every call (none for a server that takes no token).
#[derive(Clone)]
pub struct Auth(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request.metadata_mut().insert("authorization", value.clone());
        }
        Ok(request)
    }
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Auth(Bearer <redacted>)")
    }
}

impl Auth {
    pub fn new(token: &str) -> Result<Auth, String> {
        format!("Bearer {token}")
            .parse()
            .map(|value| Auth(Some(value)))
            .map_err(|_| "the token has characters a header cannot carry".into())
    }

    /// No token.
    pub fn none() -> Auth {
        Auth(None)
    }
}

/// Connects to `url`, retrying with exponential backoff (100 ms doubling to 5 s) for
/// at most `patience`. An `https://` URL needs `tls_ca`, the CA that signed the
/// coordinator's certificate.
pub async fn connect(url: &str, tls_ca: Option<&Path>, patience: Duration) -> Result<Channel, String> {
    connect_to("coordinator", url, tls_ca, patience).await
}

/// [`connect`] to a server of any kind, named `what` in the errors.
pub async fn connect_to(
    what: &str,
    url: &str,
    tls_ca: Option<&Path>,
    patience: Duration,
) -> Result<Channel, String> {
    let mut endpoint = Channel::from_shared(url.to_owned())
        .map_err(|e| format!("{what} url {url:?}: {e}"))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true);
    match (url.starts_with("https://"), tls_ca) {
        (true, Some(ca)) => {
            let pem = std::fs::read(ca).map_err(|e| format!("{}: {e}", ca.display()))?;
            let tls = tonic::transport::ClientTlsConfig::new()
                .ca_certificate(tonic::transport::Certificate::from_pem(pem));
            endpoint = endpoint.tls_config(tls).map_err(|e| format!("{}: {e}", ca.display()))?;
        }
        (true, None) => return Err(format!("{url} is https: give the CA certificate (--tls-ca)")),
        (false, Some(_)) => return Err(format!("--tls-ca given but {url} is not https://")),
        (false, None) => {}
    }
    let started = Instant::now();
    let mut delay = Duration::from_millis(100);
    loop {
        match endpoint.connect().await {
            Ok(channel) => return Ok(channel),
            Err(e) if started.elapsed() >= patience => {
                return Err(format!("cannot reach the {what} at {url}: {e}"));
            }
            Err(_) => {
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
        }
    }
}

/// How long a worker keeps retrying a call that fails transiently (the coordinator
/// restarting, a dropped connection) before it gives up and exits.
pub const RETRY_PATIENCE: Duration = Duration::from_secs(600);

/// Retries `call` with backoff (100 ms doubling to 5 s) on transient failures for up
/// to [`RETRY_PATIENCE`]: unavailable, cancelled, deadline exceeded, `Unknown` (what a
/// connection dropped mid-call reports) and refusals with a retry pushback. Other
/// statuses (refused tokens, bad requests) are returned at once.
pub async fn retry<T, F, Fut>(mut call: F) -> Result<T, tonic::Status>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, tonic::Status>>,
{
    let started = Instant::now();
    let mut delay = Duration::from_millis(100);
    loop {
        match call().await {
            Err(s) if transient(&s) && started.elapsed() < RETRY_PATIENCE => {
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            other => return other,
        }
    }
}

/// Whether a failed call is worth retrying: the connection or the coordinator is down,
/// or the coordinator asked to retry later (gRPC's retry pushback, e.g. too many
/// uploads at once).
pub fn transient(status: &tonic::Status) -> bool {
    use tonic::Code::*;
    matches!(status.code(), Unavailable | Cancelled | DeadlineExceeded | Unknown)
        || status.metadata().contains_key(proto::RETRY_PUSHBACK)
}

/// Calls `method` on a clone of `client` with a clone of `request`, retried as
/// [`retry`] does.
pub async fn call<C, Req, T, F, Fut>(
    client: &C,
    request: &Req,
    method: F,
) -> Result<tonic::Response<T>, tonic::Status>
where
    C: Clone,
    Req: Clone,
    F: Fn(C, Req) -> Fut,
    Fut: Future<Output = Result<tonic::Response<T>, tonic::Status>>,
{
    retry(|| method(client.clone(), request.clone())).await
}

/// Downloads an artifact and checks its hash.
pub async fn fetch(client: &mut Worker, hash: &str) -> Result<Vec<u8>, String> {
    let request = pb::ArtifactRef { hash: hash.to_owned(), size: 0 };
    let mut stream = call(client, &request, |mut c, r| async move { c.fetch_artifact(r).await })
        .await
        .map_err(|s| format!("fetching artifact {hash}: {}", s.message()))?
        .into_inner();
    let mut bytes = Vec::new();
    while let Some(chunk) =
        stream.message().await.map_err(|s| format!("fetching artifact {hash}: {}", s.message()))?
    {
        bytes.extend(chunk.data);
    }
    let got = sha256_hex(&bytes);
    if got != hash {
        return Err(format!("artifact {hash} arrived with hash {got}: refusing it"));
    }
    Ok(bytes)
}

/// The recorded episodes of experiment `id` (all, or only those kept as MCAP): the
/// `Episodes` reply's pages, concatenated in the order they arrive. A page that is not
/// an episode list is `DataLoss`.
pub async fn episodes(
    client: &mut Control,
    id: &str,
    kept_only: bool,
) -> Result<Vec<EpisodeRef>, tonic::Status> {
    let request = pb::EpisodesRequest { experiment_id: id.to_owned(), kept_only };
    let mut pages = client.episodes(request).await?.into_inner();
    let mut episodes = Vec::new();
    while let Some(page) = pages.message().await? {
        let page: Vec<EpisodeRef> = serde_json::from_str(&page.episodes_json).map_err(|e| {
            tonic::Status::data_loss(format!("an episodes page that is no episode list: {e}"))
        })?;
        episodes.extend(page);
    }
    Ok(episodes)
}

/// Uploads an artifact in chunks, retried as [`retry`] does; returns its hash.
pub async fn upload(client: &mut Worker, bytes: Vec<u8>) -> Result<String, tonic::Status> {
    let hash = sha256_hex(&bytes);
    let chunks = || {
        let mut chunks: Vec<pb::ArtifactChunk> = bytes
            .chunks(proto::CHUNK_BYTES)
            .map(|c| pb::ArtifactChunk { artifact: None, data: c.to_vec() })
            .collect();
        if chunks.is_empty() {
            chunks.push(pb::ArtifactChunk { artifact: None, data: vec![] });
        }
        chunks[0].artifact = Some(pb::ArtifactRef { hash: hash.clone(), size: bytes.len() as u64 });
        chunks
    };
    let reply = retry(|| {
        let mut client = client.clone();
        let chunks = chunks();
        async move { client.upload_artifact(tokio_stream::iter(chunks)).await }
    })
    .await?;
    Ok(reply.into_inner().hash)
}

/// A `Worker` client with the bearer token on every call and the message-size limits.
pub fn worker(channel: Channel, token: &str) -> Result<Worker, String> {
    Ok(WorkerClient::with_interceptor(channel, Auth::new(token)?)
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES))
}

/// A `PolicyService` client with the message-size limits, and the bearer token on every
/// call when `token` is given.
pub fn policy(channel: Channel, token: Option<&str>) -> Result<Policy, String> {
    let auth = match token {
        Some(token) => Auth::new(token)?,
        None => Auth::none(),
    };
    Ok(PolicyServiceClient::with_interceptor(channel, auth)
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES))
}

/// A `Control` client with the bearer token on every call and the message-size limits.
pub fn control(channel: Channel, token: &str) -> Result<Control, String> {
    Ok(ControlClient::with_interceptor(channel, Auth::new(token)?)
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transient_failures_are_the_connection_and_pushback_ones() {
        use tonic::{Code, Status};
        for code in [Code::Unavailable, Code::Cancelled, Code::DeadlineExceeded, Code::Unknown] {
            assert!(transient(&Status::new(code, "")), "{code:?}");
        }
        for code in [Code::Unauthenticated, Code::InvalidArgument, Code::ResourceExhausted, Code::NotFound] {
            assert!(!transient(&Status::new(code, "")), "{code:?}");
        }
        let mut pushback = Status::resource_exhausted("too many uploads");
        pushback.metadata_mut().insert(proto::RETRY_PUSHBACK, "100".parse().unwrap());
        assert!(transient(&pushback));
    }

    #[test]
    fn the_token_is_sent_as_a_bearer_header_and_never_printed() {
        use tonic::service::Interceptor;
        let mut auth = Auth::new("s3cret-token").unwrap();
        let request = auth.call(tonic::Request::new(())).unwrap();
        assert_eq!(request.metadata().get("authorization").unwrap(), "Bearer s3cret-token");
        assert_eq!(format!("{auth:?}"), "Auth(Bearer <redacted>)");
        assert!(Auth::new("line\nbreak").is_err());
    }
}
