use super::*;
use crate::episode::{EndReason, EpisodeMeta, Step};
use crate::idle::Segment;
use crate::metrics::{EpisodeMetrics, Mean};
use crate::results::{Arm, Trial, compute};
use crate::schedule::ExperimentState;

fn trial(arm: u32, trial: u32, success: bool, idle: bool, variance: (f64, f64)) -> Trial {
    let mean = |v: f64| Mean { sum: v, n: 1 };
    let metrics = EpisodeMetrics {
        idle_segments: u32::from(idle),
        idle_steps: if idle { 9 } else { 0 },
        first_idle: idle.then_some(1),
        variance_idle: mean(variance.0),
        variance_active: mean(variance.1),
        ..EpisodeMetrics::outcome(u64::from(trial), success, 10)
    };
    Trial { arm, round: 0, trial, metrics, wall_ms: 100 }
}

/// Three arms (base, pip-bc, pip) of 4 trials, from the outcomes given per arm
/// (`None`: not recorded).
fn three_arms(outcomes: [[Option<bool>; 4]; 3]) -> (Results, Vec<EpisodeRef>) {
    let text = format!(
        "name = \"t\"\ntask = \"peg-slot\"\ntrials = 4\n[policies]\np = \"sha256:{}\"\n\
         [[arms]]\nname = \"base\"\npolicy = \"p\"\nstrategy = {{ name = \"base\" }}\n\
         [[arms]]\nname = \"pip-bc\"\npolicy = \"p\"\nstrategy = {{ name = \"pip\" }}\n\
         [[arms]]\nname = \"pip\"\npolicy = \"p\"\nstrategy = {{ name = \"pip\" }}\n",
        "0".repeat(64)
    );
    let spec = crate::spec::parse("t.toml", &text).unwrap();
    let arms: Vec<Arm> = (0..3)
        .map(|a| Arm { arm: a, name: spec.arms[a as usize].name.clone(), strategy: serde_json::Value::Null })
        .collect();
    let mut trials = Vec::new();
    for (arm, row) in outcomes.iter().enumerate() {
        for (t, o) in row.iter().enumerate() {
            if let Some(success) = o {
                // Failures idle on even trials; variance idle 1e-4, non-idle 1e-3.
                trials.push(trial(arm as u32, t as u32, *success, !success && t % 2 == 0, (1e-4, 1e-3)));
            }
        }
    }
    let results = compute("x", ExperimentState::Done, &spec, &arms, &trials);
    let episodes = trials.iter().map(|t| EpisodeRef::of(t, None)).collect();
    (results, episodes)
}

#[test]
fn compare_pairs_other_arms_by_trial() {
    let (f, t) = (Some(false), Some(true));
    // pip-bc F F F T, pip T T F T: pip wins trials 0 and 1, loses none.
    let (results, episodes) = three_arms([[t, f, t, f], [f, f, f, t], [t, t, f, t]]);
    let c = compare(&results, &episodes, "pip-bc", "pip", 0);
    let p = c.paired.unwrap();
    assert_eq!((p.trials, p.difference), (4, 0.5));
    // McNemar exact with 2 discordant pairs, both one way: p = 2 * 0.5^2.
    assert!((p.p_value - 0.5).abs() < 1e-12, "{}", p.p_value);

    // Trial 3 of pip not recorded: only the 3 trials both have pair, +2/3.
    let (results, episodes) = three_arms([[t, f, t, f], [f, f, f, t], [t, t, f, None]]);
    let p = compare(&results, &episodes, "pip-bc", "pip", 0).paired.unwrap();
    assert_eq!(p.trials, 3);
    assert!((p.difference - 2.0 / 3.0).abs() < 1e-12);

    // An arm that is not there: no pairing, and no panic.
    assert_eq!(compare(&results, &episodes, "pip-bc", "rnd", 0).paired, None);
}

