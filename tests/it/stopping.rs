//! Anytime stopping end to end, through the real `flywheel run` on the embedded
//! coordinator: a clearly worse arm stops early, the arms it cannot be told from run
//! every trial, and a run killed mid-way and resumed stops at the same n with the same
//! table; with the betting sequence and a family, the coordinator stops at the n the
//! pure rule gives on the recorded outcomes at the family's level, and the tables say
//! which sequence and level.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use coordinator::db::Db;
use flywheel_core::results::Results;
use flywheel_core::schedule::{ExperimentState, JobStatus};
use flywheel_core::sequential::Stop;
use flywheel_core::spec::{Family, SequenceKind};

use crate::pipeline::{comparable, episodes, kill_after, results_of, run};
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

/// The same arms with `sequence = "betting"` and `family = "experiment"`: two
/// comparisons share the 10%, so each difference holds at 95%. The coordinator stops
/// noise where `read` stops it on the recorded outcomes under that rule, with the same
/// interval (a 90% one would be narrower), twin and base run every trial, and the
/// table, the CSV and the JSON say which sequence and levels.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn betting_with_a_family_stops_where_the_pure_rule_does() {
    use flywheel_core::sequential::read;
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("betting.toml");
    let text = spec_text()
        .replace("min_trials = 20\n", "min_trials = 20\nsequence = \"betting\"\nfamily = \"experiment\"\n");
    std::fs::write(&spec, &text).unwrap();
    let data = dir.path().join("data");
    let results = results_of(&run(&data, &spec, &[]));
    let n = check_stops(&results);
    let parsed = flywheel_core::spec::parse("betting.toml", &text).unwrap();
    let rule = parsed.stop_rule(0).unwrap();
    assert!((rule.difference_confidence - 0.95).abs() < 1e-12, "{rule:?}");
    let outcomes = |arm: u32, rows: &[coordinator::db::EpisodeRow]| {
        let mut by_trial: Vec<(u32, bool)> =
            rows.iter().filter(|e| e.arm == arm).map(|e| (e.trial, e.metrics.success)).collect();
        by_trial.sort_unstable();
        by_trial.into_iter().map(|(_, s)| s).collect::<Vec<bool>>()
    };
    let rows = episodes(&data, &results.experiment_id).await;
    let (base, noise) = (outcomes(0, &rows), outcomes(2, &rows));
    let reading = read(&base, &noise, &rule);
    assert_eq!((reading.trials, reading.stop), (n, results.rows[2].anytime.unwrap().stop));
    assert_eq!(results.rows[2].anytime.unwrap().vs_first, Some(reading.difference));
    assert_eq!(results.rows[2].anytime.unwrap().vs_first_confidence, Some(rule.difference_confidence));
    let text = table(&data, &results.experiment_id);
    assert!(
        text.contains("betting sequences: rates at 90% each, the 2 differences of the experiment together at 90% (each at 95.00%)"),
        "{text}"
    );
    assert!(text.contains("vs first (anytime, 95.00% each)"), "{text}");
    // The stopped arm's fixed-n intervals say they are fixed-n, in the text and the JSON.
    for label in [
        "90% CI (fixed-n)",
        "vs first (fixed-n)",
        "vs previous round (fixed-n)",
        "p (fixed-n)",
        "anytime CI",
        "p (anytime)",
    ] {
        assert!(text.contains(label), "{label}: {text}");
    }
    // The separated arm's anytime p-value is under the level its interval holds at.
    assert!(matches!(results.rows[2].anytime.unwrap().stop, Some(Stop::Separated { .. })));
    let p = results.rows[2].anytime.unwrap().vs_first_p.unwrap();
    assert!(p <= 1.0 - rule.difference_confidence, "{p}");
    let fixed_n = "Wilson intervals and Newcombe paired differences at the stopped n (fixed-n, no anytime \
                   guarantee), anytime intervals: betting sequences";
    assert!(text.contains(fixed_n), "{text}");
    assert_eq!(results.intervals, fixed_n);
    let saving = results.saving.unwrap();
    assert_eq!((saving.sequence, saving.family), (SequenceKind::Betting, Family::Experiment));
    let csv = Command::new(flywheel_bin())
        .arg("--data-dir")
        .arg(&data)
        .args(["results", &results.experiment_id, "--format", "csv"])
        .output()
        .unwrap();
    let csv = String::from_utf8(csv.stdout).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let column = header.iter().position(|h| *h == "anytime_diff_confidence").unwrap();
    let noise_row: Vec<&str> = csv.lines().nth(3).unwrap().split(',').collect();
    assert_eq!(noise_row[column].parse::<f64>().unwrap(), rule.difference_confidence, "{csv}");
    let p_column = header.iter().position(|h| *h == "anytime_p_value").unwrap();
    assert_eq!(noise_row[p_column].parse::<f64>().unwrap(), p, "{csv}");
}

