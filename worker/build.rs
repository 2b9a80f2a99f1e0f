//! Bakes runpaths to the native libraries into every binary of the package, so that
//! `flywheel` and the test binaries start without LD_LIBRARY_PATH, from any directory.
//!
//! The library directories come from the env vars that `.cargo/config.toml` sets to
//! paths inside `.deps/` (made by `scripts/setup.sh`). The root package reuses this
//! file as its build script.

use std::env;
use std::path::{Path, PathBuf};

fn main() {
    // MUJOCO_DYNAMIC_LINK_DIR holds libmujoco.so itself; LIBTORCH holds lib/.
    for (var, sub) in [("MUJOCO_DYNAMIC_LINK_DIR", ""), ("LIBTORCH", "lib")] {
        println!("cargo::rerun-if-env-changed={var}");
        let Some(dir) = env::var_os(var) else {
            println!("cargo::warning={var} is not set: run scripts/setup.sh from the repository root");
            continue;
        };
        let dir = Path::new(&dir).join(sub);
        match dir.canonicalize() {
            // The canonical directory, not the .deps symlink: libtorch finds its own
            // dependencies relative to where its files really are.
            Ok(real) => println!("cargo::rustc-link-arg=-Wl,-rpath,{}", real.display()),
            Err(err) => println!(
                "cargo::warning={var}: {}: {err}: run scripts/setup.sh from the repository root",
                dir.display()
            ),
        }
        println!("cargo::rerun-if-changed={}", PathBuf::from(&dir).display());
    }
    println!("cargo::rerun-if-env-changed=FLYWHEEL_BUILD_ASSETS");
}
