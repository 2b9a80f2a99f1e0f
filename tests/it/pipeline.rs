//! Whole experiments through the real `flywheel run`: scripted demonstrations, BC
//! training, the strategies, an improvement round with its fine-tunes, the result
//! table and the report; checked against the database, resumed after a SIGKILL, and
//! reused by a changed spec.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use coordinator::db::{Db, EpisodeRow};
use flywheel_core::results::Results;
use flywheel_core::schedule::{ExperimentState, JobStatus};

use crate::support::flywheel_bin;

/// Every stage, tiny: 2 demo parts, 2 trainings, 3 arms x 4 trials, one round of 4
/// collected rollouts per improving arm, PMPO finding idling again per step so that
/// its short failures give it rejected samples, 2 fine-tunes, 2 round-1 evaluations.
pub(crate) const TINY: &str = r#"
name = "tiny-pipeline"
task = "peg-slot"
seed = 41
trials = 4
batch = 2
max_steps = 120
keep = "failures"

[demos]
episodes = 12
batch = 6

[train.base]
epochs = 1
hidden = [32, 32]
select_trials = 2

[train.filtered]
epochs = 1
hidden = [32, 32]
select_trials = 0
filter_small_actions = 0.0015

[rounds]
count = 1
rollouts = 4
epochs = 1
batch = 64
select_trials = 2

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }
improve = { recipe = "bc" }

[[arms]]
name = "pip"
policy = "base"
strategy = { name = "pip", sigma = 0.9 }
improve = { recipe = "pmpo", redetect = { epsilon = 10.0, t = 3 } }

[[arms]]
name = "pause-filtered"
policy = "filtered"
strategy = { name = "pause-filtered" }
"#;

fn write_spec(dir: &Path, text: &str) -> PathBuf {
    let path = dir.join("tiny.toml");
    std::fs::write(&path, text).unwrap();
    path
}

pub(crate) fn run(data: &Path, spec: &Path, extra: &[&str]) -> Output {
    Command::new(flywheel_bin())
        .arg("--data-dir")
        .arg(data)
        .arg("run")
        .arg(spec)
        .args(["--slots", "2", "--format", "json"])
        .args(extra)
        .output()
        .unwrap()
}

