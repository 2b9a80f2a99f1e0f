//! Behaviour cloning: Laplace NLL on action chunks from recorded episodes, Adam,
//! minibatches, a held-out validation split by episode, seeded.

use std::path::Path;
use std::time::Instant;

use flywheel_core::dataset::{Normalizer, Samples, Trajectory, chunk_samples, filter_small_actions};
use flywheel_core::episode::Episode;
use flywheel_core::rng::Rng;
use serde::Serialize;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use super::artifact::{self, PolicyMeta, Source};
use super::model::Mlp;
use crate::task::TaskSpec;
use crate::{Error, Result};

/// The BC recipe.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BcConfig {
    /// Actions predicted per query (paper: 50).
    pub chunk: usize,
    pub hidden: Vec<usize>,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    /// Share of episodes held out for validation (at least one when there are two or more).
    pub val_fraction: f64,
    pub seed: u64,
    /// The pause-filtered baseline: drop steps whose action moved less than this (l2)
    /// from the previous kept one (paper: 0.0015).
    pub filter_small_actions: Option<f64>,
}

impl BcConfig {
    /// The settings of a pipeline's training job (validation split: the default).
    pub fn of(config: &flywheel_core::job::TrainConfig) -> BcConfig {
        BcConfig {
            chunk: config.chunk as usize,
            hidden: config.hidden.iter().map(|&h| h as usize).collect(),
            epochs: config.epochs as usize,
            batch: config.batch as usize,
            lr: config.lr,
            seed: config.seed,
            filter_small_actions: config.filter_small_actions,
            ..BcConfig::default()
        }
    }
}

impl Default for BcConfig {
    fn default() -> BcConfig {
        BcConfig {
            chunk: 50,
            hidden: vec![256, 256],
            epochs: 30,
            batch: 256,
            lr: 1e-3,
            val_fraction: 0.1,
            seed: 0,
            filter_small_actions: None,
        }
    }
}

/// Losses after one epoch (mean Laplace NLL per executed action, nats).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub train_loss: f64,
    /// `None` when there was nothing to hold out.
    pub val_loss: Option<f64>,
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
    pub seconds: f64,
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

