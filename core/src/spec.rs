//! Experiment specs: TOML, parsed strictly (unknown keys are errors), validated once
//! into a typed [`Spec`]. Every error names the file, the line and column, the key and
//! what is allowed.
//!
//! ```toml
//! name = "peg-slot-strategies"
//! task = "peg-slot"
//! seed = 1000000
//! trials = 200            # per arm; trial i starts from the same state in every arm
//! confidence = 0.9
//! batch = 10              # trials per job
//! keep = "failures"       # which episodes to keep as MCAP artifacts: all, failures, none
//!
//! [policies]              # paths relative to this file, or "sha256:<hex>"
//! base = "policies/base"
//!
//! [idle]
//! epsilon = 0.01
//!
//! [[arms]]
//! name = "base"
//! policy = "base"
//! strategy = { name = "base" }
//!
//! [[arms]]
//! name = "pip"
//! policy = "base"
//! strategy = { name = "pip", sigma = 0.9 }
//! ```

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use toml::Spanned;

use crate::chunking::Execution;
use crate::job::{
    Init, Recipe, Redetect, RoundData, TrainConfig, default_demo_share, default_ft_select_every,
    default_ft_val_fraction, default_patience,
};
use crate::limits;
use crate::script::PauseConfig;
use crate::strategy::{IdleConfig, Strategy};

/// The known task names, the one list: specs are validated against it here (purely),
/// and the worker's `make_task` accepts exactly these (`worker::task::TASK_NAMES`; a
/// test there checks each task module's name against it).
pub const TASKS: [&str; 3] = ["peg-slot", "aloha-insertion", "aloha-transfer-cube"];

/// Which episodes are kept as artifacts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Keep {
    All,
    Failures,
    #[default]
    None,
}

impl Keep {
    pub fn keeps(&self, success: bool) -> bool {
        match self {
            Keep::All => true,
            Keep::Failures => !success,
            Keep::None => false,
        }
    }
}

/// Which interval the results report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IntervalKind {
    #[default]
    Wilson,
    ClopperPearson,
}

/// How chunks are executed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExecutionSpec {
    #[serde(default = "default_open_loop")]
    pub open_loop: u32,
    /// ACT temporal ensembling weight; replaces the open loop when set.
    #[serde(default)]
    pub ensemble: Option<f64>,
    #[serde(default)]
    pub sample: bool,
}

fn default_open_loop() -> u32 {
    20
}

impl Default for ExecutionSpec {
    fn default() -> ExecutionSpec {
        ExecutionSpec { open_loop: default_open_loop(), ensemble: None, sample: false }
    }
}

impl ExecutionSpec {
    /// How the chunk executor runs: ensembling when a weight is set, else open loop.
    pub fn execution(&self) -> Execution {
        match self.ensemble {
            Some(m) => Execution::Ensemble { m },
            None => Execution::OpenLoop { open_loop: self.open_loop as usize },
        }
    }
}

/// One arm as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawArm {
    name: Spanned<String>,
    policy: Spanned<String>,
    strategy: Spanned<Strategy>,
    #[serde(default)]
    improve: Option<Spanned<RawImprove>>,
}

/// An arm's `improve = { recipe = ..., ... }` as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawImprove {
    recipe: RecipeName,
    #[serde(default)]
    collect: Option<String>,
    #[serde(default)]
    alpha: Option<f64>,
    #[serde(default)]
    beta: Option<f64>,
    #[serde(default)]
    window: Option<u32>,
    #[serde(default)]
    reject_cap: Option<f64>,
    #[serde(default)]
    redetect: Option<Redetect>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
enum RecipeName {
    Bc,
    Pmpo,
}

impl RawImprove {
    /// The recipe, with PMPO's defaults from the paper; PMPO's knobs on BC are refused.
    fn recipe(&self) -> Result<Recipe, String> {
        let Recipe::Pmpo { alpha, beta, window, reject_cap, redetect } = Recipe::pmpo_paper() else {
            unreachable!("the paper's recipe is PMPO")
        };
        match self.recipe {
            RecipeName::Bc => {
                let given = [
                    ("alpha", self.alpha.is_some()),
                    ("beta", self.beta.is_some()),
                    ("window", self.window.is_some()),
                    ("reject_cap", self.reject_cap.is_some()),
                    ("redetect", self.redetect.is_some()),
                ];
                match given.iter().find(|(_, g)| *g) {
                    Some((key, _)) => {
                        Err(format!("improve: {key} is a PMPO setting: recipe = \"bc\" takes none"))
                    }
                    None => Ok(Recipe::Bc),
                }
            }
            RecipeName::Pmpo => Ok(Recipe::Pmpo {
                alpha: self.alpha.unwrap_or(alpha),
                beta: self.beta.unwrap_or(beta),
                window: self.window.unwrap_or(window),
                reject_cap: self.reject_cap.unwrap_or(reject_cap),
                redetect: self.redetect.or(redetect),
            }),
        }
    }
}

