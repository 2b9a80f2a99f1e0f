//! Episodes as MCAP files: one file per episode, every channel protobuf: the standard
//! ones in Foxglove's schemas, which Foxglove and Rerun decode natively, flywheel's own
//! in `flywheel/episode.proto`; read back by flywheel as training data.
//!
//! | channel | encoding, schema | per control step |
//! | --- | --- | --- |
//! | `/joint_states` | protobuf `foxglove.JointStates` | joint names and positions (plots out of the box) |
//! | `/step` | protobuf `flywheel.episode.Step` | observation, action, predicted action, reward stage, idle / perturbed / paused flags, action variance at queries |
//! | `/camera` | protobuf `foxglove.CompressedImage` | PNG frames, only in rendered episodes |
//!
//! The schema records hold the `FileDescriptorSet` of `proto/foxglove/` and
//! `proto/flywheel/episode.proto` ([`proto::EPISODE_DESCRIPTORS`]). Files written before
//! read as they did (`/step` in JSON until Dec 23, 2026, and the standard channels
//! too before that, the image as base64): a channel's message encoding says which it is.
//!
//! The episode's [`EpisodeMeta`] is a metadata record named `flywheel.episode`, one
//! JSON value per field. Message times are simulated time from the episode start, so
//! the same episode gives the same bytes.

use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};

use base64::Engine;
use base64::engine::general_purpose::STANDARD as BASE64;
use flywheel_core::episode::Frame;
use flywheel_core::episode::{Episode, EpisodeMeta, Step};
use proto::episode::{Step as StepMessage, Values};
use proto::foxglove::{CompressedImage, JointState, JointStates, Message};
use serde::Deserialize;

pub const JOINT_STATES_TOPIC: &str = "/joint_states";
pub const STEP_TOPIC: &str = "/step";
pub const CAMERA_TOPIC: &str = "/camera";
pub const METADATA_NAME: &str = "flywheel.episode";

/// What can go wrong reading or writing an episode file; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a valid MCAP file: {source}")]
    Mcap { path: PathBuf, source: mcap::McapError },
    #[error("{path}: {what}: {source}")]
    Json { path: PathBuf, what: String, source: serde_json::Error },
    #[error("{path}: {what}")]
    Malformed { path: PathBuf, what: String },
}

/// A step as its `/step` message.
fn step_message(step: &Step) -> StepMessage {
    StepMessage {
        step: step.step,
        observation: step.observation.clone(),
        action: step.action.clone(),
        predicted_action: step.predicted_action.clone().map(|values| Values { values }),
        joints: step.joints.clone(),
        reward_stage: u32::from(step.reward_stage),
        idle: step.idle,
        perturbed: step.perturbed,
        paused: step.paused,
        action_variance: step.action_variance,
        coordinate_variance: step.coordinate_variance.clone(),
    }
}

/// A `/step` message as the step; `None` when its reward stage is not a byte.
fn step_of(m: StepMessage) -> Option<Step> {
    Some(Step {
        step: m.step,
        observation: m.observation,
        action: m.action,
        predicted_action: m.predicted_action.map(|v| v.values),
        joints: m.joints,
        reward_stage: u8::try_from(m.reward_stage).ok()?,
        idle: m.idle,
        perturbed: m.perturbed,
        paused: m.paused,
        action_variance: m.action_variance,
        coordinate_variance: m.coordinate_variance,
    })
}

/// `foxglove.CompressedImage` in the JSON form of files written before the protobuf
/// channels: bytes as base64.
#[derive(Deserialize)]
struct JsonCompressedImage {
    frame_id: String,
    data: String,
    format: String,
}

/// A message time as protobuf's well-known timestamp.
fn timestamp(ns: u64) -> proto::google::protobuf::Timestamp {
    proto::google::protobuf::Timestamp {
        seconds: (ns / 1_000_000_000) as i64,
        nanos: (ns % 1_000_000_000) as i32,
    }
}

/// Writes `episode` to `path` (zstd-compressed chunks), replacing any file there.
pub fn write_episode(path: &Path, episode: &Episode) -> Result<(), RecordError> {
    let io_err = |source| RecordError::Io { path: path.to_path_buf(), source };
    let file = std::fs::File::create(path).map_err(io_err)?;
    let mut out = std::io::BufWriter::new(file);
    write_to(&mut out, path, episode)?;
    out.flush().map_err(io_err)
}