/// Trains a fresh [`Mlp`] by behaviour cloning on `episodes` (named for the policy's
/// metadata) and writes the artifact to `out`. `progress` sees every epoch.
pub fn train_bc(
    spec: &TaskSpec,
    episodes: &[(String, Episode)],
    config: &BcConfig,
    out: &Path,
    progress: &mut dyn FnMut(&EpochLog),
) -> Result<TrainReport> {
    let started = Instant::now();
    if episodes.is_empty() {
        return Err(Error::Training("no episodes to train on".into()));
    }
    if config.chunk == 0 || config.batch == 0 {
        return Err(Error::Training(format!(
            "chunk {} and batch {} must be positive",
            config.chunk, config.batch
        )));
    }
    let mut trajectories = Vec::with_capacity(episodes.len());
    let mut names = Vec::with_capacity(episodes.len());
    let mut filtered_steps = 0;
    for (name, episode) in episodes {
        if episode.meta.task != spec.name {
            return Err(Error::Training(format!(
                "{name}: an episode of {}, not {}",
                episode.meta.task, spec.name
            )));
        }
        let bad = episode
            .steps
            .iter()
            .find(|s| s.observation.len() != spec.obs_dim || s.action.len() != spec.act_dim);
        if let Some(step) = bad {
            return Err(Error::Training(format!(
                "{name}: step {} has observation [{}] and action [{}], the task has [{}] and [{}]",
                step.step,
                step.observation.len(),
                step.action.len(),
                spec.obs_dim,
                spec.act_dim
            )));
        }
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

    // Split by episode, seeded.
    let mut rng = Rng::new(config.seed);
    let mut order: Vec<usize> = (0..trajectories.len()).collect();
    shuffle(&mut order, &mut rng);
    let n_val = if trajectories.len() >= 2 {
        ((trajectories.len() as f64 * config.val_fraction).ceil() as usize).clamp(1, trajectories.len() - 1)
    } else {
        0
    };
    let (val_idx, train_idx) = order.split_at(n_val);
    let pick = |idx: &[usize]| idx.iter().map(|&i| trajectories[i].clone()).collect::<Vec<_>>();
    let (train, val) = (pick(train_idx), pick(val_idx));
    let train_names: Vec<String> = train_idx.iter().map(|&i| names[i].clone()).collect();
    let val_names: Vec<String> = val_idx.iter().map(|&i| names[i].clone()).collect();

    let obs_norm = Normalizer::fit(train.iter().flat_map(|t| t.obs.iter().map(Vec::as_slice)));
    let act_norm = Normalizer::fit(train.iter().flat_map(|t| t.actions.iter().map(Vec::as_slice)));
    let train_split = to_split(&chunk_samples(&train, config.chunk), &obs_norm, &act_norm);
    let val_split = to_split(&chunk_samples(&val, config.chunk), &obs_norm, &act_norm);

    // Training uses CUDA when libtorch sees a GPU; the artifact is always saved for CPU.
    let device = Device::cuda_if_available();
    let (train_split, val_split) = (train_split.into_device(device), val_split.into_device(device));
    tch::manual_seed(config.seed as i64);
    let mut vs = nn::VarStore::new(device);
    let net = Mlp::new(&vs.root(), spec.obs_dim, &config.hidden, config.chunk, spec.act_dim);
    let mut opt = nn::Adam::default().build(&vs, config.lr).map_err(|e| Error::Training(e.to_string()))?;

    let mut logs = Vec::with_capacity(config.epochs);
    let mut index: Vec<i64> = (0..train_split.n as i64).collect();
    for epoch in 1..=config.epochs {
        shuffle(&mut index, &mut rng);
        let (mut total, mut batches) = (0.0, 0usize);
        for batch in index.chunks(config.batch) {
            let idx = Tensor::from_slice(batch).to_device(device);
            let out = net.forward(&train_split.obs.index_select(0, &idx));
            let loss = laplace_nll(
                &out,
                &train_split.actions.index_select(0, &idx),
                &train_split.mask.index_select(0, &idx),
            );
            opt.backward_step(&loss);
            total += loss.double_value(&[]);
            batches += 1;
        }
        let train_loss = total / batches.max(1) as f64;
        if !train_loss.is_finite() {
            return Err(Error::Training(format!("epoch {epoch}: the loss became {train_loss}")));
        }
        let val_loss = (val_split.n > 0).then(|| {
            tch::no_grad(|| laplace_nll(&net.forward(&val_split.obs), &val_split.actions, &val_split.mask))
                .double_value(&[])
        });
        let log = EpochLog { epoch, train_loss, val_loss };
        progress(&log);
        logs.push(log);
    }

    std::fs::create_dir_all(out).map_err(|source| Error::Io { path: out.to_path_buf(), source })?;
    net.save(&mut vs, spec.obs_dim, out)?;
    let meta = PolicyMeta {
        task: spec.name.to_owned(),
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        chunk: config.chunk,
        obs_norm,
        act_norm,
        source: Source::Mlp { hidden: config.hidden.clone() },
        parent: None,
        recipe: serde_json::json!({ "bc": config, "validation": val_names }),
        data: train_names,
    };
    artifact::write_meta(out, &meta)?;
    Ok(TrainReport {
        id: artifact::artifact_id(out)?,
        epochs: logs,
        train_samples: train_split.n,
        val_samples: val_split.n,
        train_episodes: train.len(),
        val_episodes: val.len(),
        filtered_steps,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The (observation, action) rows of an episode; a NaN or infinite value is an error
/// that names the episode and the step.
pub(crate) fn trajectory_of(name: &str, episode: &Episode) -> Result<Trajectory> {
    if let Some(step) =
        episode.steps.iter().find(|s| s.observation.iter().chain(&s.action).any(|x| !x.is_finite()))
    {
        return Err(Error::Training(format!("{name}: step {} has a NaN or infinite value", step.step)));
    }
    Ok(Trajectory {
        obs: episode.steps.iter().map(|s| s.observation.clone()).collect(),
        actions: episode.steps.iter().map(|s| s.action.clone()).collect(),
    })
}

/// Fisher-Yates with flywheel's rng.
pub(crate) fn shuffle<T>(items: &mut [T], rng: &mut Rng) {
    for i in (1..items.len()).rev() {
        let j = rng.int_inclusive(0, i as u64) as usize;
        items.swap(i, j);
    }
}