#[track_caller]
pub(crate) fn results_of(out: &Output) -> Results {
    assert!(out.status.success(), "flywheel run failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

pub(crate) async fn episodes(data: &Path, id: &str) -> Vec<EpisodeRow> {
    let db = Db::open(&data.join("flywheel.db")).await.unwrap();
    let rows = db.episodes(id).await.unwrap();
    db.close().await;
    rows
}

/// The Wilson interval written out from its formula (z for 90%: 1.6448536).
fn wilson(k: u64, n: u64) -> (f64, f64) {
    let (k, n, z) = (k as f64, n as f64, 1.644_853_626_951_472_2);
    let p = k / n;
    let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z / (1.0 + z * z / n) * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt();
    (centre - half, centre + half)
}

/// A full `flywheel run` of the tiny pipeline: every stage ran once, the table's
/// numbers equal those recomputed here from the database's episode rows, every
/// collected episode was kept for its fine-tune, and the report holds its figures.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tiny_pipeline_runs_and_its_table_matches_the_database() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let spec = write_spec(dir.path(), TINY);
    let report = dir.path().join("report");
    let results = results_of(&run(&data, &spec, &["--report", report.to_str().unwrap()]));
    assert_eq!(results.state, "done");
    let rows = episodes(&data, &results.experiment_id).await;

    // Evaluation: trials 0..4 of every arm in round 0, of the improving arms in round 1.
    let table: Vec<(String, u32)> = results.rows.iter().map(|r| (r.name.clone(), r.round)).collect();
    let want = [("base", 0), ("pip", 0), ("pause-filtered", 0), ("base", 1), ("pip", 1)];
    assert_eq!(table, want.map(|(n, r)| (n.to_owned(), r)));
    for row in &results.rows {
        let mine: Vec<&EpisodeRow> =
            rows.iter().filter(|e| e.arm == row.arm && e.round == row.round && e.trial < 4).collect();
        let trials: Vec<u32> = mine.iter().map(|e| e.trial).collect();
        assert_eq!(trials, [0, 1, 2, 3], "{} r{}", row.name, row.round);
        let n = mine.len() as u64;
        let k = mine.iter().filter(|e| e.metrics.success).count() as u64;
        let idle_failures = mine.iter().filter(|e| !e.metrics.success && e.metrics.idle_segments > 0).count();
        let steps = mine.iter().map(|e| f64::from(e.metrics.steps)).sum::<f64>() / n as f64;
        let s = &row.summary;
        assert_eq!((s.episodes, s.successes, s.failures_idle), (n, k, idle_failures as u64), "{}", row.name);
        assert!((s.success_rate - k as f64 / n as f64).abs() < 1e-12);
        assert!((s.mean_steps - steps).abs() < 1e-9, "{} vs {steps}", s.mean_steps);
        // Per action coordinate (x, y, z, gripper), through the database: every query
        // has all four, so their mean is the pooled variance.
        let coordinates = &s.variance_by_coordinate;
        assert_eq!(coordinates.len(), 4, "{} r{}: {coordinates:?}", row.name, row.round);
        let pooled = coordinates.iter().map(|c| c.active.unwrap()).sum::<f64>() / 4.0;
        assert!(
            (pooled / s.variance_active.unwrap() - 1.0).abs() < 1e-9,
            "{pooled} vs {:?}",
            s.variance_active
        );
        let (lo, hi) = wilson(k, n);
        assert!(
            (row.interval.lo - lo).abs() < 1e-6 && (row.interval.hi - hi).abs() < 1e-6,
            "{:?}",
            row.interval
        );
        for e in &mine {
            assert_eq!(e.metrics.seed, flywheel_core::job::trial_seed(41, e.trial), "paired seeds");
        }
        // Round 1 is paired with the arm's own round 0 on the same trials.
        match row.round.checked_sub(1) {
            None => assert!(row.vs_previous.is_none()),
            Some(previous) => {
                let before = rows
                    .iter()
                    .filter(|e| e.arm == row.arm && e.round == previous && e.trial < 4 && e.metrics.success)
                    .count() as f64;
                let p = row.vs_previous.as_ref().unwrap();
                assert_eq!(p.trials, 4);
                assert!((p.difference - (k as f64 - before) / 4.0).abs() < 1e-12, "{p:?}");
            }
        }
        // Collection: trials 4..8 of the improving arms with their round-0 policy.
        let collected: Vec<&EpisodeRow> =
            rows.iter().filter(|e| e.arm == row.arm && e.round == row.round && e.trial >= 4).collect();
        match (row.name.as_str(), row.round) {
            ("base" | "pip", 0) => {
                assert_eq!(collected.len(), 4);
                assert!(
                    collected.iter().all(|e| e.episode_artifact.is_some()),
                    "collected episodes are kept"
                );
                let ok = collected.iter().filter(|e| e.metrics.success).count() as u64;
                assert_eq!(row.collected, Some((4, ok)));
            }
            _ => assert!(collected.is_empty() && row.collected.is_none(), "{} r{}", row.name, row.round),
        }
    }

    // Every stage ran exactly once and ended done: by a worker, or, for a round-1
    // evaluation whose fine-tune kept its parent, by copying the round-0 job that
    // ran the same work.
    let db = Db::open(&data.join("flywheel.db")).await.unwrap();
    let jobs = db.jobs(&results.experiment_id).await.unwrap();
    let count = |kind: &str| jobs.iter().filter(|j| j.kind == kind).count();
    assert_eq!((count("demos"), count("train"), count("finetune")), (2, 2, 2));
    assert_eq!(count("rollout"), 2 * 3 + 2 * 2 + 2 * 2, "2-trial batches: 3 evals, 2 collections, 2 evals");
    for job in &jobs {
        assert_eq!(job.state, JobStatus::Done, "{job:?}");
        match job.reused_from.map(|id| jobs.iter().find(|s| s.id == id).expect("a job of this run")) {
            None => assert!(job.worker_id.is_some(), "{job:?}"),
            Some(source) => {
                assert_eq!(job.worker_id, None);
                assert_eq!(
                    (job.arm, job.round, source.round),
                    (source.arm, 1, 0),
                    "{job:?} copied {source:?}"
                );
                assert_eq!(
                    (&job.payload_json, job.trial_start, job.trial_end),
                    (&source.payload_json, source.trial_start, source.trial_end)
                );
                // The copied episodes are the source's, metrics and kept file alike.
                let of = |round: u32| {
                    rows.iter()
                        .filter(|e| e.arm == job.arm && e.round == round && source.trial_start <= e.trial)
                        .filter(|e| e.trial < source.trial_end)
                        .map(|e| (e.trial, e.metrics.clone(), e.episode_artifact.clone(), e.wall_ms))
                        .collect::<Vec<_>>()
                };
                assert_eq!(of(1).len(), (job.trial_end - job.trial_start) as usize);
                assert_eq!(of(1), of(0));
            }
        }
    }
    db.close().await;
    // The PMPO fine-tune trained on rejected samples; the round-1 policies are new.
    let policies: Vec<&str> = results.policies.iter().map(|(s, _)| s.as_str()).collect();
    assert_eq!(policies, ["train base", "train filtered", "fine-tune base r1", "fine-tune pip r1"]);
    let hash = |stage: &str| &results.policies.iter().find(|(s, _)| s == stage).unwrap().1;
    assert_ne!(hash("fine-tune pip r1"), hash("train base"), "PMPO changed the policy");

    for file in ["README.md", "fig3-success.svg", "fig3-success.png", "fig5-rounds.svg", "fig5-rounds.png"] {
        assert!(report.join(file).is_file(), "report/{file} missing");
    }
    let summary = std::fs::read_to_string(report.join("README.md")).unwrap();
    assert!(summary.contains("fig3-success") && summary.contains("pause-filtered"), "{summary}");

    // `flywheel results` reads the same table from the local database afterwards.
    let out = Command::new(flywheel_bin())
        .arg("--data-dir")
        .arg(&data)
        .args(["results", "tiny-pipeline", "--format", "json"])
        .env_remove("FLYWHEEL_COORDINATOR")
        .output()
        .unwrap();
    let again = results_of(&out);
    assert_eq!(again.rows, results.rows);
}

/// `replicates = 2`: each training runs twice from independent seeds, every arm runs
/// with each draw, the rows are paired within their replicate, and the pooled rows
/// add up the replicates' rows.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicates_train_independent_draws_and_pool_them() {
    let dir = tempfile::tempdir().unwrap();
    let text = TINY.replace("keep = \"failures\"\n", "keep = \"failures\"\nreplicates = 2\n");
    let spec = write_spec(dir.path(), &text);
    let results = results_of(&run(&dir.path().join("data"), &spec, &[]));
    assert_eq!(results.state, "done");
    let names: Vec<(&str, u32)> = results.rows.iter().map(|r| (r.name.as_str(), r.round)).collect();
    let want = [
        ("base/draw0", 0),
        ("pip/draw0", 0),
        ("pause-filtered/draw0", 0),
        ("base/draw1", 0),
        ("pip/draw1", 0),
        ("pause-filtered/draw1", 0),
        ("base/draw0", 1),
        ("pip/draw0", 1),
        ("base/draw1", 1),
        ("pip/draw1", 1),
    ];
    assert_eq!(names, want);
    let hash = |stage: &str| results.policies.iter().find(|(s, _)| s == stage).unwrap().1.clone();
    assert_ne!(hash("train base/draw0"), hash("train base/draw1"), "independent draws");
    // pip/draw1 is compared with base/draw1, not with base/draw0.
    let row =
        |name: &str, round: u32| results.rows.iter().find(|r| r.name == name && r.round == round).unwrap();
    let (pip, base) = (row("pip/draw1", 0), row("base/draw1", 0));
    let difference = pip.summary.success_rate - base.summary.success_rate;
    assert!((pip.vs_first.as_ref().unwrap().difference - difference).abs() < 1e-12);
    assert!(base.vs_first.is_none(), "each replicate's first arm is its baseline");
    let pooled: Vec<(&str, u32)> = results.pooled.iter().map(|p| (p.name.as_str(), p.round)).collect();
    assert_eq!(pooled, [("base", 0), ("pip", 0), ("pause-filtered", 0), ("base", 1), ("pip", 1)]);
    for p in &results.pooled {
        let parts: Vec<&flywheel_core::results::Row> =
            (0..2).map(|r| row(&format!("{}/draw{r}", p.name), p.round)).collect();
        assert_eq!(p.successes, parts.iter().map(|r| r.summary.successes).sum::<u64>());
        assert_eq!(p.episodes, 8);
        let rates: Vec<f64> = parts.iter().map(|r| r.summary.success_rate).collect();
        assert!((p.spread - (rates[0] - rates[1]).abs()).abs() < 1e-12);
        if p.name == "pip" {
            let pooled = p.vs_first.as_ref().unwrap();
            assert_eq!(pooled.trials, 8);
            let mean = parts.iter().map(|r| r.vs_first.as_ref().unwrap().difference).sum::<f64>() / 2.0;
            assert!((pooled.difference - mean).abs() < 1e-12, "pooled pairs: {pooled:?}");
        }
        assert_eq!(p.vs_previous.is_some(), p.round == 1);
    }
}