#[test]
fn splits_count_the_trials_one_arm_alone_won_and_what_the_failing_run_did() {
    let (f, t) = (Some(false), Some(true));
    // base T T F F, pip F T T F: pip loses trial 0 and wins trial 2; 1 and 3 agree.
    let (results, mut episodes) = three_arms([[t, t, f, f], [f, f, f, f], [f, t, t, f]]);
    for e in &mut episodes {
        match (e.arm, e.trial) {
            // The lost trial: pip perturbed after an idle from step 30 and reached reward 1.
            (2, 0) => (e.perturbations, e.first_idle, e.max_reward) = (1, Some(30), 1),
            // The won trial: pip perturbed after an idle from step 50; base reached 3.
            (2, 2) => (e.perturbations, e.first_idle) = (2, Some(50)),
            (0, 2) => e.max_reward = 3,
            // An agreeing trial pip perturbed in counts in neither direction.
            (2, 3) => e.perturbations = 1,
            _ => {}
        }
    }
    let s = split(&results, &episodes, "base", "pip", 0);
    assert_eq!(s.pairs, 4);
    let lost =
        Parting { trials: 1, perturbed: 1, first_idle_median: Some(30), failed_max_reward: vec![0, 1] };
    assert_eq!(s.lost, lost);
    let won =
        Parting { trials: 1, perturbed: 1, first_idle_median: Some(50), failed_max_reward: vec![0, 0, 0, 1] };
    assert_eq!(s.won, won);
    // The split agrees with the paired difference: (won - lost) / pairs.
    let p = compare(&results, &episodes, "base", "pip", 0).paired.unwrap();
    assert_eq!(p.difference, (s.won.trials as f64 - s.lost.trials as f64) / s.pairs as f64);
    assert_eq!(lower_median(vec![5, 1, 3, 9]), Some(3));
    assert_eq!(lower_median(vec![7]), Some(7));
    assert_eq!(lower_median(vec![]), None);
    // Every round of the table, with no arm missing.
    assert_eq!(splits(&results, &episodes), vec![s]);
}

/// Base, pip-bc and pip on one trained policy with 2 replicates, as the coordinator
/// runs it (the spec expanded: arms 0-2 are replicate 0, arms 3-5 replicate 1), 4
/// trials each from `outcomes` per arm.
fn replicated(outcomes: [[bool; 4]; 6]) -> (Results, Vec<EpisodeRef>) {
    let text = "name = \"t\"\ntask = \"peg-slot\"\ntrials = 4\nreplicates = 2\n[demos]\nepisodes = 4\n\
                [train.p]\n[[arms]]\nname = \"base\"\npolicy = \"p\"\nstrategy = { name = \"base\" }\n\
                [[arms]]\nname = \"pip-bc\"\npolicy = \"p\"\nstrategy = { name = \"pip\" }\n\
                [[arms]]\nname = \"pip\"\npolicy = \"p\"\nstrategy = { name = \"pip\" }\n";
    let spec = crate::spec::parse("t.toml", text).unwrap().expanded();
    let arms: Vec<Arm> = spec
        .arms
        .iter()
        .enumerate()
        .map(|(a, arm)| Arm { arm: a as u32, name: arm.name.clone(), strategy: serde_json::Value::Null })
        .collect();
    assert_eq!(arms.len(), 6);
    let trials: Vec<Trial> = outcomes
        .iter()
        .enumerate()
        .flat_map(|(arm, row)| {
            row.iter().enumerate().map(move |(t, &s)| trial(arm as u32, t as u32, s, false, (0.0, 0.0)))
        })
        .collect();
    let results = compute("x", ExperimentState::Done, &spec, &arms, &trials);
    let episodes = trials.iter().map(|t| EpisodeRef::of(t, None)).collect();
    (results, episodes)
}

