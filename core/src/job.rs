//! What a worker is asked to run: the rollout of a job, as plain data shared by the
//! coordinator (which builds it from a spec) and the worker (which runs it).

use serde::{Deserialize, Serialize};

use crate::chunking::Execution;
use crate::limits;
use crate::rng::derive_seed;
use crate::script::PauseConfig;
use crate::strategy::{IdleConfig, Strategy};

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

/// The rollout every trial of a job runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutJob {
    pub task: String,
    /// Content hash of the policy bundle (or a served policy's id).
    pub policy: String,
    pub strategy: Strategy,
    pub execution: ExecutionSpec,
    /// `None`: the PAC measure with the task's threshold.
    pub idle: Option<IdleConfig>,
    pub max_steps: Option<u32>,
    /// The experiment seed: trial i runs episode seed `trial_seed(seed, i)`.
    pub seed: u64,
    pub keep: Keep,
    /// Where `policy` is served, when a policy server runs it (`policy` is then the id
    /// its `Describe` gave); none for a policy artifact.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub served: Option<ServedPolicy>,
}

/// A policy server, as a rollout job names it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServedPolicy {
    pub url: String,
    /// The environment variable holding the server's bearer token on the worker.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_env: Option<String>,
}

/// The seed family of the checkpoint-selection start states: selection trial `i` starts
/// from episode seed `derive_seed(SELECT_STREAM, i)`, whatever the training seed, so
/// every replicate is judged on the same states. Experiments draw their trials from
/// their own seed (`trial_seed(seed, i)`), so these are never evaluation trials (and a
/// confirmation's seed is never this one: `crate::confirm::allocate`).
pub const SELECT_STREAM: u64 = 0x5e1e_c7ed_c4ec_6b00;

/// The episode seed of trial `trial`: the same in every arm (common random numbers).
pub fn trial_seed(seed: u64, trial: u32) -> u64 {
    derive_seed(seed, u64::from(trial))
}

/// Which objective a fine-tune optimises.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "recipe", rename_all = "snake_case", deny_unknown_fields)]
pub enum Recipe {
    /// BC on the successful episodes.
    Bc,
    /// PMPO (paper: alpha 0.9, beta 0.3). The rejected transitions are the `window`
    /// steps before each idle onset of a failed episode.
    Pmpo {
        alpha: f64,
        beta: f64,
        window: u32,
        reject_cap: f64,
        /// `None`: the idle segments the rollout's own detector recorded in each
        /// episode; else segments found again with a per-step detector on the joints.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        redetect: Option<Redetect>,
    },
}

/// A per-step idle detector run again on recorded joints: motion under `epsilon` per
/// step for more than `t` steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Redetect {
    pub epsilon: f64,
    pub t: u32,
}

impl Recipe {
    /// The paper's PMPO parameters on the recorded idle segments.
    pub fn pmpo_paper() -> Recipe {
        Recipe::Pmpo { alpha: 0.9, beta: 0.3, window: 20, reject_cap: 5.0, redetect: None }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Recipe::Bc => "bc",
            Recipe::Pmpo { .. } => "pmpo",
        }
    }

    /// Range checks, with the field and value named.
    pub fn validate(&self) -> Result<(), String> {
        if let Recipe::Pmpo { alpha, beta, window, reject_cap, redetect } = *self {
            if !(0.0..=1.0).contains(&alpha) {
                return Err(format!("pmpo: alpha = {alpha}: expected a weight in [0, 1]"));
            }
            if !(beta.is_finite() && beta >= 0.0) {
                return Err(format!("pmpo: beta = {beta}: expected a weight >= 0"));
            }
            limits::count("pmpo: window", window.into(), 1, limits::STEPS.into())?;
            if !(reject_cap.is_finite() && reject_cap > 0.0) {
                return Err(format!("pmpo: reject_cap = {reject_cap}: expected a positive number of nats"));
            }
            if let Some(Redetect { epsilon, t }) = redetect
                && !(epsilon.is_finite() && epsilon > 0.0 && (1..=limits::STEPS).contains(&t))
            {
                return Err(format!(
                    "pmpo: redetect = {{ epsilon = {epsilon}, t = {t} }}: expected epsilon > 0 and t from 1 to {}",
                    limits::STEPS
                ));
            }
        }
        Ok(())
    }
}

