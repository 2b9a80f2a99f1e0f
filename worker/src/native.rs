//! Facts about the native libraries and assets this process uses.

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The version string of the libmujoco this process loaded (`mj_versionString`).
pub fn mujoco_version() -> &'static str {
    mujoco_rs::mujoco_version()
}

/// The version of the libtorch this process loaded, read from the `version.py` that
/// the torch wheel keeps next to the `lib/` directory of the loaded `libtorch_cpu.so`.
///
/// libtorch has no runtime version call, so this asks the dynamic loader (through
/// `/proc/self/maps`) which file it mapped, rather than trusting a build-time path.
pub fn libtorch_version() -> Result<String> {
    // Any call into libtorch guarantees that the library is mapped.
    let _ = tch::utils::get_num_threads();
    let lib = loaded_library_path("libtorch_cpu.so")?;
    let version_py = lib
        .parent()
        .and_then(Path::parent)
        .map(|torch_dir| torch_dir.join("version.py"))
        .ok_or_else(|| Error::Libtorch(format!("{}: not inside a torch package", lib.display())))?;
    let text = std::fs::read_to_string(&version_py)
        .map_err(|err| Error::Libtorch(format!("{}: {err}", version_py.display())))?;
    flywheel_core::versions::parse_torch_version_py(&text)
        .map(str::to_owned)
        .ok_or_else(|| Error::Libtorch(format!("{}: no __version__ line", version_py.display())))
}

/// The path of the loaded libtorch_cpu.so.
pub fn libtorch_path() -> Result<PathBuf> {
    let _ = tch::utils::get_num_threads();
    loaded_library_path("libtorch_cpu.so")
}

fn loaded_library_path(file_name: &str) -> Result<PathBuf> {
    let maps = std::fs::read_to_string("/proc/self/maps")
        .map_err(|err| Error::Libtorch(format!("/proc/self/maps: {err}")))?;
    maps.lines()
        .filter_map(|line| line.split_whitespace().nth(5))
        .map(Path::new)
        .find(|path| path.file_name().is_some_and(|name| name == file_name))
        .map(Path::to_path_buf)
        .ok_or_else(|| Error::Libtorch(format!("{file_name} is not mapped into this process")))
}

/// Threads libtorch uses for intra-op parallelism.
pub fn libtorch_threads() -> i32 {
    tch::utils::get_num_threads()
}

/// Where the task assets (gym-aloha's MJCF scenes and meshes) are, and who said so.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AssetsDir {
    pub path: PathBuf,
    /// `"FLYWHEEL_ASSETS"`, `"--assets"` or `"built in"`: where the path came from.
    pub source: &'static str,
}

/// The environment variable that overrides the assets directory.
pub const ASSETS_ENV: &str = "FLYWHEEL_ASSETS";

/// Where a release bundle keeps the assets, relative to its root (`bin/..`).
pub const BUNDLE_ASSETS: &str = "share/flywheel/assets";

/// The assets directory that `scripts/setup.sh` made, baked in when this crate was built.
pub const BUILT_IN_ASSETS: Option<&str> = option_env!("FLYWHEEL_BUILD_ASSETS");

impl AssetsDir {
    /// Resolves the assets directory: an explicit path wins, then `FLYWHEEL_ASSETS`,
    /// then a release bundle's own (`share/flywheel/assets` beside the binary's `bin/`,
    /// see `scripts/bundle.sh`), then the directory baked in at build time. Fails if it
    /// does not exist.
    pub fn resolve(explicit: Option<&Path>) -> Result<AssetsDir> {
        let bundled = std::env::current_exe()
            .ok()
            .and_then(|exe| Some(exe.parent()?.parent()?.join(BUNDLE_ASSETS)))
            .filter(|dir| dir.is_dir());
        let dir = if let Some(path) = explicit {
            AssetsDir { path: path.to_path_buf(), source: "--assets" }
        } else if let Some(path) = std::env::var_os(ASSETS_ENV) {
            AssetsDir { path: PathBuf::from(path), source: ASSETS_ENV }
        } else if let Some(path) = bundled {
            AssetsDir { path, source: "the bundle's" }
        } else {
            AssetsDir { path: PathBuf::from(BUILT_IN_ASSETS.unwrap_or(".deps/assets")), source: "built in" }
        };
        if dir.path.is_dir() {
            Ok(dir)
        } else {
            Err(Error::AssetsMissing { path: dir.path, source_of_path: dir.source })
        }
    }

    /// `given`, or else the directory [`AssetsDir::resolve`] finds.
    pub fn given_or_resolved(given: Option<&AssetsDir>) -> Result<AssetsDir> {
        match given {
            Some(dir) => Ok(dir.clone()),
            None => AssetsDir::resolve(None),
        }
    }

    /// The path of a scene file inside the directory; fails if it is not there.
    pub fn scene(&self, file_name: &str) -> Result<PathBuf> {
        let path = self.path.join(file_name);
        if path.is_file() { Ok(path) } else { Err(Error::SceneMissing { path }) }
    }
}
