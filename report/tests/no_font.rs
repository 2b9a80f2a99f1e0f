//! Without a font the SVG is still written and only the PNG fails. A binary of its own:
//! the font is looked up once per process, and this one must never find it.

use flywheel_report::{Error, FontError, Rate, success_bars};

/// With FLYWHEEL_FONT naming a missing file, `success_bars` writes the SVG, leaves no
/// PNG (removing an earlier one), and fails with an error naming the PNG, the SVG and
/// the variable.
#[test]
fn without_a_font_the_svg_is_written_and_the_png_fails() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-font.ttf");
    // SAFETY: the only test in this binary sets the variable before anything in the
    // process reads the environment.
    unsafe { std::env::set_var("FLYWHEEL_FONT", &missing) };

    let stem = dir.path().join("fig3");
    let (svg, png) = (dir.path().join("fig3.svg"), dir.path().join("fig3.png"));
    std::fs::write(&png, b"a PNG from an earlier run").unwrap();
    let rate = Rate {
        arm: "base".to_string(),
        round: 0,
        successes: 1,
        episodes: 2,
        lo: 0.1,
        hi: 0.9,
        vs_previous: None,
    };
    let err = success_bars(&[rate], "no font", 0.95, &stem).unwrap_err();

    let Error::Font { path, svg: written, problem } = &err else { panic!("{err:?}") };
    assert_eq!((path, written), (&png, &svg));
    assert_eq!(problem, &FontError::EnvMissing { path: missing.clone() });
    let message = err.to_string();
    for part in
        [png.display().to_string(), svg.display().to_string(), format!("FLYWHEEL_FONT={}", missing.display())]
    {
        assert!(message.contains(&part), "{message:?} does not name {part:?}");
    }
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("base") && text.contains("50.0%"), "the SVG lacks the bar's text:\n{text}");
    assert!(!png.exists(), "a PNG is left without a font");
}