/// Scripted demonstrations to collect (the `[demos]` table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemosSpec {
    /// Demonstrations to attempt; the successful ones are kept.
    pub episodes: u32,
    #[serde(default)]
    pub seed: u64,
    /// Demonstrations per job.
    #[serde(default = "default_demo_batch")]
    pub batch: u32,
    #[serde(default)]
    pub pauses: PauseConfig,
}

fn default_demo_batch() -> u32 {
    25
}

/// Iterative improvement (the `[rounds]` table): each round, every arm with `improve`
/// collects `rollouts` episodes with its current policy (on trials after the
/// evaluation's, so no evaluation state is trained on), fine-tunes on them with its
/// recipe, and evaluates the new policy on the evaluation trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoundsSpec {
    pub count: u32,
    /// Episodes collected per improving arm and round.
    pub rollouts: u32,
    /// Evaluation trials after each round; default: the spec's `trials`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trials: Option<u32>,
    /// Fine-tune settings.
    #[serde(default = "default_ft_epochs")]
    pub epochs: u32,
    #[serde(default = "default_ft_batch")]
    pub batch: u32,
    #[serde(default = "default_ft_lr")]
    pub lr: f64,
    #[serde(default)]
    pub seed: u64,
    /// What each round trains on: "rollouts", "demos+rollouts" or "accumulate";
    /// default "demos+rollouts" when the spec records demonstrations, else "rollouts".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data: Option<RoundData>,
    /// Share of each batch from the demonstrations (with "demos+rollouts", "accumulate").
    #[serde(default = "default_demo_share")]
    pub demo_share: f64,
    /// "parent" (the previous round's weights) or "scratch".
    #[serde(default)]
    pub init: Init,
    /// KL(parent || policy) weight of BC rounds.
    #[serde(default)]
    pub kl: f64,
    /// Held-out share of the accepted episodes, for early stopping.
    #[serde(default = "default_ft_val_fraction")]
    pub val_fraction: f64,
    /// Epochs without a lower held-out NLL before a round stops (with selection
    /// rollouts: evaluations without a better checkpoint).
    #[serde(default = "default_patience")]
    pub patience: u32,
    /// Held-out start states each round's parent and checkpoints are rolled out from
    /// (with the arm's strategy); 0 lets the held-out NLL choose.
    #[serde(default = "default_round_select_trials")]
    pub select_trials: u32,
    /// Epochs between a round's selection rollouts.
    #[serde(default = "default_ft_select_every")]
    pub select_every: u32,
}

pub fn default_ft_epochs() -> u32 {
    10
}
pub fn default_ft_batch() -> u32 {
    256
}
/// 1e-6: on peg-slot (a 72% parent, 200 collected PIP rollouts, the demos replayed,
/// selection on 100 held-out states) rounds at 1e-6 gained +6.5 (PMPO) and +7.0 (BC)
/// points on 200 paired trials, at 3e-6 +2.0, and at 1e-4 every round fell by 26 to
/// 42 points (README, "Rounds").
pub fn default_ft_lr() -> f64 {
    1e-6
}
/// 200: at 100 held-out states a peg-slot round that gained 4 points there (76 to 80)
/// was not distinguishable from noise; one that "gained" 2 (27 to 29) lost 7 points on
/// the evaluation trials.
pub fn default_round_select_trials() -> u32 {
    200
}

/// How an arm's policy improves from round to round.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Improvement {
    pub recipe: Recipe,
    /// The arm whose strategy collects the rollouts (with this arm's policy); default:
    /// this arm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collect: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpec {
    name: Spanned<String>,
    task: Spanned<String>,
    #[serde(default)]
    seed: u64,
    trials: Spanned<u32>,
    #[serde(default = "default_confidence")]
    confidence: Spanned<f64>,
    #[serde(default)]
    interval: IntervalKind,
    #[serde(default = "default_batch")]
    batch: Spanned<u32>,
    #[serde(default)]
    max_steps: Option<Spanned<u32>>,
    #[serde(default)]
    keep: Keep,
    #[serde(default)]
    policies: Option<Spanned<BTreeMap<String, Spanned<String>>>>,
    #[serde(default)]
    demos: Option<Spanned<DemosSpec>>,
    #[serde(default)]
    train: Option<Spanned<BTreeMap<String, Spanned<TrainConfig>>>>,
    #[serde(default)]
    rounds: Option<Spanned<RoundsSpec>>,
    #[serde(default)]
    execution: ExecutionSpec,
    #[serde(default)]
    idle: Option<IdleConfig>,
    #[serde(default = "default_replicates")]
    replicates: Spanned<u32>,
    arms: Spanned<Vec<RawArm>>,
}

fn default_replicates() -> Spanned<u32> {
    Spanned::new(0..0, 1)
}

/// The most replicates a spec may ask for.
pub const MAX_REPLICATES: u32 = 10;

fn default_confidence() -> Spanned<f64> {
    Spanned::new(0..0, 0.9)
}

