//! Bakes runpaths to the native libraries into every binary of the package, so that
//! `flywheel` and the test binaries start without LD_LIBRARY_PATH, from any directory.
//!
//! The library directories come from the env vars that `.cargo/config.toml` sets to
//! paths inside `.deps/` (made by `scripts/setup.sh`). The root package reuses this
//! file as its build script.
//!
//! It also sets `FLYWHEEL_COMMIT`: the git commit the binary was built from (12 hex
//! digits, `-dirty` when the source it compiles differed from that commit, `unknown`
//! outside a git checkout), which `flywheel --version` prints and workers report when
//! they register, so that every recorded episode traces to the code that made it. The
//! source is the manifests, `src/`, `migrations/` and every crate folder: an edit
//! there reruns this script (and rebuilds the binary, as it would anyway), while an
//! edit to the docs or the tests neither reruns it nor marks the build dirty.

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

/// The checkout's commit, `-dirty` when [`sources`] differ from it.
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
    let (Some(dir), Some(top)) =
        (git(&["rev-parse", "--absolute-git-dir"]), git(&["rev-parse", "--show-toplevel"]))
    else {
        return "unknown".into();
    };
    // A new commit or branch moves HEAD (or the branch's ref).
    println!("cargo::rerun-if-changed={dir}/HEAD");
    if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
        println!("cargo::rerun-if-changed={dir}/{branch}");
    }
    let sources = sources(Path::new(&top));
    for path in &sources {
        println!("cargo::rerun-if-changed={}", path.display());
    }
    let mut status = vec!["status", "--porcelain", "--untracked-files=no", "--"];
    let paths: Vec<String> = sources.iter().map(|p| p.display().to_string()).collect();
    status.extend(paths.iter().map(String::as_str));
    let dirty = git(&status).is_some_and(|s| !s.is_empty());
    if dirty { format!("{head}-dirty") } else { head }
}

/// What the binaries are compiled from: the workspace manifests, `src/`, `migrations/`
/// (embedded by the coordinator) and every folder with a `Cargo.toml` (the crates).
fn sources(top: &Path) -> Vec<PathBuf> {
    let mut paths: Vec<PathBuf> =
        ["Cargo.toml", "Cargo.lock", "src", "migrations"].iter().map(|p| top.join(p)).collect();
    if let Ok(entries) = std::fs::read_dir(top) {
        let mut crates: Vec<PathBuf> =
            entries.filter_map(|e| Some(e.ok()?.path())).filter(|p| p.join("Cargo.toml").is_file()).collect();
        crates.sort();
        paths.extend(crates);
    }
    paths.retain(|p| p.exists());
    paths
}