/// The confidence sequences agree with an independent implementation in Python
/// (`tests/peers/confseq.py`, numpy, written from Waudby-Smith and Ramdas's equations
/// and the conventions of `flywheel_core::sequential`'s docs, not from its code): at
/// every n of 10 outcome streams (rates near 0, in the middle and near 1, paired
/// differences with few and many discordant pairs, streams of 1 and 2 outcomes, one
/// whose sequence empties: 100 successes then 900 failures, and 30,000 successes and
/// 15,000 ties, which empty the betting grid and refine it), for both sequences at the
/// spec's 90%, a family of 5 and a family of 15, both ends within 1e-9.
#[test]
fn the_sequences_agree_with_an_independent_python_implementation() {
    use flywheel_core::rng::{Rng, derive_seed};
    use flywheel_core::sequential::MeanSequence;

    let python = crate::support::venv_python();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/confseq.py");
    let mut streams: Vec<Vec<f64>> = Vec::new();
    for (k, p) in [0.02, 0.3, 0.7, 0.97].into_iter().enumerate() {
        let mut rng = Rng::new(derive_seed(41, k as u64));
        streams.push((0..1000).map(|_| f64::from(u8::from(rng.chance(p)))).collect());
    }
    // Paired differences as the sequences see them: (other - base + 1) / 2.
    for (k, (up, down)) in [(0.08, 0.02), (0.25, 0.25), (0.1, 0.3)].into_iter().enumerate() {
        let mut rng = Rng::new(derive_seed(42, k as u64));
        streams.push(
            (0..1000)
                .map(|_| {
                    let u = rng.next_f64();
                    if u < up {
                        1.0
                    } else if u < up + down {
                        0.0
                    } else {
                        0.5
                    }
                })
                .collect(),
        );
    }
    streams.extend([vec![1.0], vec![0.0, 0.5]]);
    streams.push((0..1000).map(|t| if t < 100 { 1.0 } else { 0.0 }).collect());
    // Past the grid's emptying, through its refinements: a rate of 1 (n = 23,962) and
    // tied pairs (n = 11,979).
    streams.extend([vec![1.0; 30_000], vec![0.5; 15_000]]);
    let confidences = [0.9, 1.0 - 0.1 / 5.0, 1.0 - 0.1 / 15.0];
    let kinds = [SequenceKind::EmpiricalBernstein, SequenceKind::Betting];
    let mut cases = Vec::new();
    for kind in kinds {
        for confidence in confidences {
            for x in &streams {
                cases.push((kind, confidence, x.clone()));
            }
        }
    }
    assert_eq!(cases.len(), 72);
    let input = serde_json::json!({
        "streams": cases
            .iter()
            .map(|(kind, confidence, x)| serde_json::json!({"sequence": kind.name(), "confidence": confidence, "x": x}))
            .collect::<Vec<_>>()
    });
    let input_path = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(input_path.path(), input.to_string()).unwrap();
    let out = Command::new(python)
        .arg(&script)
        .stdin(std::fs::File::open(input_path.path()).unwrap())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let theirs = theirs["intervals"].as_array().unwrap();
    assert_eq!(theirs.len(), cases.len());
    let (mut worst, mut emptied) = (0.0f64, 0);
    for ((kind, confidence, x), their) in cases.iter().zip(theirs) {
        let mut mine = MeanSequence::new(*kind, *confidence);
        let ends = |key: &str| -> Vec<f64> {
            their[key].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect()
        };
        let (lo, hi) = (ends("lo"), ends("hi"));
        assert_eq!((lo.len(), hi.len()), (x.len(), x.len()));
        for (t, &xt) in x.iter().enumerate() {
            let i = mine.push(xt);
            let gap = (i.lo - lo[t]).abs().max((i.hi - hi[t]).abs());
            assert!(
                gap <= 1e-9,
                "{} at {confidence}, stream of {} outcomes, n = {}: flywheel [{}, {}], Python [{}, {}]",
                kind.name(),
                x.len(),
                t + 1,
                i.lo,
                i.hi,
                lo[t],
                hi[t]
            );
            worst = worst.max(gap);
        }
        // The stream of 100 successes then 900 failures empties every sequence: the
        // empirical-Bernstein intersection crosses (its ends meet at the midpoint), the
        // betting grid loses every candidate (its interval keeps the last bracket).
        let last = mine.interval();
        emptied += usize::from(match kind {
            SequenceKind::EmpiricalBernstein => last.lo == last.hi,
            SequenceKind::Betting => x.len() == 1000 && x[0] == 1.0 && x[999] == 0.0 && last.lo < last.hi,
        });
    }
    assert!(emptied >= kinds.len() * confidences.len(), "the emptying stream must empty every sequence");
    eprintln!("confidence sequences: the largest difference from the Python implementation is {worst:.1e}");
}