fn default_batch() -> Spanned<u32> {
    Spanned::new(0..0, 10)
}

/// A policy reference: a path (relative to the spec's directory) or an artifact hash.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyRef {
    Path(String),
    Artifact(String),
}

impl PolicyRef {
    fn parse(text: &str) -> Result<PolicyRef, String> {
        match text.strip_prefix("sha256:") {
            Some(hex) if hex.len() == 64 && hex.bytes().all(|b| b.is_ascii_hexdigit()) => {
                Ok(PolicyRef::Artifact(hex.to_ascii_lowercase()))
            }
            Some(hex) => Err(format!("`sha256:{hex}` is not a 64-digit hex SHA-256")),
            None if text.is_empty() => Err("an empty path".to_owned()),
            None => Ok(PolicyRef::Path(text.to_owned())),
        }
    }
}

/// One validated arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Arm {
    pub name: String,
    /// Key into [`Spec::policies`].
    pub policy: String,
    pub strategy: Strategy,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub improve: Option<Improvement>,
    /// In a spec with `replicates`: which written arm this is a replicate of.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replicate: Option<Replicate>,
}

/// One replicate of a written arm: the same strategy, with its own draw of every
/// trained policy.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Replicate {
    /// The arm's name as written.
    pub arm: String,
    /// 0-based: replicate `index` trains with seed `derive_seed(seed, index)` (the
    /// written seed for 0).
    pub index: u32,
}

/// A validated experiment spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spec {
    pub name: String,
    pub task: String,
    pub seed: u64,
    pub trials: u32,
    pub confidence: f64,
    pub interval: IntervalKind,
    pub batch: u32,
    pub max_steps: Option<u32>,
    pub keep: Keep,
    /// Given policies (paths or artifacts).
    pub policies: BTreeMap<String, PolicyRef>,
    /// Demonstrations to collect for `train`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demos: Option<DemosSpec>,
    /// Policies to train by BC on the demos, by name (sharing a namespace with
    /// `policies`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub train: BTreeMap<String, TrainConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rounds: Option<RoundsSpec>,
    pub execution: ExecutionSpec,
    /// `None`: the task's default threshold with the PAC measure.
    pub idle: Option<IdleConfig>,
    /// Independent training draws: every `[train.NAME]` is trained this many times from
    /// independent seeds and every arm runs with each draw, as arms `NAME/rK` (see
    /// [`Spec::expanded`]); 1 (the default) keeps the spec as written.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub replicates: u32,
    pub arms: Vec<Arm>,
}

fn one() -> u32 {
    1
}

fn is_one(n: &u32) -> bool {
    *n == 1
}

/// A spec error: where and what.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpecError {
    pub origin: String,
    pub line: usize,
    pub column: usize,
    pub message: String,
}

impl std::fmt::Display for SpecError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}:{}: {}", self.origin, self.line, self.column, self.message)
    }
}

impl std::error::Error for SpecError {}

/// 1-based line and column of byte `offset` in `text`.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    // In characters, as editors count them, not bytes.
    let column = before[before.rfind('\n').map_or(0, |nl| nl + 1)..].chars().count() + 1;
    (line, column)
}

/// Which part of a spec a check refers to (to point at it in the TOML).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Field {
    Name,
    Task,
    Trials,
    Confidence,
    Batch,
    MaxSteps,
    Execution,
    Idle,
    Policies,
    Demos,
    Train(String),
    Rounds,
    Replicates,
    Arms,
    ArmName(usize),
    ArmPolicy(usize),
    ArmStrategy(usize),
    ArmImprove(usize),
}

