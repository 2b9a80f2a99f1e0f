//! An experiment as a pipeline of stages, planned purely from what is already done.
//!
//! ```text
//! demos (parts) -> train (each [train.NAME]) -> eval arms, round 0
//!                                           \-> collect (improving arms, round r)
//!                                                 -> fine-tune (round r + 1)
//!                                                       -> eval round r + 1 -> collect ...
//! ```
//!
//! The coordinator keeps the jobs; this module only answers "given the stages created
//! and done so far, which stages can start now, with what work". Because every input
//! is an artifact hash and every stage is deterministic, replanning from the same facts
//! gives the same jobs: a restarted coordinator or a re-submitted spec picks up where
//! the last one stopped.
//!
//! Trial numbering keeps evaluation and collection apart: round r evaluates trials
//! `0..eval_trials(r)`, and collection with round r's policy runs trials
//! `trials..trials + rollouts`, so no policy is trained on a start state it is later
//! evaluated on, and every arm collects from the same start states.

use std::collections::{BTreeMap, BTreeSet};
use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::job::{
    DemosJob, ExecutionSpec, FineTuneConfig, Recipe, RolloutJob, RoundData, ServedPolicy, TrainJob,
};
use crate::rng::derive_seed;
use crate::spec::{DemoSource, Keep, PolicyRef, Spec};

/// One stage of an experiment.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Stage {
    /// Demonstrations `part * batch..` (one job).
    Demos { part: u32 },
    /// BC on every demo part into the policy named in `[train.NAME]` (one job).
    Train { policy: String },
    /// The evaluation trials of an arm's round-`round` policy (jobs of `batch` trials).
    Eval { arm: u32, round: u32 },
    /// Rollouts of an arm's round-`round` policy for its next fine-tune.
    Collect { arm: u32, round: u32 },
    /// The fine-tune that makes an arm's round-`round` policy (`round >= 1`; one job).
    FineTune { arm: u32, round: u32 },
}

/// What a job row holds: its kind name in the database.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum JobKind {
    Demos,
    Train,
    Rollout,
    FineTune,
}

impl JobKind {
    pub fn name(self) -> &'static str {
        match self {
            JobKind::Demos => "demos",
            JobKind::Train => "train",
            JobKind::Rollout => "rollout",
            JobKind::FineTune => "finetune",
        }
    }

    pub fn parse(name: &str) -> Option<JobKind> {
        [JobKind::Demos, JobKind::Train, JobKind::Rollout, JobKind::FineTune]
            .into_iter()
            .find(|k| k.name() == name)
    }

    /// Whether the job ends with one output artifact (rather than recorded trials).
    pub fn has_output(self) -> bool {
        self != JobKind::Rollout
    }
}

impl Stage {
    pub fn kind(&self) -> JobKind {
        match self {
            Stage::Demos { .. } => JobKind::Demos,
            Stage::Train { .. } => JobKind::Train,
            Stage::Eval { .. } | Stage::Collect { .. } => JobKind::Rollout,
            Stage::FineTune { .. } => JobKind::FineTune,
        }
    }

    /// Which workers may run the stage's jobs: trainings and fine-tunes where the spec
    /// places them, rollouts and demonstrations anywhere.
    pub fn need(&self, spec: &Spec) -> crate::schedule::Need {
        match self.kind() {
            JobKind::Train | JobKind::FineTune => crate::schedule::Need::Train(spec.train_placement()),
            JobKind::Demos | JobKind::Rollout => crate::schedule::Need::Any,
        }
    }

    /// The (arm, round) columns of the stage's job rows: demos store their part as the
    /// arm, train jobs the index of their policy among `[train]`'s names.
    pub fn columns(&self, spec: &Spec) -> (u32, u32) {
        match self {
            Stage::Demos { part } => (*part, 0),
            Stage::Train { policy } => (spec.train.keys().position(|k| k == policy).unwrap_or(0) as u32, 0),
            Stage::Eval { arm, round } | Stage::Collect { arm, round } | Stage::FineTune { arm, round } => {
                (*arm, *round)
            }
        }
    }

