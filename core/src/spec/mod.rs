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
//! [policies]              # paths relative to this file, "sha256:<hex>", or a server
//! base = "policies/base"
//! # theirs = { served = "http://gpu-host:50061" }   # see proto/policy.proto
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

pub use crate::job::{ExecutionSpec, Keep};
use crate::job::{
    Init, Recipe, Redetect, RoundData, TrainConfig, default_demo_share, default_ft_select_every,
    default_ft_val_fraction, default_patience,
};
use crate::limits;
use crate::script::PauseConfig;
pub use crate::stats::PairedInterval;
use crate::strategy::{IdleConfig, Strategy, Unchecked};

mod check;
pub mod sweep;

pub use sweep::{SweepPoint, parse_points, select_points};

/// The known task names, the one list: specs are validated against it here (purely),
/// and the worker's `make_task` accepts exactly these (`worker::tasks::TASK_NAMES`; a
/// test there checks each task module's name against it).
pub const TASKS: [&str; 3] = ["peg-slot", "aloha-insertion", "aloha-transfer-cube"];

/// Which interval the results report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IntervalKind {
    #[default]
    Wilson,
    ClopperPearson,
}

/// One arm as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawArm {
    name: Spanned<String>,
    policy: Spanned<String>,
    /// Checked by `Spec::check`, which names the arm.
    strategy: Spanned<Unchecked<Strategy>>,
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

/// The demonstrations `[train.NAME]` and the rounds learn from (the `[demos]` table):
/// scripted ones to collect (`episodes`, `seed`, `batch`, `pauses`), or recorded ones
/// given by `from`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemosSpec {
    /// Recorded demonstrations instead of scripted ones: a directory of flywheel MCAP
    /// episodes (`flywheel demos`, `flywheel import`) or a local LeRobot v3.0 dataset
    /// (its root, holding `meta/info.json`), relative to the spec's file; or the
    /// `sha256:<hex>` of the demo bundle they became. `flywheel submit` and `run`
    /// check a path's episodes against the task, bundle and upload them and pin the
    /// bundle's hash, so that the experiment's id names the demonstrations.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<DemoSource>,
    /// Scripted demonstrations to attempt; the successful ones are kept (0 with `from`).
    #[serde(default)]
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

/// `[demos] from`: recorded demonstrations, as a path (which `flywheel submit` and
/// `run` replace by its bundle's hash) or the hash of a demo bundle already stored. In
/// TOML and in the stored spec alike it is one string: the path, or `sha256:<hex>`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DemoSource {
    Path(String),
    Artifact(String),
}

impl TryFrom<String> for DemoSource {
    type Error = String;

    fn try_from(text: String) -> Result<DemoSource, String> {
        match PolicyRef::parse(&text) {
            Ok(PolicyRef::Artifact(hash)) => Ok(DemoSource::Artifact(hash)),
            Ok(_) => Ok(DemoSource::Path(text)),
            Err(e) => Err(format!("from = {text:?}: {e}: expected a path or sha256:<hex>")),
        }
    }
}

impl From<DemoSource> for String {
    fn from(source: DemoSource) -> String {
        match source {
            DemoSource::Path(path) => path,
            DemoSource::Artifact(hash) => format!("sha256:{hash}"),
        }
    }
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

/// How long each arm's evaluation runs (the `[stopping]` table).
///
/// With `rule = "anytime"` an arm stops as soon as its paired confidence sequence
/// against the first arm (of its replicate) excludes 0, or is narrower than `precision`
/// on each side, never before `min_trials` and never past `trials`
/// ([`crate::sequential`]); the first arm runs as long as the arms compared with it.
/// Collection is unaffected. An arm whose evaluation a later round is compared with
/// (the first arm of a group in which other arms improve, when it does not improve
/// itself) runs every trial, and so do the arms compared with it there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoppingSpec {
    pub rule: StopRuleName,
    /// What stops an arm; "vs-first", the one rule so far.
    #[serde(default)]
    pub decide: Decide,
    /// The half-width (a difference, 0.03 for 3 points) at which an arm counts as
    /// measured even when its interval still holds 0; none: only a separation stops it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<f64>,
    /// No arm stops before this many trials.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_trials: Option<u32>,
    /// The most trials an arm runs: the spec's `trials`, which this may only repeat.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_trials: Option<u32>,
    /// Which confidence sequence the rule reads; left out (and so in the experiment's
    /// id) when it is the default, so that older specs keep their ids and their stops.
    #[serde(default, skip_serializing_if = "SequenceKind::is_default")]
    pub sequence: SequenceKind,
    /// Which comparisons share the spec's error budget; left out when "none".
    #[serde(default, skip_serializing_if = "Family::is_none")]
    pub family: Family,
}