impl Spec {
    /// Every value check of a spec, in one place: TOML parsing points the error at its
    /// key, the coordinator runs the same checks on what it is sent.
    pub fn check(&self) -> Result<(), (Field, String)> {
        if !TASKS.contains(&self.task.as_str()) {
            return Err((
                Field::Task,
                format!("task = {:?} is unknown: expected one of {}", self.task, TASKS.join(", ")),
            ));
        }
        if self.name.trim().is_empty() {
            return Err((Field::Name, "name is empty".to_owned()));
        }
        limits::count("trials", self.trials.into(), 1, limits::TRIALS.into())
            .map_err(|e| (Field::Trials, e))?;
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err((
                Field::Confidence,
                format!("confidence = {}: expected 0 < confidence < 1", self.confidence),
            ));
        }
        limits::count("batch", self.batch.into(), 1, limits::TRIALS.into())
            .and_then(|()| limits::jobs("trials", self.trials, self.batch))
            .map_err(|e| (Field::Batch, e))?;
        if let Some(steps) = self.max_steps {
            limits::count("max_steps", steps.into(), 1, limits::STEPS.into())
                .map_err(|e| (Field::MaxSteps, e))?;
        }
        limits::count("execution.open_loop", self.execution.open_loop.into(), 1, limits::CHUNK.into())
            .map_err(|e| (Field::Execution, e))?;
        if let Some(m) = self.execution.ensemble
            && !(m.is_finite() && m >= 0.0)
        {
            return Err((Field::Execution, format!("execution.ensemble = {m}: expected a weight >= 0")));
        }
        if let Some(idle) = &self.idle {
            idle.validate().map_err(|e| (Field::Idle, format!("[idle]: {e}")))?;
        }
        // Over the wire a spec arrives as JSON, which names artifacts without the parser's
        // check: only content ids may name one (a path would probe the coordinator's disk).
        if let Some((key, PolicyRef::Artifact(id))) = self
            .policies
            .iter()
            .find(|(_, p)| matches!(p, PolicyRef::Artifact(id) if !crate::bundle::is_hash(id)))
        {
            return Err((
                Field::Policies,
                format!("policies.{key}: artifact {id:?} is not a 64-digit hex SHA-256"),
            ));
        }
        if self.policies.is_empty() && self.train.is_empty() {
            return Err((
                Field::Policies,
                "no policies: name at least one in [policies] or train one with [train.NAME]".to_owned(),
            ));
        }
        if let Some(demos) = &self.demos {
            limits::count("episodes", demos.episodes.into(), 1, limits::DEMOS.into())
                .and_then(|()| limits::count("batch", demos.batch.into(), 1, limits::DEMOS.into()))
                .and_then(|()| limits::jobs("episodes", demos.episodes, demos.batch))
                .map_err(|e| (Field::Demos, format!("[demos]: {e}")))?;
            demos.pauses.validate().map_err(|e| (Field::Demos, format!("[demos.pauses]: {e}")))?;
            // A given policy's rounds may replay flywheel's demonstrations.
            if self.train.is_empty() && !self.round_data().is_some_and(RoundData::uses_demos) {
                return Err((
                    Field::Demos,
                    "[demos] are collected but neither a [train.NAME] nor the rounds' data uses them"
                        .to_owned(),
                ));
            }
        }
        for (name, config) in &self.train {
            let field = || Field::Train(name.clone());
            if self.demos.is_none() {
                return Err((field(), format!("[train.{name}] needs [demos] to train on")));
            }
            if self.policies.contains_key(name) {
                return Err((
                    field(),
                    format!("[train.{name}]: {name:?} is also in [policies]: policy names must be unique"),
                ));
            }
            config.validate().map_err(|e| (field(), format!("[train.{name}]: {e}")))?;
            if self.execution.ensemble.is_none() && self.execution.open_loop > config.chunk {
                return Err((
                    field(),
                    format!(
                        "[train.{name}]: chunk = {} is shorter than execution.open_loop = {}: its rollouts (checkpoint selection, evaluation) execute that many actions of each chunk",
                        config.chunk, self.execution.open_loop
                    ),
                ));
            }
        }
        if !(1..=MAX_REPLICATES).contains(&self.replicates) {
            return Err((
                Field::Replicates,
                format!("replicates = {}: expected 1 to {MAX_REPLICATES}", self.replicates),
            ));
        }
        if self.replicates > 1 && self.train.is_empty() {
            return Err((
                Field::Replicates,
                format!(
                    "replicates = {}: replicates are independent trainings, but the spec trains no policy ([train.NAME])",
                    self.replicates
                ),
            ));
        }
        if let Some((arm, r)) = self
            .arms
            .iter()
            .find_map(|a| a.replicate.as_ref().filter(|r| r.index >= self.replicates).map(|r| (a, r)))
        {
            return Err((
                Field::Replicates,
                format!(
                    "arm {:?} is replicate {} of {}, but replicates = {}",
                    arm.name, r.index, r.arm, self.replicates
                ),
            ));
        }
        if self.arms.is_empty() {
            return Err((Field::Arms, "arms is empty: define at least one [[arms]]".to_owned()));
        }
        if self.arms.len() > limits::ARMS {
            return Err((
                Field::Arms,
                format!("{} arms: expected at most {}", self.arms.len(), limits::ARMS),
            ));
        }
        for (i, arm) in self.arms.iter().enumerate() {
            if arm.name.trim().is_empty() {
                return Err((Field::ArmName(i), "arm name is empty".to_owned()));
            }
            if self.arms[..i].iter().any(|a| a.name == arm.name) {
                return Err((
                    Field::ArmName(i),
                    format!("arm {:?} is defined twice: arm names must be unique", arm.name),
                ));
            }
            if !self.policies.contains_key(&arm.policy) && !self.train.contains_key(&arm.policy) {
                let known: Vec<&str> =
                    self.policies.keys().chain(self.train.keys()).map(String::as_str).collect();
                return Err((
                    Field::ArmPolicy(i),
                    format!(
                        "arm {:?}: policy = {:?} is not in [policies] or [train] ({})",
                        arm.name,
                        arm.policy,
                        known.join(", ")
                    ),
                ));
            }
            arm.strategy
                .validate()
                .map_err(|e| (Field::ArmStrategy(i), format!("arm {:?}: {e}", arm.name)))?;
            if let Some(improve) = &arm.improve {
                let field = || Field::ArmImprove(i);
                if self.rounds.is_none() {
                    return Err((
                        field(),
                        format!("arm {:?}: improve needs a [rounds] table (count, rollouts)", arm.name),
                    ));
                }
                improve
                    .recipe
                    .validate()
                    .map_err(|e| (field(), format!("arm {:?}: improve: {e}", arm.name)))?;
                if let Some(other) = &improve.collect
                    && !self.arms.iter().any(|a| &a.name == other)
                {
                    let names: Vec<&str> = self.arms.iter().map(|a| a.name.as_str()).collect();
                    return Err((
                        field(),
                        format!(
                            "arm {:?}: improve.collect = {other:?} is not an arm ({})",
                            arm.name,
                            names.join(", ")
                        ),
                    ));
                }
            }
        }
        if let Some(rounds) = &self.rounds {
            let bad = |m: String| Err((Field::Rounds, format!("[rounds]: {m}")));
            for (key, value, max) in [
                ("count", rounds.count, limits::ROUNDS),
                ("rollouts", rounds.rollouts, limits::TRIALS),
                ("epochs", rounds.epochs, limits::EPOCHS),
                ("batch", rounds.batch, limits::TRAIN_BATCH),
            ] {
                if let Err(e) = limits::count(key, value.into(), 1, max.into()) {
                    return bad(e);
                }
            }
            if let Err(e) = limits::jobs("rollouts", rounds.rollouts, self.batch) {
                return bad(e);
            }
            if let Some(t) = rounds.trials
                && !(1..=self.trials).contains(&t)
            {
                return bad(format!(
                    "trials = {t}: expected 1 to the spec's trials ({}), so that evaluation and collection never share a start state",
                    self.trials
                ));
            }
            if !(rounds.lr.is_finite() && rounds.lr > 0.0) {
                return bad(format!("lr = {}: expected a positive learning rate", rounds.lr));
            }
            let data = self.round_data().expect("rounds exist");
            if data.uses_demos() && self.demos.is_none() {
                return bad(format!(
                    "data = {:?} replays demonstrations, but the spec has no [demos] table: add one, or use data = \"rollouts\"",
                    data.name()
                ));
            }
            if let Err(e) = self.fine_tune_config(Recipe::Bc, 1).expect("rounds exist").validate() {
                return bad(e);
            }
            if !self.arms.iter().any(|a| a.improve.is_some()) {
                return bad("no arm has improve = { recipe = ... }: nothing to improve".to_owned());
            }
        }
        Ok(())
    }

    /// The spec with its replicates spelled out (itself when `replicates` is 1, or when
    /// they already are): each `[train.NAME]` becomes `NAME/r0` .. `NAME/r{N-1}`, trained
    /// with seeds `seed`, `derive_seed(seed, 1)`, ...; each arm on a trained policy
    /// becomes one arm per replicate, `ARM/rK` on `NAME/rK` (collecting with `COLLECT/rK`
    /// when that arm is replicated too), in replicate order; arms on given policies are
    /// kept once, as written. Every other key is shared: the demos, the trials (so each
    /// replicate's arms are paired with each other), the rounds.
    pub fn expanded(mut self) -> Spec {
        if self.replicates <= 1 || self.arms.iter().any(|a| a.replicate.is_some()) {
            return self;
        }
        let n = self.replicates;
        let name = |base: &str, r: u32| format!("{base}/r{r}");
        self.train = std::mem::take(&mut self.train)
            .into_iter()
            .flat_map(|(policy, config)| {
                (0..n).map(move |r| {
                    let seed =
                        if r == 0 { config.seed } else { crate::rng::derive_seed(config.seed, u64::from(r)) };
                    (name(&policy, r), TrainConfig { seed, ..config.clone() })
                })
            })
            .collect();
        let trained = |arm: &Arm| !self.policies.contains_key(&arm.policy);
        let replicated: Vec<String> =
            self.arms.iter().filter(|a| trained(a)).map(|a| a.name.clone()).collect();
        let mut arms = Vec::new();
        for r in 0..n {
            for arm in &self.arms {
                if !trained(arm) {
                    if r == 0 {
                        arms.push(arm.clone());
                    }
                    continue;
                }
                let improve = arm.improve.clone().map(|i| Improvement {
                    collect: i.collect.map(|c| if replicated.contains(&c) { name(&c, r) } else { c }),
                    ..i
                });
                arms.push(Arm {
                    name: name(&arm.name, r),
                    policy: name(&arm.policy, r),
                    strategy: arm.strategy.clone(),
                    improve,
                    replicate: Some(Replicate { arm: arm.name.clone(), index: r }),
                });
            }
        }
        self.arms = arms;
        self
    }

    /// The experiment's id: the SHA-256 of its canonical JSON, so that the same spec
    /// submitted twice is one experiment.
    pub fn id(&self) -> String {
        crate::bundle::sha256_hex(serde_json::to_string(self).expect("specs serialise").as_bytes())
    }
}