    /// The stage of a stored job (`None` for a row that fits no stage of the spec).
    pub fn of_job(spec: &Spec, kind: JobKind, arm: u32, round: u32, trial_start: u32) -> Option<Stage> {
        let stage = match kind {
            JobKind::Demos => Stage::Demos { part: arm },
            JobKind::Train => Stage::Train { policy: spec.train.keys().nth(arm as usize)?.clone() },
            JobKind::Rollout if spec.is_collection_trial(trial_start) => Stage::Collect { arm, round },
            JobKind::Rollout => Stage::Eval { arm, round },
            JobKind::FineTune => Stage::FineTune { arm, round },
        };
        Some(stage)
    }

    /// Hand-out priority (round, phase), lower first: within a round collection goes
    /// before evaluation, so fine-tunes (on the critical path) start as early as they
    /// can while the evaluation keeps the other slots busy.
    pub fn priority(&self) -> (u32, u8) {
        match self {
            Stage::Demos { .. } => (0, 0),
            Stage::Train { .. } => (0, 1),
            Stage::Collect { round, .. } => (*round, 2),
            Stage::FineTune { round, .. } => (round.saturating_sub(1), 3),
            Stage::Eval { round, .. } => (*round, 4),
        }
    }

    /// A short human name: `demos 2`, `train base`, `eval pip r1`, ...
    pub fn label(&self, spec: &Spec) -> String {
        let arm = |a: &u32| spec.arms.get(*a as usize).map_or("?", |a| a.name.as_str()).to_owned();
        match self {
            Stage::Demos { part } => format!("demos {part}"),
            Stage::Train { policy } => format!("train {policy}"),
            Stage::Eval { arm: a, round } => format!("eval {} r{round}", arm(a)),
            Stage::Collect { arm: a, round } => format!("collect {} r{round}", arm(a)),
            Stage::FineTune { arm: a, round } => format!("fine-tune {} r{round}", arm(a)),
        }
    }

    /// The stage's kind as shown to users: demos, train, eval, collect, fine-tune.
    pub fn kind_name(&self) -> &'static str {
        match self {
            Stage::Demos { .. } => "demos",
            Stage::Train { .. } => "train",
            Stage::Eval { .. } => "eval",
            Stage::Collect { .. } => "collect",
            Stage::FineTune { .. } => "fine-tune",
        }
    }

    /// The round the stage belongs to (0 for demos and training).
    pub fn round(&self) -> u32 {
        match self {
            Stage::Demos { .. } | Stage::Train { .. } => 0,
            Stage::Eval { round, .. } | Stage::Collect { round, .. } | Stage::FineTune { round, .. } => {
                *round
            }
        }
    }

    /// Units of work: demo episodes, trials, or 1 for a training job.
    pub fn units(&self, spec: &Spec) -> u64 {
        match self {
            Stage::Demos { part } => demo_range(spec, *part).map_or(0, |r| u64::from(r.end - r.start)),
            Stage::Train { .. } | Stage::FineTune { .. } => 1,
            Stage::Eval { round, .. } => u64::from(spec.eval_trials(*round)),
            Stage::Collect { round, .. } => {
                spec.collect_trials(*round).map_or(0, |r| u64::from(r.end - r.start))
            }
        }
    }
}

/// The demo episodes of part `part`.
fn demo_range(spec: &Spec, part: u32) -> Option<Range<u32>> {
    let demos = spec.demos.as_ref()?;
    let start = part.checked_mul(demos.batch)?;
    (start < demos.episodes).then(|| start..(start + demos.batch).min(demos.episodes))
}

impl Spec {
    /// Improvement rounds (0 without `[rounds]`).
    pub fn round_count(&self) -> u32 {
        self.rounds.as_ref().map_or(0, |r| r.count)
    }

