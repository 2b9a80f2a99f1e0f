//! Behaviour cloning: Laplace NLL on action chunks from recorded episodes, AdamW with
//! warmup and cosine decay, an EMA of the weights, a held-out validation split by
//! episode, and the checkpoint chosen by rollouts from held-out start states. Seeded.
//!
//! The recipe (defaults in [`TrainConfig`]) follows the anchors in
//! `../shared/LEARNING-ANCHORS.md`:
//! - AdamW with decoupled weight decay 1e-4: ACT (`detr/main.py`).
//! - Linear warmup (500 steps) then cosine decay, stepped per batch, and an EMA with
//!   diffusion_policy's decay `1 - (1 + step)^-0.75` capped at 0.9999, whose weights
//!   are the ones evaluated and saved: diffusion_policy (`ema_model.py`, its workspace).
//! - A softplus scale with an additive floor (`min_scale`): robomimic's GMM head and
//!   beta-NLL. The earlier hard clamp of the log scale at -7 passed no gradient below
//!   it and weighted location errors up to 1100x.
//! - Every `select_every` epochs the EMA weights are rolled out from `select_trials`
//!   held-out start states, and the checkpoint with the most successes is kept
//!   (robomimic `save.on_best_rollout_success_rate`, diffusion_policy
//!   `checkpoint.topk` on `test_mean_score`; [`super::select`]). The start states come
//!   from their own seed stream, never an experiment's trial seeds. The validation NLL
//!   is logged and breaks ties; it does not see what the task sees (issue 12: four
//!   seeds with validation losses within 0.7 nats had 0% to 39.5% success).

use std::ops::ControlFlow;
use std::path::Path;
use std::time::Instant;

use flywheel_core::chunking::ChunkExecutor;
use flywheel_core::dataset::{
    Normalizer, Samples, Trajectory, chunk_samples, filter_small_actions, held_out_count,
};
use flywheel_core::episode::Episode;
use flywheel_core::optim::{Checkpoint, best_checkpoint, evaluates_after, warmup_cosine};
use flywheel_core::rng::Rng;
use serde::Serialize;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use super::act::ActShape;
use super::artifact::{self, PolicyMeta, Source};
use super::model::{Arch, Average, MlpShape, Network, ScaleHead};
use super::select::Selector;
use crate::kernels::Kernels;
use crate::rollout::RolloutConfig;
use crate::task::{Task, TaskSpec};
use crate::{Error, Result};

pub use flywheel_core::job::TrainConfig;

/// Losses after one epoch (mean Laplace NLL per executed action, nats).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub train_loss: f64,
    /// Of the weights that would be saved (the EMA's); `None` when there was nothing to
    /// hold out.
    pub val_loss: Option<f64>,
    /// The learning rate at the epoch's last step.
    pub lr: f64,
    /// Successes out of trials of the selection rollouts, on the epochs that ran them.
    pub select: Option<(u32, u32)>,
    /// Where the epoch's wall time went; for progress lines only, never recorded (the
    /// report, like the policy, is the same bits on every run).
    #[serde(skip)]
    pub seconds: EpochSeconds,
}

/// Wall seconds of one epoch's parts.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EpochSeconds {
    /// The optimiser steps (batch gathering, forward, loss, backward, AdamW, EMA).
    pub steps: f64,
    /// The validation loss of the EMA weights.
    pub validation: f64,
    /// The selection rollouts from held-out start states (0 on epochs without them).
    pub select: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainReport {
    pub id: String,
    pub epochs: Vec<EpochLog>,
    pub train_samples: usize,
    pub val_samples: usize,
    pub train_episodes: usize,
    pub val_episodes: usize,
    /// Steps removed by `filter_small_actions`.
    pub filtered_steps: usize,
    /// The evaluated checkpoints and the one kept (`None`: the final weights, when
    /// `select_trials` is 0).
    pub checkpoints: Vec<Checkpoint>,
    pub selected: Option<Checkpoint>,
    pub seconds: f64,
    /// Of which selection rollouts.
    pub select_seconds: f64,
}

/// The masked Laplace NLL of `target` `[B, chunk, act]` under `out` `[B, 2, chunk, act]`:
/// per executed step the sum over action dimensions, averaged over unmasked steps.
pub fn laplace_nll(out: &Tensor, target: &Tensor, mask: &Tensor) -> Tensor {
    laplace_nll_capped(out, target, mask, None)
}

