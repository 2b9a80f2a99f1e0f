//! Bakes runpaths to the native libraries into every binary of the package, so that
//! `flywheel` and the test binaries start without LD_LIBRARY_PATH, from any directory.
//!
//! The library directories come from the env vars that `.cargo/config.toml` sets to
//! paths inside `.deps/` (made by `scripts/setup.sh`). The root package reuses this
//! file as its build script.
//!
//! It also sets `FLYWHEEL_COMMIT`: the git commit the binary was built from (12 hex
//! digits, `-dirty` when tracked files differed from it, `unknown` outside a git
//! checkout), which `flywheel --version` prints and workers report when they
//! register, so that every recorded episode traces to the code that made it.

use std::env;
use std::path::{Path, PathBuf};
use std::process::Command;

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
    println!("cargo::rustc-env=FLYWHEEL_COMMIT={}", commit());
}

/// The checkout's commit; rebuilt when HEAD moves or the index changes.
fn commit() -> String {
    let git = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
    };
    let Some(head) = git(&["rev-parse", "--short=12", "HEAD"]) else { return "unknown".into() };
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        for file in ["HEAD", "index"] {
            println!("cargo::rerun-if-changed={dir}/{file}");
        }
        if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
            println!("cargo::rerun-if-changed={dir}/{branch}");
        }
    }
    let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    if dirty { format!("{head}-dirty") } else { head }
}
