//! The figures drawn from hand-made data, checked through the files they leave.

use std::path::{Path, PathBuf};

use flywheel_core::episode::{EndReason, Episode, EpisodeMeta, Step};
use flywheel_core::idle::Segment;

use crate::style::{self, svg_hex};
use crate::{Error, Rate, Trace, joint_motion, markdown, rounds_lines, success_bars};

fn rate(arm: &str, round: u32, successes: u64, episodes: u64) -> Rate {
    let p = successes as f64 / episodes as f64;
    Rate {
        arm: arm.to_string(),
        round,
        successes,
        episodes,
        lo: (p - 0.1).max(0.0),
        hi: (p + 0.1).min(1.0),
        vs_previous: None,
    }
}

fn step(i: u32, q: f64, perturbed: bool) -> Step {
    Step {
        step: i,
        observation: vec![q],
        action: vec![q, 0.0],
        predicted_action: None,
        joints: vec![q, 0.0],
        reward_stage: 0,
        idle: false,
        perturbed,
        paused: false,
        action_variance: None,
        coordinate_variance: vec![],
    }
}

/// Ten steps at 10 Hz: moving 0.1 a step, still over steps 4..8, moving again; step
/// 8 perturbed when `perturbed`.
fn episode(idle_segments: Vec<Segment>, perturbed: bool, success: bool) -> Episode {
    let q = [0.0, 0.1, 0.2, 0.3, 0.4, 0.4, 0.4, 0.4, 0.5, 0.6];
    let steps: Vec<Step> = (0..10).map(|i| step(i, q[i as usize], perturbed && i == 8)).collect();
    Episode {
        meta: EpisodeMeta {
            task: "peg-slot".to_string(),
            seed: 3,
            initial_joints: vec![0.0, 0.0],
            initial_objects: vec![],
            policy: "abc123".to_string(),
            strategy: "pip".to_string(),
            params: "{}".to_string(),
            joint_names: vec!["j0".to_string(), "j1".to_string()],
            control_hz: 10.0,
            success,
            max_reward: if success { 4 } else { 1 },
            end: if success { EndReason::Success } else { EndReason::MaxSteps },
            steps: steps.len() as u32,
            idle_segments,
        },
        steps,
        frames: vec![],
    }
}

/// The SVG text, after checking that it is one `<svg>` element.
#[track_caller]
fn read_svg(path: &Path) -> String {
    let svg = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let trimmed = svg.trim();
    assert!(trimmed.starts_with("<svg") && trimmed.ends_with("</svg>"), "not an svg document: {path:?}");
    assert_eq!(svg.matches("<text").count(), svg.matches("</text>").count(), "unbalanced <text> in {path:?}");
    svg
}

/// The contents of the SVG's `<text>` elements, trimmed and unescaped.
fn texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|rest| {
            let body = &rest[rest.find('>')? + 1..rest.find("</text>")?];
            Some(
                body.trim()
                    .replace("&lt;", "<")
                    .replace("&gt;", ">")
                    .replace("&quot;", "\"")
                    .replace("&amp;", "&"),
            )
        })
        .collect()
}

/// The `<rect>` elements filled with `hex`.
fn rects_filled(svg: &str, hex: &str) -> usize {
    let fill = format!("fill=\"{hex}\"");
    svg.split("<rect")
        .skip(1)
        .filter(|rest| rest[..rest.find("/>").unwrap_or(rest.len())].contains(&fill))
        .count()
}

/// `(width, height)` from the PNG's IHDR, after checking the signature.
#[track_caller]
fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(bytes.len() > 24, "{path:?}: {} bytes", bytes.len());
    assert_eq!(bytes[..8], [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1A, b'\n'], "{path:?}: no PNG signature");
    assert_eq!(&bytes[12..16], b"IHDR", "{path:?}: first chunk is not IHDR");
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

