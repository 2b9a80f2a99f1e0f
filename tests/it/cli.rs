//! The built `flywheel` executable, run as a user would.

use std::process::Command;

use crate::support::flywheel_bin;

/// With an empty environment (`env -i`: no LD_LIBRARY_PATH, no HOME, no PATH) the
/// binary still starts, because its runpaths find libmujoco and libtorch, and doctor
/// finds the built-in assets and steps a real scene.
#[test]
fn doctor_runs_in_an_empty_environment() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(flywheel_bin())
        .env_clear()
        .current_dir(dir.path())
        .args(["doctor", "--smoke-steps", "20"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "doctor failed: {}\nstdout:\n{stdout}\nstderr:\n{stderr}", out.status);
    for want in ["mujoco    3.17.0 (pinned 3.17.0)", "libtorch  2.13.0", "held its pose for 20 control steps"]
    {
        assert!(stdout.contains(want), "missing {want:?} in:\n{stdout}");
    }
    assert!(stdout.contains("database  flywheel-data/flywheel.db (would be created)"), "{stdout}");
    assert!(stdout.ends_with("all checks passed\n"), "{stdout}");
    assert!(!dir.path().join("flywheel-data").exists(), "doctor must not create the database");
}

/// A missing assets directory fails doctor with a message that names the path and
/// says how to fix it.
#[test]
fn doctor_fails_on_missing_assets() {
    let out = Command::new(flywheel_bin())
        .env_clear()
        .env("FLYWHEEL_ASSETS", "/nonexistent/assets")
        .arg("doctor")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr:\n{stderr}");
    assert!(
        stderr.contains(
            "assets directory /nonexistent/assets (FLYWHEEL_ASSETS) does not exist: run scripts/setup.sh"
        ),
        "{stderr}"
    );
}

/// Every spec shipped in experiments/ parses and passes the checks (a sweep: each of
/// its points).
#[test]
fn shipped_specs_parse() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let text = std::fs::read_to_string(&path).unwrap();
            flywheel_core::spec::parse_points(&path.display().to_string(), &text)
                .unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert!(n >= 1, "no specs in {}", dir.display());
}

/// A policy's bits do not depend on the CPU's kernels: `flywheel train` under the
/// environment that emulates an AVX2-only machine (`MKL_ENABLE_INSTRUCTIONS=AVX2
/// ATEN_CPU_CAPABILITY=avx2`) gives the same policy id as without it, and the policy
/// records the kernel mode. An unknown mode is refused by name.
#[test]
fn trainings_give_the_same_policy_whatever_the_cpu_kernels() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    let out = Command::new(flywheel_bin())
        .args(["demos", "--task", "peg-slot", "--episodes", "6", "--seed", "3", "--no-pauses", "--out"])
        .arg(&demos)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let train = |name: &str, env: &[(&str, &str)]| {
        let policy = dir.path().join(name);
        let mut command = Command::new(flywheel_bin());
        command
            .args(["train", "--epochs", "2", "--hidden", "64,64", "--chunk", "10", "--batch", "64"])
            .args(["--select-trials", "2", "--open-loop", "5", "--threads", "1", "--demos"])
            .arg(&demos)
            .arg("--out")
            .arg(&policy);
        for (key, value) in env {
            command.env(key, value);
        }
        let out = command.output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(policy.join("policy.json")).unwrap()).unwrap();
        (worker::policy::Policy::load(&policy).unwrap().id().to_owned(), meta)
    };
    let (plain, meta) = train("plain", &[]);
    // Selection rollouts must fit the chunk: refused before training, by name.
    let out = Command::new(flywheel_bin())
        .args(["train", "--chunk", "10", "--open-loop", "20", "--demos"])
        .arg(&demos)
        .arg("--out")
        .arg(dir.path().join("refused"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("checkpoint selection rollouts: open loop 20 is outside 1..=10"), "{stderr}");
    let (emulated, _) =
        train("avx2", &[("MKL_ENABLE_INSTRUCTIONS", "AVX2"), ("ATEN_CPU_CAPABILITY", "avx2")]);
    assert_eq!(plain, emulated, "the emulated AVX2 machine trained another policy");
    assert_eq!(meta["recipe"]["kernels"]["mode"], "avx2");
    assert_eq!(meta["recipe"]["kernels"]["settings"]["MKL_CBWR"], "AVX2,STRICT");

    let out = Command::new(flywheel_bin()).env("FLYWHEEL_KERNELS", "fastest").arg("doctor").output().unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr)
            .contains("FLYWHEEL_KERNELS=fastest: expected avx2 (the default), compatible or native"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `flywheel run` on a spec that does not parse says where, and creates no database
/// (it created and locked `flywheel.db` before reading the spec).
#[test]
fn run_refuses_a_bad_spec_before_touching_the_database() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("bad.toml");
    std::fs::write(&spec, "name = \"bad\"\ntask = \"peg-slot\"\ntrials = 0\n").unwrap();
    let out = Command::new(flywheel_bin()).current_dir(dir.path()).arg("run").arg(&spec).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("bad.toml:"), "{stderr}");
    assert!(!dir.path().join("flywheel-data").exists(), "no database for a bad spec");
}