/// `[stopping] sequence`: the confidence sequence of rates and paired differences
/// ([`crate::sequential`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SequenceKind {
    /// The predictable plug-in empirical-Bernstein sequence (closed form): the first
    /// one flywheel had, kept as the default so that stored experiments stop where
    /// they stopped.
    #[default]
    EmpiricalBernstein,
    /// The hedged-capital betting sequence: tighter on the same outcomes at the small n
    /// where a stopping rule decides, as wide by n = 1000.
    Betting,
}

impl SequenceKind {
    fn is_default(&self) -> bool {
        *self == SequenceKind::default()
    }

    /// Its name in a spec and in tables.
    pub fn name(self) -> &'static str {
        match self {
            SequenceKind::EmpiricalBernstein => "empirical-bernstein",
            SequenceKind::Betting => "betting",
        }
    }
}

/// `[stopping] family`: the comparisons (each arm's paired difference to the arm it is
/// compared with) whose intervals hold together at the spec's confidence. The error
/// budget `1 - confidence` is split evenly over the family's comparisons (Bonferroni),
/// which holds under any dependence between them and under the stopping rule, because
/// each sequence holds at every n at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Family {
    /// Each comparison holds at the spec's confidence on its own.
    #[default]
    None,
    /// The comparisons of one round hold together.
    Round,
    /// Every comparison of every round holds together.
    Experiment,
}

impl Family {
    fn is_none(&self) -> bool {
        *self == Family::None
    }

    /// Its name in a spec and in tables.
    pub fn name(self) -> &'static str {
        match self {
            Family::None => "none",
            Family::Round => "round",
            Family::Experiment => "experiment",
        }
    }
}

/// `[stopping] rule`: a fixed number of trials per arm (today's design), or stopping
/// when the anytime-valid intervals settle the question.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopRuleName {
    Fixed,
    Anytime,
}

/// `[stopping] decide`: what an arm's evaluation is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Decide {
    /// Whether it differs from the first arm (of its replicate), and by how much.
    #[default]
    VsFirst,
}

/// `min_trials` when `[stopping]` leaves it out (and `flywheel bench stopping`'s
/// default): no arm stops on fewer trials, so that a few lucky first trials never end
/// an evaluation.
pub const DEFAULT_MIN_TRIALS: u32 = 50;

/// Where the experiment's trainings and fine-tunes run (the `[placement]` table).
/// Rollouts and demonstrations run on every worker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlacementSpec {
    pub train: crate::schedule::Placement,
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
    #[serde(default)]
    paired_interval: PairedInterval,
    #[serde(default = "default_batch")]
    batch: Spanned<u32>,
    #[serde(default)]
    max_steps: Option<Spanned<u32>>,
    #[serde(default)]
    keep: Keep,
    #[serde(default)]
    policies: Option<Spanned<BTreeMap<String, Spanned<toml::Value>>>>,
    #[serde(default)]
    demos: Option<Spanned<DemosSpec>>,
    #[serde(default)]
    train: Option<Spanned<BTreeMap<String, Spanned<TrainConfig>>>>,
    #[serde(default)]
    rounds: Option<Spanned<RoundsSpec>>,
    #[serde(default)]
    stopping: Option<Spanned<StoppingSpec>>,
    #[serde(default)]
    placement: Option<PlacementSpec>,
    #[serde(default)]
    execution: ExecutionSpec,
    /// Checked by `Spec::check`, which points at `[idle]`.
    #[serde(default)]
    idle: Option<Unchecked<IdleConfig>>,
    #[serde(default = "default_replicates")]
    replicates: Spanned<u32>,
    arms: Spanned<Vec<RawArm>>,
    /// Read by [`sweep::parse_points`]; [`parse`] refuses it.
    #[serde(default)]
    sweep: Option<Spanned<toml::Value>>,
    #[serde(default)]
    confirm: Option<Spanned<crate::confirm::ConfirmSpec>>,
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

/// A policy reference: a path (relative to the spec's directory), an artifact hash, or
/// a policy server.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyRef {
    Path(String),
    Artifact(String),
    /// Served over the policy service (`proto/policy.proto`) at `url`. `id` is what
    /// the server's `Describe` says it serves: `flywheel submit` and `run` ask and pin
    /// it (a spec may give it, and then the server must agree), so the experiment's id
    /// and results name the weights, and workers refuse a server that now serves others.
    Served {
        url: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        id: Option<String>,
        /// The environment variable that holds the server's bearer token on each worker.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        token_env: Option<String>,
    },
}