#[track_caller]
fn assert_written(files: &[PathBuf], stem: &Path) -> String {
    let svg = PathBuf::from(format!("{}.svg", stem.display()));
    let png = PathBuf::from(format!("{}.png", stem.display()));
    assert_eq!(files, [svg.clone(), png.clone()]);
    assert_eq!(png_size(&png), (1000, 600));
    read_svg(&svg)
}

#[track_caller]
fn assert_has(texts: &[String], want: &str) {
    assert!(texts.iter().any(|t| t == want), "no text {want:?} among {texts:?}");
}

/// Fig. 3: a bar per arm, named and labelled with its percentage, in both formats;
/// an arm's later round is not drawn.
#[test]
fn success_bars_name_each_arm_and_write_its_percentage() {
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("figs/fig3");
    let rates =
        [rate("base", 0, 5, 8), rate("pip", 0, 7, 8), rate("base", 1, 8, 8), rate("noise & rnd", 0, 0, 8)];
    let files = success_bars(&rates, "Success in round 0", 0.95, &stem).unwrap();
    let svg = assert_written(&files, &stem);
    let texts = texts(&svg);
    for want in ["Success in round 0", "base", "pip", "noise & rnd", "62.5%", "87.5%", "0.0%"] {
        assert_has(&texts, want);
    }
    assert!(texts.iter().any(|t| t.contains("95% interval")), "{texts:?}");
    assert!(!texts.iter().any(|t| t == "100.0%"), "base's round 1 was drawn: {texts:?}");
    // One filled bar per arm, in the arms' colours.
    for i in 0..3 {
        assert_eq!(rects_filled(&svg, &svg_hex(style::arm(i))), 1, "arm {i}");
    }
}

/// Figs. 5-6: only arms seen in two or more rounds get a line, with a tick per round.
#[test]
fn rounds_lines_draw_the_arms_that_span_rounds() {
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("fig5");
    let rates = [
        rate("pip", 0, 4, 10),
        rate("base", 0, 3, 10),
        rate("pip", 2, 9, 10),
        rate("pip", 1, 6, 10),
        rate("noise", 0, 2, 10),
        Rate {
            vs_previous: Some(crate::Change { difference: 0.3, lo: 0.05, hi: 0.55, p: 0.07 }),
            ..rate("noise", 1, 5, 10)
        },
    ];
    let files = rounds_lines(&rates, "Improvement rounds", 0.9, &stem).unwrap();
    let texts = texts(&assert_written(&files, &stem));
    for want in ["Improvement rounds", "pip", "noise", "0", "1", "2", "round", "+30.0 [+5.0, +55.0] p 0.070"]
    {
        assert_has(&texts, want);
    }
    assert!(!texts.iter().any(|t| t == "base"), "base has one round and was drawn: {texts:?}");
    assert!(!texts.iter().any(|t| t == "0.5" || t == "1.5"), "non-integer round ticks: {texts:?}");
    assert!(texts.iter().any(|t| t.contains("90% interval")), "{texts:?}");
}

/// Figs. 5-6 before any improvement round: every arm is drawn.
#[test]
fn rounds_lines_draw_every_arm_when_none_spans_rounds() {
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("fig5");
    let files =
        rounds_lines(&[rate("pip", 0, 4, 10), rate("base", 0, 3, 10)], "Round 0", 0.95, &stem).unwrap();
    let texts = texts(&assert_written(&files, &stem));
    assert_has(&texts, "pip");
    assert_has(&texts, "base");
}

/// Fig. 2: the idle segment is shaded, the perturbed step marked, epsilon labelled,
/// and the outcome is in the title.
#[test]
fn joint_motion_shades_idle_segments_and_marks_perturbations() {
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("fig2-idle");
    let ep = episode(vec![Segment { start: 4, end: 8 }], true, false);
    let trace = Trace { label: "pip seed 3".to_string(), episode: &ep };
    let files = joint_motion(&trace, Some(0.05), &stem).unwrap();
    let svg = assert_written(&files, &stem);
    let texts = texts(&svg);
    for want in ["pip seed 3: failure (out of steps)", "idle", "perturbed", "ε = 0.05", "time (s)"] {
        assert_has(&texts, want);
    }
    // The segment and its legend swatch.
    assert_eq!(rects_filled(&svg, &svg_hex(style::IDLE)), 2);
    assert!(svg.contains(&format!("fill=\"{}\"", svg_hex(style::PERTURBED))), "no perturbed marker");
}

