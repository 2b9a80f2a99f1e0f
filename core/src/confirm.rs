//! Confirmation: an experiment's claims checked again on start states nothing has
//! seen.
//!
//! An experiment's table is exploratory: whoever iterates on a spec (a recipe, a
//! sigma, a seed) and keeps the variant that gained chose it on those very trials, and
//! the interval beside the gain does not know. A confirmation re-runs what the
//! experiment ended with (each arm's policy of each round, with its strategy) as an
//! ordinary experiment of its own on a fresh trial seed, paired across the arms, and
//! puts each comparison the table prints beside the same comparison there.
//!
//! The fresh seed is drawn from the confirmation stream ([`CONFIRM_STREAM`]): the
//! database's k-th confirmation uses [`seed`]`(k)` (the next one when an experiment
//! already holds it), so a second confirmation of the same experiment, or of another
//! variant of the same search, runs on new start states. Everything here is pure: the
//! coordinator hands in what its database holds.

use crate::bundle::short;
use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::results::{self, Paired, Results, Trial};
use crate::spec::{Arm, PolicyRef, Replicate, Spec};
use crate::stats::Interval;

/// The seed stream confirmations draw their trial seeds from (never an experiment's
/// trials or a selection's start states: [`allocate`] skips any seed in use).
pub const CONFIRM_STREAM: u64 = 0xc0f1_2a7e_5eed_0001;

/// The trial seed of the database's `index`-th confirmation (before [`allocate`]
/// skips seeds in use).
pub fn seed(index: u32) -> u64 {
    crate::rng::derive_seed(CONFIRM_STREAM, u64::from(index))
}

/// The index and trial seed of the next confirmation, after `done` confirmations in
/// the database: the first index from `done` whose seed no experiment, demonstration
/// or selection stream in `used` holds.
pub fn allocate(done: u32, used: &BTreeSet<u64>) -> (u32, u64) {
    (done..).map(|i| (i, seed(i))).find(|(_, s)| !used.contains(s)).expect("a free seed")
}

/// The `[confirm]` table: run a confirmation as the experiment's last stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfirmSpec {
    /// Fresh trials each policy runs (paired across the arms).
    pub trials: u32,
}

/// What a confirmation spec confirms: stored in its spec (so its id differs from any
/// other experiment's, and its results know what they check).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Confirms {
    /// The id of the experiment whose claims it checks.
    pub experiment: String,
    /// The database's `index`-th confirmation (its seed is [`seed`]`(index)` or, when
    /// that one was in use, a later one).
    pub index: u32,
    /// Per arm of the confirmation, in order: the (arm, round) of the confirmed
    /// experiment whose policy and strategy it runs again.
    pub arms: Vec<(u32, u32)>,
}

/// One policy an experiment evaluated: arm `arm`'s in round `round`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Evaluated {
    pub arm: u32,
    pub round: u32,
    pub policy: PolicyRef,
}

/// The name of arm `arm`'s round-`round` policy in a confirmation: the arm's own name
/// without rounds, `NAME r1` with them (`NAME r1/draw0` for a replicate).
fn arm_name(spec: &Spec, arm: &Arm, round: u32) -> (String, Option<Replicate>) {
    let written = arm.replicate.as_ref().map_or(arm.name.as_str(), |r| r.arm.as_str());
    let base = if spec.round_count() == 0 { written.to_owned() } else { format!("{written} r{round}") };
    match &arm.replicate {
        Some(r) => (format!("{base}/draw{}", r.index), Some(Replicate { arm: base, index: r.index })),
        None => (base, None),
    }
}