/// What must not depend on being interrupted: the table and every recorded episode.
pub(crate) fn comparable(results: &Results) -> serde_json::Value {
    let mut value = serde_json::to_value(results).unwrap();
    for row in value["rows"].as_array_mut().unwrap() {
        row.as_object_mut().unwrap().remove("episodes_per_worker_second");
    }
    // Trials in flight past a stopping point depend on timing; the rows leave them out.
    if let Some(saving) = value.get_mut("saving").and_then(|s| s.as_object_mut()) {
        saving.remove("past_stop");
    }
    value
}

/// A run killed with SIGKILL mid-way and run again resumes (the same experiment, done
/// stages and recorded trials kept) and ends with exactly the table and episodes of an
/// uninterrupted run: every stage is deterministic from its inputs.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_run_resumes_to_the_same_results() {
    let dir = tempfile::tempdir().unwrap();
    let spec = write_spec(dir.path(), TINY);
    let whole = results_of(&run(&dir.path().join("whole"), &spec, &[]));

    let data = dir.path().join("killed");
    kill_after(&data, &spec, 3, &dir.path().join("killed.log")).await;
    let db = Db::open(&data.join("flywheel.db")).await.unwrap();
    let state = db.experiments().await.unwrap()[0].state;
    let partial = db.episodes(&whole.experiment_id).await.unwrap().len();
    db.close().await;
    assert_eq!(state, ExperimentState::Running, "the kill came after the end: the test proves nothing");
    assert!(partial < 28, "{partial} of 28 episodes were in before the kill");

    let resumed = results_of(&run(&data, &spec, &[]));
    assert_eq!(resumed.experiment_id, whole.experiment_id, "the same spec is the same experiment");
    assert_eq!(comparable(&resumed), comparable(&whole));
    let key = |e: &EpisodeRow| (e.arm, e.round, e.trial, e.metrics.clone(), e.episode_artifact.clone());
    let a: Vec<_> = episodes(&dir.path().join("whole"), &whole.experiment_id).await.iter().map(key).collect();
    let b: Vec<_> = episodes(&data, &whole.experiment_id).await.iter().map(key).collect();
    assert_eq!(a.len(), 28);
    assert!(a == b, "the resumed run's episodes differ from the uninterrupted run's");
}

