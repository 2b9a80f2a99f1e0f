//! Conversions between the protobuf wire types and the coordinator's own: a job's
//! kind and payload as `pb::job::Work`, a worker's `pb::Capabilities`, and errors as
//! `tonic::Status`.

use flywheel_core::pipeline::JobKind;
use flywheel_core::schedule::Capabilities;
use proto::v1 as pb;
use tonic::Status;

/// An error of the coordinator's own making (serialising, the kernel's randomness),
/// not the caller's: INTERNAL with its message.
pub(super) fn internal(e: impl std::fmt::Display) -> Status {
    Status::internal(e.to_string())
}

/// The coordinator's errors as statuses: the database and the artifact store failing
/// is the server's fault (INTERNAL, with the message that names the file); another
/// coordinator holding the database is UNAVAILABLE.
impl From<crate::Error> for Status {
    fn from(e: crate::Error) -> Status {
        match e {
            crate::Error::InUse { .. } => Status::unavailable(e.to_string()),
            crate::Error::Open { .. }
            | crate::Error::Migrate { .. }
            | crate::Error::Sqlx(_)
            | crate::Error::Tokens(_)
            | crate::Error::Io { .. } => internal(e),
        }
    }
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

/// A registering worker's capabilities, as the scheduler places jobs by them (a worker
/// that sends none is `Capabilities::UNDECLARED`).
pub(super) fn capabilities(caps: &pb::Capabilities) -> Capabilities {
    Capabilities {
        slots: caps.slots,
        cores: caps.cores,
        cuda_devices: caps.cuda_devices,
        free_memory_bytes: caps.free_memory_bytes,
        can_train: caps.can_train,
    }
}