/// [`laplace_nll`] with each action dimension's NLL clamped at `cap` nats (no gradient
/// beyond it), so that pushing a rejected sample's likelihood down stops once it is
/// unlikely enough.
pub fn laplace_nll_capped(out: &Tensor, target: &Tensor, mask: &Tensor, cap: Option<f64>) -> Tensor {
    let loc = out.select(1, 0);
    let log_scale = out.select(1, 1);
    let mut nll = (target - loc).abs() * (-&log_scale).exp() + log_scale + std::f64::consts::LN_2;
    if let Some(cap) = cap {
        nll = nll.clamp_max(cap);
    }
    let per_step = nll.sum_dim_intlist([2].as_slice(), false, Kind::Float);
    (per_step * mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0)
}

/// Tensors of one split, normalised.
pub(crate) struct Split {
    pub obs: Tensor,
    pub actions: Tensor,
    pub mask: Tensor,
    pub n: usize,
}

impl Split {
    pub(crate) fn into_device(self, device: Device) -> Split {
        if device == Device::Cpu {
            return self;
        }
        Split {
            obs: self.obs.to_device(device),
            actions: self.actions.to_device(device),
            mask: self.mask.to_device(device),
            n: self.n,
        }
    }
}

pub(crate) fn to_split(samples: &Samples, obs_norm: &Normalizer, act_norm: &Normalizer) -> Split {
    let mut obs = vec![0f32; samples.obs.len()];
    for (row, out) in samples.obs.chunks(samples.obs_dim.max(1)).zip(obs.chunks_mut(samples.obs_dim.max(1))) {
        let raw: Vec<f64> = row.iter().map(|&x| f64::from(x)).collect();
        obs_norm.normalize(&raw, out);
    }
    let mut actions = vec![0f32; samples.actions.len()];
    for (row, out) in
        samples.actions.chunks(samples.act_dim.max(1)).zip(actions.chunks_mut(samples.act_dim.max(1)))
    {
        let raw: Vec<f64> = row.iter().map(|&x| f64::from(x)).collect();
        act_norm.normalize(&raw, out);
    }
    let n = samples.n as i64;
    Split {
        obs: Tensor::from_slice(&obs).view([n, samples.obs_dim as i64]),
        actions: Tensor::from_slice(&actions).view([n, samples.chunk as i64, samples.act_dim as i64]),
        mask: Tensor::from_slice(&samples.mask).view([n, samples.chunk as i64]),
        n: samples.n,
    }
}

/// The demonstrations as trajectories (small actions filtered when asked), split by
/// episode into training and held-out sets, with their episodes' names.
struct BcData {
    train: Vec<Trajectory>,
    val: Vec<Trajectory>,
    train_names: Vec<String>,
    val_names: Vec<String>,
    /// Steps the small-action filter dropped.
    filtered_steps: usize,
}

impl BcData {
    /// Checks each episode against the task, then holds out `val_fraction` of them,
    /// chosen by a shuffle from `rng`.
    fn split(
        episodes: &[(String, Episode)],
        config: &TrainConfig,
        spec: &TaskSpec,
        rng: &mut Rng,
    ) -> Result<BcData> {
        let mut trajectories = Vec::with_capacity(episodes.len());
        let mut names = Vec::with_capacity(episodes.len());
        let mut filtered_steps = 0;
        for (name, episode) in episodes {
            check_episode(name, episode, spec.name, spec.obs_dim, spec.act_dim)?;
            let mut trajectory = trajectory_of(name, episode)?;
            if let Some(eps) = config.filter_small_actions {
                let before = trajectory.actions.len();
                trajectory = filter_small_actions(&trajectory, eps);
                filtered_steps += before - trajectory.actions.len();
            }
            if !trajectory.actions.is_empty() {
                trajectories.push(trajectory);
                names.push(name.clone());
            }
        }
        let mut order: Vec<usize> = (0..trajectories.len()).collect();
        shuffle(&mut order, rng);
        let n_val = held_out_count(trajectories.len(), config.val_fraction);
        let (val_idx, train_idx) = order.split_at(n_val);
        let pick = |idx: &[usize]| idx.iter().map(|&i| trajectories[i].clone()).collect::<Vec<_>>();
        let names_of = |idx: &[usize]| idx.iter().map(|&i| names[i].clone()).collect::<Vec<_>>();
        Ok(BcData {
            train: pick(train_idx),
            val: pick(val_idx),
            train_names: names_of(train_idx),
            val_names: names_of(val_idx),
            filtered_steps,
        })
    }
}