/// What a round fine-tunes on, after Collect and Infer (Riedmiller et al. 2021: every
/// transition is kept and reused) and lerobot's and robomimic's replay of expert data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum RoundData {
    /// The round's own rollouts only.
    #[serde(rename = "rollouts")]
    Rollouts,
    /// The round's rollouts, with the demonstrations replayed as `demo_share` of every
    /// batch.
    #[default]
    #[serde(rename = "demos+rollouts")]
    DemosAndRollouts,
    /// The demonstrations (as `demo_share` of every batch) and the rollouts of every
    /// round so far.
    #[serde(rename = "accumulate")]
    Accumulate,
}

impl RoundData {
    pub fn uses_demos(self) -> bool {
        self != RoundData::Rollouts
    }

    pub fn name(self) -> &'static str {
        match self {
            RoundData::Rollouts => "rollouts",
            RoundData::DemosAndRollouts => "demos+rollouts",
            RoundData::Accumulate => "accumulate",
        }
    }
}

/// Where a round's weights start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// The previous round's policy.
    #[default]
    Parent,
    /// Fresh weights (seeded) of the parent's shape, with its normalisers.
    Scratch,
}

/// A fine-tune's recipe and optimiser settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FineTuneConfig {
    pub recipe: Recipe,
    /// The most epochs; early stopping may end it sooner.
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    #[serde(default)]
    pub data: RoundData,
    /// Share of each batch drawn from the demonstrations, when the data has them.
    #[serde(default = "default_demo_share")]
    pub demo_share: f64,
    #[serde(default)]
    pub init: Init,
    /// Weight of KL(parent || policy) for the BC recipe (PMPO has its own beta).
    #[serde(default)]
    pub kl: f64,
    /// Share of the accepted episodes held out (by episode) for early stopping on their
    /// NLL; 0 holds out none and trains every epoch.
    #[serde(default = "default_ft_val_fraction")]
    pub val_fraction: f64,
    /// Epochs without a lower held-out NLL before stopping; the best epoch's weights
    /// are kept. With selection rollouts: evaluations without a better checkpoint.
    #[serde(default = "default_patience")]
    pub patience: u32,
    /// Held-out start states the parent (as epoch 0) and the checkpoints are rolled
    /// out from, with the arm's own strategy and execution; a checkpoint replaces the
    /// parent only with a significant paired gain there ([`crate::optim::kept_over_parent`]).
    /// 0: no rollouts, the held-out NLL chooses.
    #[serde(default)]
    pub select_trials: u32,
    /// Epochs between selection rollouts (the last epoch is always evaluated).
    #[serde(default = "default_ft_select_every")]
    pub select_every: u32,
}

pub fn default_demo_share() -> f64 {
    0.5
}
pub fn default_ft_val_fraction() -> f64 {
    0.1
}
pub fn default_patience() -> u32 {
    2
}
pub fn default_ft_select_every() -> u32 {
    1
}

impl FineTuneConfig {
    /// Range checks, with the field and value named.
    pub fn validate(&self) -> Result<(), String> {
        self.recipe.validate()?;
        limits::count("epochs", self.epochs as u64, 1, limits::EPOCHS.into())?;
        limits::count("batch", self.batch as u64, 1, limits::TRAIN_BATCH.into())?;
        limits::count("patience", self.patience.into(), 0, limits::ROUNDS.into())?;
        limits::count("select_trials", self.select_trials.into(), 0, limits::TRIALS.into())?;
        limits::count("select_every", self.select_every.into(), 1, limits::EPOCHS.into())?;
        if !(0.0..=1.0).contains(&self.demo_share) {
            return Err(format!("demo_share = {}: expected a share in [0, 1]", self.demo_share));
        }
        if !(self.kl.is_finite() && self.kl >= 0.0) {
            return Err(format!("kl = {}: expected a weight >= 0", self.kl));
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return Err(format!("val_fraction = {}: expected a share in [0, 1)", self.val_fraction));
        }
        Ok(())
    }
}