    /// Evaluation trials of round `round`.
    pub fn eval_trials(&self, round: u32) -> u32 {
        match (&self.rounds, round) {
            (Some(r), 1..) => r.trials.unwrap_or(self.trials),
            _ => self.trials,
        }
    }

    /// What the rounds train on (`None` without `[rounds]`): as written, else
    /// "demos+rollouts" when the spec records demonstrations and "rollouts" when not.
    pub fn round_data(&self) -> Option<RoundData> {
        let rounds = self.rounds.as_ref()?;
        Some(rounds.data.unwrap_or(if self.demos.is_some() {
            RoundData::DemosAndRollouts
        } else {
            RoundData::Rollouts
        }))
    }

    /// The fine-tune of round `round` (1-based) with `recipe`: the `[rounds]` settings,
    /// seeded per round.
    pub fn fine_tune_config(&self, recipe: Recipe, round: u32) -> Option<FineTuneConfig> {
        let rounds = self.rounds.as_ref()?;
        Some(FineTuneConfig {
            recipe,
            epochs: rounds.epochs as usize,
            batch: rounds.batch as usize,
            lr: rounds.lr,
            seed: derive_seed(rounds.seed, u64::from(round)),
            data: self.round_data()?,
            demo_share: rounds.demo_share,
            init: rounds.init,
            kl: rounds.kl,
            val_fraction: rounds.val_fraction,
            patience: rounds.patience,
            select_trials: rounds.select_trials,
            select_every: rounds.select_every,
        })
    }

    /// The trials round `round`'s collection runs: after every evaluation trial, and
    /// new start states in every round (round r: `trials + r * rollouts ..`), so that
    /// an unchanged policy does not collect the same episodes again.
    pub fn collect_trials(&self, round: u32) -> Option<Range<u32>> {
        self.rounds.as_ref().map(|r| {
            let start = self.first_collection_trial() + round * r.rollouts;
            start..start + r.rollouts
        })
    }

    /// Evaluation trials are `0..trials` in every round; collection trials start after
    /// them, at `trials`. This is the one place that says so.
    pub fn first_collection_trial(&self) -> u32 {
        self.trials
    }

    /// Whether `trial` is a collection trial (see [`Spec::first_collection_trial`]).
    pub fn is_collection_trial(&self, trial: u32) -> bool {
        trial >= self.first_collection_trial()
    }

    /// The demo parts (one job each; empty without `[demos]` and with `from`).
    pub fn demo_parts(&self) -> Range<u32> {
        match &self.demos {
            Some(d) if d.from.is_none() => 0..d.episodes.div_ceil(d.batch),
            _ => 0..0,
        }
    }

    /// Whether arm `arm` has an evaluation in round `round` (every arm in round 0, the
    /// improving ones after): the one rule for which `Stage::Eval`s exist.
    pub fn evaluates(&self, arm: u32, round: u32) -> bool {
        self.arms
            .get(arm as usize)
            .is_some_and(|a| round == 0 || (a.improve.is_some() && round <= self.round_count()))
    }

    /// Every stage the experiment has, in pipeline order.
    pub fn stages(&self) -> Vec<Stage> {
        let mut stages = Vec::new();
        stages.extend(self.demo_parts().map(|part| Stage::Demos { part }));
        stages.extend(self.train.keys().map(|policy| Stage::Train { policy: policy.clone() }));
        for round in 0..=self.round_count() {
            for (i, arm) in self.arms.iter().enumerate() {
                let arm_id = i as u32;
                let improves = arm.improve.is_some();
                if round > 0 && improves {
                    stages.push(Stage::FineTune { arm: arm_id, round });
                }
                if self.evaluates(arm_id, round) {
                    stages.push(Stage::Eval { arm: arm_id, round });
                }
                if improves && round < self.round_count() {
                    stages.push(Stage::Collect { arm: arm_id, round });
                }
            }
        }
        stages
    }
}