/// Newcombe's paired interval and the exact coverage agree with an independent
/// implementation in plain Python (`tests/peers/newcombe.py`, written from Newcombe's
/// paper and the multinomial law, not from flywheel's code): every 2x2 table of 1 to
/// 12 trials and a spread of larger ones at 90% and 95% within 1e-12 (given flywheel's
/// z), and the coverage of both intervals on four cases within 1e-9.
#[test]
fn newcombe_agrees_with_an_independent_python_implementation() {
    use flywheel_core::coverage::{PairedCase, exact};
    use flywheel_core::stats::{PairedInterval, Pairs, z_two_sided};

    let mut tables: Vec<[u64; 4]> = Vec::new();
    for n in 1..=12u64 {
        for e in 0..=n {
            for f in 0..=n - e {
                for g in 0..=n - e - f {
                    tables.push([e, f, g, n - e - f - g]);
                }
            }
        }
    }
    tables.extend([
        [36, 12, 2, 0],
        [20, 12, 2, 16],
        [0, 0, 0, 200],
        [200, 0, 0, 0],
        [0, 1, 0, 199],
        [500, 3, 40, 457],
    ]);
    let confidences = [0.9, 0.95];
    let cases = [(0.02, 0.05, 0.0, 20u64), (0.5, 0.5, 0.9, 20), (0.72, 0.84, 0.6, 15), (0.97, 0.97, 0.0, 25)];
    let input = serde_json::json!({
        "tables": confidences
            .iter()
            .flat_map(|&c| tables.iter().map(move |t| serde_json::json!([t[0], t[1], t[2], t[3], z_two_sided(c)])))
            .collect::<Vec<_>>(),
        "cases": cases.iter().map(|&(b, o, r, n)| serde_json::json!([b, o, r, n, z_two_sided(0.9)])).collect::<Vec<_>>(),
    });
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/newcombe.py");
    let mut child = Command::new(crate::support::venv_python())
        .arg(&script)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::io::Write::write_all(&mut child.stdin.take().unwrap(), input.to_string().as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let intervals = theirs["intervals"].as_array().unwrap();
    assert_eq!(intervals.len(), 2 * tables.len());
    let mut worst = 0.0f64;
    for (k, their) in intervals.iter().enumerate() {
        let ([e, f, g, h], confidence) = (tables[k % tables.len()], confidences[k / tables.len()]);
        let pairs = Pairs { n: e + f + g + h, only_other: f, only_base: g, both: e };
        let mine = pairs.difference_interval(PairedInterval::Newcombe, confidence);
        let (lo, hi) = (their[0].as_f64().unwrap(), their[1].as_f64().unwrap());
        let gap = (mine.lo - lo).abs().max((mine.hi - hi).abs());
        assert!(gap < 1e-12, "{e} {f} {g} {h} at {confidence}: {mine:?} vs [{lo}, {hi}]");
        worst = worst.max(gap);
    }
    for (&(p_base, p_other, correlation, n), their) in
        cases.iter().zip(theirs["coverage"].as_array().unwrap())
    {
        let case = PairedCase { p_base, p_other, correlation };
        let newcombe = exact(PairedInterval::Newcombe, case, n, 0.9).unwrap();
        let wald = exact(PairedInterval::Wald, case, n, 0.9).unwrap();
        let want: Vec<f64> = their.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        for (mine, theirs) in [newcombe.coverage, wald.coverage, newcombe.no_discordant].iter().zip(&want) {
            assert!((mine - theirs).abs() < 1e-9, "{case:?} n {n}: {mine} vs {theirs}");
        }
    }
    eprintln!("{} tables, worst gap {worst:.1e}", intervals.len());
}