#[test]
fn replicates_pair_with_their_own_replicate() {
    let (f, t) = (false, true);
    // Replicate 0: pip-bc F F F T, pip T T F T (+2 for pip); replicate 1: pip-bc T T T T,
    // pip F T T T (-1). Pooled within replicates: 8 pairs, +1/8. Pairing pip/draw1 with
    // pip-bc/draw0 instead would give 0 and 4 discordant pairs.
    let (results, episodes) =
        replicated([[t, f, t, f], [f, f, f, t], [t, t, f, t], [t, t, t, t], [t, t, t, t], [f, t, t, t]]);
    let rows = replicate_rows(&results, "pip", 0);
    assert_eq!(rows.iter().map(|r| r.name.as_str()).collect::<Vec<_>>(), ["pip/draw0", "pip/draw1"]);
    assert!(rows.iter().all(|r| written_arm(r) == "pip"));
    let p = compare(&results, &episodes, "pip-bc", "pip", 0).paired.unwrap();
    assert_eq!((p.trials, p.difference), (8, 0.125));
    // Without replicates a row is its own written arm.
    let (plain, _) = three_arms([[Some(true); 4], [Some(true); 4], [Some(true); 4]]);
    assert_eq!(written_arm(&plain.rows[2]), "pip");
    assert_eq!(plain.rows[2].replicate, None);
}

#[test]
fn arm_lines_failures_and_variance_by_hand() {
    let (f, t) = (Some(false), Some(true));
    let (results, _) = three_arms([[t, f, t, f], [f, f, f, t], [t, t, f, t]]);
    let pip = arm_line(&results, "pip", 0).unwrap();
    assert_eq!((pip.successes, pip.episodes, pip.rate), (3, 4, 0.75));
    // pip against base: T T F T vs T F T F: +1 on trials 1 and 3, -1 on trial 2: +1/4.
    assert_eq!(pip.vs_first.unwrap().difference, 0.25);
    assert_eq!((pip.above, pip.below), (0, 0));
    assert!(arm_line(&results, "rnd", 0).is_none());
    // pip-bc fails trials 0, 1, 2, of which 0 and 2 idle.
    assert_eq!(failures_idle(&results, "pip-bc"), (2, 3));
    let (s, i) = share(2, 3, 0.9).unwrap();
    assert!((s - 2.0 / 3.0).abs() < 1e-12 && i.lo < s && s < i.hi);
    assert_eq!(share(0, 0, 0.9), None);
    let v = variance(&results, "base");
    assert_eq!(v.replicates.len(), 1);
    let (idle, active) = v.mean().unwrap();
    assert!((idle - 1e-4).abs() < 1e-15 && (active - 1e-3).abs() < 1e-15);
    assert_eq!(v.idle_lower(), (1, 1));
}

#[test]
fn variance_over_coordinates_skips_the_ones_left_out() {
    let v = Variance {
        replicates: vec![(1.0, 2.0), (3.0, 1.0)],
        by_coordinate: vec![(Some(1.0), Some(3.0)), (Some(5.0), Some(7.0)), (None, Some(1.0))],
    };
    assert_eq!(v.mean(), Some((2.0, 1.5)));
    assert_eq!(v.idle_lower(), (1, 2));
    assert_eq!(v.over(|_| true), Some((3.0, 5.0)));
    assert_eq!(v.over(|c| c != 1), Some((1.0, 3.0)));
    assert_eq!(v.over(|c| c == 2), None);
    assert!(is_gripper("left/gripper") && !is_gripper("left/waist"));
}

#[test]
fn verdicts() {
    let i = |lo, hi| Some(Interval { lo, hi });
    assert_eq!(Verdict::positive(i(0.01, 0.05)), Verdict::Agrees);
    assert_eq!(Verdict::positive(i(-0.05, -0.01)), Verdict::Disagrees);
    assert_eq!(Verdict::positive(i(-0.01, 0.05)), Verdict::Unsettled);
    assert_eq!(Verdict::positive(None), Verdict::Missing);
    assert_eq!(Verdict::of_draws(3, 3), Verdict::Agrees);
    assert_eq!(Verdict::of_draws(0, 3), Verdict::Disagrees);
    assert_eq!(Verdict::of_draws(2, 3), Verdict::Unsettled);
    assert_eq!(Verdict::of_draws(0, 0), Verdict::Missing);
}