/// Parses and validates a spec; `origin` (a file name) prefixes every error.
pub fn parse(origin: &str, text: &str) -> Result<Spec, SpecError> {
    let at = |span: std::ops::Range<usize>, message: String| {
        let (line, column) = line_col(text, span.start);
        SpecError { origin: origin.to_owned(), line, column, message }
    };
    let raw: RawSpec = toml::from_str(text).map_err(|e| {
        let span = e.span().unwrap_or(0..0);
        match inline_field(text, span.clone(), e.message()) {
            Some((field_at, message)) => at(field_at..field_at, message),
            None => at(span.clone(), with_key(text, span.start, e.message())),
        }
    })?;
    let mut policies = BTreeMap::new();
    let no_policies = BTreeMap::new();
    for (key, value) in raw.policies.as_ref().map_or(&no_policies, Spanned::get_ref) {
        let policy = PolicyRef::parse(value.get_ref())
            .map_err(|e| at(value.span(), format!("policies.{key}: {e}: expected a path or sha256:<hex>")))?;
        policies.insert(key.clone(), policy);
    }
    let spec = Spec {
        name: raw.name.get_ref().clone(),
        task: raw.task.get_ref().clone(),
        seed: raw.seed,
        trials: *raw.trials.get_ref(),
        confidence: *raw.confidence.get_ref(),
        interval: raw.interval,
        batch: *raw.batch.get_ref(),
        max_steps: raw.max_steps.as_ref().map(|m| *m.get_ref()),
        keep: raw.keep,
        policies,
        demos: raw.demos.as_ref().map(|d| d.get_ref().clone()),
        train: raw
            .train
            .as_ref()
            .map(|t| t.get_ref().iter().map(|(k, v)| (k.clone(), v.get_ref().clone())).collect())
            .unwrap_or_default(),
        rounds: raw.rounds.as_ref().map(|r| r.get_ref().clone()),
        execution: raw.execution,
        idle: raw.idle,
        replicates: *raw.replicates.get_ref(),
        arms: raw
            .arms
            .get_ref()
            .iter()
            .map(|a| {
                let improve = match &a.improve {
                    Some(i) => Some(Improvement {
                        recipe: i
                            .get_ref()
                            .recipe()
                            .map_err(|m| at(i.span(), format!("arm {:?}: {m}", a.name.get_ref())))?,
                        collect: i.get_ref().collect.clone(),
                    }),
                    None => None,
                };
                Ok(Arm {
                    name: a.name.get_ref().clone(),
                    policy: a.policy.get_ref().clone(),
                    strategy: a.strategy.get_ref().clone(),
                    improve,
                    replicate: None,
                })
            })
            .collect::<Result<_, SpecError>>()?,
    };
    spec.check().map_err(|(field, message)| {
        let arm = |i: usize| &raw.arms.get_ref()[i];
        let span = match field {
            Field::Name => raw.name.span(),
            Field::Task => raw.task.span(),
            Field::Trials => raw.trials.span(),
            Field::Confidence => raw.confidence.span(),
            Field::Batch => raw.batch.span(),
            Field::MaxSteps => raw.max_steps.as_ref().map_or(0..0, Spanned::span),
            Field::Execution | Field::Idle => {
                key_span(text, if field == Field::Idle { "[idle]" } else { "[execution]" })
            }
            Field::Policies => raw.policies.as_ref().map_or(0..0, Spanned::span),
            Field::Demos => raw.demos.as_ref().map_or(0..0, Spanned::span),
            Field::Train(name) => raw
                .train
                .as_ref()
                .and_then(|t| t.get_ref().get(&name).map(Spanned::span))
                .unwrap_or_else(|| key_span(text, &format!("[train.{name}]"))),
            Field::Rounds => raw.rounds.as_ref().map_or(0..0, Spanned::span),
            Field::Replicates => raw.replicates.span(),
            Field::Arms => raw.arms.span(),
            Field::ArmName(i) => arm(i).name.span(),
            Field::ArmPolicy(i) => arm(i).policy.span(),
            Field::ArmStrategy(i) => arm(i).strategy.span(),
            Field::ArmImprove(i) => arm(i).improve.as_ref().map_or(arm(i).name.span(), Spanned::span),
        };
        at(span, message)
    })?;
    Ok(spec.expanded())
}