/// Trains a fresh [`Network`] (`config.act`: ACT, else an MLP) by behaviour cloning on
/// `episodes` (named for the policy's metadata) and writes the artifact to `out`. Checkpoints are rolled out on `task`
/// with `select` (the execution the policy will be evaluated with). `progress` sees
/// every epoch; `Break` stops training there with [`Error::Stopped`].
pub fn train_bc(
    task: &mut dyn Task,
    episodes: &[(String, Episode)],
    config: &TrainConfig,
    select: &RolloutConfig,
    out: &Path,
    progress: &mut dyn FnMut(&EpochLog) -> ControlFlow<()>,
) -> Result<TrainReport> {
    let started = Instant::now();
    config.validate().map_err(Error::Training)?;
    let spec = task.spec().clone();
    if episodes.is_empty() {
        return Err(Error::Training("no episodes to train on".into()));
    }
    let chunk = config.chunk as usize;
    let batch_size = config.batch as usize;
    if config.select_trials > 0 {
        // Refused now, not after the first epochs, when the selection rollouts would.
        ChunkExecutor::new(select.effective_execution(), chunk, spec.act_dim).map_err(|e| {
            Error::Training(format!(
                "checkpoint selection rollouts: {e}: use an open loop of at most the chunk"
            ))
        })?;
    }
    // The split's shuffle and then every epoch's draw from one seeded stream.
    let mut rng = Rng::new(config.seed);
    let BcData { train, val, train_names, val_names, filtered_steps } =
        BcData::split(episodes, config, &spec, &mut rng)?;

    let obs_norm = Normalizer::fit(train.iter().flat_map(|t| t.obs.iter().map(Vec::as_slice)));
    let act_norm = Normalizer::fit(train.iter().flat_map(|t| t.actions.iter().map(Vec::as_slice)));
    let train_split = to_split(&chunk_samples(&train, chunk), &obs_norm, &act_norm);
    let val_split = to_split(&chunk_samples(&val, chunk), &obs_norm, &act_norm);

    // Training uses CUDA when libtorch sees a GPU; the artifact is always saved for CPU.
    let device = Device::cuda_if_available();
    let (train_split, val_split) = (train_split.into_device(device), val_split.into_device(device));
    let arch = bc_arch(&spec, config);
    let mut learner = BcLearner::new(&arch, config, device)?;

    let meta = PolicyMeta {
        task: spec.name.to_owned(),
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        chunk,
        obs_norm,
        act_norm,
        source: match arch {
            Arch::Mlp(shape) => Source::Mlp { hidden: shape.hidden, min_scale: Some(config.min_scale) },
            Arch::Act(shape) => Source::Act { act: shape.sizes, min_scale: config.min_scale },
        },
        parent: None,
        recipe: serde_json::Value::Null,
        data: train_names,
    };
    std::fs::create_dir_all(out).map_err(|source| Error::Io { path: out.to_path_buf(), source })?;
    let mut selector =
        Selector::new(out, config.select_trials, |checkpoints, _| best_checkpoint(checkpoints));

    let steps_per_epoch = train_split.n.div_ceil(batch_size).max(1) as u64;
    let total_steps = steps_per_epoch * u64::from(config.epochs);
    let mut step = 0u64;
    let mut lr = config.lr;
    let mut logs = Vec::with_capacity(config.epochs as usize);
    let mut index: Vec<i64> = (0..train_split.n as i64).collect();
    for epoch in 1..=config.epochs {
        shuffle(&mut index, &mut rng);
        let clock = Instant::now();
        let (mut total, mut batches) = (0.0, 0usize);
        for batch in index.chunks(batch_size) {
            lr = warmup_cosine(step, u64::from(config.warmup_steps), total_steps, config.lr);
            let idx = Tensor::from_slice(batch).to_device(device);
            total += learner.step(
                &train_split.obs.index_select(0, &idx),
                &train_split.actions.index_select(0, &idx),
                &train_split.mask.index_select(0, &idx),
                lr,
            );
            step += 1;
            batches += 1;
        }
        let train_loss = total / batches.max(1) as f64;
        if !train_loss.is_finite() {
            return Err(Error::Training(format!("epoch {epoch}: the loss became {train_loss}")));
        }
        let steps_seconds = clock.elapsed().as_secs_f64();
        let ema = &learner.ema;
        let saved = ema.net();
        let val_loss = (val_split.n > 0).then(|| {
            tch::no_grad(|| laplace_nll(&saved.forward(&val_split.obs), &val_split.actions, &val_split.mask))
                .double_value(&[])
        });
        let validation_seconds = clock.elapsed().as_secs_f64() - steps_seconds;
        let select_result = if config.select_trials > 0
            && evaluates_after(epoch, config.epochs, config.select_every)
        {
            let save = |dir: &Path| saved.save(ema.store(), dir);
            let checkpoint = selector.evaluate(task, &meta, &save, ema.store(), epoch, val_loss, select)?;
            Some((checkpoint.successes, checkpoint.trials))
        } else {
            None
        };
        let seconds = EpochSeconds {
            steps: steps_seconds,
            validation: validation_seconds,
            select: clock.elapsed().as_secs_f64() - steps_seconds - validation_seconds,
        };
        let log =
            EpochLog { epoch: epoch as usize, train_loss, val_loss, lr, select: select_result, seconds };
        if progress(&log).is_break() {
            return Err(Error::Stopped);
        }
        logs.push(log);
    }

    let ema = &learner.ema;
    let selected = selector.restore(ema.store())?;
    ema.net().save(ema.store(), out)?;
    let recipe = serde_json::json!({
        "bc": config,
        "validation": val_names,
        "selection": selector.record(select, spec.max_steps),
        "kernels": Kernels::record(),
    });
    artifact::write_meta(out, &PolicyMeta { recipe, ..meta })?;
    Ok(TrainReport {
        id: artifact::artifact_id(out)?,
        epochs: logs,
        train_samples: train_split.n,
        val_samples: val_split.n,
        train_episodes: train.len(),
        val_episodes: val.len(),
        filtered_steps,
        checkpoints: selector.checkpoints,
        selected,
        seconds: started.elapsed().as_secs_f64(),
        select_seconds: selector.seconds,
    })
}

