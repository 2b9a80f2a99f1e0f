//! Conversions between the protobuf wire types and the coordinator's own: a job's
//! kind and payload as `pb::job::Work`, and errors as `tonic::Status`.

use flywheel_core::pipeline::JobKind;
use proto::v1 as pb;
use tonic::Status;

pub(super) fn internal(e: impl std::fmt::Display) -> Status {
    Status::internal(e.to_string())
}

/// The work a job carries, from its kind and payload.
pub(super) fn work_of(kind: JobKind, payload: String) -> pb::job::Work {
    match kind {
        JobKind::Rollout => pb::job::Work::RolloutJson(payload),
        JobKind::Demos => pb::job::Work::DemosJson(payload),
        JobKind::Train => pb::job::Work::TrainJson(payload),
        JobKind::FineTune => pb::job::Work::FinetuneJson(payload),
    }
}

/// The kind and payload of a job's work (the inverse of [`work_of`]).
pub(super) fn unpack(work: &pb::job::Work) -> (JobKind, &str) {
    match work {
        pb::job::Work::RolloutJson(p) => (JobKind::Rollout, p),
        pb::job::Work::DemosJson(p) => (JobKind::Demos, p),
        pb::job::Work::TrainJson(p) => (JobKind::Train, p),
        pb::job::Work::FinetuneJson(p) => (JobKind::FineTune, p),
    }
}