/// The confirmation of `spec` (experiment `experiment`): every policy in `evaluated`
/// with its arm's strategy, on `trials` trials from `seed`, round 0 first and the
/// first arm first (so "vs first" is against the first arm's round-0 policy, as in the
/// experiment's round 0). The spec's confidence, intervals, execution, idle detector and
/// replicates carry over; it trains and improves nothing, and runs every trial (a fixed
/// design, whatever the spec's stopping rule, so that every claim's interval holds).
pub fn confirmation_spec(
    spec: &Spec,
    experiment: &str,
    evaluated: &[Evaluated],
    trials: u32,
    index: u32,
    seed: u64,
) -> Result<Spec, String> {
    let mut evaluated: Vec<&Evaluated> = evaluated.iter().collect();
    evaluated.sort_by_key(|e| (e.round, e.arm));
    evaluated.dedup_by_key(|e| (e.round, e.arm));
    if evaluated.first().is_none_or(|e| (e.arm, e.round) != (0, 0)) {
        return Err("the first arm's round-0 policy is not known yet: confirm an experiment once its \
                    evaluations are done"
            .to_owned());
    }
    let mut policies = BTreeMap::new();
    let mut arms = Vec::new();
    for e in &evaluated {
        let arm = spec.arms.get(e.arm as usize).ok_or_else(|| format!("arm {} is not in the spec", e.arm))?;
        let (name, replicate) = arm_name(spec, arm, e.round);
        policies.insert(name.clone(), e.policy.clone());
        arms.push(Arm {
            name: name.clone(),
            policy: name,
            strategy: arm.strategy.clone(),
            improve: None,
            replicate,
        });
    }
    let confirmation = Spec {
        name: format!("{}.confirm{index}", spec.name),
        task: spec.task.clone(),
        seed,
        trials,
        confidence: spec.confidence,
        interval: spec.interval,
        paired_interval: spec.paired_interval,
        batch: spec.batch.min(trials),
        max_steps: spec.max_steps,
        keep: spec.keep,
        policies,
        demos: None,
        train: BTreeMap::new(),
        rounds: None,
        // Every policy runs every trial: a rule that stops arms against the first one
        // would leave the other comparisons (vs previous round, later rounds) on
        // adaptively stopped data, where a fixed-n interval does not hold.
        stopping: None,
        placement: None,
        execution: spec.execution,
        idle: spec.idle,
        replicates: spec.replicates,
        arms,
        sweep: None,
        confirm: None,
        confirms: Some(Confirms {
            experiment: experiment.to_owned(),
            index,
            arms: evaluated.iter().map(|e| (e.arm, e.round)).collect(),
        }),
    };
    confirmation.check().map_err(|(_, message)| format!("the confirmation spec: {message}"))?;
    Ok(confirmation)
}

/// Which comparison of the table a claim is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClaimKind {
    /// The row's "vs first" column.
    VsFirst,
    /// The row's "vs previous round" column.
    VsPrevious,
}

/// What the fresh trials say of a claim.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// The confirmation's interval excludes 0 on the side of the exploratory difference.
    Confirmed,
    /// The confirmation's interval holds 0 (or the exploratory difference is 0).
    NotConfirmed,
    /// The confirmation's interval excludes 0 on the other side.
    Reversed,
    /// The confirmation has no trials for it yet.
    Pending,
}

impl Verdict {
    /// The exploratory difference against the confirmation's interval.
    pub fn of(exploratory: f64, confirmation: Option<&Interval>) -> Verdict {
        let Some(interval) = confirmation else { return Verdict::Pending };
        let claimed = if exploratory > 0.0 {
            1
        } else if exploratory < 0.0 {
            -1
        } else {
            0
        };
        match (claimed, interval.side_of_zero()) {
            (_, 0) | (0, _) => Verdict::NotConfirmed,
            (c, s) if c == s => Verdict::Confirmed,
            _ => Verdict::Reversed,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Confirmed => "confirmed",
            Verdict::NotConfirmed => "not confirmed",
            Verdict::Reversed => "reversed",
            Verdict::Pending => "pending",
        }
    }
}

/// One comparison of the table with its confirmation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Claim {
    /// `pip r0 vs base r0`: the row's arm (as written, for pooled replicates) and round
    /// against what it is compared with.
    pub label: String,
    pub kind: ClaimKind,
    /// Over replicates pooled (a pooled row's comparison) or one row's.
    pub pooled: bool,
    /// As the table printed it, on the experiment's trials.
    pub exploratory: Paired,
    /// The same two policies on the confirmation's trials (the spec's paired interval;
    /// a confirmation runs every trial), `None` before both have trials.
    pub confirmation: Option<Paired>,
    pub verdict: Verdict,
}

