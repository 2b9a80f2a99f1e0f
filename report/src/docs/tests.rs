//! The pages from hand-made records: their outline is the same whatever the numbers,
//! and the numbers land where the claims say.

use flywheel_core::metrics::{EpisodeMetrics, Mean};
use flywheel_core::published::{Provenance, Published, RanOn, comparisons, splits};
use flywheel_core::results::{Arm, EpisodeRef, Trial, compute};
use flywheel_core::schedule::ExperimentState;

use super::*;

const ARMS: [(&str, &str); 6] = [
    ("base", "base"),
    ("pip", "pip"),
    ("pip-bc", "pip"),
    ("noise", "noise"),
    ("rnd", "rnd"),
    ("pause-filtered", "pause-filtered"),
];

/// A record of 20 trials per arm: arm `a` succeeds on trials below `successes[a]`;
/// failures idle on even trials.
fn record(task: &str, successes: [u32; 6]) -> Published {
    let mut text = format!(
        "name = \"{task}\"\ntask = \"{task}\"\ntrials = 20\n[policies]\np = \"sha256:{}\"\n",
        "0".repeat(64)
    );
    for (name, strategy) in ARMS {
        text +=
            &format!("[[arms]]\nname = \"{name}\"\npolicy = \"p\"\nstrategy = {{ name = \"{strategy}\" }}\n");
    }
    let spec = flywheel_core::spec::parse("t.toml", &text).unwrap();
    let arms: Vec<Arm> = (0..6)
        .map(|a| Arm { arm: a, name: ARMS[a as usize].0.into(), strategy: serde_json::Value::Null })
        .collect();
    let mut trials = Vec::new();
    for (arm, &k) in successes.iter().enumerate() {
        for t in 0..20 {
            let success = t < k;
            let idle = !success && t % 2 == 0;
            let metrics = EpisodeMetrics {
                idle_segments: u32::from(idle),
                variance_idle: Mean { sum: 1e-4, n: 1 },
                variance_active: Mean { sum: 2e-3, n: 1 },
                ..EpisodeMetrics::outcome(u64::from(t), success, 10)
            };
            trials.push(Trial { arm: arm as u32, round: 0, trial: t, metrics, wall_ms: 1 });
        }
    }
    let results = compute("e", ExperimentState::Done, &spec, &arms, &trials);
    let episodes: Vec<EpisodeRef> = trials.iter().map(|t| EpisodeRef::of(t, None)).collect();
    Published {
        spec: format!("experiments/{task}.toml"),
        comparisons: comparisons(&results, &episodes),
        splits: splits(&results, &episodes),
        results,
        provenance: Provenance {
            experiment_id: "e".into(),
            created_unix_ms: 0,
            finished_unix_ms: Some(3_600_000),
            episodes: 120,
            reused_episodes: 0,
            episode_wall_ms: 120,
            workers: vec![RanOn {
                name: "w".into(),
                versions: "flywheel 0.1.0 (abc) mujoco 3.17.0 libtorch 2.13.0".into(),
                slots: 2,
                cores: 2,
                cuda_devices: 0,
                free_memory_bytes: 1 << 30,
                jobs: 6,
            }],
        },
        published_by: "0.1.0 (abc)".into(),
        machine: "a CPU".into(),
        published_unix_ms: 3_600_000,
        coordinates: vec![],
        figures: vec!["t/fig3-success.svg".into(), "t/fig3-success.png".into()],
        idle_measures: None,
    }
}

#[test]
fn markdown_tables_escape_bars() {
    let cells = vec![vec!["a".to_owned(), "b".into()], vec!["x|y".into(), "2".into()]];
    assert_eq!(markdown_table(&cells), "| a | b |\n| --- | --- |\n| x\\|y | 2 |\n");
    assert_eq!(markdown_table(&[]), "");
}

#[test]
fn outlines_keep_headings_and_header_rows_only() {
    let md = "# T\n\ntext\n| a | b |\n| --- | --- |\n| 1 | 2 |\n\n```sh\n# not a heading\n| no |\n```\n## U\n| c |\n";
    assert_eq!(outline(md), ["# T", "| a | b |", "## U", "| c |"]);
}

#[test]
fn the_pages_outline_does_not_depend_on_the_numbers() {
    let one = [
        record("aloha-insertion", [5, 9, 9, 6, 5, 2]),
        record("aloha-transfer-cube", [10, 12, 12, 10, 10, 3]),
    ];
    let two = [
        record("aloha-insertion", [0, 0, 0, 0, 0, 0]),
        record("aloha-transfer-cube", [20, 20, 20, 20, 20, 20]),
    ];
    assert_eq!(outline(&readme(&one, "docs/results")), outline(&readme(&two, "docs/results")));
    assert_eq!(outline(&claims(&one)), outline(&claims(&two)));
    assert!(outline(&readme(&one, "docs/results")).contains(&"## aloha-transfer-cube".to_owned()));
}