/// A fine-tune a worker is asked to run: the parent policy and the recorded episodes,
/// all by artifact hash; the result is a new policy artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FineTuneJob {
    pub parent: String,
    /// MCAP episode artifacts (successes and failures; the recipe picks).
    pub episodes: Vec<String>,
    /// Demonstration bundles (as a train job's `demos`), when the data mixes them in.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub demos: Vec<String>,
    pub config: FineTuneConfig,
    /// How the arm is evaluated (its `policy` is the parent's): the selection rollouts
    /// run it, from the held-out start states rather than its trials. Present when
    /// `config.select_trials > 0`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub select: Option<RolloutJob>,
}

/// Behaviour cloning settings: a spec's `[train.NAME]`, `flywheel train`'s flags, and
/// what a worker's training job runs. The defaults are the recipe the learning issue
/// measured (README, "The BC recipe"): AdamW with decoupled weight decay (ACT), linear
/// warmup then cosine decay per batch and an EMA of the weights (diffusion_policy), a
/// softplus scale with an additive floor (robomimic's GMM head, beta-NLL), and the
/// checkpoint chosen by rollout success on held-out start states (robomimic,
/// diffusion_policy).
///
/// The network is an MLP, or ACT's transformer when `act` is present (`model = "act"`
/// in a spec, [`ActConfig`]). The keys a network's recipe sets differently default per
/// network ([`Model::defaults`]); what a config serialises is unchanged for the MLP,
/// so stored experiments keep their ids.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawTrainConfig")]
pub struct TrainConfig {
    /// Actions predicted per query (paper: 50).
    pub chunk: u32,
    /// The MLP's hidden widths (ACT sizes itself in `act`).
    pub hidden: Vec<u32>,
    pub epochs: u32,
    pub batch: u32,
    /// Peak learning rate (reached after the warmup, then cosine-decayed to 0).
    pub lr: f64,
    /// AdamW's decoupled weight decay (ACT: 1e-4).
    pub weight_decay: f64,
    /// Optimiser steps of linear warmup (diffusion_policy: 500).
    pub warmup_steps: u32,
    /// Power of the EMA decay `1 - (1 + step)^-power` (diffusion_policy: 0.75); 0 keeps
    /// no average and saves the live weights.
    pub ema_power: f64,
    /// Largest EMA decay (diffusion_policy: 0.9999).
    pub ema_max: f64,
    /// Floor of the Laplace scale, in normalised action units: `b = softplus(raw) +
    /// min_scale`, so that the scale keeps its gradient down to the floor.
    pub min_scale: f64,
    /// Held-out start states each checkpoint is rolled out from; 0 keeps the final
    /// weights without rollouts.
    pub select_trials: u32,
    /// Epochs between checkpoint evaluations (the last epoch is always evaluated).
    pub select_every: u32,
    /// Share of episodes held out for the validation loss (at least one episode when
    /// there are two or more; 0 holds out none).
    pub val_fraction: f64,
    pub seed: u64,
    /// The pause-filtered baseline: drop steps whose action moved less than this (l2)
    /// from the previous kept one (paper: 0.0015).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub filter_small_actions: Option<f64>,
    /// ACT's sizes and loss weights: present exactly when the network is ACT.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub act: Option<ActConfig>,
}

/// The network a [`TrainConfig`] trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Model {
    /// An MLP from the observation to the chunk's Laplace head.
    #[default]
    Mlp,
    /// ACT (Zhao et al. 2023): a CVAE over the demonstration's chunk, a transformer
    /// encoder over the latent and the observation, a decoder of `chunk` queries.
    Act,
}