impl PolicyRef {
    /// A `[policies]` value: a string (path or `sha256:<hex>`) or a table `{ served =
    /// URL, id = ID, token_env = NAME }`.
    fn from_toml(value: &toml::Value) -> Result<PolicyRef, String> {
        let table = match value {
            toml::Value::String(text) => {
                return PolicyRef::parse(text).map_err(|e| format!("{e}: expected a path or sha256:<hex>"));
            }
            toml::Value::Table(table) => table,
            other => {
                return Err(format!(
                    "expected a path, sha256:<hex> or {{ served = \"http://HOST:PORT\" }}, not the {} {other}",
                    other.type_str()
                ));
            }
        };
        let text = |key: &str| match table.get(key) {
            None => Ok(None),
            Some(toml::Value::String(s)) if !s.trim().is_empty() => Ok(Some(s.clone())),
            Some(other) => Err(format!("{key} = {other}: expected a non-empty string")),
        };
        if let Some(key) = table.keys().find(|k| !["served", "id", "token_env"].contains(&k.as_str())) {
            return Err(format!("unknown key {key:?} (expected served, id, token_env)"));
        }
        let Some(url) = text("served")? else {
            return Err("a table without served = \"http://HOST:PORT\"".to_owned());
        };
        if !(url.starts_with("http://") || url.starts_with("https://")) {
            return Err(format!("served = {url:?}: expected an http:// or https:// URL"));
        }
        Ok(PolicyRef::Served { url, id: text("id")?, token_env: text("token_env")? })
    }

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
    /// The interval of the paired differences (Newcombe's unless a spec names Wald);
    /// left out of the JSON at its default, so that specs written before it keep
    /// their ids.
    #[serde(default, skip_serializing_if = "PairedInterval::is_default")]
    pub paired_interval: PairedInterval,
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
    /// `None`: every arm runs its `trials` (`rule = "fixed"`, which the parser stores
    /// as `None`, so that writing it does not change the experiment's id).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stopping: Option<StoppingSpec>,
    /// `None`: trainings on a GPU worker while one is live, else on any
    /// (`train = "any"`, which the parser stores as `None`, keeping the id).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement: Option<PlacementSpec>,
    pub execution: ExecutionSpec,
    /// `None`: the task's default threshold with the PAC measure.
    pub idle: Option<IdleConfig>,
    /// Independent training draws: every `[train.NAME]` is trained this many times from
    /// independent seeds and every arm runs with each draw, as arms `NAME/drawK` (see
    /// [`Spec::expanded`]); 1 (the default) keeps the spec as written.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub replicates: u32,
    pub arms: Vec<Arm>,
    /// Which point of a `[sweep]` this spec is (see [`sweep`]); `None` for a spec
    /// written without one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep: Option<SweepPoint>,
    /// `[confirm]`: once every stage is done, the coordinator confirms the experiment's
    /// claims on fresh trials (see [`crate::confirm`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confirm: Option<crate::confirm::ConfirmSpec>,
    /// Set only in a confirmation's spec, which the coordinator makes: what it confirms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confirms: Option<crate::confirm::Confirms>,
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
    Stopping,
    Confirm,
    Replicates,
    Arms,
    ArmName(usize),
    ArmPolicy(usize),
    ArmStrategy(usize),
    ArmImprove(usize),
}

