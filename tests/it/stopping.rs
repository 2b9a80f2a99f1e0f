//! Anytime stopping end to end, through the real `flywheel run` on the embedded
//! coordinator: a clearly worse arm stops early, the arms it cannot be told from run
//! every trial, and a run killed mid-way and resumed stops at the same n with the same
//! table.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use coordinator::db::Db;
use flywheel_core::results::Results;
use flywheel_core::schedule::{ExperimentState, JobStatus};
use flywheel_core::sequential::Stop;

use crate::pipeline::{comparable, kill_after, results_of, run};
use crate::support::flywheel_bin;

/// A BC policy for peg-slot (`flywheel train`, 60 epochs, hidden [256, 256], chunk 50,
/// selected by rollouts: 35 of 50 held-out successes), about 70% on its own.
fn policy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policies/peg-slot-bc")
}

const TRIALS: u32 = 120;

/// base; twin, the same policy and strategy (the same episodes, so never separated
/// from base); noise on every step at 5 training stds (it never succeeds).
fn spec_text() -> String {
    format!(
        r#"
name = "anytime"
task = "peg-slot"
seed = 5
trials = {TRIALS}
batch = 10

[policies]
bc = "{}"

[stopping]
rule = "anytime"
min_trials = 20

[[arms]]
name = "base"
policy = "bc"
strategy = {{ name = "base" }}

[[arms]]
name = "twin"
policy = "bc"
strategy = {{ name = "base" }}

[[arms]]
name = "noise"
policy = "bc"
strategy = {{ name = "noise", probability = 1.0, std = 5.0 }}
"#,
        policy().display()
    )
}

fn table(data: &Path, id: &str) -> String {
    let out: Output =
        Command::new(flywheel_bin()).arg("--data-dir").arg(data).args(["results", id]).output().unwrap();
    assert!(out.status.success(), "flywheel results: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// What the rule must have done: noise separated from base, below it, before the
/// last trial and counted on exactly its trials before the stop; twin and base ran
/// every trial; the summary counts what was saved.
#[track_caller]
fn check_stops(results: &Results) -> u32 {
    let [base, twin, noise] = &results.rows[..] else { panic!("{:?}", results.rows) };
    let n = noise.anytime.unwrap().trials;
    assert!(
        matches!(noise.anytime.unwrap().stop, Some(Stop::Separated { difference }) if difference.hi < 0.0),
        "{noise:?}"
    );
    assert!((20..TRIALS).contains(&n), "noise stopped at {n}");
    assert_eq!(noise.summary.episodes, u64::from(n));
    for row in [base, twin] {
        assert_eq!(row.summary.episodes, u64::from(TRIALS), "{}", row.name);
        assert_eq!(row.anytime.unwrap().stop, Some(Stop::MaxTrials), "{}", row.name);
    }
    assert!(base.summary.successes > 0, "the fixture policy succeeds: {base:?}");
    let saving = results.saving.clone().unwrap();
    assert_eq!((saving.counted, saving.fixed), (u64::from(2 * TRIALS + n), u64::from(3 * TRIALS)));
    n
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_clearly_worse_arm_stops_early_and_a_resumed_run_stops_at_the_same_n() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("anytime.toml");
    std::fs::write(&spec, spec_text()).unwrap();
    let whole_data = dir.path().join("whole");
    let whole = results_of(&run(&whole_data, &spec, &[]));
    let n = check_stops(&whole);

    // The stopped arm's jobs from its stopping point on were skipped, not run: the
    // episodes recorded past the point are only those of jobs in flight.
    let db = Db::open(&whole_data.join("flywheel.db")).await.unwrap();
    let jobs = db.jobs(&whole.experiment_id).await.unwrap();
    let episodes = db.episodes(&whole.experiment_id).await.unwrap();
    db.close().await;
    let skipped: Vec<_> = jobs.iter().filter(|j| j.state == JobStatus::Skipped).collect();
    assert!(!skipped.is_empty() && skipped.iter().all(|j| j.arm == 2 && j.trial_start >= n), "{jobs:?}");
    assert!(jobs.iter().filter(|j| j.arm != 2).all(|j| j.state == JobStatus::Done));
    let noise_recorded = episodes.iter().filter(|e| e.arm == 2).count() as u32;
    assert!(noise_recorded < TRIALS, "noise ran {noise_recorded} of {TRIALS}");
    let text = table(&whole_data, &whole.experiment_id);
    assert!(text.contains(&format!("separated from base at n = {n}")), "{text}");
    assert!(text.contains("anytime stopping: "), "{text}");

    // Killed after 15 episodes (before noise can stop: min_trials is 20), resumed.
    let data = dir.path().join("killed");
    kill_after(&data, &spec, 15, &dir.path().join("killed.log")).await;
    let db = Db::open(&data.join("flywheel.db")).await.unwrap();
    let state = db.experiments().await.unwrap()[0].state;
    db.close().await;
    assert_eq!(state, ExperimentState::Running, "the kill came after the end: the test proves nothing");
    let resumed = results_of(&run(&data, &spec, &[]));
    assert_eq!(resumed.experiment_id, whole.experiment_id);
    assert_eq!(check_stops(&resumed), n);
    assert_eq!(comparable(&resumed), comparable(&whole));
    assert_eq!(table(&data, &whole.experiment_id), text);
}