impl Model {
    pub fn name(self) -> &'static str {
        match self {
            Model::Mlp => "mlp",
            Model::Act => "act",
        }
    }

    /// The recipe keys whose defaults differ by network.
    pub fn defaults(self) -> ModelDefaults {
        match self {
            Model::Mlp => {
                ModelDefaults { epochs: 60, batch: 256, lr: 1e-3, warmup_steps: 500, select_every: 10 }
            }
            // ACT's batch is 8 and its learning rate 1e-5 (LeRobot's slim peer here: 1e-4);
            // these are the sizes measured on this 2-core machine (README, "ACT").
            Model::Act => ModelDefaults {
                epochs: ACT_DEFAULT_EPOCHS,
                batch: ACT_DEFAULT_BATCH,
                lr: ACT_DEFAULT_LR,
                warmup_steps: 200,
                select_every: 1,
            },
        }
    }
}

/// ACT's default budget: passes over every (episode, step) sample of the
/// demonstrations. On 60 transfer-cube demonstrations (24.5k training samples) 5
/// epochs are 123k samples, about 35 minutes of one core here, two trainings side by
/// side (docs/results/act): more than the 84k samples of the original recipe and of
/// LeRobot's 35-minute peer on the same demonstrations.
pub const ACT_DEFAULT_EPOCHS: u32 = 5;
/// ACT's batch (ACT, LeRobot: 8). On one core a batch of 32 trains only 12% more
/// samples a second than 8 (`flywheel bench train --model act`), for four times fewer
/// steps.
pub const ACT_DEFAULT_BATCH: u32 = 8;
/// LeRobot's slim peer's learning rate (ACT's original: 1e-5 over 2000 epochs).
pub const ACT_DEFAULT_LR: f64 = 1e-4;

/// What [`Model::defaults`] gives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelDefaults {
    pub epochs: u32,
    pub batch: u32,
    pub lr: f64,
    pub warmup_steps: u32,
    pub select_every: u32,
}

/// ACT's network and its loss weights (`[train.NAME.act]`). The defaults are the slim
/// state-only ACT that LeRobot trained on this machine (d 256, feed-forward 1024, 8
/// heads, 2 CVAE-encoder, 2 encoder and 1 decoder layers, latent 32: about 4.3M
/// parameters), with ACT's KL weight 10 and dropout 0.1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActConfig {
    pub d_model: u32,
    pub heads: u32,
    /// Width of each layer's feed-forward block.
    pub ff: u32,
    /// Layers of the CVAE's encoder over [CLS, observation, action chunk] (training only).
    pub vae_layers: u32,
    /// Layers of the transformer encoder over [latent, observation].
    pub enc_layers: u32,
    /// Layers of the decoder of `chunk` learned queries.
    pub dec_layers: u32,
    /// Size of the CVAE's latent; at inference it is the prior's mean, 0.
    pub latent: u32,
    /// Weight of KL(q(z | chunk, observation) || N(0, I)) against the reconstruction
    /// (ACT: 10).
    pub kl_weight: f64,
    /// Dropout in every attention and feed-forward block while training (ACT: 0.1).
    pub dropout: f64,
}

impl Default for ActConfig {
    /// Also what a missing key of `[train.NAME.act]` takes (`#[serde(default)]`).
    fn default() -> ActConfig {
        ActConfig {
            d_model: 256,
            heads: 8,
            ff: 1024,
            vae_layers: 2,
            enc_layers: 2,
            dec_layers: 1,
            latent: 32,
            kl_weight: 10.0,
            dropout: 0.1,
        }
    }
}

impl ActConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (key, value, max) in [
            ("act.d_model", self.d_model, limits::WIDTH),
            ("act.heads", self.heads, 64),
            ("act.ff", self.ff, limits::WIDTH),
            ("act.enc_layers", self.enc_layers, limits::LAYERS as u32),
            ("act.dec_layers", self.dec_layers, limits::LAYERS as u32),
            ("act.vae_layers", self.vae_layers, limits::LAYERS as u32),
            ("act.latent", self.latent, limits::WIDTH),
        ] {
            limits::count(key, value.into(), 1, max.into())?;
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return Err(format!(
                "act.d_model = {}: expected a multiple of act.heads = {}",
                self.d_model, self.heads
            ));
        }
        if !(self.kl_weight.is_finite() && self.kl_weight >= 0.0) {
            return Err(format!("act.kl_weight = {}: expected a weight >= 0", self.kl_weight));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("act.dropout = {}: expected a probability in [0, 1)", self.dropout));
        }
        Ok(())
    }
}

