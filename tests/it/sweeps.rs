//! Sweeps through the real `flywheel run`: a small grid on peg-slot whose points share
//! their demonstrations and trainings (each made once, counted in the database), that
//! resumes after a SIGKILL to the tables of an uninterrupted run, and whose table
//! (`flywheel run`, `flywheel results NAME`) lists every point with its values.

use std::path::Path;
use std::process::Command;

use std::collections::{BTreeMap, BTreeSet};

use coordinator::db::{Db, JobRow};
use flywheel_core::results::Results;

use crate::pipeline::{TINY, comparable, kill_after, run};
use crate::support::flywheel_bin;

/// The tiny pipeline with PIP's sigma swept over two points. Both record the same
/// demonstrations, train the same two policies and fine-tune base on the same
/// collection; only PIP's rollouts and its fine-tune differ.
fn sweep_spec() -> String {
    let tiny = TINY.replace("name = \"tiny-pipeline\"", "name = \"tiny-sweep\"");
    format!("{tiny}\n[sweep]\n\"arms.1.strategy.sigma\" = [0.9, 0.5]\n")
}

#[track_caller]
fn points_of(out: &std::process::Output) -> Vec<Results> {
    assert!(out.status.success(), "flywheel run failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Every rollout job over the experiments in `data`, grouped by what it runs (payload
/// and trials): the points' identical rollouts share a group.
async fn rollouts_by_work(data: &Path) -> Vec<Vec<JobRow>> {
    let db = Db::open(&data.join("flywheel.db")).await.unwrap();
    let mut groups: BTreeMap<(String, u32, u32), Vec<JobRow>> = BTreeMap::new();
    for e in db.experiments().await.unwrap() {
        for job in db.jobs(&e.id).await.unwrap().into_iter().filter(|j| j.kind == "rollout") {
            let key = (job.payload_json.clone().unwrap(), job.trial_start, job.trial_end);
            groups.entry(key).or_default().push(job);
        }
    }
    db.close().await;
    groups.into_values().collect()
}

/// Each rollout job's work ran once: one job of a group ran on a worker, and each
/// other (of the other point, or of a later round whose fine-tune kept its parent)
/// copied its episodes, naming it and no worker. Returns how many jobs copied.
#[track_caller]
fn each_rollout_ran_once(groups: &[Vec<JobRow>]) -> usize {
    let mut copied = 0;
    for group in groups {
        let ran: Vec<&JobRow> = group.iter().filter(|j| j.worker_id.is_some()).collect();
        assert_eq!(ran.len(), 1, "one job of each work ran on a worker: {group:#?}");
        assert_eq!(ran[0].reused_from, None);
        for job in group.iter().filter(|j| j.worker_id.is_none()) {
            assert_eq!(job.reused_from, Some(ran[0].id), "{job:#?}");
            copied += 1;
        }
    }
    copied
}

/// Jobs of `kind` over every experiment in `data` that a worker ran (a cached stage's
/// job names no worker).
async fn ran(data: &Path, kind: &str) -> usize {
    let db = Db::open(&data.join("flywheel.db")).await.unwrap();
    let mut n = 0;
    for e in db.experiments().await.unwrap() {
        n += db.jobs(&e.id).await.unwrap().iter().filter(|j| j.kind == kind && j.worker_id.is_some()).count();
    }
    db.close().await;
    n
}

/// `flywheel publish tiny-sweep` of the points in `data` into `out`.
#[track_caller]
fn publish(data: &Path, spec: &Path, out: &Path) {
    let published = Command::new(flywheel_bin())
        .arg("--data-dir")
        .arg(data)
        .args(["publish", "tiny-sweep", "--spec"])
        .arg(spec)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(published.status.success(), "{}", String::from_utf8_lossy(&published.stderr));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_shares_its_stages_resumes_and_tables_every_point() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("sweep.toml");
    std::fs::write(&spec, sweep_spec()).unwrap();

    let whole_data = dir.path().join("whole");
    let whole = points_of(&run(&whole_data, &spec, &[]));
    assert_eq!(whole.len(), 2);
    for (i, point) in whole.iter().enumerate() {
        let sweep = point.sweep.as_ref().expect("a sweep point");
        assert_eq!(
            (sweep.sweep.as_str(), sweep.index, point.name.clone()),
            ("tiny-sweep", i as u32, format!("tiny-sweep-p{i}"))
        );
        assert_eq!(point.state, "done");
        assert_eq!(point.rows.len(), 5, "3 arms in round 0, 2 in round 1");
    }
    assert_ne!(whole[0].experiment_id, whole[1].experiment_id);
    assert_eq!(whole[0].policies[..2], whole[1].policies[..2], "the same two trained policies");
    // The shared stages ran once over both points: 2 demo parts, 2 trainings, and the
    // fine-tunes of base (shared) and of each point's PIP.
    assert_eq!(ran(&whole_data, "demos").await, 2);
    assert_eq!(ran(&whole_data, "train").await, 2);
    assert_eq!(ran(&whole_data, "finetune").await, 3);
    // So did the rollouts that sigma leaves unchanged: base's evaluations (rounds 0 and
    // 1) and collection, and the pause-filtered policy's evaluation. Each ran once, and
    // the other point copied its episodes; PIP's ran in each point.
    let groups = rollouts_by_work(&whole_data).await;
    for group in &groups {
        let points: BTreeSet<&str> = group.iter().map(|j| j.experiment_id.as_str()).collect();
        let pip = group.iter().any(|j| j.arm == 1);
        assert_eq!(points.len(), if pip { 1 } else { 2 }, "{group:#?}");
    }
    let jobs: usize = groups.iter().map(Vec::len).sum();
    assert_eq!(each_rollout_ran_once(&groups), jobs - groups.len());
    let unswept =
        |point: &Results| point.rows.iter().filter(|r| r.name != "pip").cloned().collect::<Vec<_>>();
    assert_eq!(unswept(&whole[0]).len(), 3);
    assert_eq!(unswept(&whole[0]), unswept(&whole[1]), "the copied arms read as the arms they copied");

    // Killed mid-way and run again, every point ends as the uninterrupted run did.
    let data = dir.path().join("killed");
    kill_after(&data, &spec, 3, &dir.path().join("killed.log")).await;
    let db = Db::open(&data.join("flywheel.db")).await.unwrap();
    let states: Vec<_> = db.experiments().await.unwrap().iter().map(|e| e.state).collect();
    db.close().await;
    assert!(
        states.contains(&flywheel_core::schedule::ExperimentState::Running),
        "the kill came after the end: the test proves nothing ({states:?})"
    );
    let resumed = points_of(&run(&data, &spec, &[]));
    let ids = |p: &[Results]| p.iter().map(|r| r.experiment_id.clone()).collect::<Vec<_>>();
    assert_eq!(ids(&resumed), ids(&whole));
    for (a, b) in resumed.iter().zip(&whole) {
        assert_eq!(comparable(a), comparable(b), "point {}", a.name);
    }
    assert_eq!(ran(&data, "train").await, 2, "a resumed sweep still trains each policy once");
    each_rollout_ran_once(&rollouts_by_work(&data).await);

    // `flywheel results NAME` of the sweep: one table, the swept key as a column.
    let out = Command::new(flywheel_bin())
        .arg("--data-dir")
        .arg(&data)
        .args(["results", "tiny-sweep"])
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(table.starts_with("sweep tiny-sweep: 2 points\narms.1.strategy.sigma  point  state"), "{table}");
    for (sigma, point) in [("0.9", "0"), ("0.5", "1")] {
        let lines =
            table.lines().filter(|l| l.starts_with(sigma) && l.split_whitespace().nth(1) == Some(point));
        assert_eq!(lines.count(), 5, "point {point} (sigma {sigma}): a line per arm and round:\n{table}");
    }

    // `flywheel publish NAME` of the sweep: its record and page under OUT/regime.
    let out_dir = dir.path().join("results");
    publish(&data, &spec, &out_dir);
    let page = std::fs::read_to_string(out_dir.join("regime/README.md")).unwrap();
    assert!(page.contains("## tiny-sweep (peg-slot)") && page.contains("2 of 2 points done"), "{page}");
    assert!(page.contains("| arms.1.strategy.sigma | point | state | base success [90%]"), "{page}");
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("regime/tiny-sweep.json")).unwrap())
            .unwrap();
    assert_eq!(record["lines"].as_array().unwrap().len(), 2);
    assert!(out_dir.join("regime/tiny-sweep-gain.svg").is_file());

    // One point run again alone in a fresh data directory (`--points 1`): the same
    // experiment and the same table as in the whole sweep. An index the sweep lacks is
    // refused, naming it.
    let part_data = dir.path().join("part");
    let bad = run(&part_data, &spec, &["--points", "1,2"]);
    assert!(!bad.status.success());
    let said = String::from_utf8_lossy(&bad.stderr);
    assert!(said.contains("--points 1,2: the sweep has points 0 to 1, not 2"), "{said}");
    let mut part = points_of(&run(&part_data, &spec, &["--points", "1"]));
    assert_eq!(ids(&part), ids(&whole[1..]));
    // The search on record is the database's: alone there, the point has none before it.
    assert_eq!((part[0].searched_before, whole[1].searched_before), (Some(0), Some(1)));
    part[0].searched_before = whole[1].searched_before;
    assert_eq!(comparable(&part[0]), comparable(&whole[1]));
    // Confirmed there, and published into the record that holds both points: point 0
    // stays as it was recorded, point 1 shows its claim on fresh trials.
    let confirmed = Command::new(flywheel_bin())
        .arg("--data-dir")
        .arg(&part_data)
        .args(["confirm", "tiny-sweep-p1", "--trials", "20", "--slots", "2"])
        .output()
        .unwrap();
    assert!(confirmed.status.success(), "{}", String::from_utf8_lossy(&confirmed.stderr));
    publish(&part_data, &spec, &out_dir);
    let record: flywheel_core::published::sweep::SweepRecord =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("regime/tiny-sweep.json")).unwrap())
            .unwrap();
    assert_eq!(ids(&record.points), ids(&whole));
    assert_eq!(record.provenance.len(), 2);
    assert!(record.lines[0].pip_confirmed.is_none());
    let fresh = record.lines[1].pip_confirmed.clone().expect("point 1's PIP claim on fresh trials");
    assert_eq!(fresh.paired.trials, 20);
    let page = std::fs::read_to_string(out_dir.join("regime/README.md")).unwrap();
    assert!(page.contains("2 of 2 points done"), "{page}");
    assert!(page.contains("| PIP vs base on fresh trials, pts [90%] |"), "{page}");
    assert!(page.contains(&format!("(20 pairs), {} |", fresh.verdict.as_str())), "{page}");
}