fn step(k: u32, joints: f64, prediction: f64) -> Step {
    Step {
        step: k,
        observation: vec![],
        action: vec![prediction, 0.0],
        predicted_action: None,
        joints: vec![joints, 0.0],
        reward_stage: 0,
        idle: false,
        perturbed: false,
        paused: false,
        action_variance: None,
        coordinate_variance: vec![],
    }
}

fn episode(steps: Vec<Step>, recorded: Vec<Segment>) -> Episode {
    let meta = EpisodeMeta {
        task: "t".into(),
        seed: 0,
        initial_joints: vec![],
        initial_objects: vec![],
        policy: "p".into(),
        strategy: "base".into(),
        params: "{}".into(),
        joint_names: vec![],
        control_hz: 50.0,
        success: false,
        max_reward: 0,
        end: EndReason::MaxSteps,
        steps: steps.len() as u32,
        idle_segments: recorded,
    };
    Episode { meta, steps, frames: vec![] }
}

/// 30 steps each. Still joints and still predictions: the chunk measure has its
/// first value at step 20, so steps 20..30 are still (10 > 8, idle, 10 steps); the
/// prediction measure from step 1, so 1..30 (29 > 2, idle, 29 steps). Joints moving
/// 0.1 a step (2.0 a chunk) with still predictions: prediction-idle only. Both
/// moving: neither.
/// [`IdleMeasures::add`] over every episode.
fn idle_measures<'a>(
    episodes: impl IntoIterator<Item = &'a Episode>,
    settings: &[(Measure, f64, u32)],
) -> IdleMeasures {
    let mut out = IdleMeasures::new(settings);
    for episode in episodes {
        out.add(episode);
    }
    out
}

#[test]
fn idle_measures_by_hand() {
    let still = episode((0..30).map(|k| step(k, 0.0, 0.5)).collect(), vec![Segment { start: 20, end: 30 }]);
    let moving_joints = episode((0..30).map(|k| step(k, 0.1 * f64::from(k), 0.5)).collect(), vec![]);
    let moving = episode((0..30).map(|k| step(k, 0.1 * f64::from(k), 0.01 * f64::from(k))).collect(), vec![]);
    let m = idle_measures([&still, &moving_joints, &moving], &COMPARED);
    assert_eq!((m.episodes, m.steps, m.recorded_idle), (3, 90, 1));
    assert_eq!((m.tallies[0].episodes_idle, m.tallies[0].idle_steps), (1, 10));
    assert_eq!((m.tallies[1].episodes_idle, m.tallies[1].idle_steps), (2, 58));
    assert_eq!((m.both, m.one, m.neither), (1, 1, 1));
    // A replaced action is measured by what the policy predicted, not what ran.
    let mut replaced = moving;
    for s in &mut replaced.steps {
        s.predicted_action = Some(vec![0.5, 0.0]);
    }
    assert_eq!(idle_measures([&replaced], &COMPARED).tallies[1].episodes_idle, 1);
}

#[test]
fn provenance_elapsed_and_builds() {
    let w = |versions: &str| RanOn {
        name: "w".into(),
        versions: versions.into(),
        slots: 2,
        cores: 2,
        cuda_devices: 0,
        free_memory_bytes: 0,
        jobs: 1,
    };
    let p = Provenance {
        experiment_id: "x".into(),
        created_unix_ms: 1_000,
        finished_unix_ms: None,
        episodes: 0,
        reused_episodes: 0,
        episode_wall_ms: 0,
        workers: vec![w("a"), w("b"), w("a")],
    };
    assert_eq!(p.elapsed_ms(4_500), 3_500);
    assert_eq!(p.builds(), ["a", "b"]);
    let done = Provenance { finished_unix_ms: Some(2_000), ..p };
    assert_eq!(done.elapsed_ms(9_999), 1_000);
}

#[test]
fn times_print_in_utc() {
    assert_eq!(utc(0), "1970-01-01 00:00:00");
    // 2026-12-17 03:04:05 UTC, by `date -u -d @1797476645`.
    assert_eq!(utc(1_797_476_645_000), "2026-12-17 03:04:05");
    assert_eq!(utc(951_782_400_000), "2000-02-29 00:00:00");
}