/// Prefixes a value error (wrong type, value or variant) with the key written on its
/// line, which the TOML parser's message leaves out.
fn with_key(text: &str, offset: usize, message: &str) -> String {
    if message == "duplicate key" {
        // toml says which line, not which key: the key (or table header) starts there.
        let line = text[offset.min(text.len())..].lines().next().unwrap_or("");
        let key = line.split_once('=').map_or(line, |(key, _)| key).trim();
        return format!("duplicate key `{key}`: each key may appear once per table");
    }
    let value_error = ["invalid type", "invalid value", "unknown variant", "invalid length"];
    if !value_error.iter().any(|p| message.starts_with(p)) {
        return message.to_owned();
    }
    let start = text[..offset.min(text.len())].rfind('\n').map_or(0, |i| i + 1);
    let line = text[start..].lines().next().unwrap_or("");
    match line.split_once('=') {
        Some((key, _)) if !key.trim().is_empty() && !key.contains(['[', '{']) => {
            format!("{}: {message}", key.trim())
        }
        _ => message.to_owned(),
    }
}

/// For a value error that toml reports on a whole inline table (the strategy tables,
/// read through serde's buffered enums, lose their inner spans): the offset of the
/// field whose value it is about, and the message naming `table.field`.
fn inline_field(text: &str, span: std::ops::Range<usize>, message: &str) -> Option<(usize, String)> {
    let table_text = text.get(span.clone())?;
    if !table_text.starts_with('{') || !message.starts_with("invalid type: ") {
        return None;
    }
    // "invalid type: string \"0.9\", expected f64": the offending value as TOML.
    let (found, _) = message["invalid type: ".len()..].split_once(", expected")?;
    let (_, literal) = found.split_once(' ')?;
    let literal = literal.trim_matches('`');
    let table: toml::Table = format!("t = {table_text}").parse().ok()?;
    let inner = table.get("t")?.as_table()?;
    let (field, _) = inner.iter().find(|(_, v)| {
        let shown = match v {
            toml::Value::String(s) => format!("{s:?}"),
            other => other.to_string(),
        };
        shown == literal
    })?;
    let in_table = table_text.find(&format!("{field} ")).or_else(|| table_text.find(&format!("{field}=")))?;
    let line_start = text[..span.start].rfind('\n').map_or(0, |i| i + 1);
    let key = text[line_start..span.start].split_once('=').map(|(k, _)| k.trim()).unwrap_or("table");
    Some((span.start + in_table, format!("{key}.{field}: {message}")))
}

