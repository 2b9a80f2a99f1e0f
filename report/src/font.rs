//! The font the PNGs' text is drawn with, found and registered once per process.
//!
//! plotters (feature `ab_glyph`) draws text only with fonts registered by
//! `plotters::style::register_font`, which wants `'static` bytes: the first PNG (or a
//! call to [`ensure`]) reads the file, leaks it (once per process) and registers it as
//! `sans-serif`, the family every figure uses. The outcome, font or error, is kept for
//! the life of the process, so it is safe to call from any number of threads.
//!
//! Where the font comes from: the file named by `FLYWHEEL_FONT` when that is set (and
//! nothing else then), else the first of [`DEFAULT_FONTS`] that exists.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The environment variable naming a `.ttf` (or `.otf`) file to draw text with.
pub const FONT_ENV: &str = "FLYWHEEL_FONT";

/// Where DejaVu Sans lies on Debian and Ubuntu (`fonts-dejavu-core`), Fedora and Arch.
pub const DEFAULT_FONTS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// The family name the font is registered under and the figures ask for.
pub(crate) const FAMILY: &str = "sans-serif";

/// Why no font could be registered.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FontError {
    #[error(
        "no font to draw the PNG's text with (tried {}): install fonts-dejavu-core \
         (scripts/setup.sh does) or set {FONT_ENV} to a .ttf file",
        list(tried)
    )]
    Missing { tried: Vec<PathBuf> },
    #[error("{FONT_ENV}={}: no such file: point it at a .ttf file or unset it", path.display())]
    EnvMissing { path: PathBuf },
    #[error("font {}: {reason}", path.display())]
    Unreadable { path: PathBuf, reason: String },
    #[error("font {}: not a TrueType or OpenType font", path.display())]
    Invalid { path: PathBuf },
}

fn list(paths: &[PathBuf]) -> String {
    paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
}

/// Finds, reads and registers the font on the first call; later calls return the
/// first call's outcome. Returns the font file used.
pub fn ensure() -> Result<&'static Path, FontError> {
    static FONT: OnceLock<Result<PathBuf, FontError>> = OnceLock::new();
    FONT.get_or_init(|| {
        let path = find(std::env::var_os(FONT_ENV), |p| p.is_file())?;
        register(&path)?;
        Ok(path)
    })
    .as_ref()
    .map(PathBuf::as_path)
    .map_err(Clone::clone)
}

/// The font file to use, given the value of `FLYWHEEL_FONT` and a test for a file.
fn find(env: Option<OsString>, exists: impl Fn(&Path) -> bool) -> Result<PathBuf, FontError> {
    if let Some(path) = env.filter(|v| !v.is_empty()).map(PathBuf::from) {
        return if exists(&path) { Ok(path) } else { Err(FontError::EnvMissing { path }) };
    }
    let tried: Vec<PathBuf> = DEFAULT_FONTS.iter().map(PathBuf::from).collect();
    tried.iter().find(|p| exists(p)).cloned().ok_or(FontError::Missing { tried })
}

fn register(path: &Path) -> Result<(), FontError> {
    let bytes = std::fs::read(path)
        .map_err(|e| FontError::Unreadable { path: path.to_path_buf(), reason: e.to_string() })?;
    // register_font keeps a reference for the life of the process; this runs once.
    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    plotters::style::register_font(FAMILY, plotters::style::FontStyle::Normal, bytes)
        .map_err(|_| FontError::Invalid { path: path.to_path_buf() })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// FLYWHEEL_FONT wins when set, and a missing file there is an error naming it
    /// rather than a silent fall back to DejaVu.
    #[test]
    fn the_env_var_is_the_only_candidate_when_set() {
        let all = |_: &Path| true;
        assert_eq!(find(Some("/x/my.ttf".into()), all), Ok(PathBuf::from("/x/my.ttf")));
        let err = find(Some("/x/my.ttf".into()), |_| false).unwrap_err();
        assert_eq!(err, FontError::EnvMissing { path: "/x/my.ttf".into() });
        assert_eq!(
            err.to_string(),
            "FLYWHEEL_FONT=/x/my.ttf: no such file: point it at a .ttf file or unset it"
        );
    }

    /// Without the variable (or with it empty) the first existing default is used, and
    /// when none exists the error lists every path tried and says how to fix it.
    #[test]
    fn defaults_are_tried_in_order() {
        let second = |p: &Path| p == Path::new(DEFAULT_FONTS[1]);
        assert_eq!(find(None, second), Ok(PathBuf::from(DEFAULT_FONTS[1])));
        assert_eq!(find(Some("".into()), second), Ok(PathBuf::from(DEFAULT_FONTS[1])));
        let message = find(None, |_| false).unwrap_err().to_string();
        for path in DEFAULT_FONTS {
            assert!(message.contains(path), "{message}");
        }
        assert!(message.contains("fonts-dejavu-core") && message.contains(FONT_ENV), "{message}");
    }

    /// A file that is not a font is refused by name.
    #[test]
    fn a_file_that_is_not_a_font_is_invalid() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("not-a-font.ttf");
        std::fs::write(&path, b"hello").unwrap();
        assert_eq!(register(&path), Err(FontError::Invalid { path: path.clone() }));
    }
}