impl Spec {
    /// The spec with its replicates spelled out (itself when `replicates` is 1, or when
    /// they already are): each `[train.NAME]` becomes `NAME/draw0` .. `NAME/draw{N-1}`, trained
    /// with seeds `seed`, `derive_seed(seed, 1)`, ...; each arm on a trained policy
    /// becomes one arm per replicate, `ARM/drawK` on `NAME/drawK` (collecting with `COLLECT/drawK`
    /// when that arm is replicated too), in replicate order; arms on given policies are
    /// kept once, as written. Every other key is shared: the demos, the trials (so each
    /// replicate's arms are paired with each other), the rounds.
    pub fn expanded(mut self) -> Spec {
        if self.replicates <= 1 || self.arms.iter().any(|a| a.replicate.is_some()) {
            return self;
        }
        let n = self.replicates;
        let name = |base: &str, r: u32| format!("{base}/draw{r}");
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

    /// `[stopping] rule = "fixed"` and `[placement] train = "any"` stored as no table
    /// (the defaults), so that writing a default keeps the experiment's id.
    fn defaults_as_none(mut self) -> Spec {
        if self.stopping.is_some_and(|s| s.rule == StopRuleName::Fixed) {
            self.stopping = None;
        }
        if self.placement.is_some_and(|p| p.train == crate::schedule::Placement::Any) {
            self.placement = None;
        }
        self
    }

    /// Where the trainings and fine-tunes run.
    pub fn train_placement(&self) -> crate::schedule::Placement {
        self.placement.map(|p| p.train).unwrap_or_default()
    }

    /// The experiment's id: the SHA-256 of its canonical JSON, so that the same spec
    /// submitted twice is one experiment.
    pub fn id(&self) -> String {
        crate::bundle::sha256_hex(serde_json::to_string(self).expect("specs serialise").as_bytes())
    }
}

/// Parses and validates a spec without a `[sweep]` (see [`parse_points`] for one that
/// may have it); `origin` (a file name) prefixes every error.
pub fn parse(origin: &str, text: &str) -> Result<Spec, SpecError> {
    parse_text(origin, text, false)
}

/// [`parse`], with `[sweep]` ignored when `sweep` (the base of a sweep) and refused
/// otherwise.
fn parse_text(origin: &str, text: &str, sweep: bool) -> Result<Spec, SpecError> {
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
    if let Some(table) = raw.sweep.as_ref().filter(|_| !sweep) {
        return Err(at(
            table.span(),
            "[sweep]: this spec is a sweep of several points: `flywheel run` and `submit` expand it into its points"
                .to_owned(),
        ));
    }
    let mut policies = BTreeMap::new();
    let no_policies = BTreeMap::new();
    for (key, value) in raw.policies.as_ref().map_or(&no_policies, Spanned::get_ref) {
        let policy = PolicyRef::from_toml(value.get_ref())
            .map_err(|e| at(value.span(), format!("policies.{key}: {e}")))?;
        policies.insert(key.clone(), policy);
    }
    let spec = Spec {
        name: raw.name.get_ref().clone(),
        task: raw.task.get_ref().clone(),
        seed: raw.seed,
        trials: *raw.trials.get_ref(),
        confidence: *raw.confidence.get_ref(),
        interval: raw.interval,
        paired_interval: raw.paired_interval,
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
        stopping: raw.stopping.as_ref().map(|s| *s.get_ref()),
        placement: raw.placement,
        execution: raw.execution,
        idle: raw.idle.as_ref().map(|i| i.0),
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
                    strategy: a.strategy.get_ref().0.clone(),
                    improve,
                    replicate: None,
                })
            })
            .collect::<Result<_, SpecError>>()?,
        sweep: None,
        confirm: raw.confirm.as_ref().map(|c| *c.get_ref()),
        confirms: None,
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
            Field::Stopping => raw.stopping.as_ref().map_or(0..0, Spanned::span),
            Field::Confirm => raw.confirm.as_ref().map_or(0..0, Spanned::span),
            Field::Replicates => raw.replicates.span(),
            Field::Arms => raw.arms.span(),
            Field::ArmName(i) => arm(i).name.span(),
            Field::ArmPolicy(i) => arm(i).policy.span(),
            Field::ArmStrategy(i) => arm(i).strategy.span(),
            Field::ArmImprove(i) => arm(i).improve.as_ref().map_or(arm(i).name.span(), Spanned::span),
        };
        at(span, message)
    })?;
    Ok(spec.defaults_as_none().expanded())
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
    if !table_text.starts_with('{') {
        return None;
    }
    let table: toml::Table = format!("t = {table_text}").parse().ok()?;
    let inner = table.get("t")?.as_table()?;
    let (field, _) = if let Some(rest) = message.strip_prefix("invalid type: ") {
        // "invalid type: string \"0.9\", expected f64": the offending value as TOML.
        let (found, _) = rest.split_once(", expected")?;
        let (_, literal) = found.split_once(' ')?;
        let literal = literal.trim_matches('`');
        inner.iter().find(|(_, v)| {
            let shown = match v {
                toml::Value::String(s) => format!("{s:?}"),
                other => other.to_string(),
            };
            shown == literal
        })?
    } else if let Some(rest) = message.strip_prefix("invalid length ") {
        // "invalid length 2, expected an array of length 3": the array with 2 elements.
        let (n, _) = rest.split_once(',')?;
        let n: usize = n.parse().ok()?;
        inner.iter().find(|(_, v)| v.as_array().is_some_and(|a| a.len() == n))?
    } else {
        return None;
    };
    let in_table = table_text.find(&format!("{field} ")).or_else(|| table_text.find(&format!("{field}=")))?;
    let line_start = text[..span.start].rfind('\n').map_or(0, |i| i + 1);
    let key = text[line_start..span.start].split_once('=').map(|(k, _)| k.trim()).unwrap_or("table");
    Some((span.start + in_table, format!("{key}.{field}: {message}")))
}

/// The line and column of `[policies]`'s `key = ...` value in `text`, for errors found
/// after parsing (a policy directory that does not load).
pub fn policy_position(text: &str, key: &str) -> Option<(usize, usize)> {
    value_position(text, "[policies]", key)
}

/// Where the value of `[demos] from` starts (line, column; 1-based).
pub fn demos_from_position(text: &str) -> Option<(usize, usize)> {
    value_position(text, "[demos]", "from")
}

/// Where the value of `key` in the table headed `header` starts (line, column;
/// 1-based), for errors found after parsing.
fn value_position(text: &str, header: &str, key: &str) -> Option<(usize, usize)> {
    let table = text.find(header)?;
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
mod tests;