/// A confirmation of an experiment, as its results show it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Confirmation {
    pub experiment_id: String,
    pub index: u32,
    pub seed: u64,
    pub state: String,
    /// Fresh trials per policy the confirmation plans.
    pub trials: u32,
    pub claims: Vec<Claim>,
}

impl Confirmation {
    /// How many of its claims the fresh trials confirmed.
    pub fn confirmed(&self) -> usize {
        self.count(Verdict::Confirmed)
    }

    /// How many of its claims have `verdict`.
    pub fn count(&self, verdict: Verdict) -> usize {
        self.claims.iter().filter(|c| c.verdict == verdict).count()
    }

    /// Its claim of arm `arm` (by name) in `round` against the first arm, on the row of
    /// one arm (not pooled over replicates).
    pub fn vs_first(&self, arm: &str, round: u32) -> Option<&Claim> {
        let row = row_label(arm, round);
        self.claims.iter().find(|c| {
            c.kind == ClaimKind::VsFirst
                && !c.pooled
                && c.label.split_once(" vs ").is_some_and(|(a, _)| a == row)
        })
    }
}

/// One side of a claim's label (`pip r0`): the arm as written and the round.
fn row_label(arm: &str, round: u32) -> String {
    format!("{arm} r{round}")
}

/// One side of a comparison: (arm, round) of the confirmed experiment.
type Side = (u32, u32);

/// A row the claims read: its arms (one, or a pooled row's replicates), its round,
/// whether it is pooled, and its vs-first and vs-previous comparisons.
type Group<'a> = (Vec<u32>, u32, bool, [&'a Option<Paired>; 2]);

/// The claims of `exploratory` (the results of `spec`) checked on the confirmation
/// `confirmation` (its spec and recorded trials).
pub fn claims(spec: &Spec, exploratory: &Results, confirmation: &Spec, trials: &[Trial]) -> Vec<Claim> {
    let Some(confirms) = &confirmation.confirms else { return Vec::new() };
    let index: BTreeMap<Side, u32> =
        confirms.arms.iter().enumerate().map(|(i, side)| (*side, i as u32)).collect();
    let counted = results::counted_trials(confirmation, trials);
    let name = |arm: u32| {
        spec.arms
            .get(arm as usize)
            .map_or("?".to_owned(), |a| a.replicate.as_ref().map_or(a.name.clone(), |r| r.arm.clone()))
    };
    let against = |kind: ClaimKind, arm: u32, round: u32| -> Side {
        match kind {
            ClaimKind::VsFirst => {
                let base = spec.baseline(arm);
                (base, spec.baseline_round(base, round))
            }
            ClaimKind::VsPrevious => (arm, round.saturating_sub(1)),
        }
    };
    let label = |kind: ClaimKind, arm: u32, round: u32| {
        let (b, br) = against(kind, arm, round);
        format!("{} vs {}", row_label(&name(arm), round), row_label(&name(b), br))
    };
    // The claim of `members` (one row's arm, or a pooled row's replicates) in `round`:
    // their pairs on the fresh trials, pooled.
    let check = |kind: ClaimKind, members: &[u32], round: u32, pooled: bool, exploratory: &Paired| {
        let pairs: Option<Vec<(u32, u32)>> = members
            .iter()
            .map(|&a| Some((*index.get(&against(kind, a, round))?, *index.get(&(a, round))?)))
            .collect();
        let confirmation = pairs.as_ref().and_then(|pairs| {
            results::pair_arms(&counted, pairs, confirmation.paired_interval, confirmation.confidence)
                .filter(|p| p.trials > 0)
        });
        let verdict = Verdict::of(exploratory.difference, confirmation.as_ref().map(|c| &c.interval));
        let label = label(kind, members[0], round);
        Claim { label, kind, pooled, exploratory: exploratory.clone(), confirmation, verdict }
    };
    // Every row the table prints on its own, then every pooled row over its replicates.
    let mut groups: Vec<Group<'_>> = exploratory
        .rows
        .iter()
        .filter(|r| r.replicate.is_none())
        .map(|r| (vec![r.arm], r.round, false, [&r.vs_first, &r.vs_previous]))
        .collect();
    for pooled in &exploratory.pooled {
        let members: Vec<u32> = exploratory
            .rows
            .iter()
            .filter(|r| r.round == pooled.round && r.replicate.as_ref().is_some_and(|x| x.arm == pooled.name))
            .map(|r| r.arm)
            .collect();
        groups.push((members, pooled.round, true, [&pooled.vs_first, &pooled.vs_previous]));
    }
    let mut claims = Vec::new();
    for (members, round, pooled, paired) in groups.iter().filter(|g| !g.0.is_empty()) {
        for (kind, p) in [ClaimKind::VsFirst, ClaimKind::VsPrevious].into_iter().zip(paired) {
            // A comparison the table shows as "no data" claims nothing.
            if let Some(p) = p.as_ref().filter(|p| p.trials > 0) {
                claims.push(check(kind, members, *round, *pooled, p));
            }
        }
    }
    claims
}

