//! Scripted demonstrations end to end: success rates, pauses, MCAP files (written with
//! the Foxglove protobuf channels, older JSON ones still read).

use std::path::Path;

use flywheel_core::script::PauseConfig;
use proto::foxglove::{JointStates, Message};
use proto::google::protobuf::Timestamp;
use worker::demos::{DemoRun, generate};
use worker::episode_file::{read_episode, write_episode};
use worker::render::RenderConfig;

use crate::support::assert_same_episode;

fn job<'a>(task: &'a str, episodes: usize, pauses: &'a PauseConfig, out: &'a Path) -> DemoRun<'a> {
    DemoRun { task, episodes, seed: 2026, pauses, out, threads: 2, assets: None, render: None }
}

/// Without pauses the scripted experts succeed on at least 90% of seeds on
/// aloha-transfer-cube, 80% on aloha-insertion and 95% on peg-slot (60 seeds each).
#[test]
fn scripted_experts_succeed_often_enough() {
    let off = PauseConfig::off();
    for (task, min_rate) in [("peg-slot", 0.95), ("aloha-transfer-cube", 0.9), ("aloha-insertion", 0.8)] {
        let dir = tempfile::tempdir().unwrap();
        let summary = generate(&job(task, 60, &off, dir.path()), &|_| {}).unwrap();
        let rate = summary.kept as f64 / 60.0;
        eprintln!("{task}: scripted expert success {}/60 = {rate:.3}", summary.kept);
        assert!(rate >= min_rate, "{task}: success rate {rate} < {min_rate}: {:?}", summary.failures);
        assert_eq!(summary.paused_share, 0.0);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), summary.kept, "one file per kept episode");
    }
}

/// With teleoperation-like pauses the demos still succeed, are longer, and a real
/// share of their steps is paused, only at the configured sites.
#[test]
fn paused_demos_pause_where_configured() {
    let dir = tempfile::tempdir().unwrap();
    let pauses = PauseConfig { probability: 1.0, sites: vec!["insertion".into()], ..PauseConfig::teleop() };
    let summary = generate(&job("peg-slot", 8, &pauses, dir.path()), &|_| {}).unwrap();
    assert_eq!(summary.kept, 8, "{:?}", summary.failures);
    assert!(summary.paused_share > 0.04 && summary.mean_steps > 291.0 + 14.0, "{summary:?}");
    let episode = read_episode(&summary.files[0]).unwrap();
    let first_pause = episode.steps.iter().position(|s| s.paused).unwrap();
    // The insertion site is script step 210 and the clock only stops there.
    assert_eq!(first_pause, 210);
    let pause_len = episode.steps[first_pause..].iter().take_while(|s| s.paused).count();
    assert!((15..=60).contains(&pause_len), "pause of {pause_len} steps");
    // While paused the hand trembles but stays put: under 2 mm from where it stopped.
    let anchor = &episode.steps[first_pause].action;
    for step in &episode.steps[first_pause..first_pause + pause_len] {
        let d: f64 = (0..3).map(|i| (step.action[i] - anchor[i]).powi(2)).sum::<f64>().sqrt();
        assert!(d < 0.002, "moved {d} m while paused");
    }
}

/// Two runs with the same seed write byte-identical files, whatever the threads.
#[test]
fn demos_are_byte_identical_across_runs() {
    let pauses = PauseConfig::teleop();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let first =
        generate(&DemoRun { threads: 1, ..job("aloha-transfer-cube", 3, &pauses, a.path()) }, &|_| {})
            .unwrap();
    let second =
        generate(&DemoRun { threads: 2, ..job("aloha-transfer-cube", 3, &pauses, b.path()) }, &|_| {})
            .unwrap();
    assert_eq!(first.kept, second.kept);
    assert!(first.kept > 0);
    for (x, y) in first.files.iter().zip(&second.files) {
        assert_eq!(x.file_name(), y.file_name());
        assert!(std::fs::read(x).unwrap() == std::fs::read(y).unwrap(), "{} differs", x.display());
    }
}

