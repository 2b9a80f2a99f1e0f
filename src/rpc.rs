//! The command line's calls on a coordinator shared by its commands (`cluster.rs` for
//! submit, status and results, `report.rs`, `publish.rs`, the benchmarks): reading an
//! experiment's results, episodes and provenance, and a refused call as an error that
//! names the call.

use flywheel_core::published::Provenance;
use flywheel_core::results::{EpisodeRef, Results};
use proto::v1 as pb;

/// Turns a refused call into an error naming `what` was called, with the status's
/// message and code.
pub(crate) fn status_err(what: &str) -> impl FnOnce(tonic::Status) -> anyhow::Error + '_ {
    move |s| anyhow::anyhow!("{what}: {} ({:?})", s.message(), s.code())
}

/// The result tables of experiment `id` (an id, id prefix or name).
pub(crate) async fn results(control: &mut client::Control, id: &str) -> anyhow::Result<Results> {
    let reply = control
        .results(pb::ResultsRequest { experiment_id: id.to_owned() })
        .await
        .map_err(status_err("results"))?;
    Ok(serde_json::from_str(&reply.into_inner().results_json)?)
}

/// The recorded episodes of experiment `id` (all, or only those kept as MCAP).
pub(crate) async fn episodes(
    control: &mut client::Control,
    id: &str,
    kept_only: bool,
) -> anyhow::Result<Vec<EpisodeRef>> {
    client::episodes(control, id, kept_only).await.map_err(status_err("episodes"))
}

/// Where experiment `id`'s numbers came from: its workers and builds, its times.
pub(crate) async fn provenance(control: &mut client::Control, id: &str) -> anyhow::Result<Provenance> {
    let reply = control
        .provenance(pb::ProvenanceRequest { experiment_id: id.to_owned() })
        .await
        .map_err(status_err("provenance"))?;
    Ok(serde_json::from_str(&reply.into_inner().provenance_json)?)
}