/// What is known about an experiment's stages.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Facts {
    /// Stages that have jobs.
    pub created: BTreeSet<Stage>,
    /// Stages all of whose jobs are done.
    pub done: BTreeSet<Stage>,
    /// The output artifact of each done demos, train and fine-tune stage.
    pub outputs: BTreeMap<Stage, String>,
}

/// The work of a stage that can start.
#[derive(Debug, Clone, PartialEq)]
pub enum Work {
    Demos(DemosJob),
    Train(TrainJob),
    /// Trials of one rollout, to split into jobs of the spec's batch.
    Rollouts {
        job: RolloutJob,
        trials: Range<u32>,
    },
    /// A fine-tune on the episodes the coordinator recorded for each of `episodes_of`
    /// (arm, round, trials; filled in by the coordinator, which holds them), with the
    /// demonstration bundles `demos` when the round's data replays them.
    FineTune {
        parent: String,
        config: FineTuneConfig,
        episodes_of: Vec<(u32, u32, Range<u32>)>,
        demos: Vec<String>,
        /// The arm's evaluation, which the selection rollouts run.
        select: Option<RolloutJob>,
    },
}

/// A stage ready to start.
#[derive(Debug, Clone, PartialEq)]
pub struct Planned {
    pub stage: Stage,
    pub work: Work,
}

/// The demo bundles a training reads, once they exist: the demo parts' outputs, or the
/// bundle `[demos] from` pins (never a path: submit replaces it by its hash).
fn demo_bundles(spec: &Spec, facts: &Facts) -> Option<Vec<String>> {
    match spec.demos.as_ref().and_then(|d| d.from.as_ref()) {
        Some(DemoSource::Artifact(hash)) => Some(vec![hash.clone()]),
        Some(DemoSource::Path(_)) => None,
        None => spec.demo_parts().map(|part| facts.outputs.get(&Stage::Demos { part }).cloned()).collect(),
    }
}

/// The policy artifact arm `arm` runs in round `round`, once it exists.
pub fn policy_of(spec: &Spec, facts: &Facts, arm: u32, round: u32) -> Option<String> {
    if round > 0 {
        return facts.outputs.get(&Stage::FineTune { arm, round }).cloned();
    }
    let name = &spec.arms.get(arm as usize)?.policy;
    match spec.policies.get(name) {
        Some(PolicyRef::Artifact(hash)) => Some(hash.clone()),
        Some(PolicyRef::Served { id, .. }) => id.clone(),
        Some(PolicyRef::Path(_)) => None,
        None => facts.outputs.get(&Stage::Train { policy: name.clone() }).cloned(),
    }
}

/// Where arm `arm`'s round-`round` policy is served, when a server runs it (only a
/// given policy can be: fine-tunes are flywheel's own artifacts).
pub fn served_of(spec: &Spec, arm: u32, round: u32) -> Option<ServedPolicy> {
    let name = &spec.arms.get(arm as usize)?.policy;
    match spec.policies.get(name) {
        Some(PolicyRef::Served { url, token_env, .. }) if round == 0 => {
            Some(ServedPolicy { url: url.clone(), token_env: token_env.clone() })
        }
        _ => None,
    }
}

/// The stages that can start now: not yet created, every input done.
pub fn next(spec: &Spec, facts: &Facts) -> Vec<Planned> {
    let mut planned = Vec::new();
    for stage in spec.stages() {
        if facts.created.contains(&stage) {
            continue;
        }
        if let Some(work) = work(spec, facts, &stage) {
            planned.push(Planned { stage, work });
        }
    }
    planned
}

/// Whether every stage of the spec is done.
pub fn complete(spec: &Spec, facts: &Facts) -> bool {
    spec.stages().iter().all(|s| facts.done.contains(s))
}