/// An episode written as MCAP reads back equal, field for field, and its file has the
/// channels and schemas that Foxglove recognises.
#[test]
fn mcap_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let pauses = PauseConfig::teleop();
    let summary = generate(&job("peg-slot", 1, &pauses, dir.path()), &|_| {}).unwrap();
    let episode = read_episode(&summary.files[0]).unwrap();
    assert_eq!(episode.meta.task, "peg-slot");
    assert!(episode.meta.success);
    assert_eq!(episode.steps.len(), episode.meta.steps as usize);

    let again = dir.path().join("again.mcap");
    write_episode(&again, &episode).unwrap();
    assert_same_episode(&read_episode(&again).unwrap(), &episode);
    assert_eq!(std::fs::read(&again).unwrap(), std::fs::read(&summary.files[0]).unwrap());

    let bytes = std::fs::read(&again).unwrap();
    let summary = mcap::read::Summary::read(&bytes).unwrap().expect("a summary section");
    let mut channels: Vec<(String, String, String)> = summary
        .channels
        .values()
        .map(|c| {
            let schema = c.schema.as_ref().unwrap();
            (c.topic.clone(), schema.name.clone(), schema.encoding.clone())
        })
        .collect();
    channels.sort();
    assert_eq!(
        channels,
        [
            ("/joint_states".into(), "foxglove.JointStates".into(), "protobuf".into()),
            ("/step".into(), "flywheel.episode.Step".into(), "protobuf".into())
        ]
    );
    let joints = summary.channels.values().find(|c| c.topic == "/joint_states").unwrap();
    assert_eq!(joints.message_encoding, "protobuf");
    assert!(joints.schema.as_ref().unwrap().data.as_ref() == proto::EPISODE_DESCRIPTORS);
    let first = mcap::MessageStream::new(&bytes).unwrap().next().unwrap().unwrap();
    let joint_states = JointStates::decode(first.data.as_ref()).unwrap();
    assert_eq!(joint_states.timestamp, Some(Timestamp { seconds: 0, nanos: 0 }));
    let names: Vec<&str> = joint_states.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, episode.meta.joint_names);
    let positions: Vec<f64> = joint_states.joints.iter().map(|j| j.position.unwrap()).collect();
    assert_eq!(positions, episode.steps[0].joints);
}

/// A file written before the protobuf channels (`tests/fixtures/episode-json-channels.mcap`:
/// `/joint_states`, `/step` and `/camera` in JSON, the PNGs as base64, by build
/// f3dd399) reads as it did; written again it has the protobuf channels and reads back
/// the same episode, frames included.
#[test]
fn files_with_json_channels_still_read() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/episode-json-channels.mcap");
    let old = read_episode(&fixture).unwrap();
    assert_eq!((old.meta.task.as_str(), old.meta.steps, old.steps.len()), ("peg-slot", 390, 390));
    let steps: Vec<u32> = old.frames.iter().map(|f| f.step).collect();
    assert_eq!(steps, [0, 100, 200, 300]);
    assert!(old.frames.iter().all(|f| f.format == "png" && f.data.starts_with(b"\x89PNG")));
    let dir = tempfile::tempdir().unwrap();
    let again = dir.path().join("again.mcap");
    write_episode(&again, &old).unwrap();
    let new = read_episode(&again).unwrap();
    assert_same_episode(&new, &old);
    assert_eq!(new.frames, old.frames);
    let bytes = std::fs::read(&again).unwrap();
    let summary = mcap::read::Summary::read(&bytes).unwrap().unwrap();
    let encoding = |topic: &str| {
        let c = summary.channels.values().find(|c| c.topic == topic).unwrap();
        (c.message_encoding.clone(), c.schema.as_ref().unwrap().name.clone())
    };
    assert_eq!(encoding("/camera"), ("protobuf".into(), "foxglove.CompressedImage".into()));
    assert_eq!(encoding("/step"), ("protobuf".into(), "flywheel.episode.Step".into()));
    // The same episode is smaller now than all-JSON f3dd399 wrote it.
    let (before, now) = (std::fs::metadata(&fixture).unwrap().len(), bytes.len() as u64);
    eprintln!("the fixture's episode: {before} bytes as f3dd399 wrote it, {now} now");
    assert!(now < before, "{now} bytes now, {before} before");
}

/// A truncated file is refused with an error that names it.
#[test]
fn truncated_mcap_is_refused_with_its_path() {
    let dir = tempfile::tempdir().unwrap();
    let pauses = PauseConfig::off();
    let summary = generate(&job("peg-slot", 1, &pauses, dir.path()), &|_| {}).unwrap();
    let bytes = std::fs::read(&summary.files[0]).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = read_episode(&cut).unwrap_err().to_string();
    assert!(err.starts_with(&format!("{}: not a valid MCAP file", cut.display())), "{err}");
}

