//! Helpers shared by the integration tests.

use std::path::PathBuf;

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

/// The `flywheel` executable cargo built for these tests.
pub fn flywheel_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_flywheel"))
}
