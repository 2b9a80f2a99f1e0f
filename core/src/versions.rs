//! The native library versions flywheel is pinned to, and the check that a running
//! process loaded exactly those.

use std::fmt;

/// MuJoCo release that `mujoco-rs 7.0.0` was generated against.
pub const MUJOCO: &str = "3.17.0";
/// PyTorch release whose libtorch `tch 0.26.0` expects.
pub const LIBTORCH: &str = "2.13.0";

/// A native library whose loaded version differs from the pinned one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mismatch {
    pub library: &'static str,
    pub expected: &'static str,
    pub found: String,
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {} is loaded but flywheel is pinned to {}", self.library, self.found, self.expected)
    }
}

impl std::error::Error for Mismatch {}

/// Checks a reported version against the pinned one. Local build tags such as the
/// `+cu130` of a PyTorch wheel are ignored: they name the build, not the release.
pub fn check(library: &'static str, expected: &'static str, found: &str) -> Result<(), Mismatch> {
    let release = found.trim().split_once('+').map_or(found.trim(), |(r, _)| r);
    if release == expected {
        Ok(())
    } else {
        Err(Mismatch { library, expected, found: found.trim().to_owned() })
    }
}

/// Extracts `__version__` from the `version.py` that a PyTorch wheel ships beside its
/// libraries (`__version__ = '2.13.0+cu130'`).
pub fn parse_torch_version_py(text: &str) -> Option<&str> {
    text.lines().find_map(|line| {
        let rest = line.trim().strip_prefix("__version__")?.trim_start().strip_prefix('=')?;
        let rest = rest.trim();
        let quote = rest.chars().next().filter(|c| *c == '\'' || *c == '"')?;
        let inner = &rest[1..];
        inner.find(quote).map(|end| &inner[..end])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_release_passes() {
        assert_eq!(check("MuJoCo", MUJOCO, "3.17.0"), Ok(()));
    }

    #[test]
    fn local_build_tag_is_ignored() {
        assert_eq!(check("libtorch", LIBTORCH, "2.13.0+cu130\n"), Ok(()));
        assert_eq!(check("libtorch", LIBTORCH, "2.13.0+cpu"), Ok(()));
    }

    #[test]
    fn other_release_is_a_mismatch_that_names_both() {
        let err = check("libtorch", LIBTORCH, "2.12.1+cpu").unwrap_err();
        assert_eq!(err.found, "2.12.1+cpu");
        assert_eq!(err.to_string(), "libtorch 2.12.1+cpu is loaded but flywheel is pinned to 2.13.0");
        // A prefix is not a match.
        assert!(check("MuJoCo", MUJOCO, "3.17.01").is_err());
        assert!(check("MuJoCo", MUJOCO, "").is_err());
    }

    #[test]
    fn torch_version_py_is_parsed() {
        let text = "from typing import Optional\n\n__all__ = ['__version__']\n__version__ = '2.13.0+cu130'\ndebug = False\n";
        assert_eq!(parse_torch_version_py(text), Some("2.13.0+cu130"));
        assert_eq!(parse_torch_version_py("__version__ = \"2.13.0\""), Some("2.13.0"));
        assert_eq!(parse_torch_version_py("__version__ = 2"), None);
        assert_eq!(parse_torch_version_py("__version__ = '2.13"), None);
        assert_eq!(parse_torch_version_py("version = '2.13.0'"), None);
    }
}