/// Writes `episode` as MCAP into any seekable writer; `path` only names it in errors.
pub fn write_to<W: Write + Seek>(w: W, path: &Path, episode: &Episode) -> Result<(), RecordError> {
    let mcap_err = |source| RecordError::Mcap { path: path.to_path_buf(), source };
    let json_err =
        |what: &str, source| RecordError::Json { path: path.to_path_buf(), what: what.to_owned(), source };
    let mut writer = mcap::WriteOptions::new()
        .profile("")
        .library(concat!("flywheel ", env!("CARGO_PKG_VERSION")))
        .compression(Some(mcap::Compression::Zstd))
        .create(w)
        .map_err(mcap_err)?;
    let joint_schema = writer.add_schema("foxglove.JointStates", "protobuf", proto::EPISODE_DESCRIPTORS);
    let joint_schema = joint_schema.map_err(mcap_err)?;
    let step_schema = writer.add_schema("flywheel.episode.Step", "protobuf", proto::EPISODE_DESCRIPTORS);
    let step_schema = step_schema.map_err(mcap_err)?;
    let no_metadata = BTreeMap::new();
    let joints =
        writer.add_channel(joint_schema, JOINT_STATES_TOPIC, "protobuf", &no_metadata).map_err(mcap_err)?;
    let steps = writer.add_channel(step_schema, STEP_TOPIC, "protobuf", &no_metadata).map_err(mcap_err)?;

    let period_ns = (1e9 / episode.meta.control_hz).round() as u64;
    let mut buf = Vec::new();
    for (sequence, step) in (0u32..).zip(&episode.steps) {
        let time = u64::from(step.step) * period_ns;
        let message = JointStates {
            timestamp: Some(timestamp(time)),
            joints: (episode.meta.joint_names.iter().zip(&step.joints))
                .map(|(name, &position)| JointState {
                    name: name.clone(),
                    position: Some(position),
                    ..JointState::default()
                })
                .collect(),
        };
        let header = |channel_id| mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: time,
            publish_time: time,
        };
        message.encode(&mut buf).expect("a Vec grows");
        writer.write_to_known_channel(&header(joints), &buf).map_err(mcap_err)?;
        buf.clear();
        step_message(step).encode(&mut buf).expect("a Vec grows");
        writer.write_to_known_channel(&header(steps), &buf).map_err(mcap_err)?;
        buf.clear();
    }

    if !episode.frames.is_empty() {
        let schema = writer.add_schema("foxglove.CompressedImage", "protobuf", proto::EPISODE_DESCRIPTORS);
        let camera = writer.add_channel(schema.map_err(mcap_err)?, CAMERA_TOPIC, "protobuf", &no_metadata);
        let camera = camera.map_err(mcap_err)?;
        for (sequence, frame) in (0u32..).zip(&episode.frames) {
            let time = u64::from(frame.step) * period_ns;
            let message = CompressedImage {
                timestamp: Some(timestamp(time)),
                frame_id: frame.camera.clone(),
                data: frame.data.clone(),
                format: frame.format.clone(),
            };
            message.encode(&mut buf).expect("a Vec grows");
            let header = mcap::records::MessageHeader {
                channel_id: camera,
                sequence,
                log_time: time,
                publish_time: time,
            };
            writer.write_to_known_channel(&header, &buf).map_err(mcap_err)?;
            buf.clear();
        }
    }

    let metadata = meta_to_map(&episode.meta).map_err(|e| json_err("metadata", e))?;
    writer
        .write_metadata(&mcap::records::Metadata { name: METADATA_NAME.to_owned(), metadata })
        .map_err(mcap_err)?;
    writer.finish().map_err(mcap_err)?;
    Ok(())
}

/// One entry per metadata field, each value the field's JSON.
fn meta_to_map(meta: &EpisodeMeta) -> serde_json::Result<BTreeMap<String, String>> {
    let serde_json::Value::Object(fields) = serde_json::to_value(meta)? else {
        unreachable!("EpisodeMeta serialises to an object")
    };
    fields.into_iter().map(|(key, value)| Ok((key, serde_json::to_string(&value)?))).collect()
}

fn meta_from_map(map: &BTreeMap<String, String>) -> serde_json::Result<EpisodeMeta> {
    let fields = map
        .iter()
        .map(|(key, value)| Ok((key.clone(), serde_json::from_str(value)?)))
        .collect::<serde_json::Result<serde_json::Map<_, _>>>()?;
    serde_json::from_value(serde_json::Value::Object(fields))
}

/// Reads an episode file back.
pub fn read_episode(path: &Path) -> Result<Episode, RecordError> {
    let bytes = std::fs::read(path).map_err(|source| RecordError::Io { path: path.to_path_buf(), source })?;
    read_from(&bytes, path)
}

/// The longest MCAP record (a step, a camera frame, a decompressed chunk's record) a
/// reader accepts. The `mcap` crate's own readers size buffers from lengths in the file
/// (a flipped bit in a chunk asked for exabytes, and aborted the process), so records
/// are read through its sans-io reader with this limit.
pub const RECORD_LIMIT: usize = 64 << 20;

