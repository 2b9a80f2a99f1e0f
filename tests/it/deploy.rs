//! The deploy files as a cluster user meets them: the Kubernetes manifests agree on
//! the Secret's keys and give the StatefulSet a headless Service, the systemd units need
//! no user created by hand, and the Slurm script runs outside an array, finds its
//! binary and removes its cache (run with stand-ins for `srun` and `flywheel`).

use std::path::{Path, PathBuf};
use std::process::Command;

fn deploy(file: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy").join(file);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The `(secret, key)` pairs a manifest reads with `secretKeyRef`.
fn secret_refs(yaml: &str) -> Vec<(String, String)> {
    yaml.lines()
        .filter_map(|l| l.split("secretKeyRef: {").nth(1))
        .map(|rest| {
            let field = |name: &str| {
                rest.split(name).nth(1).unwrap().split([',', '}']).next().unwrap().trim().to_owned()
            };
            (field("name:"), field("key:"))
        })
        .collect()
}

#[test]
fn kubernetes_manifests_agree_on_the_secret_and_the_service() {
    let (coordinator, worker) = (deploy("kubernetes/coordinator.yaml"), deploy("kubernetes/worker.yaml"));
    // The keys the documented `kubectl create secret` gives.
    let documented: Vec<String> = coordinator
        .lines()
        .filter_map(|l| l.split("--from-literal=").nth(1))
        .map(|kv| kv.split('=').next().unwrap().to_owned())
        .collect();
    assert_eq!(documented, ["FLYWHEEL_ADMIN_TOKENS", "FLYWHEEL_WORKER_TOKENS", "FLYWHEEL_WORKER_TOKEN"]);
    let refs: Vec<(String, String)> = [&coordinator, &worker].iter().flat_map(|y| secret_refs(y)).collect();
    assert_eq!(refs.len(), 3, "{refs:?}");
    for (secret, key) in &refs {
        assert_eq!(secret, "flywheel-tokens");
        assert!(documented.contains(key), "{key} is read but not in the documented secret");
    }
    // The StatefulSet's serviceName is a headless Service.
    let service = coordinator.lines().find_map(|l| l.trim().strip_prefix("serviceName: ")).unwrap();
    let governing = coordinator
        .split("\n---\n")
        .find(|doc| doc.contains("kind: Service") && doc.contains(&format!("name: {service}\n")))
        .unwrap_or_else(|| panic!("no Service named {service}"));
    assert!(governing.contains("clusterIP: None"), "{governing}");
}

#[test]
fn systemd_units_need_no_user_made_by_hand() {
    for unit in ["systemd/flywheel-coordinator.service", "systemd/flywheel-worker.service"] {
        let text = deploy(unit);
        assert!(text.lines().any(|l| l == "DynamicUser=yes"), "{unit}");
        assert!(!text.lines().any(|l| l.starts_with("User=")), "{unit} names a user nothing creates");
    }
}

/// A directory with stand-ins: `srun` drops its options and runs the command; the
/// `flywheel` stand-in records its arguments and makes the cache directory it is given.
fn stand_ins(dir: &Path) -> PathBuf {
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let write = |name: &str, text: &str| {
        let path = bin.join(name);
        std::fs::write(&path, text).unwrap();
        Command::new("chmod").arg("+x").arg(&path).status().unwrap();
    };
    write("srun", "#!/bin/bash\nwhile [[ $1 == --* ]]; do shift; done\nexec \"$@\"\n");
    let record = dir.join("args");
    write(
        "fake-flywheel",
        &format!("#!/bin/bash\necho \"$@\" > {}\nmkdir -p \"$2\"\ntouch \"$2/policy\"\n", record.display()),
    );
    bin
}

#[test]
fn the_slurm_script_runs_without_an_array_and_cleans_its_cache() {
    let dir = tempfile::tempdir().unwrap();
    let bin = stand_ins(dir.path());
    let tmp = dir.path().join("tmp");
    std::fs::create_dir_all(&tmp).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/slurm/workers.sbatch");
    let run = |bin_var: Option<&Path>| {
        let mut command = Command::new("bash");
        command
            .arg(&script)
            .env_clear()
            .env("PATH", format!("{}:/usr/bin:/bin", bin.display()))
            .env("TMPDIR", &tmp)
            .env("SLURM_JOB_ID", "42")
            .env("SLURM_SUBMIT_DIR", dir.path())
            .env("FLYWHEEL_COORDINATOR", "http://127.0.0.1:1")
            .env("FLYWHEEL_TOKEN", "t");
        if let Some(b) = bin_var {
            command.env("FLYWHEEL_BIN", b);
        }
        command.output().unwrap()
    };
    let out = run(Some(&bin.join("fake-flywheel")));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let args = std::fs::read_to_string(dir.path().join("args")).unwrap();
    let cache = tmp.join("flywheel-42-0");
    assert_eq!(args.trim(), format!("--data-dir {} worker --slots 1 --name slurm-42-0", cache.display()));
    assert!(!cache.exists(), "the task's cache is removed when the worker ends");
    // No FLYWHEEL_BIN, no flywheel on PATH, none built in the submit directory.
    let out = run(None);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("set FLYWHEEL_BIN"), "{out:?}");
}
