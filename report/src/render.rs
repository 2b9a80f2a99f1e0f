//! What every figure shares: drawing once per backend, the files, the title and legend.
//!
//! Nothing drawn for the SVG asks plotters to measure text (no `caption`, no series
//! labels, no right-hand axis), so the SVG needs no font; the PNG does.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint};
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::style::{self, INK, SIZE};
use crate::{Error, Result};

/// A figure that can draw itself on any backend.
pub(crate) trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<(), DB>;
}

/// `STEM.svg` and `STEM.png` (the stem's own dots are kept: `fig.a` gives `fig.a.svg`).
pub(crate) fn paths(out_stem: &Path) -> (PathBuf, PathBuf) {
    let with = |ext: &str| {
        let mut name = out_stem.as_os_str().to_owned();
        name.push(".");
        name.push(ext);
        PathBuf::from(name)
    };
    (with("svg"), with("png"))
}

/// Draws `figure` into `STEM.svg`, then `STEM.png`; returns both paths.
pub(crate) fn write(figure: &impl Figure, out_stem: &Path) -> Result<Vec<PathBuf>> {
    let (svg, png) = paths(out_stem);
    if let Some(dir) = out_stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| Error::Io { path: dir.to_path_buf(), source })?;
    }
    let text = svg_text(figure, &svg)?;
    std::fs::write(&svg, text).map_err(|source| Error::Io { path: svg.clone(), source })?;

    if let Err(problem) = crate::font::ensure() {
        // A PNG left from an earlier run would no longer match the SVG.
        let _ = std::fs::remove_file(&png);
        return Err(Error::Font { path: png, svg, problem });
    }
    {
        let root = BitMapBackend::new(&png, SIZE).into_drawing_area();
        figure.draw(&root).map_err(drawn(&png))?;
        root.present().map_err(drawn(&png))?;
    }
    Ok(vec![svg, png])
}

/// [`write`] for a figure that may have nothing to draw (`None`: an error naming
/// `STEM.svg`).
pub(crate) fn write_drawn(figure: Option<impl Figure>, out_stem: &Path) -> Result<Vec<PathBuf>> {
    write(&figure.ok_or_else(|| no_rates(&paths(out_stem).0))?, out_stem)
}

/// A figure that may have nothing to draw as SVG text, written nowhere; errors name
/// `name` (`fig3-success.svg`).
pub(crate) fn svg_drawn(figure: Option<impl Figure>, name: &str) -> Result<String> {
    let path = Path::new(name);
    svg_text(&figure.ok_or_else(|| no_rates(path))?, path)
}

/// The figure as SVG text (which needs no font); errors name `path`.
fn svg_text(figure: &impl Figure, path: &Path) -> Result<String> {
    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, SIZE).into_drawing_area();
        figure.draw(&root).map_err(drawn(path))?;
        root.present().map_err(drawn(path))?;
    }
    Ok(text)
}

/// The error of a figure asked to draw no rates.
fn no_rates(svg: &Path) -> Error {
    Error::NoData { path: svg.to_path_buf(), what: "no rates".to_string() }
}

/// Turns a plotters error into one that names `path`.
fn drawn<E: std::error::Error + Send + Sync>(
    path: &Path,
) -> impl FnOnce(DrawingAreaErrorKind<E>) -> Error + '_ {
    move |e| Error::Draw { path: path.to_path_buf(), reason: e.to_string() }
}

/// Text in the figures' family, `size` pixels, dark.
pub(crate) fn text(size: u32) -> TextStyle<'static> {
    (crate::font::FAMILY, size).into_font().color(&INK)
}

/// Text anchored at `h`, `v` of its box.
pub(crate) fn anchored(size: u32, h: HPos, v: VPos) -> TextStyle<'static> {
    text(size).pos(Pos::new(h, v))
}

/// What a legend entry shows before its label.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Swatch {
    /// A line with a round marker on it.
    Marker(RGBColor),
    Line(RGBColor),
    Dashed(RGBColor),
    /// A filled box, with its alpha.
    Fill(RGBColor, f64),
}

#[derive(Debug, Clone)]
pub(crate) struct Entry {
    pub swatch: Swatch,
    pub label: String,
}