/// SIGTERM (systemd stop, `kill`; Ctrl-C the same) stops a run the way it stops a
/// worker: the episodes under way are finished and recorded, the other jobs given back
/// (none left leased, to wait out their lease on the next run), the database closed,
/// exit 130 with how to resume; run again, it finishes with every trial recorded once.
/// Before, SIGTERM killed it wherever it was (exit 143).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sigtermed_run_gives_its_jobs_back_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let spec = write_spec(dir.path(), TINY);
    let data = dir.path().join("stopped");
    let log_path = dir.path().join("stopped.log");
    let status = signal_after(&data, &spec, 3, &log_path, "-TERM").await;
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert_eq!(status.code(), Some(130), "{log}");
    assert!(log.contains("run: stopping: finishing the episodes under way"), "{log}");
    assert!(log.contains("the same command resumes"), "{log}");
    let db = Db::open(&data.join("flywheel.db")).await.unwrap();
    let experiment = db.experiments().await.unwrap().remove(0);
    let jobs = db.jobs(&experiment.id).await.unwrap();
    db.close().await;
    assert_eq!(
        experiment.state,
        ExperimentState::Running,
        "the stop came after the end: the test proves nothing"
    );
    let leased: Vec<_> = jobs.iter().filter(|j| j.state == JobStatus::Leased).collect();
    assert!(leased.is_empty(), "jobs left leased after a graceful stop: {leased:?}");

    let resumed = results_of(&run(&data, &spec, &[]));
    assert_eq!(resumed.experiment_id, experiment.id);
    let mut trials: Vec<_> =
        episodes(&data, &experiment.id).await.iter().map(|e| (e.arm, e.round, e.trial)).collect();
    let all = trials.len();
    trials.dedup();
    assert_eq!((all, trials.len()), (28, 28), "every trial recorded, once");
}

