//! The paper's figures as SVG and PNG, and a Markdown page that shows them.
//!
//! Plain data in, files out: each figure function takes the numbers to draw and an
//! output stem, writes `STEM.svg` and `STEM.png` (creating the stem's folder), and
//! returns both paths.
//!
//! - [`success_bars`]: Fig. 3, success per arm with interval whiskers;
//! - [`rounds_lines`]: Figs. 5-6, success across improvement rounds;
//! - [`success_bars_svg`], [`rounds_lines_svg`]: the same as SVG text, for the
//!   coordinator's dashboard;
//! - [`joint_motion`]: Fig. 2, one episode's joint motion with its idle segments and
//!   perturbed steps;
//! - [`gain_vs_idle`]: the regime study's PIP gain against the share of failures
//!   that idle, a point per sweep point;
//! - [`markdown`]: a summary page linking the files;
//! - [`docs`]: the pages of `docs/results`, from what `flywheel publish` recorded.
//!
//! Text in the PNGs is drawn with a TrueType font found at run time (see [`font`]):
//! `FLYWHEEL_FONT`, else DejaVu Sans (Debian `fonts-dejavu-core`, which
//! `scripts/setup.sh` installs). The SVG is always written, since SVG text needs no
//! glyphs; without a font only the PNG fails, with [`Error::Font`].

pub mod docs;
pub mod font;
mod gain;
mod motion;
mod render;
mod rounds;
mod style;
mod success;
#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};

pub use font::FontError;
pub use gain::gain_vs_idle;
pub use motion::joint_motion;
pub use rounds::{rounds_lines, rounds_lines_svg};
pub use success::{success_bars, success_bars_svg};

/// One bar or point: an arm's success in one round.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Rate {
    pub arm: String,
    pub round: u32,
    pub successes: u64,
    pub episodes: u64,
    /// The interval on the rate, in 0..1.
    pub lo: f64,
    pub hi: f64,
    /// From round 1 on: the arm's paired difference to its own previous round.
    #[serde(default)]
    pub vs_previous: Option<Change>,
}

/// A paired difference in success rate (0..1 units) with its interval and McNemar p.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Change {
    pub difference: f64,
    pub lo: f64,
    pub hi: f64,
    pub p: f64,
}

impl Change {
    /// `+5.0 [-1.2, +11.2] p 0.031`, in points.
    pub fn label(&self) -> String {
        format!(
            "{:+.1} [{:+.1}, {:+.1}] p {:.3}",
            100.0 * self.difference,
            100.0 * self.lo,
            100.0 * self.hi,
            self.p
        )
    }
}

impl Rate {
    /// The success rate in 0..1 (0 without episodes).
    pub fn rate(&self) -> f64 {
        if self.episodes == 0 { 0.0 } else { self.successes as f64 / self.episodes as f64 }
    }
}

/// An experiment's Figs. 3 and 5-6, from its results: what `flywheel report` writes
/// and the dashboard serves.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentFigures {
    rates: Vec<Rate>,
    title: String,
    confidence: f64,
}

impl ExperimentFigures {
    pub fn of(results: &flywheel_core::results::Results) -> ExperimentFigures {
        ExperimentFigures {
            rates: rates(results),
            title: format!("{}: {}", results.name, results.task),
            confidence: results.confidence,
        }
    }

    /// Whether there are rounds past 0 (and so a Fig. 5 to draw).
    pub fn has_rounds(&self) -> bool {
        self.rates.iter().any(|r| r.round > 0)
    }

    fn round0(&self) -> Vec<Rate> {
        self.rates.iter().filter(|r| r.round == 0).cloned().collect()
    }

    fn success_title(&self) -> String {
        format!("{}, success per arm", self.title)
    }

    fn rounds_title(&self) -> String {
        format!("{}, success across improvement rounds", self.title)
    }

    /// Fig. 3 (round 0) into `STEM.svg` and `STEM.png`.
    pub fn success(&self, out_stem: &Path) -> Result<Vec<PathBuf>> {
        success_bars(&self.round0(), &self.success_title(), self.confidence, out_stem)
    }

    pub fn success_svg(&self) -> Result<String> {
        success_bars_svg(&self.round0(), &self.success_title(), self.confidence)
    }

    /// Figs. 5-6 into `STEM.svg` and `STEM.png`.
    pub fn rounds(&self, out_stem: &Path) -> Result<Vec<PathBuf>> {
        rounds_lines(&self.rates, &self.rounds_title(), self.confidence, out_stem)
    }