/// A [`TrainConfig`] as written: every key optional, so that the defaults can depend on
/// the network. `flywheel train` fills one from its flags.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTrainConfig {
    pub model: Option<Model>,
    pub chunk: Option<u32>,
    pub hidden: Option<Vec<u32>>,
    pub epochs: Option<u32>,
    pub batch: Option<u32>,
    pub lr: Option<f64>,
    pub weight_decay: Option<f64>,
    pub warmup_steps: Option<u32>,
    pub ema_power: Option<f64>,
    pub ema_max: Option<f64>,
    pub min_scale: Option<f64>,
    pub select_trials: Option<u32>,
    pub select_every: Option<u32>,
    pub val_fraction: Option<f64>,
    pub seed: Option<u64>,
    pub filter_small_actions: Option<f64>,
    pub act: Option<ActConfig>,
}

impl TryFrom<RawTrainConfig> for TrainConfig {
    type Error = String;

    fn try_from(raw: RawTrainConfig) -> Result<TrainConfig, String> {
        // A serialised ACT config names no model, only its `act` table.
        let act = match (raw.model, raw.act) {
            (Some(Model::Mlp), Some(_)) => {
                return Err("act: ACT's sizes, but model = \"mlp\" (set model = \"act\" or drop act)".into());
            }
            (Some(Model::Act), act) => Some(act.unwrap_or_default()),
            (None, act) => act,
            (Some(Model::Mlp), None) => None,
        };
        let model = if act.is_some() { Model::Act } else { Model::Mlp };
        // The default is let through: an ACT config is serialised with it (`hidden` is
        // always written), and must read back.
        if model == Model::Act && raw.hidden.as_ref().is_some_and(|h| *h != default_hidden()) {
            return Err("hidden: the MLP's widths; ACT's sizes are in act (d_model, ff, layers)".into());
        }
        let d = model.defaults();
        Ok(TrainConfig {
            chunk: raw.chunk.unwrap_or_else(default_chunk),
            hidden: raw.hidden.unwrap_or_else(default_hidden),
            epochs: raw.epochs.unwrap_or(d.epochs),
            batch: raw.batch.unwrap_or(d.batch),
            lr: raw.lr.unwrap_or(d.lr),
            weight_decay: raw.weight_decay.unwrap_or_else(default_weight_decay),
            warmup_steps: raw.warmup_steps.unwrap_or(d.warmup_steps),
            ema_power: raw.ema_power.unwrap_or_else(default_ema_power),
            ema_max: raw.ema_max.unwrap_or_else(default_ema_max),
            min_scale: raw.min_scale.unwrap_or_else(default_min_scale),
            select_trials: raw.select_trials.unwrap_or_else(default_select_trials),
            select_every: raw.select_every.unwrap_or(d.select_every),
            val_fraction: raw.val_fraction.unwrap_or_else(default_val_fraction),
            seed: raw.seed.unwrap_or(0),
            filter_small_actions: raw.filter_small_actions,
            act,
        })
    }
}

fn default_chunk() -> u32 {
    50
}
fn default_hidden() -> Vec<u32> {
    vec![256, 256]
}
fn default_weight_decay() -> f64 {
    1e-4
}
/// diffusion_policy's EMA power (also what fine-tunes average with).
pub fn default_ema_power() -> f64 {
    0.75
}
/// diffusion_policy's largest EMA decay.
pub fn default_ema_max() -> f64 {
    0.9999
}
fn default_min_scale() -> f64 {
    0.01
}
fn default_select_trials() -> u32 {
    50
}
fn default_val_fraction() -> f64 {
    0.1
}