/// Starts `flywheel run` of `spec` on `data` and SIGKILLs it once `episodes` episodes
/// are recorded (see [`signal_after`]).
pub(crate) async fn kill_after(data: &Path, spec: &Path, episodes: usize, log_path: &Path) {
    signal_after(data, spec, episodes, log_path, "-KILL").await;
}

/// Starts `flywheel run` of `spec` on `data`, sends it `signal` once `episodes`
/// episodes are recorded and waits for it to exit. The run is looked at while it is
/// stopped (SIGSTOP), so that it cannot race past the signal point however slowly a
/// loaded machine lets the check run: it makes progress only between two looks, 50 ms
/// at a time.
pub(crate) async fn signal_after(
    data: &Path,
    spec: &Path,
    episodes: usize,
    log_path: &Path,
    signal: &str,
) -> std::process::ExitStatus {
    let mut child = Command::new(flywheel_bin())
        .arg("--data-dir")
        .arg(data)
        .arg("run")
        .arg(spec)
        .args(["--slots", "2"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log_path).unwrap())
        .spawn()
        .unwrap();
    let log = || std::fs::read_to_string(log_path).unwrap_or_default();
    let pid = child.id().to_string();
    let send = |name: &str| {
        let status = Command::new("kill").args([name, &pid]).status().unwrap();
        assert!(status.success(), "kill {name}");
    };
    loop {
        // A progress condition, not a deadline: the run is alive until it has done all.
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before {episodes} episodes were recorded:\n{}",
            log()
        );
        send("-STOP");
        if let Ok(n) = recorded(data).await
            && n >= episodes
        {
            break;
        }
        send("-CONT");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    send(signal);
    if signal != "-KILL" {
        // A stopped process acts on its other signals once continued.
        send("-CONT");
    }
    child.wait().unwrap()
}

/// Episodes recorded so far in the run's database, read through a read-only
/// connection: opening it with `Db::open` would apply migrations, and while the run is
/// stopped between reading and applying its own, that made the run fail with a
/// migration already applied ("the run ended before 3 episodes were recorded", once,
/// under CI load).
async fn recorded(data: &Path) -> Result<usize, Box<dyn std::error::Error>> {
    use sqlx::Connection;
    let path = data.join("flywheel.db");
    if !path.is_file() {
        return Ok(0);
    }
    let options = sqlx::sqlite::SqliteConnectOptions::new().filename(&path).read_only(true);
    let mut conn = sqlx::SqliteConnection::connect_with(&options).await?;
    // Before the run's migrations the table is not there: an error, that is, not yet.
    let n: i64 = sqlx::query_scalar("SELECT count(*) FROM episodes").fetch_one(&mut conn).await?;
    conn.close().await?;
    Ok(n as usize)
}

/// A changed spec is a new experiment, but its demos and trainings are the same work
/// with the same inputs: their outputs are reused without a worker running them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_changed_spec_reuses_the_stages_it_shares() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let first = results_of(&run(&data, &write_spec(dir.path(), TINY), &[]));
    let changed = TINY.replace("sigma = 0.9", "sigma = 0.8").replace("count = 1", "count = 1\ntrials = 2");
    let second = results_of(&run(&data, &write_spec(dir.path(), &changed), &[]));
    assert_ne!(first.experiment_id, second.experiment_id);
    let db = Db::open(&data.join("flywheel.db")).await.unwrap();
    let jobs = db.jobs(&second.experiment_id).await.unwrap();
    for kind in ["demos", "train"] {
        let mine: Vec<_> = jobs.iter().filter(|j| j.kind == kind).collect();
        assert!(!mine.is_empty() && mine.iter().all(|j| j.worker_id.is_none()), "{kind} ran again: {mine:?}");
    }
    // The base arm's fine-tune had the same inputs too (its collection is unchanged).
    let reused =
        |arm| jobs.iter().find(|j| j.kind == "finetune" && j.arm == arm).unwrap().worker_id.is_none();
    assert_eq!((reused(0), reused(1)), (true, false), "base's fine-tune reused, pip's (new strategy) run");
    db.close().await;
    assert_eq!(first.policies[..2], second.policies[..2]);
    assert_eq!(second.rows.iter().find(|r| r.round == 1).unwrap().planned, Some(2));
}