/// A policy directory that does not load is an error at its line and column in the
/// spec, with the file it missed said once.
#[test]
fn a_missing_policy_directory_is_named_at_its_line() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("spec.toml");
    std::fs::write(
        &spec,
        "name = \"x\"\ntask = \"peg-slot\"\ntrials = 5\n[policies]\nbase = \"nowhere\"\n[[arms]]\nname = \"a\"\npolicy = \"base\"\nstrategy = { name = \"base\" }\n",
    )
    .unwrap();
    let out = Command::new(flywheel_bin()).current_dir(dir.path()).arg("run").arg(&spec).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("spec.toml:5:8: policies.base = \"nowhere\": "), "{stderr}");
    assert_eq!(stderr.matches("No such file or directory").count(), 1, "{stderr}");
}

/// `flywheel rollout --policy` takes a run's stored artifact (a bundle named by its
/// hash) as well as a directory: it is unpacked into the data directory's cache under
/// its hash, and rolls out the same episodes as the directory it was made from. A
/// file that is no bundle is refused with its path.
#[test]
fn rollout_takes_a_policy_bundle_as_a_run_stores_it() {
    let fixture = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policies/peg-slot-bc");
    let dir = tempfile::tempdir().unwrap();
    let bytes = worker::policy::bundle(&fixture).unwrap();
    let hash = flywheel_core::bundle::sha256_hex(&bytes);
    let stored = dir.path().join("artifacts").join(&hash);
    std::fs::create_dir_all(stored.parent().unwrap()).unwrap();
    std::fs::write(&stored, &bytes).unwrap();
    let rollout = |policy: &std::path::Path, summary: &str| {
        Command::new(flywheel_bin())
            .current_dir(dir.path())
            .args([
                "--data-dir",
                "data",
                "rollout",
                "--episodes",
                "2",
                "--threads",
                "1",
                "--summary-json",
                summary,
            ])
            .arg("--policy")
            .arg(policy)
            .output()
            .unwrap()
    };
    for (policy, summary) in [(fixture.as_path(), "from-dir.json"), (stored.as_path(), "from-bundle.json")] {
        let out = rollout(policy, summary);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let cached = dir.path().join("data/worker-cache/policies").join(&hash);
    assert_eq!(worker::policy::Policy::load(&cached).unwrap().id(), hash);
    let summary = |name: &str| std::fs::read_to_string(dir.path().join(name)).unwrap();
    assert_eq!(summary("from-dir.json"), summary("from-bundle.json"));
    let table: serde_json::Value = serde_json::from_str(&summary("from-bundle.json")).unwrap();
    assert_eq!(table["policies"], serde_json::json!([["policy", hash]]));

    let junk = dir.path().join("junk");
    std::fs::write(&junk, b"not a bundle").unwrap();
    let out = rollout(&junk, "junk.json");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!("{}: neither an artifact directory nor a policy bundle", junk.display())),
        "{stderr}"
    );
}