/// What one behaviour-cloning step updates: a seeded [`Network`], its AdamW (decoupled
/// weight decay) and the EMA of its weights, and the stream of its training noise
/// (ACT's dropout and latent draws). `train_bc` runs every step through it, and
/// `flywheel bench train` times it against the same step in PyTorch.
pub struct BcLearner {
    _store: nn::VarStore,
    net: Network,
    opt: nn::Optimizer,
    ema: Ema,
    noise: Rng,
    steps: u64,
}

impl BcLearner {
    /// A fresh network of `arch` seeded with `config.seed`, with `config`'s AdamW and EMA.
    pub fn new(arch: &Arch, config: &TrainConfig, device: Device) -> Result<BcLearner> {
        let store = nn::VarStore::new(device);
        let net = Network::seeded(&store.root(), arch, config.seed as i64);
        let opt = nn::AdamW { wd: config.weight_decay, ..nn::AdamW::default() }
            .build(&store, config.lr)
            .map_err(|e| Error::Training(e.to_string()))?;
        let ema = Ema::new(&store, arch, config.ema_power, config.ema_max)?;
        let noise = Rng::new(flywheel_core::rng::derive_seed(config.seed, NOISE_STREAM));
        Ok(BcLearner { _store: store, net, opt, ema, noise, steps: 0 })
    }

    /// One step on a batch at learning rate `lr`: forward, the network's objective (the
    /// masked Laplace NLL, or ACT's), backward, AdamW, the EMA; returns the batch's loss.
    pub fn step(&mut self, obs: &Tensor, actions: &Tensor, mask: &Tensor, lr: f64) -> f64 {
        self.opt.set_lr(lr);
        let loss = self.net.objective(obs, actions, mask, &mut self.noise);
        self.opt.backward_step(&loss);
        self.steps += 1;
        self.ema.update(self.steps);
        loss.double_value(&[])
    }
}

/// The seed stream (of `config.seed`) of a training's noise, apart from its split and
/// batch order.
const NOISE_STREAM: u64 = 0x4143_5400;

/// The network `config` trains for `spec`'s task: an MLP of its widths, or ACT of its
/// sizes, with its chunk and the softplus scale head with `config.min_scale`.
pub fn bc_arch(spec: &TaskSpec, config: &TrainConfig) -> Arch {
    match &config.act {
        None => Arch::Mlp(MlpShape {
            obs_dim: spec.obs_dim,
            hidden: config.hidden.iter().map(|&h| h as usize).collect(),
            chunk: config.chunk as usize,
            act_dim: spec.act_dim,
            head: ScaleHead::Softplus { min_scale: config.min_scale },
        }),
        Some(sizes) => Arch::Act(ActShape {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
            chunk: config.chunk as usize,
            sizes: sizes.clone(),
            min_scale: config.min_scale,
        }),
    }
}