fn rollout(
    spec: &Spec,
    policy: String,
    served: Option<ServedPolicy>,
    strategy_arm: usize,
    keep: Keep,
) -> RolloutJob {
    RolloutJob {
        task: spec.task.clone(),
        policy,
        served,
        strategy: spec.arms[strategy_arm].strategy.clone(),
        execution: spec.execution,
        idle: spec.idle,
        max_steps: spec.max_steps,
        seed: spec.seed,
        keep,
    }
}

/// The work of `stage` once its inputs are done (planned again the same way after a
/// restart).
pub fn work(spec: &Spec, facts: &Facts, stage: &Stage) -> Option<Work> {
    match stage {
        Stage::Demos { part } => {
            let demos = spec.demos.as_ref()?;
            let range = demo_range(spec, *part)?;
            Some(Work::Demos(DemosJob {
                task: spec.task.clone(),
                seed: demos.seed,
                first: range.start,
                end: range.end,
                pauses: demos.pauses.clone(),
            }))
        }
        Stage::Train { policy } => {
            let config = spec.train.get(policy)?.clone();
            // The execution and step budget are the selection rollouts' alone: a
            // training without them is the same work whatever the experiment's are, so
            // sweep points that differ only there share it.
            let (execution, max_steps) = if config.select_trials > 0 {
                (spec.execution, spec.max_steps)
            } else {
                (ExecutionSpec::default(), None)
            };
            Some(Work::Train(TrainJob {
                task: spec.task.clone(),
                demos: demo_bundles(spec, facts)?,
                config,
                execution,
                max_steps,
            }))
        }
        Stage::Eval { arm, round } => {
            let policy = policy_of(spec, facts, *arm, *round)?;
            let job = rollout(spec, policy, served_of(spec, *arm, *round), *arm as usize, spec.keep);
            Some(Work::Rollouts { job, trials: 0..spec.eval_trials(*round) })
        }
        Stage::Collect { arm, round } => {
            let policy = policy_of(spec, facts, *arm, *round)?;
            let improve = spec.arms[*arm as usize].improve.as_ref()?;
            let by = match &improve.collect {
                Some(name) => spec.arms.iter().position(|a| &a.name == name)?,
                None => *arm as usize,
            };
            // Every collected episode is kept: the fine-tune reads them.
            let job = rollout(spec, policy, served_of(spec, *arm, *round), by, Keep::All);
            Some(Work::Rollouts { job, trials: spec.collect_trials(*round)? })
        }
        Stage::FineTune { arm, round } => {
            let previous = round.checked_sub(1)?;
            if !facts.done.contains(&Stage::Collect { arm: *arm, round: previous }) {
                return None;
            }
            let parent = policy_of(spec, facts, *arm, previous)?;
            let improve = spec.arms[*arm as usize].improve.as_ref()?;
            let config = spec.fine_tune_config(improve.recipe, *round)?;
            let from = if config.data == RoundData::Accumulate { 0 } else { previous };
            let episodes_of =
                (from..=previous).map(|r| Some((*arm, r, spec.collect_trials(r)?))).collect::<Option<_>>()?;
            let demos = if config.data.uses_demos() { demo_bundles(spec, facts)? } else { Vec::new() };
            let select = (config.select_trials > 0)
                .then(|| rollout(spec, parent.clone(), None, *arm as usize, Keep::None));
            Some(Work::FineTune { parent, config, episodes_of, demos, select })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: &str = r#"
name = "flywheel"
task = "peg-slot"
trials = 10
batch = 5

[demos]
episodes = 30
batch = 12

[train.base]
epochs = 2

[policies]
given = "sha256:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"

[rounds]
count = 2
rollouts = 4

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }
improve = { recipe = "bc" }

[[arms]]
name = "pip"
policy = "base"
strategy = { name = "pip" }
improve = { recipe = "pmpo", collect = "pip" }

[[arms]]
name = "given"
policy = "given"
strategy = { name = "base" }
"#;

    fn spec() -> Spec {
        crate::spec::parse("pipeline.toml", SPEC).unwrap()
    }

    /// Marks `stage` done (with an output named after it when it has one).
    fn finish(facts: &mut Facts, stage: &Stage) {
        facts.created.insert(stage.clone());
        facts.done.insert(stage.clone());
        if stage.kind().has_output() {
            facts.outputs.insert(stage.clone(), format!("out-{stage:?}"));
        }
    }

    fn stages(planned: &[Planned]) -> Vec<Stage> {
        planned.iter().map(|p| p.stage.clone()).collect()
    }

    #[test]
    fn the_stages_of_a_spec() {
        let spec = spec();
        let all = spec.stages();
        // 3 demo parts (12, 12, 6), 1 training, 3 evals in round 0, 2 collects per
        // improving round, 2 fine-tunes and 2 evals in rounds 1 and 2.
        assert_eq!(all.len(), 3 + 1 + 3 + 2 + (2 + 2 + 2) + (2 + 2));
        assert_eq!(Stage::Demos { part: 2 }.units(&spec), 6);
        assert_eq!(Stage::Collect { arm: 0, round: 1 }.units(&spec), 4);
        assert!(!all.contains(&Stage::Collect { arm: 0, round: 2 }), "the last round collects nothing");
        assert!(
            !all.contains(&Stage::Eval { arm: 2, round: 1 }),
            "arms that do not improve are evaluated once"
        );
    }

    #[test]
    fn stages_start_when_their_inputs_are_done() {
        let spec = spec();
        let mut facts = Facts::default();
        // The given policy's arm and every demo part start at once.
        let first = next(&spec, &facts);
        assert_eq!(
            stages(&first),
            vec![
                Stage::Demos { part: 0 },
                Stage::Demos { part: 1 },
                Stage::Demos { part: 2 },
                Stage::Eval { arm: 2, round: 0 }
            ]
        );
        let Work::Demos(d) = &first[2].work else { panic!("demos work") };
        assert_eq!((d.first, d.end), (24, 30));
        for p in &first {
            facts.created.insert(p.stage.clone());
        }
        finish(&mut facts, &Stage::Demos { part: 0 });
        finish(&mut facts, &Stage::Demos { part: 1 });
        assert!(next(&spec, &facts).is_empty(), "training waits for every part");
        finish(&mut facts, &Stage::Demos { part: 2 });
        let train = next(&spec, &facts);
        assert_eq!(stages(&train), vec![Stage::Train { policy: "base".into() }]);
        let Work::Train(t) = &train[0].work else { panic!("train work") };
        assert_eq!(t.demos.len(), 3);
        assert_eq!(t.demos[2], format!("out-{:?}", Stage::Demos { part: 2 }));
        finish(&mut facts, &Stage::Train { policy: "base".into() });
        let round0 = next(&spec, &facts);
        assert_eq!(
            stages(&round0),
            vec![
                Stage::Eval { arm: 0, round: 0 },
                Stage::Collect { arm: 0, round: 0 },
                Stage::Eval { arm: 1, round: 0 },
                Stage::Collect { arm: 1, round: 0 },
            ]
        );
        let Work::Rollouts { job, trials } = &round0[1].work else { panic!("rollouts") };
        assert_eq!((trials.clone(), job.keep), (10..14, Keep::All), "collection follows the eval trials");
        let Work::Rollouts { job, trials } = &round0[0].work else { panic!("rollouts") };
        assert_eq!((trials.clone(), job.keep), (0..10, Keep::None));
        assert_eq!(job.policy, format!("out-{:?}", Stage::Train { policy: "base".into() }));
        for p in &round0 {
            facts.created.insert(p.stage.clone());
        }
        // The pip arm's collection ends first: its fine-tune starts, base's does not.
        finish(&mut facts, &Stage::Collect { arm: 1, round: 0 });
        let ft = next(&spec, &facts);
        assert_eq!(stages(&ft), vec![Stage::FineTune { arm: 1, round: 1 }]);
        let Work::FineTune { parent, config, episodes_of, demos, select } = &ft[0].work else {
            panic!("fine-tune")
        };
        assert_eq!(parent, &format!("out-{:?}", Stage::Train { policy: "base".into() }));
        let select = select.as_ref().expect("selection rollouts by default");
        assert_eq!((&select.policy, select.strategy.name(), select.keep), (parent, "pip", Keep::None));
        assert_eq!(config.select_trials, 200);
        assert_eq!(episodes_of, &[(1, 0, 10..14)]);
        assert_eq!(config.recipe, Recipe::pmpo_paper());
        assert_eq!(config.data, RoundData::DemosAndRollouts, "the default with [demos]");
        let parts: Vec<String> =
            spec.demo_parts().map(|part| format!("out-{:?}", Stage::Demos { part })).collect();
        assert_eq!(demos, &parts, "the demonstrations are replayed");
        finish(&mut facts, &Stage::FineTune { arm: 1, round: 1 });
        let after = stages(&next(&spec, &facts));
        assert_eq!(after, vec![Stage::Eval { arm: 1, round: 1 }, Stage::Collect { arm: 1, round: 1 }]);
        assert!(!complete(&spec, &facts));
    }

    #[test]
    fn collection_by_another_arm_uses_its_strategy_with_this_policy() {
        let text =
            SPEC.replace(r#"improve = { recipe = "bc" }"#, r#"improve = { recipe = "bc", collect = "pip" }"#);
        let spec = crate::spec::parse("p.toml", &text).unwrap();
        let mut facts = Facts::default();
        finish(&mut facts, &Stage::Train { policy: "base".into() });
        let planned = next(&spec, &facts);
        let collect = planned.iter().find(|p| p.stage == Stage::Collect { arm: 0, round: 0 }).unwrap();
        let Work::Rollouts { job, .. } = &collect.work else { panic!("rollouts") };
        assert_eq!(job.strategy.name(), "pip");
    }

    #[test]
    fn everything_done_is_complete_and_plans_nothing() {
        let spec = spec();
        let mut facts = Facts::default();
        for stage in spec.stages() {
            finish(&mut facts, &stage);
        }
        assert!(complete(&spec, &facts));
        assert!(next(&spec, &facts).is_empty());
    }

    /// Round 2 of an accumulating arm fine-tunes on the collections of rounds 0 and 1
    /// and the demos; a "rollouts" round sees its own collection only, no demos.
    #[test]
    fn accumulate_reads_every_earlier_collection_and_rollouts_only_its_own() {
        let fine_tune_of = |data: &str| {
            let text = SPEC.replace("rollouts = 4\n", &format!("rollouts = 4\ndata = {data:?}\n"));
            let spec = crate::spec::parse("p.toml", &text).unwrap();
            let mut facts = Facts::default();
            for stage in spec.stages() {
                if stage != (Stage::FineTune { arm: 0, round: 2 }) {
                    finish(&mut facts, &stage);
                }
            }
            let planned = next(&spec, &facts);
            let ft = planned.iter().find(|p| p.stage == Stage::FineTune { arm: 0, round: 2 }).unwrap();
            let Work::FineTune { episodes_of, demos, config, .. } = ft.work.clone() else {
                panic!("fine-tune")
            };
            (episodes_of, demos.len(), config.data)
        };
        let (of, demos, data) = fine_tune_of("accumulate");
        // Each round collects on start states of its own, after the evaluation trials.
        assert_eq!((of, demos, data), (vec![(0, 0, 10..14), (0, 1, 14..18)], 3, RoundData::Accumulate));
        let (of, demos, data) = fine_tune_of("rollouts");
        assert_eq!((of, demos, data), (vec![(0, 1, 14..18)], 0, RoundData::Rollouts));
    }

    #[test]
    fn job_rows_map_back_to_their_stages() {
        let spec = spec();
        for stage in spec.stages() {
            let (arm, round) = stage.columns(&spec);
            let trial_start = match &stage {
                Stage::Collect { .. } => spec.trials,
                _ => 0,
            };
            assert_eq!(Stage::of_job(&spec, stage.kind(), arm, round, trial_start), Some(stage.clone()));
            assert_eq!(JobKind::parse(stage.kind().name()), Some(stage.kind()));
        }
        assert!(
            Stage::FineTune { arm: 0, round: 1 }.priority() < Stage::Eval { arm: 0, round: 0 }.priority()
        );
    }

    /// `[demos] from`: no demo stage, the training reads the pinned bundle at once, and
    /// the rounds replay it; a path (not yet pinned) starts no training.
    #[test]
    fn recorded_demos_are_one_bundle_and_no_stage() {
        let hash = "ab".repeat(32);
        let text = SPEC.replace("episodes = 30\nbatch = 12\n", &format!("from = \"sha256:{hash}\"\n"));
        let spec = crate::spec::parse("pipeline.toml", &text).unwrap();
        assert_eq!(spec.demo_parts(), 0..0);
        assert!(spec.stages().iter().all(|s| !matches!(s, Stage::Demos { .. })));
        let mut facts = Facts::default();
        let first = next(&spec, &facts);
        assert_eq!(
            stages(&first),
            vec![Stage::Train { policy: "base".into() }, Stage::Eval { arm: 2, round: 0 }]
        );
        let Work::Train(t) = &first[0].work else { panic!("train work") };
        assert_eq!(t.demos, vec![hash.clone()]);
        for stage in [Stage::Train { policy: "base".into() }, Stage::Collect { arm: 0, round: 0 }] {
            finish(&mut facts, &stage);
        }
        let Some(Work::FineTune { demos, .. }) = work(&spec, &facts, &Stage::FineTune { arm: 0, round: 1 })
        else {
            panic!("fine-tune work")
        };
        assert_eq!(demos, vec![hash], "demos+rollouts replays the bundle");

        let path =
            crate::spec::parse("p.toml", &SPEC.replace("episodes = 30\nbatch = 12\n", "from = \"demos\"\n"))
                .unwrap();
        assert_eq!(path.demos.as_ref().unwrap().from, Some(DemoSource::Path("demos".into())));
        assert_eq!(stages(&next(&path, &Facts::default())), vec![Stage::Eval { arm: 2, round: 0 }]);
    }

    /// A training carries the experiment's execution and step budget only for its
    /// selection rollouts: without them, two experiments that differ only there (the
    /// points of a `max_steps` sweep) make the same training, and share it.
    #[test]
    fn a_training_without_selection_is_the_same_for_any_step_budget() {
        let train_of = |select: u32, max_steps: u32| {
            let text =
                SPEC.replace("epochs = 2\n", &format!("epochs = 2\nselect_trials = {select}\n")).replace(
                    "batch = 5\n",
                    &format!(
                        "batch = 5\nmax_steps = {max_steps}\nexecution = {{ open_loop = {} }}\n",
                        max_steps / 50
                    ),
                );
            let spec = crate::spec::parse("p.toml", &text).unwrap();
            let mut facts = Facts::default();
            for part in spec.demo_parts() {
                finish(&mut facts, &Stage::Demos { part });
            }
            let Some(Work::Train(t)) = work(&spec, &facts, &Stage::Train { policy: "base".into() }) else {
                panic!("train work")
            };
            serde_json::to_string(&t).unwrap()
        };
        assert_eq!(train_of(0, 500), train_of(0, 2500));
        let unselected: TrainJob = serde_json::from_str(&train_of(0, 500)).unwrap();
        assert_eq!((unselected.execution, unselected.max_steps), (ExecutionSpec::default(), None));
        assert_ne!(train_of(5, 500), train_of(5, 2500), "selection rollouts run as the experiment does");
        let selected: TrainJob = serde_json::from_str(&train_of(5, 2500)).unwrap();
        assert_eq!((selected.execution.open_loop, selected.max_steps), (50, Some(2500)));
    }
}