/// Fig. 2 without idle segments, perturbations or epsilon: nothing shaded, nothing
/// marked, no legend entries for them.
#[test]
fn joint_motion_without_idle_segments_shades_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("fig2-plain");
    let ep = episode(vec![], false, true);
    let trace = Trace { label: "base seed 3".to_string(), episode: &ep };
    let files = joint_motion(&trace, None, &stem).unwrap();
    let svg = assert_written(&files, &stem);
    let texts = texts(&svg);
    assert_has(&texts, "base seed 3: success");
    assert!(!texts.iter().any(|t| t == "idle" || t == "perturbed" || t.starts_with("ε")), "{texts:?}");
    assert_eq!(rects_filled(&svg, &svg_hex(style::IDLE)), 0);
    assert!(!svg.contains(&svg_hex(style::PERTURBED)), "a perturbed marker without perturbations");
}

/// An episode of one step has no motion to draw but still gives a figure.
#[test]
fn joint_motion_of_a_single_step_draws_empty_axes() {
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("one");
    let mut ep = episode(vec![], false, false);
    ep.steps.truncate(1);
    let files = joint_motion(&Trace { label: "x".to_string(), episode: &ep }, Some(0.1), &stem).unwrap();
    assert_written(&files, &stem);
}

/// No rates is an error naming the file that was not written.
#[test]
fn no_rates_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("empty");
    let err = success_bars(&[], "t", 0.95, &stem).unwrap_err();
    assert!(matches!(err, Error::NoData { .. }), "{err:?}");
    assert_eq!(err.to_string(), format!("{}.svg: nothing to draw: no rates", stem.display()));
    assert!(rounds_lines(&[], "t", 0.95, &stem).is_err());
    assert!(!dir.path().join("empty.svg").exists());
}

/// A stem whose folder cannot be made fails with the folder's name and the reason.
#[test]
fn an_unwritable_stem_names_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "").unwrap();
    let err = success_bars(&[rate("base", 0, 1, 2)], "t", 0.95, &file.join("fig3")).unwrap_err();
    let Error::Io { path, .. } = &err else { panic!("{err:?}") };
    assert_eq!(path, &file);
    assert!(err.to_string().starts_with(&file.display().to_string()), "{err}");
}

/// The summary: heading, the preformatted table fenced, notes, and each figure shown
/// once (its SVG) with links to both files, relative to the page's folder.
#[test]
fn markdown_links_figures_relative_to_its_folder() {
    let dir = Path::new("/out/report");
    let files = [
        dir.join("fig3.svg"),
        dir.join("fig3.png"),
        dir.join("eps 2/fig2.png"),
        PathBuf::from("/elsewhere/x.svg"),
    ];
    let table = "arm   success\nbase  5/8\n";
    let md = markdown("Experiment peg", table, &["seed 7".to_string()], &files, dir);
    let want = "# Experiment peg

```text
arm   success
base  5/8
```

- seed 7

![fig3](fig3.svg)

[fig3.svg](fig3.svg) · [fig3.png](fig3.png)

![fig2](<eps 2/fig2.png>)

[fig2.png](<eps 2/fig2.png>)

![x](/elsewhere/x.svg)

[x.svg](/elsewhere/x.svg)
";
    assert_eq!(md, want);
}

/// A Markdown table goes in as it is, not fenced.
#[test]
fn markdown_keeps_a_markdown_table() {
    let table = "| arm | success |\n| --- | --- |\n| base | 5/8 |";
    let md = markdown("t", table, &[], &[], Path::new("."));
    assert_eq!(md, format!("# t\n\n{table}\n"));
}