/// The cells of one confirmation's claims, the header first.
pub fn claim_cells(confirmation: &Confirmation) -> Vec<Vec<String>> {
    let mut rows =
        vec![["claim", "exploratory", "p", "confirmation", "p", "verdict"].map(str::to_owned).to_vec()];
    for c in &confirmation.claims {
        let (explored, explored_p) = results::table_paired(Some(&c.exploratory));
        let (fresh, fresh_p) = results::table_paired(c.confirmation.as_ref());
        let label = if c.pooled { format!("{} (pooled)", c.label) } else { c.label.clone() };
        rows.push(vec![label, explored, explored_p, fresh, fresh_p, c.verdict.as_str().to_owned()]);
    }
    rows
}

/// The size of the search the results come out of, in words (`None` when nothing
/// ran on their evaluation trials before them, or the database was not asked).
pub fn searched_text(results: &Results) -> Option<String> {
    let n = results.searched_before.filter(|&n| n > 0)?;
    Some(format!(
        "{n} earlier experiment{} ran on these evaluation trials (the same task, trials seed and a round-0 policy \
         in common)",
        if n == 1 { "" } else { "s" }
    ))
}

/// The search size and each confirmation's claims, as the text table's last lines
/// (empty when there is neither).
pub fn claims_text(results: &Results) -> String {
    let mut out = String::new();
    if let Some(searched) = searched_text(results) {
        out += &format!("searched: {searched}; the intervals above do not know it\n");
    }
    if let Some(c) = &results.confirms {
        out += &format!("a confirmation (index {}) of experiment {}\n", c.index, short(&c.experiment));
    }
    for c in &results.confirmations {
        let confirmed = c.confirmed();
        out += &format!(
            "confirmation {} ({}, {}): {} fresh trials per policy from seed {:#x}; {confirmed} of {} claims confirmed\n",
            c.index,
            short(&c.experiment_id),
            c.state,
            c.trials,
            c.seed,
            c.claims.len()
        );
        out += &results::aligned(&claim_cells(c));
    }
    out
}

/// What an experiment is, for counting a search: experiments on the same task and
/// trials seed that evaluated a policy in common were run on the same evaluation
/// trials, so every one of them is a variant tried on those trials.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Searched {
    pub experiment_id: String,
    /// Submission order.
    pub seq: i64,
    pub task: String,
    pub seed: u64,
    /// The policies its round-0 evaluations ran (artifact hashes or served ids).
    pub policies: BTreeSet<String>,
    /// Whether it is a confirmation (never part of a search).
    pub confirmation: bool,
}