/// The shipped ALOHA smoke specs run every stage of the paper's protocol, tiny; and
/// `flywheel publish` makes of them the pages docs/results has: the same headings and
/// the same table columns, from the commands those pages name.
#[test]
fn the_aloha_smoke_specs_run_and_publish_as_docs_results() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = tempfile::tempdir().unwrap();
    for name in ["aloha-transfer-cube-smoke", "aloha-insertion-smoke"] {
        let dir = tempfile::tempdir().unwrap();
        let started = Instant::now();
        let spec = format!("experiments/{name}.toml");
        let results = results_of(&run(dir.path(), &root.join(&spec), &[]));
        assert_eq!(results.state, "done", "{name}");
        let rounds: Vec<u32> = results.rows.iter().map(|r| r.round).collect();
        assert_eq!(rounds, [0, 0, 0, 0, 0, 0, 1, 1, 1], "{name}: six arms, three improving");
        assert!(results.rows.iter().all(|r| r.summary.episodes == 4), "{name}");
        let published = Command::new(flywheel_bin())
            .current_dir(root)
            .arg("--data-dir")
            .arg(dir.path())
            .args(["publish", name, "--spec", &spec, "--out"])
            .arg(out.path())
            .output()
            .unwrap();
        assert!(published.status.success(), "{name}: {}", String::from_utf8_lossy(&published.stderr));
        let task = results.task.clone();
        let record: flywheel_core::published::Published =
            serde_json::from_slice(&std::fs::read(out.path().join(&task).join("published.json")).unwrap())
                .unwrap();
        assert_eq!(record.results, results, "{name}: the record holds the run's results");
        let counted: u64 =
            results.rows.iter().map(|r| r.summary.episodes + r.collected.map_or(0, |c| c.0)).sum();
        assert!(record.provenance.episodes >= counted, "{name}: every recorded episode");
        assert!(record.provenance.builds().iter().all(|b| b.starts_with("flywheel 0.1.0 (")), "{name}");
        assert!(!record.coordinates.is_empty(), "{name}: names from a kept failure");
        for figure in &record.figures {
            assert!(out.path().join(figure).is_file(), "{name}: {figure}");
        }
        assert!(record.figures.iter().any(|f| f.ends_with("fig3-success.svg")), "{name}");
        eprintln!("{name}: {:.1} s", started.elapsed().as_secs_f64());
    }
    // `flywheel pages` writes the same pages again from the records alone.
    let pages = ["README.md", "claims.md", "aloha-transfer-cube/README.md", "aloha-insertion/README.md"];
    let before: Vec<String> =
        pages.iter().map(|p| std::fs::read_to_string(out.path().join(p)).unwrap()).collect();
    let rewritten = Command::new(flywheel_bin()).arg("pages").arg(out.path()).output().unwrap();
    assert!(rewritten.status.success(), "pages: {}", String::from_utf8_lossy(&rewritten.stderr));
    for (page, before) in pages.iter().zip(&before) {
        assert_eq!(&std::fs::read_to_string(out.path().join(page)).unwrap(), before, "{page}");
    }
    for page in ["README.md", "claims.md"] {
        let made = std::fs::read_to_string(out.path().join(page)).unwrap();
        let committed = std::fs::read_to_string(root.join("docs/results").join(page)).unwrap();
        let (made, committed) =
            (flywheel_report::docs::outline(&made), flywheel_report::docs::outline(&committed));
        assert!(made.len() > 10, "{page}: {made:?}");
        assert_eq!(made, committed, "docs/results/{page} is not what `flywheel publish` writes");
    }
    let readme = std::fs::read_to_string(out.path().join("README.md")).unwrap();
    assert!(readme.contains(&format!(
        "flywheel --data-dir flywheel-data/aloha-insertion-smoke publish aloha-insertion-smoke \
         --spec experiments/aloha-insertion-smoke.toml --out {}",
        out.path().display()
    )));
}