    pub fn rounds_svg(&self) -> Result<String> {
        rounds_lines_svg(&self.rates, &self.rounds_title(), self.confidence)
    }
}

/// The figures' data from an experiment's results: one rate per result row.
pub fn rates(results: &flywheel_core::results::Results) -> Vec<Rate> {
    results
        .rows
        .iter()
        .map(|r| Rate {
            arm: r.name.clone(),
            round: r.round,
            successes: r.summary.successes,
            episodes: r.summary.episodes,
            lo: r.interval.lo,
            hi: r.interval.hi,
            vs_previous: r.vs_previous.as_ref().map(|p| Change {
                difference: p.difference,
                lo: p.interval.lo,
                hi: p.interval.hi,
                p: p.p_value,
            }),
        })
        .collect()
}

/// One episode to draw for Fig. 2.
#[derive(Debug, Clone)]
pub struct Trace<'a> {
    pub label: String,
    pub episode: &'a flywheel_core::episode::Episode,
}

/// The files a report wrote, in the order they were written.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Figures {
    pub files: Vec<PathBuf>,
}

/// What went wrong writing a figure; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: cannot draw the figure: {reason}")]
    Draw { path: PathBuf, reason: String },
    #[error("{path}: {problem} (the SVG, {svg}, was written)")]
    Font { path: PathBuf, svg: PathBuf, problem: FontError },
    #[error("{path}: nothing to draw: {what}")]
    NoData { path: PathBuf, what: String },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A short Markdown page: `title` as the heading, `table`, `notes` as a list, then each
/// figure (files sharing a stem) as one image, the SVG when there is one, with links
/// to all its files. Paths are written relative to `dir` when they lie under it.
///
/// A `table` whose lines all start with `|` is a Markdown table and goes in as it is;
/// any other text is preformatted and goes in a fenced block.
pub fn markdown(title: &str, table: &str, notes: &[String], files: &[PathBuf], dir: &Path) -> String {
    let mut md = format!("# {title}\n\n");
    let table = table.trim_end();
    if !table.is_empty() {
        let is_markdown =
            table.lines().filter(|l| !l.trim().is_empty()).all(|l| l.trim_start().starts_with('|'));
        if is_markdown {
            md.push_str(table);
            md.push_str("\n\n");
        } else {
            md.push_str(&format!("```text\n{table}\n```\n\n"));
        }
    }
    for note in notes {
        md.push_str(&format!("- {note}\n"));
    }
    if !notes.is_empty() {
        md.push('\n');
    }

    md += &figure_links(files, dir, Caption::Name);
    md.truncate(md.trim_end().len());
    md.push('\n');
    md
}

/// What an image's text says of its figure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Caption {
    /// The stem's file name (`fig2`).
    Name,
    /// The stem relative to the page's folder (`aloha-insertion/fig2`).
    Path,
}

/// Each figure (files sharing a stem, in the order of their first file) as one image,
/// its SVG when it has one, else its PNG, captioned as `caption` says, followed by
/// links to all its files, each figure's files in the given order. Paths are written
/// relative to `dir` when they lie under it.
pub fn figure_links(files: &[PathBuf], dir: &Path, caption: Caption) -> String {
    let mut md = String::new();
    let mut figures: Vec<(PathBuf, Vec<&PathBuf>)> = Vec::new();
    for file in files {
        let stem = file.with_extension("");
        match figures.iter_mut().find(|(s, _)| *s == stem) {
            Some((_, group)) => group.push(file),
            None => figures.push((stem, vec![file])),
        }
    }
    for (stem, group) in &figures {
        let name = match (caption, stem.strip_prefix(dir)) {
            (Caption::Path, Ok(relative)) => relative.to_string_lossy().into_owned(),
            _ => stem.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        };
        let has = |ext: &str| group.iter().find(|f| f.extension().is_some_and(|e| e == ext));
        if let Some(image) = has("svg").or_else(|| has("png")) {
            md.push_str(&format!("![{name}]({})\n\n", link_target(image, dir)));
        }
        let links: Vec<String> = group
            .iter()
            .map(|f| {
                let text = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                format!("[{text}]({})", link_target(f, dir))
            })
            .collect();
        md.push_str(&links.join(" · "));
        md.push_str("\n\n");
    }
    md
}

/// `file` relative to `dir`, in angle brackets when it holds characters that end a bare
/// Markdown link target.
fn link_target(file: &Path, dir: &Path) -> String {
    let text = file.strip_prefix(dir).unwrap_or(file).to_string_lossy().into_owned();
    if text.contains([' ', '(', ')']) { format!("<{text}>") } else { text }
}