/// How many experiments in `all` were run on the same evaluation trials as `this`
/// before it: submitted earlier, on the same task and trials seed, with a round-0
/// policy in common; confirmations are not counted.
pub fn searched_before(this: &Searched, all: &[Searched]) -> u32 {
    all.iter()
        .filter(|e| {
            !e.confirmation
                && e.experiment_id != this.experiment_id
                && e.seq < this.seq
                && e.task == this.task
                && e.seed == this.seed
                && !e.policies.is_disjoint(&this.policies)
        })
        .count() as u32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::EpisodeMetrics;
    use crate::schedule::ExperimentState;

    const SPEC: &str = r#"
name = "c"
task = "peg-slot"
seed = 7
trials = 4
batch = 2
[policies]
base = "sha256:0000000000000000000000000000000000000000000000000000000000000001"
[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }
[[arms]]
name = "pip"
policy = "base"
strategy = { name = "pip", sigma = 0.6 }
"#;

    fn hash(i: u8) -> PolicyRef {
        PolicyRef::Artifact(format!("{:064x}", i))
    }

    fn trial(arm: u32, trial: u32, seed: u64, success: bool) -> Trial {
        let metrics = EpisodeMetrics::outcome(crate::job::trial_seed(seed, trial), success, 10);
        Trial { arm, round: 0, trial, metrics, wall_ms: 0 }
    }

    #[test]
    fn seeds_skip_those_in_use_and_count_on() {
        let used: BTreeSet<u64> = [seed(2), seed(3)].into();
        assert_eq!(allocate(0, &used), (0, seed(0)));
        assert_eq!(allocate(2, &used), (4, seed(4)));
        assert_ne!(seed(0), seed(1));
    }

    #[test]
    fn verdicts_by_hand() {
        let i = |lo, hi| Interval { lo, hi };
        assert_eq!(Verdict::of(0.12, Some(&i(0.05, 0.2))), Verdict::Confirmed);
        assert_eq!(Verdict::of(-0.12, Some(&i(-0.2, -0.01))), Verdict::Confirmed);
        assert_eq!(Verdict::of(0.12, Some(&i(-0.01, 0.2))), Verdict::NotConfirmed);
        assert_eq!(Verdict::of(0.12, Some(&i(-0.2, -0.01))), Verdict::Reversed);
        assert_eq!(Verdict::of(0.0, Some(&i(0.05, 0.2))), Verdict::NotConfirmed);
        assert_eq!(Verdict::of(0.12, None), Verdict::Pending);
    }

    #[test]
    fn the_confirmation_spec_runs_each_policy_once_on_the_fresh_seed() {
        let spec = crate::spec::parse("c.toml", SPEC).unwrap();
        let evaluated = [
            Evaluated { arm: 1, round: 0, policy: hash(1) },
            Evaluated { arm: 0, round: 0, policy: hash(1) },
        ];
        let c = confirmation_spec(&spec, "abc", &evaluated, 10, 3, 99).unwrap();
        assert_eq!(c.seed, 99);
        assert_eq!(c.trials, 10);
        assert_eq!(c.name, "c.confirm3");
        assert_eq!(c.arms.iter().map(|a| a.name.as_str()).collect::<Vec<_>>(), ["base", "pip"]);
        assert_eq!(c.arms[1].strategy, spec.arms[1].strategy);
        assert_eq!(c.confirms.as_ref().unwrap().arms, [(0, 0), (1, 0)]);
        assert!(c.train.is_empty() && c.demos.is_none() && c.rounds.is_none());
        assert_ne!(c.id(), spec.id());
        // Without the first arm's round-0 policy there is nothing to compare with.
        assert!(confirmation_spec(&spec, "abc", &evaluated[..1], 10, 3, 99).is_err());
    }

    #[test]
    fn a_claim_is_checked_on_the_fresh_trials() {
        let spec = crate::spec::parse("c.toml", SPEC).unwrap();
        let arms: Vec<results::Arm> = spec
            .arms
            .iter()
            .enumerate()
            .map(|(i, a)| results::Arm {
                arm: i as u32,
                name: a.name.clone(),
                strategy: serde_json::to_value(&a.strategy).unwrap(),
            })
            .collect();
        // Exploratory: pip wins 3 of 4 discordant trials the other way round: +75 points.
        let explored: Vec<Trial> =
            (0..4).flat_map(|t| [trial(0, t, 7, t == 0), trial(1, t, 7, true)]).collect();
        let exploratory = results::compute("e", ExperimentState::Done, &spec, &arms, &explored);
        assert!((exploratory.rows[1].vs_first.as_ref().unwrap().difference - 0.75).abs() < 1e-12);
        let evaluated = [
            Evaluated { arm: 0, round: 0, policy: hash(1) },
            Evaluated { arm: 1, round: 0, policy: hash(1) },
        ];
        let c = confirmation_spec(&spec, "e", &evaluated, 40, 0, 5).unwrap();
        // Fresh trials: the two policies tie on every trial, so the claim does not hold.
        let tied: Vec<Trial> =
            (0..40).flat_map(|t| [trial(0, t, 5, t % 2 == 0), trial(1, t, 5, t % 2 == 0)]).collect();
        let found = claims(&spec, &exploratory, &c, &tied);
        assert_eq!(found.len(), 1);
        assert_eq!(found[0].label, "pip r0 vs base r0");
        assert_eq!(found[0].kind, ClaimKind::VsFirst);
        let fresh = found[0].confirmation.as_ref().unwrap();
        assert_eq!(fresh.trials, 40);
        assert_eq!(fresh.difference, 0.0);
        assert_eq!(found[0].verdict, Verdict::NotConfirmed);
        // Fresh trials where pip succeeds on all and base on none: confirmed.
        let gain: Vec<Trial> = (0..40).flat_map(|t| [trial(0, t, 5, false), trial(1, t, 5, true)]).collect();
        assert_eq!(claims(&spec, &exploratory, &c, &gain)[0].verdict, Verdict::Confirmed);
        // And the other way round: reversed.
        let loss: Vec<Trial> = (0..40).flat_map(|t| [trial(0, t, 5, true), trial(1, t, 5, false)]).collect();
        assert_eq!(claims(&spec, &exploratory, &c, &loss)[0].verdict, Verdict::Reversed);
        // Before any fresh trial: pending.
        assert_eq!(claims(&spec, &exploratory, &c, &[])[0].verdict, Verdict::Pending);
    }

    /// The trap the confirmation is for: an arm equal to base in distribution (each
    /// trial an independent draw at the same rate), searched over trial seeds until its
    /// 30-trial interval excludes 0. Every searched claim is "significant"; on 400 fresh
    /// trials each is confirmed with probability at most 5% (a 90% interval on the
    /// claimed side). A true gain of 25 points found the same way is confirmed.
    #[test]
    fn claims_searched_out_of_noise_rarely_confirm_and_true_gains_do() {
        let spec = crate::spec::parse("c.toml", SPEC).unwrap();
        let arms = results::spec_arms(&spec);
        let evaluated = [
            Evaluated { arm: 0, round: 0, policy: hash(1) },
            Evaluated { arm: 1, round: 0, policy: hash(1) },
        ];
        let draw = |rng: &mut crate::rng::Rng, seed: u64, n: u32, p: [f64; 2]| -> Vec<Trial> {
            (0..n)
                .flat_map(|t| [trial(0, t, seed, rng.chance(p[0])), trial(1, t, seed, rng.chance(p[1]))])
                .collect()
        };
        let mut rng = crate::rng::Rng::new(11);
        let mut verdicts = |p: [f64; 2], searches: u32| {
            let mut out = BTreeMap::new();
            let mut spec = spec.clone();
            spec.trials = 30;
            for _ in 0..searches {
                // Search: new trial seeds until one separates the arms.
                let exploratory = (0u64..)
                    .find_map(|seed| {
                        let explored = draw(&mut rng, seed, 30, p);
                        spec.seed = seed;
                        let r = results::compute("e", ExperimentState::Done, &spec, &arms, &explored);
                        (r.rows[1].vs_first.as_ref()?.interval.side_of_zero() != 0).then_some(r)
                    })
                    .unwrap();
                let c = confirmation_spec(&spec, "e", &evaluated, 400, 0, 5).unwrap();
                let fresh = draw(&mut rng, 5, 400, p);
                let [claim] = &claims(&spec, &exploratory, &c, &fresh)[..] else { panic!() };
                assert!(claim.exploratory.interval.side_of_zero() != 0, "searched until significant");
                *out.entry(claim.verdict).or_insert(0u32) += 1;
            }
            out
        };
        let null = verdicts([0.6, 0.6], 200);
        // Binomial(200, <= 0.05): mean at most 10, sd 3.1; 25 is 4.9 sds above.
        let confirmed = null.get(&Verdict::Confirmed).copied().unwrap_or(0);
        assert!(confirmed <= 25, "{null:?}");
        assert!(null.get(&Verdict::NotConfirmed).copied().unwrap_or(0) >= 150, "{null:?}");
        // A gain of 25 points: 400 fresh trials separate it (power far above 0.99), and
        // a claim searched out in the wrong direction is reversed.
        let gain = verdicts([0.5, 0.75], 20);
        assert_eq!(
            gain.get(&Verdict::Confirmed).copied().unwrap_or(0)
                + gain.get(&Verdict::Reversed).copied().unwrap_or(0),
            20,
            "{gain:?}"
        );
        assert!(gain.get(&Verdict::Confirmed).copied().unwrap_or(0) >= 15, "{gain:?}");
    }

    /// A replicated spec: each draw's policy runs again as its own arm, the confirmation
    /// keeps the replicates (so it passes the spec's checks), and the pooled claim pools
    /// each draw's pairs.
    #[test]
    fn a_replicated_claim_is_pooled_over_its_draws() {
        let text = r#"
name = "r"
task = "peg-slot"
seed = 7
trials = 4
replicates = 2
[demos]
episodes = 2
[train.p]
epochs = 1
[[arms]]
name = "base"
policy = "p"
strategy = { name = "base" }
[[arms]]
name = "pip"
policy = "p"
strategy = { name = "pip", sigma = 0.6 }
"#;
        let spec = crate::spec::parse("r.toml", text).unwrap();
        assert_eq!(spec.arms.len(), 4);
        let arms = results::spec_arms(&spec);
        // Each draw: pip succeeds on every trial, base on none.
        let explored: Vec<Trial> =
            (0..4).flat_map(|a| (0..4).map(move |t| trial(a, t, 7, a % 2 == 1))).collect();
        let exploratory = results::compute("e", ExperimentState::Done, &spec, &arms, &explored);
        let evaluated: Vec<Evaluated> =
            (0..4).map(|a| Evaluated { arm: a, round: 0, policy: hash(a as u8 / 2 + 1) }).collect();
        let c = confirmation_spec(&spec, "e", &evaluated, 30, 0, 5).unwrap();
        assert_eq!(c.replicates, 2);
        assert_eq!(
            c.arms.iter().map(|a| a.name.as_str()).collect::<Vec<_>>(),
            ["base/draw0", "pip/draw0", "base/draw1", "pip/draw1"]
        );
        let fresh: Vec<Trial> =
            (0..4).flat_map(|a| (0..30).map(move |t| trial(a, t, 5, a % 2 == 1))).collect();
        let found = claims(&spec, &exploratory, &c, &fresh);
        let pooled: Vec<&Claim> = found.iter().filter(|x| x.pooled).collect();
        let [claim] = &pooled[..] else { panic!("{found:?}") };
        assert_eq!(claim.label, "pip r0 vs base r0");
        assert_eq!(claim.confirmation.as_ref().unwrap().trials, 60);
        assert_eq!(claim.verdict, Verdict::Confirmed);
    }

    #[test]
    fn a_search_counts_earlier_variants_on_the_same_trials() {
        let e = |id: &str, seq, seed, policies: &[&str], confirmation| Searched {
            experiment_id: id.to_owned(),
            seq,
            task: "peg-slot".to_owned(),
            seed,
            policies: policies.iter().map(|p| (*p).to_owned()).collect(),
            confirmation,
        };
        let all = [
            e("a", 1, 41, &["base"], false),
            e("b", 2, 41, &["base", "other"], false),
            e("c", 3, 42, &["base"], false),
            e("d", 4, 41, &["another"], false),
            e("e", 5, 41, &["base"], true),
            e("f", 6, 41, &["base"], false),
            e("g", 7, 41, &["base"], false),
        ];
        // f: a and b share its trials and a policy; c has other trials, d other
        // policies, e is a confirmation, g came after.
        assert_eq!(searched_before(&all[5], &all), 2);
        assert_eq!(searched_before(&all[0], &all), 0);
        let mut other_task = all[6].clone();
        other_task.task = "aloha-insertion".to_owned();
        assert_eq!(searched_before(&other_task, &all), 0);
    }
}