impl Default for TrainConfig {
    /// The MLP recipe. The MLP's 60 epochs: on peg-slot's 1000 demos, three training
    /// seeds gave 24.5, 85.0 and 82.0% after 30 epochs and 72.0, 100.0 and 85.5% after
    /// 60 (README, "The BC recipe").
    fn default() -> TrainConfig {
        TrainConfig::of(Model::Mlp)
    }
}

impl TrainConfig {
    /// Every default of `model`'s recipe.
    pub fn of(model: Model) -> TrainConfig {
        let raw = RawTrainConfig { model: Some(model), ..RawTrainConfig::default() };
        TrainConfig::try_from(raw).expect("the defaults are consistent")
    }

    /// The network trained.
    pub fn model(&self) -> Model {
        if self.act.is_some() { Model::Act } else { Model::Mlp }
    }

    pub fn validate(&self) -> Result<(), String> {
        for (key, value, max) in [
            ("chunk", self.chunk, limits::CHUNK),
            ("epochs", self.epochs, limits::EPOCHS),
            ("batch", self.batch, limits::TRAIN_BATCH),
            ("select_every", self.select_every, limits::EPOCHS),
        ] {
            limits::count(key, value.into(), 1, max.into())?;
        }
        limits::count("select_trials", self.select_trials.into(), 0, limits::TRIALS.into())?;
        limits::count("warmup_steps", self.warmup_steps.into(), 0, limits::WARMUP_STEPS.into())?;
        check_widths(&self.hidden)?;
        if let Some(act) = &self.act {
            act.validate()?;
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(format!("lr = {}: expected a positive learning rate", self.lr));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(format!("weight_decay = {}: expected a decay >= 0", self.weight_decay));
        }
        if !(self.ema_power.is_finite() && self.ema_power >= 0.0) {
            return Err(format!("ema_power = {}: expected a power >= 0 (0: no average)", self.ema_power));
        }
        if !(0.0..1.0).contains(&self.ema_max) {
            return Err(format!("ema_max = {}: expected a decay in [0, 1)", self.ema_max));
        }
        if !(self.min_scale.is_finite() && self.min_scale > 0.0) {
            return Err(format!(
                "min_scale = {}: expected a positive scale (normalised units)",
                self.min_scale
            ));
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return Err(format!("val_fraction = {}: expected a share in [0, 1)", self.val_fraction));
        }
        if let Some(eps) = self.filter_small_actions
            && !(eps.is_finite() && eps > 0.0)
        {
            return Err(format!("filter_small_actions = {eps}: expected a positive l2 threshold"));
        }
        Ok(())
    }
}

/// Hidden layer widths: 1 to [`limits::LAYERS`] layers of 1 to [`limits::WIDTH`] units.
pub fn check_widths(hidden: &[u32]) -> Result<(), String> {
    let fits = (1..=limits::LAYERS).contains(&hidden.len())
        && hidden.iter().all(|w| (1..=limits::WIDTH).contains(w));
    if !fits {
        return Err(format!(
            "hidden = {hidden:?}: expected 1 to {} layers of 1 to {} units",
            limits::LAYERS,
            limits::WIDTH
        ));
    }
    Ok(())
}

/// Scripted demonstrations a worker records: episodes `first..end`, episode `i` with
/// seed `derive_seed(seed, i)`; the successful ones come back as one bundle of MCAP
/// files named `<task>-<i>.mcap`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemosJob {
    pub task: String,
    pub seed: u64,
    pub first: u32,
    pub end: u32,
    pub pauses: PauseConfig,
}

/// A policy a worker trains by BC on demo bundles (artifact hashes, in order); the
/// result is a policy artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainJob {
    pub task: String,
    pub demos: Vec<String>,
    pub config: TrainConfig,
    /// How the checkpoint-selection rollouts execute the policy: the experiment's own
    /// execution and step budget, so that the checkpoint is chosen for how it is used.
    #[serde(default)]
    pub execution: ExecutionSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_steps: Option<u32>,
}