/// A sweep's lines: base's rate, its failures that idle (failures idle on even
/// trials), PIP paired against base, no pause-filtered arm; in point order, with the
/// point's values; the table says "no data" where an arm has none.
#[test]
fn sweep_points_line_up_in_order_with_their_values() {
    let (f, t) = (Some(false), Some(true));
    // base F F F T: failures at trials 0, 1, 2, of which 0 and 2 idle; pip T F T T.
    let (mut first, _) = three_arms([[f, f, f, t], [None; 4], [t, f, t, t]]);
    first.sweep = Some(crate::spec::SweepPoint {
        sweep: "s".into(),
        index: 1,
        points: 2,
        values: vec![("max_steps".into(), "2500".into())],
    });
    let (mut second, _) = three_arms([[None; 4], [None; 4], [None; 4]]);
    second.sweep = Some(crate::spec::SweepPoint {
        index: 0,
        values: vec![("max_steps".into(), "500".into())],
        ..first.sweep.clone().unwrap()
    });
    let lines = sweep::point_lines(&[first, second]);
    assert_eq!(lines.iter().map(|l| l.index).collect::<Vec<_>>(), vec![0, 1]);
    let l = &lines[1];
    let base = l.base.unwrap();
    assert_eq!((base.part, base.of), (1, 4));
    let idle = l.failures_idle.unwrap();
    assert_eq!((idle.part, idle.of), (2, 3));
    assert_eq!(idle.interval, wilson(2, 3, 0.9));
    let pip = l.pip.clone().unwrap();
    assert_eq!((pip.trials, pip.difference), (4, 0.5));
    assert!(l.filtered.is_none());
    assert!(lines[0].base.is_none() && lines[0].pip.is_none());
    let cells = sweep::cells(&lines, 0.9);
    assert_eq!(cells[0][..3], ["max_steps".to_owned(), "point".to_owned(), "state".to_owned()]);
    assert_eq!(cells[1][..4], ["500".to_owned(), "0".to_owned(), "done".to_owned(), "no data".to_owned()]);
    assert!(cells[2][3].starts_with("25.0% (1/4) ["), "{:?}", cells[2]);
    assert!(cells[2][5].starts_with("+50.0 ["), "{:?}", cells[2]);
    assert_eq!(cells[2][7], "no data");
}

fn ran(id: &str, created: i64, finished: Option<i64>) -> Provenance {
    Provenance {
        experiment_id: id.into(),
        created_unix_ms: created,
        finished_unix_ms: finished,
        episodes: 0,
        reused_episodes: 0,
        episode_wall_ms: 1_000,
        workers: Vec::new(),
    }
}

fn point(name: &str, index: u32) -> Results {
    let (mut r, _) = three_arms([[None; 4], [None; 4], [None; 4]]);
    r.name = name.into();
    r.experiment_id = format!("id-{name}");
    r.sweep = Some(crate::spec::SweepPoint { sweep: "s".into(), index, points: 3, values: Vec::new() });
    r
}

fn record(points: Vec<(Results, Provenance)>) -> sweep::SweepRecord {
    let (points, provenance) = points.into_iter().unzip();
    sweep::SweepRecord {
        sweep: "s".into(),
        spec: "s.toml".into(),
        task: "peg-slot".into(),
        confidence: 0.9,
        lines: Vec::new(),
        points,
        provenance,
        figures: Vec::new(),
        published_by: "v".into(),
        machine: "m".into(),
        published_unix_ms: 0,
    }
}

/// Points that ran together count once, a point run again a day later apart, and one
/// still running up to `now`; slot time is summed.
#[test]
fn a_sweeps_wall_time_is_the_union_of_its_points_runs() {
    let r = record(vec![
        (point("s-p0", 0), ran("a", 0, Some(60_000))),
        (point("s-p1", 1), ran("b", 30_000, Some(90_000))),
        (point("s-p2", 2), ran("c", 86_400_000, Some(86_460_000))),
    ]);
    assert_eq!(r.times(0), (150.0, 3.0));
    let running = record(vec![(point("s-p0", 0), ran("a", 10_000, None))]);
    assert_eq!(running.times(25_000), (15.0, 1.0));
}