impl BcLearner {
    /// Samples/s of `steps` steps of the network `config` trains for `spec`, on batches
    /// drawn from `samples` random samples (all steps imitated), after `warmup` untimed
    /// steps, at `config.lr`: what `flywheel bench train` measures.
    pub fn samples_per_second(
        spec: &TaskSpec,
        config: &TrainConfig,
        samples: usize,
        steps: usize,
        warmup: usize,
    ) -> Result<f64> {
        let mut learner = BcLearner::new(&bc_arch(spec, config), config, Device::Cpu)?;
        let (n, chunk, act) = (samples as i64, i64::from(config.chunk), spec.act_dim as i64);
        let options = (Kind::Float, Device::Cpu);
        let obs = Tensor::randn([n, spec.obs_dim as i64], options);
        let actions = Tensor::randn([n, chunk, act], options);
        let mask = Tensor::ones([n, chunk], options);
        let mut step = || {
            let idx = Tensor::randint(n, [i64::from(config.batch)], (Kind::Int64, Device::Cpu));
            let batch = |t: &Tensor| t.index_select(0, &idx);
            learner.step(&batch(&obs), &batch(&actions), &batch(&mask), config.lr)
        };
        for _ in 0..warmup {
            step();
        }
        let started = Instant::now();
        for _ in 0..steps {
            std::hint::black_box(step());
        }
        Ok((steps * config.batch as usize) as f64 / started.elapsed().as_secs_f64())
    }
}

impl std::fmt::Debug for BcLearner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BcLearner").field("steps", &self.steps).finish_non_exhaustive()
    }
}

/// An exponential moving average of a network's weights, in a store and network of
/// its own (the one evaluated and saved).
struct Ema {
    store: nn::VarStore,
    net: Network,
    average: Average,
}

impl Ema {
    fn new(live: &nn::VarStore, arch: &Arch, power: f64, max: f64) -> Result<Ema> {
        let mut store = nn::VarStore::new(live.device());
        let net = Network::new(&store.root(), arch);
        let average = Average::into_store(&mut store, live, power, max)?;
        Ok(Ema { store, net, average })
    }

    /// After optimiser step `step` (1-based).
    fn update(&mut self, step: u64) {
        self.average.update(step);
    }

    /// The averaged network (the live one when the power is 0: its decay is 0).
    fn net(&self) -> &Network {
        &self.net
    }

    fn store(&self) -> &nn::VarStore {
        &self.store
    }
}

/// The (observation, action) rows of an episode, its perturbed steps marked as not
/// imitated; a NaN or infinite value is an error
/// that names the episode and the step.
/// Refuses an episode of another task, or one whose steps have other dimensions than
/// `obs_dim` and `act_dim`, naming the episode, the step and both shapes: every reader
/// of recorded episodes checks this before it indexes a step.
pub(crate) fn check_episode(
    name: &str,
    episode: &Episode,
    task: &str,
    obs_dim: usize,
    act_dim: usize,
) -> Result<()> {
    if episode.meta.task != task {
        return Err(Error::Training(format!("{name}: an episode of {}, not {task}", episode.meta.task)));
    }
    let bad = episode.steps.iter().find(|s| s.observation.len() != obs_dim || s.action.len() != act_dim);
    if let Some(step) = bad {
        return Err(Error::Training(format!(
            "{name}: step {} has observation [{}] and action [{}], the policy has [{obs_dim}] and [{act_dim}]",
            step.step,
            step.observation.len(),
            step.action.len(),
        )));
    }
    Ok(())
}

pub(crate) fn trajectory_of(name: &str, episode: &Episode) -> Result<Trajectory> {
    if let Some(step) =
        episode.steps.iter().find(|s| s.observation.iter().chain(&s.action).any(|x| !x.is_finite()))
    {
        return Err(Error::Training(format!("{name}: step {} has a NaN or infinite value", step.step)));
    }
    Ok(Trajectory {
        obs: episode.steps.iter().map(|s| s.observation.clone()).collect(),
        actions: episode.steps.iter().map(|s| s.action.clone()).collect(),
        imitate: episode.steps.iter().map(|s| !s.perturbed).collect(),
    })
}

/// Fisher-Yates with flywheel's rng.
pub(crate) fn shuffle<T>(items: &mut [T], rng: &mut Rng) {
    for i in (1..items.len()).rev() {
        let j = rng.int_inclusive(0, i as u64) as usize;
        items.swap(i, j);
    }
}