#[test]
fn claims_read_the_numbers_they_name() {
    // pip 9 of 20 against base 5 of 20 (pip wins trials 5-8): +20 points.
    let page = claims(&[record("aloha-insertion", [5, 9, 9, 6, 5, 2])]);
    let summary = page.lines().find(|l| l.starts_with("| PIP's gain over base")).unwrap();
    assert!(summary.contains("+20.0 ["), "{summary}");
    // Base fails trials 5..20, of which the even ones (6, 8, ..., 18) idle: 7 of 15.
    let idle = page.lines().find(|l| l.starts_with("| Base failures that idle")).unwrap();
    assert!(
        idle.contains("46.7% [") && idle.contains("(7 of 15)") && idle.contains("**disagrees**"),
        "{idle}"
    );
    let variance = page.lines().find(|l| l.starts_with("| Base action variance")).unwrap();
    assert!(variance.contains("1.00e-4 vs 2.00e-3") && variance.contains("**agrees**"), "{variance}");
    // One round only: the round claims have nothing to read.
    let rounds = page.lines().find(|l| l.starts_with("| PIP + PMPO vs base after")).unwrap();
    assert!(rounds.contains("no data yet"), "{rounds}");
    // Pip alone succeeds in trials 5-8, where base reached reward 0 (a failure's, by
    // `EpisodeMetrics::outcome`), without perturbing; base never alone.
    let split = page.lines().find(|l| l.starts_with("| aloha-insertion | 0 | 20 |")).unwrap();
    assert_eq!(split, "| aloha-insertion | 0 | 20 | 0 | 0 (-) | - | - | 4 | 0 (0.0%) | - | 0: 4 |");
    let readme = readme(&[record("aloha-insertion", [5, 9, 9, 6, 5, 2])], "docs/results/rounds");
    assert!(readme.contains("--out docs/results/rounds\n"), "{readme}");
    assert!(readme.contains("![t/fig3-success](t/fig3-success.svg)"), "{readme}");
    assert!(readme.contains("| wall time | 1 h 00 min |"), "{readme}");
}

#[test]
fn a_confirmation_shows_beside_its_claims() {
    use flywheel_core::confirm::{Claim, ClaimKind, Confirmation, Verdict};
    let plain = record("aloha-insertion", [5, 9, 9, 6, 5, 2]);
    // Without a confirmation or a search, no section.
    assert!(!readme(std::slice::from_ref(&plain), "docs/results").contains("Confirmation on fresh trials"));
    let mut confirmed = plain.clone();
    let pip = confirmed.results.rows[1].vs_first.clone().unwrap();
    confirmed.results.searched_before = Some(2);
    confirmed.results.confirmations = vec![Confirmation {
        experiment_id: "c0ffee00c0ffee00".into(),
        index: 0,
        seed: 0xabc,
        state: "done".into(),
        trials: 500,
        claims: vec![Claim {
            label: "pip r0 vs base r0".into(),
            kind: ClaimKind::VsFirst,
            pooled: false,
            exploratory: pip.clone(),
            confirmation: Some(pip),
            verdict: Verdict::Confirmed,
        }],
    }];
    assert!(!claims(std::slice::from_ref(&plain)).contains("## Confirmed on fresh trials"));
    let summary = claims(std::slice::from_ref(&confirmed));
    let line =
        summary.lines().find(|l| l.starts_with("| aloha-insertion | 0 (`c0ffee00c0ff`, done) |")).unwrap();
    assert_eq!(line, "| aloha-insertion | 0 (`c0ffee00c0ff`, done) | 500 | 1 of 1 | 0 | 0 |");
    let page = readme(&[confirmed], "docs/results");
    assert!(page.contains("### Confirmation on fresh trials"), "{page}");
    assert!(page.contains("2 earlier experiments ran on these evaluation trials"), "{page}");
    assert!(
        page.contains("on 500 fresh trials from seed `0xabc`") && page.contains("1 of 1 claims confirmed")
    );
    let row = page.lines().find(|l| l.starts_with("| pip r0 vs base r0 |")).unwrap();
    assert!(row.contains("+20.0 [") && row.ends_with("| confirmed |"), "{row}");
}