/// The database's points replace the record's; the record's others stay while they are
/// still the spec's points, and are named when not.
#[test]
fn a_sweep_published_in_parts_keeps_its_other_points() {
    let before = record(vec![
        (point("s-p0", 0), ran("id-s-p0", 0, Some(1))),
        (point("s-p1", 1), ran("id-s-p1", 0, Some(1))),
        (point("s-p2", 2), ran("id-s-p2", 0, Some(1))),
    ]);
    let mut again = point("s-p1", 1);
    again.state = "running".into();
    let current = |r: &Results| r.experiment_id != "id-s-p2";
    let (points, stale) = sweep::merge_points(Some(&before), vec![(again, ran("id-s-p1", 5, None))], current);
    let got: Vec<(&str, &str, i64)> =
        points.iter().map(|(r, p)| (r.name.as_str(), r.state.as_str(), p.created_unix_ms)).collect();
    assert_eq!(got, vec![("s-p0", "done", 0), ("s-p1", "running", 5)]);
    assert_eq!(stale, vec!["s-p2".to_owned()]);
    let (points, stale) = sweep::merge_points(None, vec![(point("s-p2", 2), ran("x", 0, None))], current);
    assert_eq!((points.len(), stale.len()), (1, 0));
}

/// A point's PIP claim on fresh trials: its latest confirmation that has trials for
/// it, with the verdict; "-" on a point never confirmed.
#[test]
fn a_sweep_point_shows_pips_claim_on_fresh_trials() {
    use crate::confirm::{Claim, ClaimKind, Confirmation, Verdict};
    let paired = |difference: f64, lo: f64, hi: f64| Paired {
        trials: 200,
        difference,
        interval: Interval { lo, hi },
        p_value: 0.01,
    };
    let claim = |label: &str, kind: ClaimKind, confirmation: Option<Paired>, verdict: Verdict| Claim {
        label: label.into(),
        kind,
        pooled: false,
        exploratory: paired(0.035, 0.013, 0.064),
        confirmation,
        verdict,
    };
    let confirmation = |index: u32, claims: Vec<Claim>| Confirmation {
        experiment_id: format!("c{index}"),
        index,
        seed: 7 + u64::from(index),
        state: "done".into(),
        trials: 200,
        claims,
    };
    let mut confirmed = point("s-p0", 0);
    confirmed.confirmations = vec![
        confirmation(
            0,
            vec![
                claim(
                    "pip-bc r0 vs base r0",
                    ClaimKind::VsFirst,
                    Some(paired(-0.5, -0.6, -0.4)),
                    Verdict::Reversed,
                ),
                claim(
                    "pip r0 vs base r0",
                    ClaimKind::VsFirst,
                    Some(paired(0.03, 0.009, 0.056)),
                    Verdict::Confirmed,
                ),
            ],
        ),
        // A later confirmation still running has no trials for the claim yet.
        confirmation(1, vec![claim("pip r0 vs base r0", ClaimKind::VsFirst, None, Verdict::Pending)]),
    ];
    let lines = sweep::point_lines(&[confirmed, point("s-p1", 1)]);
    let c = lines[0].pip_confirmed.clone().unwrap();
    assert_eq!((c.paired.difference, c.verdict, c.seed), (0.03, Verdict::Confirmed, 7));
    assert!(lines[1].pip_confirmed.is_none());
    let cells = sweep::cells(&lines, 0.9);
    assert_eq!(cells[0].last().unwrap(), "PIP vs base on fresh trials, pts [90%]");
    assert_eq!(cells[1].last().unwrap(), "+3.0 [+0.9, +5.6] (200 pairs), confirmed");
    assert_eq!(cells[2].last().unwrap(), "-");
    // Records written before the column read without it, and write it only when set.
    let json = serde_json::to_value(&lines[1]).unwrap();
    assert!(json.get("pip_confirmed").is_none());
    let back: sweep::PointLine = serde_json::from_value(json).unwrap();
    assert_eq!(back, lines[1]);
}
