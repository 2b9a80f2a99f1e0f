//! Helpers shared by the integration tests.

use std::path::PathBuf;

use flywheel_core::episode::Episode;
use worker::native::AssetsDir;

/// Asserts `|got - want| <= tol`, printing both values and the difference.
#[track_caller]
pub fn assert_close(what: &str, got: f64, want: f64, tol: f64) {
    let diff = (got - want).abs();
    assert!(diff <= tol, "{what}: expected {want}, got {got} (difference {diff:e} > tolerance {tol:e})");
}

/// The assets directory that `scripts/setup.sh` made; panics with the fix if missing.
#[track_caller]
pub fn assets() -> AssetsDir {
    AssetsDir::resolve(None).unwrap_or_else(|err| panic!("{err}"))
}

/// The Python of `scripts/setup.sh`'s venv (numpy, pyarrow, grpcio), for the tests'
/// peers in Python.
#[track_caller]
pub fn venv_python() -> PathBuf {
    worker::native::BUILT_IN_ASSETS
        .map(|a| std::path::Path::new(a).with_file_name("venv").join("bin/python3"))
        .filter(|p| p.is_file())
        .expect("the venv of scripts/setup.sh")
}

/// The `flywheel` executable cargo built for these tests.
pub fn flywheel_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_flywheel"))
}

/// Asserts two episodes are equal, naming the first field or step that differs
/// instead of printing both episodes whole.
#[track_caller]
pub fn assert_same_episode(got: &Episode, want: &Episode) {
    assert_eq!(got.meta, want.meta, "episode metadata");
    assert_eq!(got.steps.len(), want.steps.len(), "number of steps");
    for (g, w) in got.steps.iter().zip(&want.steps) {
        assert_eq!(g, w, "step {}", w.step);
    }
}
