//! flywheel's gRPC wire types, generated from `flywheel.proto` and `policy.proto` at
//! build time, and the Foxglove schemas its episode files' standard channels use.
//!
//! This is the only crate that knows protobuf: other crates convert these messages to
//! their own domain types in one place.

#[allow(clippy::all, missing_debug_implementations, unused_qualifications)]
pub mod v1 {
    tonic::include_proto!("flywheel.v1");
}

/// The policy service (`policy.proto`): how workers query a policy served elsewhere.
#[allow(clippy::all, missing_debug_implementations, unused_qualifications)]
pub mod policy {
    pub mod v1 {
        tonic::include_proto!("flywheel.policy.v1");
    }
}

/// Foxglove's well-known schemas of the episode files' standard channels
/// (`foxglove/*.proto`): `/joint_states` as `JointStates`, `/camera` as
/// `CompressedImage`, which Foxglove and Rerun decode natively.
#[allow(clippy::all, missing_debug_implementations, unused_qualifications)]
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));

    /// Their encoding and decoding.
    pub use prost::Message;
}

/// The protobuf well-known type the Foxglove schemas use (`google.protobuf.Timestamp`),
/// generated here rather than taken from `prost-types`.
#[allow(clippy::all, missing_debug_implementations, unused_qualifications)]
pub mod google {
    pub mod protobuf {
        include!(concat!(env!("OUT_DIR"), "/google.protobuf.rs"));
    }
}

/// flywheel's own channel of the episode files (`/step`: `flywheel.episode.Step`,
/// `flywheel/episode.proto`).
#[allow(clippy::all, missing_debug_implementations, unused_qualifications)]
pub mod episode {
    include!(concat!(env!("OUT_DIR"), "/flywheel.episode.rs"));
}

/// The `FileDescriptorSet` of the episode files' schemas (Foxglove's and
/// `flywheel.episode`), their imports included: the data of an MCAP schema record with
/// encoding `protobuf` for any of their messages, as Foxglove, Rerun and the `mcap`
/// readers build their descriptor pools from it.
pub const EPISODE_DESCRIPTORS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/episode.fds"));

/// What a policy server's `Describe` names its protocol.
pub const POLICY_PROTOCOL: &str = "flywheel.policy.v1";

/// Largest message either side accepts; artifacts travel in chunks below it.
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;
/// The size of an artifact chunk, both ways.
pub const CHUNK_BYTES: usize = 1 << 20;

/// The trailer with which a server marks a refusal as worth retrying after that many
/// milliseconds (gRPC's retry pushback): the coordinator sets it when too many uploads
/// are in progress, and workers retry such refusals.
pub const RETRY_PUSHBACK: &str = "grpc-retry-pushback-ms";

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::v1::{Capabilities, Versions};

    /// The generated types encode and decode losslessly, nested messages included.
    #[test]
    fn capabilities_round_trip() {
        let caps = Capabilities {
            slots: 16,
            can_train: true,
            cores: 8,
            cuda_devices: 1,
            free_memory_bytes: 64 << 30,
            versions: Some(Versions {
                flywheel: "0.1.0".into(),
                mujoco: "3.17.0".into(),
                libtorch: "2.13.0+cu130".into(),
            }),
        };
        let bytes = caps.encode_to_vec();
        assert_eq!(Capabilities::decode(bytes.as_slice()).unwrap(), caps);
        // Field 1 (slots), varint 16: the wire format really is protobuf.
        assert_eq!(&bytes[..2], &[0x08, 16]);
    }
}
