//! The policy service's server side for a policy flywheel holds (`flywheel
//! serve-policy`): one loaded [`Policy`] answering `Describe` and `Infer` over gRPC,
//! so that workers on other machines can run it, and as the reference that other
//! servers are checked against.
//!
//! Each observation of an `Infer` call is its own forward pass, exactly the query a
//! worker makes in process, so a served policy gives the same actions bit for bit
//! whatever else shared its call (a batched matrix product may round differently at
//! another batch size). Calls run on tokio's blocking pool, several at once.

use std::future::Future;
use std::sync::Arc;

use proto::policy::v1 as pb;
use proto::policy::v1::policy_service_server::{PolicyService, PolicyServiceServer};
use tonic::{Request, Response, Status};

use crate::policy::Policy;

/// Observations one `Infer` call may carry.
pub const MAX_BATCH: usize = 1024;

/// A policy behind the policy service.
#[derive(Clone)]
pub struct PolicyServer {
    policy: Arc<Policy>,
    /// Bearer tokens accepted; none: calls need no token.
    tokens: Arc<Vec<String>>,
}

impl std::fmt::Debug for PolicyServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyServer")
            .field("policy", &self.policy.id())
            .field("tokens", &self.tokens.len())
            .finish()
    }
}

impl PolicyServer {
    pub fn new(policy: Policy, tokens: Vec<String>) -> PolicyServer {
        PolicyServer { policy: Arc::new(policy), tokens: Arc::new(tokens) }
    }

    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// Serves on `listener` until `shutdown` resolves.
    pub async fn serve(
        self,
        listener: tokio::net::TcpListener,
        shutdown: impl Future<Output = ()> + Send,
    ) -> Result<(), tonic::transport::Error> {
        serve(self, listener, shutdown).await
    }

    fn authorize<T>(&self, request: &Request<T>) -> Result<(), Status> {
        if self.tokens.is_empty() {
            return Ok(());
        }
        let header = request.metadata().get("authorization").and_then(|v| v.to_str().ok());
        match header.and_then(flywheel_core::token::bearer) {
            Some(token) if flywheel_core::token::matches_any(&self.tokens, token) => Ok(()),
            Some(_) => Err(Status::unauthenticated("unknown token")),
            None => Err(Status::unauthenticated("missing bearer token (authorization: Bearer <token>)")),
        }
    }

    /// What `Describe` answers.
    pub fn description(&self) -> pb::PolicyDescription {
        let meta = &self.policy.meta;
        pb::PolicyDescription {
            protocol: proto::POLICY_PROTOCOL.to_owned(),
            id: self.policy.id().to_owned(),
            task: meta.task.clone(),
            state_dim: meta.obs_dim as u32,
            action_dim: meta.act_dim as u32,
            chunk: meta.chunk as u32,
            distribution: self.policy.has_distribution(),
            cameras: vec![],
            max_batch: MAX_BATCH as u32,
            action_mean: meta.act_norm.mean.clone(),
            action_std: meta.act_norm.std.clone(),
        }
    }
}

/// Serves any implementation of the policy service on `listener` until `shutdown`
/// resolves, with the message-size limits the client keeps to.
pub async fn serve<S: PolicyService>(
    service: S,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let service = PolicyServiceServer::new(service)
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    tonic::transport::Server::builder()
        .add_service(service)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
}

/// Checks a request's observations against the policy's state size.
fn check_request(request: &pb::InferRequest, id: &str, state_dim: usize) -> Result<(), Status> {
    if !request.policy_id.is_empty() && request.policy_id != id {
        return Err(Status::failed_precondition(format!(
            "this server serves policy {id}, not {} (the weights changed since the client connected)",
            request.policy_id
        )));
    }
    if request.observations.len() > MAX_BATCH {
        return Err(Status::invalid_argument(format!(
            "{} observations in one call; at most {MAX_BATCH}",
            request.observations.len()
        )));
    }
    for (i, o) in request.observations.iter().enumerate() {
        if o.state.len() != state_dim {
            return Err(Status::invalid_argument(format!(
                "observation {i} has {} state values; the policy's state_dim is {state_dim}",
                o.state.len()
            )));
        }
        if !o.images.is_empty() {
            return Err(Status::invalid_argument(format!(
                "observation {i} carries {} images; this policy asks for none",
                o.images.len()
            )));
        }
    }
    Ok(())
}

#[tonic::async_trait]
impl PolicyService for PolicyServer {
    async fn describe(
        &self,
        request: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::PolicyDescription>, Status> {
        self.authorize(&request)?;
        Ok(Response::new(self.description()))
    }

    async fn infer(&self, request: Request<pb::InferRequest>) -> Result<Response<pb::InferReply>, Status> {
        self.authorize(&request)?;
        let request = request.into_inner();
        check_request(&request, self.policy.id(), self.policy.meta.obs_dim)?;
        let policy = self.policy.clone();
        let chunks = tokio::task::spawn_blocking(move || {
            // An actions-only policy sends no scales (its predictions carry zeros).
            let distribution = policy.has_distribution();
            let chunk = |p: crate::policy::Prediction| pb::ActionChunk {
                actions: p.loc,
                scale: if distribution { p.scale } else { vec![] },
            };
            request
                .observations
                .iter()
                .map(|o| policy.predict(&o.state).map(chunk))
                .collect::<crate::Result<Vec<_>>>()
        })
        .await
        .map_err(|e| Status::internal(format!("the inference task failed: {e}")))?
        .map_err(|e| Status::internal(e.to_string()))?;
        Ok(Response::new(pb::InferReply { chunks }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(states: &[usize], id: &str) -> pb::InferRequest {
        pb::InferRequest {
            observations: states
                .iter()
                .map(|&n| pb::Observation { state: vec![0.0; n], images: vec![] })
                .collect(),
            policy_id: id.to_owned(),
        }
    }

    /// A request for other weights, with a state of the wrong size, or with images is
    /// refused with what is wrong; an empty id is not checked.
    #[test]
    fn requests_are_checked() {
        assert!(check_request(&request(&[3, 3], "abc"), "abc", 3).is_ok());
        assert!(check_request(&request(&[3], ""), "abc", 3).is_ok());
        let e = check_request(&request(&[3], "old"), "abc", 3).unwrap_err();
        assert_eq!(e.code(), tonic::Code::FailedPrecondition);
        assert!(e.message().contains("serves policy abc, not old"), "{}", e.message());
        let e = check_request(&request(&[3, 2], ""), "abc", 3).unwrap_err();
        assert_eq!(e.message(), "observation 1 has 2 state values; the policy's state_dim is 3");
        let mut with_image = request(&[3], "");
        with_image.observations[0].images.push(pb::Image::default());
        assert!(check_request(&with_image, "abc", 3).unwrap_err().message().contains("carries 1 images"));
    }
}