/// Fills the figure white, writes `title` centred at the top and `legend` in a row
/// under it; returns the area left for the chart.
pub(crate) fn frame<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    legend: &[Entry],
) -> DrawResult<DrawingArea<DB, Shift>, DB> {
    root.fill(&WHITE)?;
    let head_height = if legend.is_empty() { 56 } else { 92 };
    let (head, body) = root.split_vertically(head_height);
    let width = root.dim_in_pixel().0 as i32;
    head.draw(&Text::new(title, (width / 2, 14), anchored(style::TITLE_SIZE, HPos::Center, VPos::Top)))?;

    // Laid out by an estimate of the label widths (measuring needs a font, see above).
    let y = 70;
    let mut x = 90;
    for entry in legend {
        draw_swatch(&head, entry.swatch, x, y)?;
        let label = anchored(style::LABEL_SIZE, HPos::Left, VPos::Center);
        head.draw(&Text::new(entry.label.as_str(), (x + 40, y), label))?;
        x += 40 + estimated_width(&entry.label, style::LABEL_SIZE) + 32;
    }
    Ok(body)
}

fn draw_swatch<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    swatch: Swatch,
    x: i32,
    y: i32,
) -> DrawResult<(), DB> {
    let line = [(x, y), (x + 30, y)];
    match swatch {
        Swatch::Marker(c) => {
            area.draw(&PathElement::new(line, c.stroke_width(3)))?;
            area.draw(&Circle::new((x + 15, y), 6, c.filled()))
        }
        Swatch::Line(c) => area.draw(&PathElement::new(line, c.stroke_width(3))),
        Swatch::Dashed(c) => area.draw(&DashedPathElement::new(line, 8, 5, c.stroke_width(2))),
        Swatch::Fill(c, alpha) => {
            area.draw(&Rectangle::new([(x, y - 10), (x + 30, y + 10)], c.mix(alpha).filled()))
        }
    }
}

/// About how wide `label` is at `size` pixels in a sans-serif font.
fn estimated_width(label: &str, size: u32) -> i32 {
    (label.chars().count() as f64 * f64::from(size) * 0.6).ceil() as i32
}

/// Whiskers from `lo` to `hi` at `x`, caps `half_cap` wide either side (chart units).
pub(crate) fn whisker(x: f64, lo: f64, hi: f64, half_cap: f64, c: RGBColor) -> [PathElement<(f64, f64)>; 3] {
    let style = c.stroke_width(2);
    [
        PathElement::new(vec![(x, lo), (x, hi)], style),
        PathElement::new(vec![(x - half_cap, lo), (x + half_cap, lo)], style),
        PathElement::new(vec![(x - half_cap, hi), (x + half_cap, hi)], style),
    ]
}

/// `0.95` as `95%`, `0.975` as `97.5%`.
pub(crate) fn confidence_label(confidence: f64) -> String {
    format!("{}%", (confidence * 1000.0).round() / 10.0)
}

/// A rate in 0..1 as a percentage with one decimal: `62.5%`.
pub(crate) fn percent(rate: f64) -> String {
    format!("{:.1}%", rate * 100.0)
}

/// An interval end in 0..1 as a percentage for the chart, clamped into 0..100.
pub(crate) fn pct_clamped(x: f64) -> f64 {
    if x.is_finite() { (x * 100.0).clamp(0.0, 100.0) } else { 0.0 }
}

/// A linear axis with the ticks given: plotters' own `with_key_points` lacks the
/// formatter `configure_mesh` asks for, and its f64 axis picks ticks such as 0.5.
#[derive(Debug, Clone)]
pub(crate) struct Ticked {
    range: std::ops::Range<f64>,
    ticks: Vec<f64>,
}

impl Ticked {
    pub(crate) fn new(range: std::ops::Range<f64>, ticks: impl IntoIterator<Item = f64>) -> Ticked {
        Ticked { range, ticks: ticks.into_iter().collect() }
    }
}

impl Ranged for Ticked {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        RangedCoordf64::from(self.range.clone()).map(value, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() { Vec::new() } else { self.ticks.clone() }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.range.clone()
    }
}

/// The y axis of the success figures: percent, ticks every 20, room for labels above 100.
pub(crate) fn percent_axis() -> Ticked {
    Ticked::new(0.0..116.0, [0.0, 20.0, 40.0, 60.0, 80.0, 100.0])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stem keeps its dots and gains one extension per format.
    #[test]
    fn paths_append_the_extension() {
        let (svg, png) = paths(Path::new("out/fig.round0"));
        assert_eq!(svg, Path::new("out/fig.round0.svg"));
        assert_eq!(png, Path::new("out/fig.round0.png"));
    }

    #[test]
    fn labels() {
        assert_eq!(confidence_label(0.95), "95%");
        assert_eq!(confidence_label(0.975), "97.5%");
        assert_eq!(percent(5.0 / 8.0), "62.5%");
        assert_eq!(pct_clamped(1.2), 100.0);
        assert_eq!(pct_clamped(f64::NAN), 0.0);
    }
}