/// The line and column of `[policies]`'s `key = ...` value in `text`, for errors found
/// after parsing (a policy directory that does not load).
pub fn policy_position(text: &str, key: &str) -> Option<(usize, usize)> {
    let table = text.find("[policies]")?;
    let mut offset = table;
    for line in text[table..].split_inclusive('\n').skip(1) {
        offset += text[offset..].find(line)?;
        let trimmed = line.trim_start();
        if trimmed.starts_with('[') {
            return None;
        }
        if let Some((k, _)) = trimmed.split_once('=')
            && k.trim().trim_matches('"') == key
        {
            let value = offset + line.find('=')? + 1;
            let value = value + text[value..].len() - text[value..].trim_start().len();
            return Some(line_col(text, value));
        }
    }
    None
}

/// Where a table header starts (for errors about a whole table).
fn key_span(text: &str, header: &str) -> std::ops::Range<usize> {
    text.find(header).map_or(0..0, |i| i..i + header.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "strategies"
task = "peg-slot"
seed = 7
trials = 20

[policies]
base = "policies/base"
other = "sha256:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }

[[arms]]
name = "pip"
policy = "other"
strategy = { name = "pip", sigma = 0.9 }
"#;

    #[test]
    fn a_good_spec_with_defaults() {
        let spec = parse("good.toml", GOOD).unwrap();
        assert_eq!((spec.trials, spec.batch, spec.confidence, spec.keep), (20, 10, 0.9, Keep::None));
        assert_eq!(spec.policies["base"], PolicyRef::Path("policies/base".into()));
        assert!(matches!(spec.policies["other"], PolicyRef::Artifact(ref h) if h.len() == 64));
        assert_eq!(spec.arms[1].strategy.name(), "pip");
        assert_eq!(spec.execution, ExecutionSpec::default());
    }

    fn error(text: &str) -> String {
        parse("bad.toml", text).unwrap_err().to_string()
    }

    /// A given policy's rounds may replay flywheel's demonstrations; demonstrations
    /// that nothing uses are refused.
    #[test]
    fn demos_are_for_a_training_or_for_rounds_that_replay_them() {
        let improving = GOOD.replace(
            "strategy = { name = \"pip\", sigma = 0.9 }",
            "strategy = { name = \"pip\", sigma = 0.9 }\nimprove = { recipe = \"bc\" }",
        );
        let text = format!("{improving}\n[demos]\nepisodes = 10\n\n[rounds]\ncount = 1\nrollouts = 4\n");
        let spec = parse("good.toml", &text).unwrap();
        assert_eq!(spec.round_data(), Some(RoundData::DemosAndRollouts));
        assert!(spec.train.is_empty());
        let e = error(&text.replace("rollouts = 4", "rollouts = 4\ndata = \"rollouts\""));
        assert!(
            e.ends_with("[demos] are collected but neither a [train.NAME] nor the rounds' data uses them"),
            "{e}"
        );
    }

    #[test]
    fn errors_name_file_line_key_and_allowed_values() {
        assert_eq!(
            error(&GOOD.replace("task = \"peg-slot\"", "task = \"peg\"")),
            "bad.toml:3:8: task = \"peg\" is unknown: expected one of peg-slot, aloha-insertion, aloha-transfer-cube"
        );
        let e = error(&GOOD.replace("seed = 7", "sede = 7"));
        assert!(e.starts_with("bad.toml:4:1: unknown field `sede`, expected one of"), "{e}");
        let e = error(&GOOD.replace("policy = \"other\"", "policy = \"missing\""));
        assert_eq!(
            e,
            "bad.toml:18:10: arm \"pip\": policy = \"missing\" is not in [policies] or [train] (base, other)"
        );
        let e = error(&GOOD.replace("sigma = 0.9", "sigma = 1.9"));
        assert!(e.starts_with("bad.toml:19:12: arm \"pip\": pip: sigma = 1.9 is invalid"), "{e}");
        let e = error(&GOOD.replace("name = \"pip\"", "name = \"base\""));
        assert!(e.contains("arm \"base\" is defined twice"), "{e}");
        let e = error(&GOOD.replace("trials = 20", "trials = -1"));
        assert!(e.starts_with("bad.toml:5:10:"), "{e}");
        let e = error(&GOOD.replace("sha256:00", "sha256:zz"));
        assert!(
            e.contains("policies.other: `sha256:zz") && e.contains("expected a path or sha256:<hex>"),
            "{e}"
        );
    }

    #[test]
    fn line_and_column_are_one_based() {
        assert_eq!(line_col("ab\ncd", 0), (1, 1));
        assert_eq!(line_col("ab\ncd", 4), (2, 2));
        let spec = "name = \"x\"\n[policies]\nother = \"a\"\nbase = \"dir/p\"\n[[arms]]\nbase = 1\n";
        assert_eq!(policy_position(spec, "base"), Some((4, 8)));
        assert_eq!(policy_position(spec, "missing"), None);
        // Columns count characters: `x` is the 6th character but the 7th byte.
        assert_eq!(line_col("né = x", "né = ".len()), (1, 6));
    }

    #[test]
    fn keep_policies() {
        assert!(Keep::All.keeps(true) && Keep::Failures.keeps(false) && !Keep::Failures.keeps(true));
        assert!(!Keep::None.keeps(false));
    }
}

#[cfg(test)]
mod replicate_tests {
    use super::*;

    const SPEC: &str = r#"
name = "replicated"
task = "peg-slot"
trials = 10
replicates = 3

[demos]
episodes = 20

[train.base]
seed = 4

[policies]
given = "sha256:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"

[rounds]
count = 1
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

    /// Each replicate trains its own draw of every trained policy, from the written seed
    /// and then derived ones; every arm on a trained policy runs once per replicate, in
    /// replicate order, collecting within its replicate; arms on given policies once.
    #[test]
    fn replicates_expand_trainings_and_arms() {
        let spec = parse("r.toml", SPEC).unwrap();
        let seeds: Vec<(&str, u64)> = spec.train.iter().map(|(k, c)| (k.as_str(), c.seed)).collect();
        assert_eq!(
            seeds,
            [
                ("base/r0", 4),
                ("base/r1", crate::rng::derive_seed(4, 1)),
                ("base/r2", crate::rng::derive_seed(4, 2))
            ]
        );
        let arms: Vec<(&str, &str)> =
            spec.arms.iter().map(|a| (a.name.as_str(), a.policy.as_str())).collect();
        assert_eq!(
            arms,
            [
                ("base/r0", "base/r0"),
                ("pip/r0", "base/r0"),
                ("given", "given"),
                ("base/r1", "base/r1"),
                ("pip/r1", "base/r1"),
                ("base/r2", "base/r2"),
                ("pip/r2", "base/r2"),
            ]
        );
        assert_eq!(spec.arms[4].improve.as_ref().unwrap().collect.as_deref(), Some("pip/r1"));
        assert_eq!(spec.arms[4].replicate, Some(Replicate { arm: "pip".into(), index: 1 }));
        assert_eq!(spec.arms[2].replicate, None);
        assert_eq!(spec.clone().expanded(), spec, "expanding twice changes nothing");
        spec.check().unwrap();
    }

    #[test]
    fn one_replicate_is_the_spec_as_written_and_bounds_are_checked() {
        let one = parse("r.toml", &SPEC.replace("replicates = 3", "replicates = 1")).unwrap();
        let none = parse("r.toml", &SPEC.replace("replicates = 3\n", "")).unwrap();
        assert_eq!(one, none);
        assert_eq!(one.id(), none.id());
        assert!(one.train.contains_key("base") && one.arms.iter().all(|a| a.replicate.is_none()));
        let err = parse("r.toml", &SPEC.replace("replicates = 3", "replicates = 11")).unwrap_err();
        assert_eq!(err.to_string(), "r.toml:5:14: replicates = 11: expected 1 to 10");
    }
}
