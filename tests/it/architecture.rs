//! ARCHITECTURE.md's grep-checkable invariants, checked on the source tree: which
//! crates and files may use which capability. Each check names the files that break it.

use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Every `.rs` file under `dir` (relative to the repository root), with its text.
fn sources(dir: &str) -> Vec<(String, String)> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        for entry in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(&path, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push(path);
            }
        }
    }
    let mut files = Vec::new();
    walk(&root().join(dir), &mut files);
    files.sort();
    files
        .into_iter()
        .map(|p| {
            let text = std::fs::read_to_string(&p).unwrap();
            (p.strip_prefix(root()).unwrap().to_string_lossy().into_owned(), text)
        })
        .collect()
}

/// The code of a file without its comments (line comments and doc comments), so that
/// prose naming a forbidden API does not count.
fn code(text: &str) -> String {
    text.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n")
}

/// The files under `dirs` whose code contains one of `needles`, except `allowed`
/// (path prefixes).
fn offenders(dirs: &[&str], needles: &[&str], allowed: &[&str]) -> Vec<String> {
    let mut found = Vec::new();
    for dir in dirs {
        for (path, text) in sources(dir) {
            if allowed.iter().any(|a| path.starts_with(a)) {
                continue;
            }
            let code = code(&text);
            if let Some(n) = needles.iter().find(|n| code.contains(*n)) {
                found.push(format!("{path} ({n})"));
            }
        }
    }
    found
}

const PRODUCT: [&str; 7] =
    ["core/src", "proto/src", "client/src", "coordinator/src", "worker/src", "report/src", "src"];

#[test]
fn the_core_does_no_io() {
    let io = [
        "std::fs",
        "std::net",
        "std::thread",
        "std::process",
        "Instant::now",
        "SystemTime",
        "tokio",
        "tch::",
        "mujoco_rs",
        "std::env",
    ];
    assert_eq!(offenders(&["core/src"], &io, &[]), Vec::<String>::new());
}

#[test]
fn protobuf_types_stay_at_the_wire() {
    let allowed = [
        "proto/src",
        "client/src",
        "coordinator/src/server/",
        "worker/src/remote/",
        // The episode files' Foxglove channels: a wire format of their own.
        "worker/src/episode_file.rs",
        "src/cluster.rs",
        "src/progress.rs",
        "src/rpc.rs",
        "src/bench_coordinator.rs",
        "src/bench_run.rs",
    ];
    assert_eq!(offenders(&PRODUCT, &["proto::", "pb::"], &allowed), Vec::<String>::new());
}

#[test]
fn only_the_coordinator_opens_its_database() {
    // The coordinator benchmark's baseline writes a scratch database of its own.
    let allowed = ["coordinator/src", "src/bench_coordinator.rs"];
    assert_eq!(offenders(&PRODUCT, &["Db::open"], &allowed), Vec::<String>::new());
}

#[test]
fn only_the_worker_uses_mujoco_and_libtorch() {
    let allowed = ["worker/src"];
    assert_eq!(
        offenders(&PRODUCT, &[" tch::", "(tch::", "use tch", "mujoco_rs"], &allowed),
        Vec::<String>::new()
    );
}

#[test]
fn randomness_comes_from_the_core_rng_or_the_kernel() {
    // Seeded streams: flywheel_core::rng. Unpredictable names and tokens: random_hex.
    assert_eq!(
        offenders(&PRODUCT, &["/dev/urandom"], &["coordinator/src/server/mod.rs"]),
        Vec::<String>::new()
    );
    assert_eq!(offenders(&PRODUCT, &["rand::", "getrandom", "fastrand"], &[]), Vec::<String>::new());
}

/// The checks see what they claim to: each forbidden use is found where it is.
#[test]
fn the_checks_find_what_they_look_for() {
    assert!(!offenders(&["coordinator/src"], &["Db::open"], &[]).is_empty());
    assert!(!offenders(&["worker/src"], &["(tch::", " tch::", "use tch"], &[]).is_empty());
    assert!(!offenders(&["coordinator/src"], &["/dev/urandom"], &[]).is_empty());
    assert_eq!(code("let x = 1; // std::fs here\n/// tokio in a doc"), "let x = 1; \n");
}
