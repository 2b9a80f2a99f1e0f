//! Scripted demonstrations end to end: success rates, pauses, MCAP files.

use flywheel_core::script::PauseConfig;
use worker::demos::{DemoRun, generate};
use worker::episode_file::{read_episode, write_episode};
use worker::render::RenderConfig;

use crate::support::assert_same_episode;

fn job<'a>(task: &'a str, episodes: usize, pauses: &'a PauseConfig, out: &'a std::path::Path) -> DemoRun<'a> {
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
            ("/joint_states".into(), "foxglove.JointStates".into(), "jsonschema".into()),
            ("/step".into(), "flywheel.Step".into(), "jsonschema".into())
        ]
    );
    let first = mcap::MessageStream::new(&bytes).unwrap().next().unwrap().unwrap();
    let joint_states: serde_json::Value = serde_json::from_slice(&first.data).unwrap();
    assert_eq!(joint_states["joints"][0]["name"], "x");
    assert_eq!(joint_states["timestamp"], serde_json::json!({"sec": 0, "nsec": 0}));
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