/// Every record of an MCAP file, in order, with chunks decompressed.
fn for_each_record(
    bytes: &[u8],
    mut each: impl FnMut(mcap::records::Record<'_>) -> Result<(), RecordError>,
    mcap_err: impl Fn(mcap::McapError) -> RecordError,
) -> Result<(), RecordError> {
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let mut reader =
        LinearReader::new_with_options(LinearReaderOptions::default().with_record_length_limit(RECORD_LIMIT));
    let mut at = 0;
    while let Some(event) = reader.next_event() {
        match event.map_err(&mcap_err)? {
            LinearReadEvent::ReadRequest(n) => {
                let len = n.min(bytes.len() - at);
                reader.insert(len).copy_from_slice(&bytes[at..at + len]);
                reader.notify_read(len);
                at += len;
            }
            LinearReadEvent::Record { data, opcode } => {
                each(mcap::parse_record(opcode, data).map_err(&mcap_err)?)?
            }
        }
    }
    Ok(())
}

/// Reads an episode from MCAP bytes; `path` only names it in errors.
pub fn read_from(bytes: &[u8], path: &Path) -> Result<Episode, RecordError> {
    let mcap_err = |source| RecordError::Mcap { path: path.to_path_buf(), source };
    let malformed = |what: String| RecordError::Malformed { path: path.to_path_buf(), what };
    let json_err = |what: String| move |source| RecordError::Json { path: path.to_path_buf(), what, source };
    let mut meta = None;
    // Each channel's topic and message encoding.
    let mut channels: BTreeMap<u16, (String, String)> = BTreeMap::new();
    let mut steps: Vec<Step> = Vec::new();
    // (log time, image): frames are numbered by step once the control rate is known.
    let mut images: Vec<(u64, CompressedImage)> = Vec::new();
    for_each_record(
        bytes,
        |record| {
            match record {
                mcap::records::Record::Metadata(m) if m.name == METADATA_NAME => {
                    meta = Some(meta_from_map(&m.metadata).map_err(json_err("metadata".into()))?);
                }
                mcap::records::Record::Channel(c) => {
                    channels.insert(c.id, (c.topic, c.message_encoding));
                }
                mcap::records::Record::Message { header, data } => {
                    let Some((topic, encoding)) = channels.get(&header.channel_id) else { return Ok(()) };
                    if topic == STEP_TOPIC {
                        let what = || format!("step message {}", header.sequence);
                        let step: Step = if encoding == "protobuf" {
                            let message = StepMessage::decode(data.as_ref())
                                .map_err(|err| malformed(format!("{}: {err}", what())))?;
                            let stage = message.reward_stage;
                            step_of(message)
                                .ok_or_else(|| malformed(format!("{}: reward stage {stage}", what())))?
                        } else {
                            serde_json::from_slice(&data).map_err(json_err(what()))?
                        };
                        steps.push(step);
                    } else if topic == CAMERA_TOPIC {
                        let what = || format!("camera message {}", header.sequence);
                        let image = if encoding == "protobuf" {
                            CompressedImage::decode(data.as_ref())
                                .map_err(|err| malformed(format!("{}: {err}", what())))?
                        } else {
                            let json: JsonCompressedImage =
                                serde_json::from_slice(&data).map_err(json_err(what()))?;
                            let data = BASE64
                                .decode(json.data.as_bytes())
                                .map_err(|err| malformed(format!("{}: {err}", what())))?;
                            CompressedImage {
                                timestamp: None,
                                frame_id: json.frame_id,
                                data,
                                format: json.format,
                            }
                        };
                        images.push((header.log_time, image));
                    }
                }
                _ => {}
            }
            Ok(())
        },
        mcap_err,
    )?;
    let meta = meta.ok_or_else(|| malformed(format!("no {METADATA_NAME} metadata record")))?;
    let period_ns = (1e9 / meta.control_hz).round() as u64;
    let frames = images
        .into_iter()
        .map(|(time, image)| Frame {
            step: (time / period_ns.max(1)) as u32,
            camera: image.frame_id,
            format: image.format,
            data: image.data,
        })
        .collect();
    if steps.len() != meta.steps as usize {
        return Err(malformed(format!("metadata says {} steps, the file has {}", meta.steps, steps.len())));
    }
    if let Some((i, s)) = steps.iter().enumerate().find(|(i, s)| s.step as usize != *i) {
        return Err(malformed(format!("step message {i} is numbered {}", s.step)));
    }
    Ok(Episode { meta, steps, frames })
}
