//! Episodes as MCAP files: one file per episode, JSON-encoded channels that Foxglove
//! and any MCAP reader understand, read back by flywheel as training data.
//!
//! | channel | schema (jsonschema) | per control step |
//! | --- | --- | --- |
//! | `/joint_states` | `foxglove.JointStates` | joint names and positions (plots out of the box) |
//! | `/step` | `flywheel.Step` | observation, action, predicted action, reward stage, idle / perturbed / paused flags, action variance at queries |
//! | `/camera` | `foxglove.CompressedImage` | PNG frames, only in rendered episodes |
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
use serde::{Deserialize, Serialize};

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

const JOINT_STATES_SCHEMA: &str = r#"{"title":"foxglove.JointStates","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"joints":{"type":"array","items":{"type":"object","properties":{"name":{"type":"string"},"position":{"type":"number"}}}}}}"#;

const STEP_SCHEMA: &str = r#"{"title":"flywheel.Step","type":"object","properties":{"step":{"type":"integer"},"observation":{"type":"array","items":{"type":"number"}},"action":{"type":"array","items":{"type":"number"}},"predicted_action":{"type":["array","null"],"items":{"type":"number"}},"joints":{"type":"array","items":{"type":"number"}},"reward_stage":{"type":"integer"},"idle":{"type":"boolean"},"perturbed":{"type":"boolean"},"paused":{"type":"boolean"},"action_variance":{"type":["number","null"]},"coordinate_variance":{"type":"array","items":{"type":"number"}}}}"#;

const COMPRESSED_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;

#[derive(Serialize, Deserialize)]
struct Timestamp {
    sec: u64,
    nsec: u32,
}

impl Timestamp {
    fn from_ns(ns: u64) -> Timestamp {
        Timestamp { sec: ns / 1_000_000_000, nsec: (ns % 1_000_000_000) as u32 }
    }
}

/// `foxglove.CompressedImage` in its JSON form: bytes as base64.
#[derive(Serialize, Deserialize)]
struct CompressedImage {
    timestamp: Timestamp,
    frame_id: String,
    data: String,
    format: String,
}

#[derive(Serialize)]
struct JointState<'a> {
    name: &'a str,
    position: f64,
}

#[derive(Serialize)]
struct JointStates<'a> {
    timestamp: Timestamp,
    joints: Vec<JointState<'a>>,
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
    let joint_schema =
        writer.add_schema("foxglove.JointStates", "jsonschema", JOINT_STATES_SCHEMA.as_bytes());
    let joint_schema = joint_schema.map_err(mcap_err)?;
    let step_schema =
        writer.add_schema("flywheel.Step", "jsonschema", STEP_SCHEMA.as_bytes()).map_err(mcap_err)?;
    let no_metadata = BTreeMap::new();
    let joints =
        writer.add_channel(joint_schema, JOINT_STATES_TOPIC, "json", &no_metadata).map_err(mcap_err)?;
    let steps = writer.add_channel(step_schema, STEP_TOPIC, "json", &no_metadata).map_err(mcap_err)?;

    let period_ns = (1e9 / episode.meta.control_hz).round() as u64;
    let mut buf = Vec::new();
    for (sequence, step) in (0u32..).zip(&episode.steps) {
        let time = u64::from(step.step) * period_ns;
        let message = JointStates {
            timestamp: Timestamp::from_ns(time),
            joints: episode
                .meta
                .joint_names
                .iter()
                .zip(&step.joints)
                .map(|(name, &position)| JointState { name, position })
                .collect(),
        };
        let header = |channel_id| mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: time,
            publish_time: time,
        };
        serde_json::to_writer(&mut buf, &message).map_err(|e| json_err("joint states", e))?;
        writer.write_to_known_channel(&header(joints), &buf).map_err(mcap_err)?;
        buf.clear();
        serde_json::to_writer(&mut buf, step).map_err(|e| json_err("step", e))?;
        writer.write_to_known_channel(&header(steps), &buf).map_err(mcap_err)?;
        buf.clear();
    }

    if !episode.frames.is_empty() {
        let schema =
            writer.add_schema("foxglove.CompressedImage", "jsonschema", COMPRESSED_IMAGE_SCHEMA.as_bytes());
        let camera = writer.add_channel(schema.map_err(mcap_err)?, CAMERA_TOPIC, "json", &no_metadata);
        let camera = camera.map_err(mcap_err)?;
        for (sequence, frame) in (0u32..).zip(&episode.frames) {
            let time = u64::from(frame.step) * period_ns;
            let message = CompressedImage {
                timestamp: Timestamp::from_ns(time),
                frame_id: frame.camera.clone(),
                data: BASE64.encode(&frame.data),
                format: frame.format.clone(),
            };
            serde_json::to_writer(&mut buf, &message).map_err(|e| json_err("camera frame", e))?;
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
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let mut steps: Vec<Step> = Vec::new();
    // (log time, image): frames are numbered by step once the control rate is known.
    let mut images: Vec<(u64, CompressedImage, Vec<u8>)> = Vec::new();
    for_each_record(
        bytes,
        |record| {
            match record {
                mcap::records::Record::Metadata(m) if m.name == METADATA_NAME => {
                    meta = Some(meta_from_map(&m.metadata).map_err(json_err("metadata".into()))?);
                }
                mcap::records::Record::Channel(c) => {
                    topics.insert(c.id, c.topic);
                }
                mcap::records::Record::Message { header, data } => {
                    let topic = topics.get(&header.channel_id).map(String::as_str);
                    if topic == Some(STEP_TOPIC) {
                        let step: Step = serde_json::from_slice(&data)
                            .map_err(json_err(format!("step message {}", header.sequence)))?;
                        steps.push(step);
                    } else if topic == Some(CAMERA_TOPIC) {
                        let image: CompressedImage = serde_json::from_slice(&data)
                            .map_err(json_err(format!("camera message {}", header.sequence)))?;
                        let data = BASE64
                            .decode(image.data.as_bytes())
                            .map_err(|err| malformed(format!("camera message {}: {err}", header.sequence)))?;
                        images.push((header.log_time, image, data));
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
        .map(|(time, image, data)| Frame {
            step: (time / period_ns.max(1)) as u32,
            camera: image.frame_id,
            format: image.format,
            data,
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