/// `--render` records real camera frames: PNGs of the configured size that show a
/// scene (not a blank buffer), stored on `/camera` and read back unchanged.
#[test]
fn rendered_demo_has_real_frames() {
    let dir = tempfile::tempdir().unwrap();
    let pauses = PauseConfig::off();
    let render = RenderConfig { camera: None, width: 160, height: 120, every: 100 };
    let job = DemoRun { render: Some(&render), ..job("peg-slot", 1, &pauses, dir.path()) };
    let summary = generate(&job, &|_| {}).unwrap();
    let episode = read_episode(&summary.files[0]).unwrap();
    let steps: Vec<u32> = episode.frames.iter().map(|f| f.step).collect();
    assert_eq!(steps, [0, 100, 200]);
    for frame in &episode.frames {
        assert_eq!((frame.camera.as_str(), frame.format.as_str()), ("overview", "png"));
        let decoder = png::Decoder::new(std::io::Cursor::new(&frame.data));
        let mut reader = decoder.read_info().unwrap();
        let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut pixels).unwrap();
        assert_eq!((info.width, info.height), (160, 120));
        let distinct: std::collections::BTreeSet<&[u8]> = pixels.chunks(3).collect();
        assert!(distinct.len() > 20, "frame {} has only {} colours", frame.step, distinct.len());
    }
}

/// The official MCAP reader with its protobuf decoder (`tests/peers/mcap_reader.py`,
/// the setup's venv) builds a descriptor pool from each schema record and decodes
/// every message of a rendered demo: the joints, their positions and times are the
/// episode's steps, `/step`'s fields the steps themselves, the images its frames, byte
/// for byte.
#[test]
fn the_official_mcap_reader_decodes_the_protobuf_channels() {
    let dir = tempfile::tempdir().unwrap();
    let pauses = PauseConfig::teleop();
    let render = RenderConfig { camera: None, width: 32, height: 24, every: 50 };
    let job = DemoRun { render: Some(&render), ..job("peg-slot", 1, &pauses, dir.path()) };
    let summary = generate(&job, &|_| {}).unwrap();
    let episode = read_episode(&summary.files[0]).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/mcap_reader.py");
    let out = std::process::Command::new(crate::support::venv_python())
        .arg(&script)
        .arg(&summary.files[0])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    let read: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        read["encodings"]["/joint_states"],
        serde_json::json!(["protobuf", "protobuf", "foxglove.JointStates"])
    );
    assert_eq!(
        read["encodings"]["/camera"],
        serde_json::json!(["protobuf", "protobuf", "foxglove.CompressedImage"])
    );
    assert_eq!(
        read["encodings"]["/step"],
        serde_json::json!(["protobuf", "protobuf", "flywheel.episode.Step"])
    );
    let steps = read["steps"].as_array().unwrap();
    assert_eq!(steps.len(), episode.steps.len());
    for (message, step) in steps.iter().zip(&episode.steps) {
        let want = serde_json::json!({
            "step": step.step,
            "observation": step.observation,
            "action": step.action,
            "predicted_action": step.predicted_action,
            "joints": step.joints,
            "reward_stage": step.reward_stage,
            "idle": step.idle,
            "perturbed": step.perturbed,
            "paused": step.paused,
            "action_variance": step.action_variance,
            "coordinate_variance": step.coordinate_variance,
        });
        assert_eq!(message, &want, "step {}", step.step);
    }
    assert!(episode.steps.iter().any(|s| s.paused), "a paused demo, so the flags are seen set");
    let period_ns = (1e9 / episode.meta.control_hz).round() as u64;
    let time = |step: u32| {
        let ns = u64::from(step) * period_ns;
        serde_json::json!([ns / 1_000_000_000, ns % 1_000_000_000])
    };
    let joint_states = read["joint_states"].as_array().unwrap();
    assert_eq!(joint_states.len(), episode.steps.len());
    for (message, step) in joint_states.iter().zip(&episode.steps) {
        assert_eq!(serde_json::json!([message["sec"], message["nsec"]]), time(step.step));
        assert_eq!(message["names"], serde_json::json!(episode.meta.joint_names));
        assert_eq!(message["positions"], serde_json::json!(step.joints), "step {}", step.step);
    }
    let camera = read["camera"].as_array().unwrap();
    assert_eq!(camera.len(), episode.frames.len());
    assert!(camera.len() > 3);
    for (message, frame) in camera.iter().zip(&episode.frames) {
        assert_eq!(serde_json::json!([message["sec"], message["nsec"]]), time(frame.step));
        assert_eq!(
            (message["frame_id"].as_str(), message["format"].as_str()),
            (Some("overview"), Some("png"))
        );
        assert_eq!(message["data"], flywheel_core::bundle::sha256_hex(&frame.data));
    }
}