/// A spec whose `[policies]` path does not load is refused, naming the file, line, key
/// and path, before `flywheel run` creates anything in its data directory.
#[test]
fn run_refuses_a_missing_policy_before_it_creates_a_database() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("spec.toml");
    std::fs::write(
        &spec,
        "name = \"x\"\ntask = \"peg-slot\"\ntrials = 4\n\n[policies]\nbase = \"missing/policy\"\n\n\
         [[arms]]\nname = \"base\"\npolicy = \"base\"\nstrategy = { name = \"base\" }\n",
    )
    .unwrap();
    let data = dir.path().join("data");
    let out =
        Command::new(flywheel_bin()).arg("--data-dir").arg(&data).arg("run").arg(&spec).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("spec.toml:6:8: policies.base = \"missing/policy\""), "{stderr}");
    assert!(!data.join("flywheel.db").exists(), "the database was created for a spec that was refused");
}

/// `flywheel bench train` runs flywheel's BC step and the PyTorch peer on the same
/// shapes and prints both rates and their ratio; with the setup's venv, whose torch
/// wheel lacks the CUDA libraries `import torch` needs, it prints flywheel's rate and
/// fails saying why and what to give instead. (No timing is asserted.)
#[test]
fn bench_train_measures_both_sides_or_says_why_not() {
    let out = Command::new(flywheel_bin())
        .args(["bench", "train", "--steps", "3", "--warmup", "1", "--repeats", "1", "--batch", "16"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stdout.starts_with("peg-slot: obs ") && stdout.contains("batch 16"), "{stdout}\n{stderr}");
    if out.status.success() {
        let ratio: f64 = stdout.trim_end().rsplit("ratio ").next().unwrap().parse().unwrap();
        assert!(ratio.is_finite() && ratio > 0.0, "{stdout}");
    } else {
        assert!(stdout.contains("samples/s; PyTorch peer not run"), "{stdout}");
        assert!(stderr.contains("cannot import torch") && stderr.contains("give --python"), "{stderr}");
    }
}

/// `flywheel bench stopping` compares every sequence and family it is given on the same
/// simulated specs: with two rounds of three arms (one clearly better, one equal to
/// base), a line per sequence and family with its level (a round's 2 comparisons at
/// 95%, the experiment's 4 at 97.5%), the clearly better arm separated in every spec, and
/// a summary table; a sequence it does not know is refused by name.
#[test]
fn bench_stopping_compares_sequences_and_families() {
    let out = Command::new(flywheel_bin())
        .args(["bench", "stopping", "--rates", "0.5,0.95,0.5", "--rounds", "2", "--trials", "200"])
        .args(["--runs", "40"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    for (sequence, family, level) in [
        ("empirical-bernstein", "none", "90.00"),
        ("empirical-bernstein", "round", "95.00"),
        ("empirical-bernstein", "experiment", "97.50"),
        ("betting", "none", "90.00"),
        ("betting", "round", "95.00"),
        ("betting", "experiment", "97.50"),
    ] {
        assert!(
            stdout.contains(&format!("{sequence} sequence, family {family} (each comparison at {level}%)")),
            "{sequence} {family}: {stdout}"
        );
        assert!(stdout.contains(&format!("| {sequence} | {family} | {level}% | ")), "{stdout}");
    }
    assert_eq!(
        stdout.matches("true difference +45.0 pts; separated 100.0% (wrong sign 0.00%)").count(),
        6,
        "{stdout}"
    );
    let out = Command::new(flywheel_bin())
        .args(["bench", "stopping", "--rates", "0.5,0.6", "--sequence", "hoeffding"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("\"hoeffding\": expected empirical-bernstein or betting"),
        "{stderr}"
    );
}
