//! Fine-tuning a policy on rollouts: behaviour cloning on the successful episodes (the
//! standard iterative-improvement recipe), or PMPO with idle-derived preferences.
//!
//! PMPO (paper, Sec. IV-B) minimises
//! `alpha * NLL(D_s) - (1 - alpha) * NLL(D_f) + beta * KL(pi_ref || pi)` where `D_s` is
//! every transition of the successful episodes, `D_f` the transitions leading into idle
//! segments of failed episodes (the segments the rollout's detector recorded, or found
//! again with a per-step detector; the `window` steps before each segment's onset,
//! default 20: one open-loop chunk of the paper's setting), `pi_ref` the policy before
//! fine-tuning, and the KL is the closed-form Laplace KL summed over the chunk's actions,
//! averaged over the states of both sets. BC on successes is the same objective with
//! alpha = 1, beta = 0 and no `D_f`.
//!
//! One departure from the formula: the rejected term is unbounded (a Laplace head can
//! make any sample arbitrarily unlikely by shrinking its scale), and on real rollouts it
//! dominated within one epoch (rejected NLL ~1e5, KL to the reference ~1e3). Each
//! action dimension's rejected NLL is therefore clamped at `reject_cap` nats (default
//! 5, a likelihood e^-5 below a unit-scale density's peak): past it a rejected action
//! counts as rejected enough and gives no gradient.

use std::path::Path;
use std::time::Instant;

use flywheel_core::dataset::{Samples, Trajectory, chunk_samples, chunk_samples_where};
use flywheel_core::episode::Episode;
use flywheel_core::idle::{Segment, idle_segments};
use flywheel_core::rng::{Rng, derive_seed};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor, TrainableCModule};

use super::artifact::{self, MODULE_FILE, Policy, PolicyMeta, Source, WEIGHTS_FILE};
use super::model::Mlp;
use super::train::{Split, laplace_nll, laplace_nll_capped, shuffle, to_split, trajectory_of};
use crate::{Error, Result};

pub use flywheel_core::job::{FineTuneConfig, Recipe, Redetect};

/// What a fine-tune did; serialised as a fine-tune job's report (`id` as `policy`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FineTuneReport {
    #[serde(rename = "policy")]
    pub id: String,
    pub accepted: usize,
    pub rejected: usize,
    /// Per epoch: the objective's value, averaged over its batches.
    pub losses: Vec<f64>,
    /// Mean KL(pi_ref || pi) over the states of both sets after training.
    pub kl_to_reference: f64,
    /// Mean NLL of the rejected samples before and after (None without rejected samples).
    pub rejected_nll: Option<(f64, f64)>,
    pub seconds: f64,
}

/// Closed-form KL(p || q) of Laplace heads `[B, 2, C, A]`, summed over the action
/// dimensions, averaged over the unmasked chunk steps.
pub fn laplace_kl(p: &Tensor, q: &Tensor, mask: &Tensor) -> Tensor {
    let (mu_p, ls_p) = (p.select(1, 0), p.select(1, 1));
    let (mu_q, ls_q) = (q.select(1, 0), q.select(1, 1));
    let d = (&mu_p - &mu_q).abs();
    let kl =
        (&ls_q - &ls_p) + &d * (-&ls_q).exp() + (&ls_p - &ls_q).exp() * (-(&d * (-&ls_p).exp())).exp() - 1.0;
    let per_step = kl.sum_dim_intlist([2].as_slice(), false, Kind::Float);
    (per_step * mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0)
}

/// A failed episode with its idle segments.
pub type Rejected = (Trajectory, Vec<Segment>);

/// The accepted and rejected transitions of a set of rollouts.
pub fn preference_data(
    episodes: &[(String, Episode)],
    recipe: &Recipe,
) -> Result<(Vec<Trajectory>, Vec<Rejected>)> {
    let mut accepted = Vec::new();
    let mut rejected = Vec::new();
    for (name, episode) in episodes {
        let trajectory = trajectory_of(name, episode)?;
        if episode.meta.success {
            accepted.push(trajectory);
        } else if let Recipe::Pmpo { redetect, .. } = recipe {
            let segments = match redetect {
                None => episode.meta.idle_segments.clone(),
                Some(Redetect { epsilon, t }) => {
                    let joints: Vec<Vec<f64>> = episode.steps.iter().map(|s| s.joints.clone()).collect();
                    idle_segments(&joints, *epsilon, *t)
                        .map_err(|e| Error::Training(format!("{name}: {e}")))?
                }
            };
            if !segments.is_empty() {
                rejected.push((trajectory, segments));
            }
        }
    }
    Ok((accepted, rejected))
}

fn rejected_samples(rejected: &[Rejected], window: u32, chunk: usize) -> Samples {
    let trajectories: Vec<Trajectory> = rejected.iter().map(|(t, _)| t.clone()).collect();
    chunk_samples_where(&trajectories, chunk, |i, t| {
        let t = t as u32;
        rejected[i].1.iter().any(|s| t < s.start && t + window >= s.start)
    })
}

/// Fine-tunes the flywheel-built policy in `parent` on `episodes` and writes the new
/// artifact to `out` (same architecture and normalisers, `parent` recorded).
pub fn fine_tune(
    parent: &Path,
    episodes: &[(String, Episode)],
    config: &FineTuneConfig,
    out: &Path,
    progress: &mut dyn FnMut(usize, f64),
) -> Result<FineTuneReport> {
    let started = Instant::now();
    let reference = Policy::load(parent)?;
    let meta = reference.meta.clone();
    let (accepted, rejected) = preference_data(episodes, &config.recipe)?;
    let (alpha, beta, window, cap) = match config.recipe {
        Recipe::Bc => (1.0, 0.0, 0, None),
        Recipe::Pmpo { alpha, beta, window, reject_cap, .. } => (alpha, beta, window, Some(reject_cap)),
    };
    let accepted_samples = chunk_samples(&accepted, meta.chunk);
    let rejected_samples = rejected_samples(&rejected, window, meta.chunk);
    if accepted_samples.n == 0 && rejected_samples.n == 0 {
        return Err(Error::NothingToLearn(format!(
            "{} episodes, none successful{}",
            episodes.len(),
            if matches!(config.recipe, Recipe::Pmpo { .. }) {
                " and no idle segment in the failed ones"
            } else {
                ""
            }
        )));
    }
    // Flywheel's MLPs train on CUDA when libtorch sees a GPU; scripted modules stay on
    // the CPU they were loaded on. Artifacts are always saved for the CPU.
    let device = match meta.source {
        Source::Mlp { .. } => Device::cuda_if_available(),
        Source::Scripted => Device::Cpu,
    };
    let ds = to_split(&accepted_samples, &meta.obs_norm, &meta.act_norm).into_device(device);
    let df = to_split(&rejected_samples, &meta.obs_norm, &meta.act_norm).into_device(device);

    let mut ref_vs = nn::VarStore::new(device);
    let ref_net = Net::load(parent, &meta, &mut ref_vs)?;
    ref_vs.freeze();
    let mut vs = nn::VarStore::new(device);
    let net = Net::load(parent, &meta, &mut vs)?;
    let mut opt = nn::Adam::default().build(&vs, config.lr).map_err(|e| Error::Training(e.to_string()))?;

    let nll_of = |split: &Split| -> Result<Option<f64>> {
        if split.n == 0 {
            return Ok(None);
        }
        let out = tch::no_grad(|| net.forward(&split.obs))?;
        Ok(Some(laplace_nll(&out, &split.actions, &split.mask).double_value(&[])))
    };
    let rejected_before = nll_of(&df)?;
    let mut order_s = Rng::new(derive_seed(config.seed, 0));
    let mut order_f = Rng::new(derive_seed(config.seed, 1));
    let mut idx_s: Vec<i64> = (0..ds.n as i64).collect();
    let mut idx_f: Vec<i64> = (0..df.n as i64).collect();
    let mut losses = Vec::with_capacity(config.epochs);
    // An epoch is a pass over the accepted samples (the rejected ones cycle within it),
    // or over the rejected ones when nothing was accepted: so that with alpha = 1 and
    // beta = 0 the updates are exactly those of BC on the successes.
    let epoch_len = if ds.n > 0 { ds.n } else { df.n };
    let batches_per_epoch = epoch_len.div_ceil(config.batch.max(1)).max(1);
    for epoch in 1..=config.epochs {
        shuffle(&mut idx_s, &mut order_s);
        shuffle(&mut idx_f, &mut order_f);
        let mut total = 0.0;
        for b in 0..batches_per_epoch {
            let mut loss = Tensor::zeros([], (Kind::Float, device));
            let mut kl_terms = Vec::new();
            for (split, idx, sign, weight, cap) in
                [(&ds, &idx_s, 1.0, alpha, None), (&df, &idx_f, -1.0, 1.0 - alpha, cap)]
            {
                if split.n == 0 {
                    continue;
                }
                let rows: Vec<i64> =
                    (0..config.batch).map(|i| idx[(b * config.batch + i) % split.n]).collect();
                let rows = Tensor::from_slice(&rows).to_device(device);
                let obs = split.obs.index_select(0, &rows);
                let mask = split.mask.index_select(0, &rows);
                let out = net.forward(&obs)?;
                let nll = laplace_nll_capped(&out, &split.actions.index_select(0, &rows), &mask, cap);
                loss += nll * (sign * weight);
                if beta > 0.0 {
                    let reference = tch::no_grad(|| ref_net.forward(&obs))?;
                    kl_terms.push(laplace_kl(&reference, &out, &mask));
                }
            }
            if !kl_terms.is_empty() {
                let n = kl_terms.len() as f64;
                let kl =
                    kl_terms.into_iter().fold(Tensor::zeros([], (Kind::Float, device)), |a, k| a + k) / n;
                loss += kl * beta;
            }
            opt.backward_step(&loss);
            total += loss.double_value(&[]);
        }
        let mean = total / batches_per_epoch as f64;
        if !mean.is_finite() {
            return Err(Error::Training(format!("epoch {epoch}: the objective became {mean}")));
        }
        progress(epoch, mean);
        losses.push(mean);
    }
    let rejected_nll = rejected_before.zip(nll_of(&df)?);
    let mut kls = Vec::new();
    for split in [&ds, &df].into_iter().filter(|s| s.n > 0) {
        let (p, q) =
            tch::no_grad(|| Ok::<_, Error>((ref_net.forward(&split.obs)?, net.forward(&split.obs)?)))?;
        kls.push(laplace_kl(&p, &q, &split.mask).double_value(&[]));
    }
    let kl_to_reference = kls.iter().sum::<f64>() / kls.len() as f64;

    std::fs::create_dir_all(out).map_err(|source| Error::Io { path: out.to_path_buf(), source })?;
    net.save(&mut vs, out, meta.obs_dim)?;
    let new_meta = PolicyMeta {
        parent: Some(reference.id().to_owned()),
        recipe: serde_json::json!({ "fine_tune": config }),
        data: episodes.iter().map(|(name, _)| name.clone()).collect(),
        ..meta
    };
    artifact::write_meta(out, &new_meta)?;
    Ok(FineTuneReport {
        id: artifact::artifact_id(out)?,
        accepted: ds.n,
        rejected: df.n,
        losses,
        kl_to_reference,
        rejected_nll,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The trainable network behind either kind of policy.
enum Net {
    /// Built by flywheel: weights from `weights.safetensors`, saved as a traced module.
    Mlp(Mlp),
    /// Scripted in Python: the module holds its parameters and is saved as itself.
    Scripted(TrainableCModule),
}

impl Net {
    fn load(dir: &Path, meta: &PolicyMeta, vs: &mut nn::VarStore) -> Result<Net> {
        match &meta.source {
            Source::Mlp { hidden } => {
                let net = Mlp::new(&vs.root(), meta.obs_dim, hidden, meta.chunk, meta.act_dim);
                let weights = dir.join(WEIGHTS_FILE);
                vs.load(&weights).map_err(|e| Error::Policy { path: weights, message: e.to_string() })?;
                Ok(Net::Mlp(net))
            }
            Source::Scripted => {
                let path = dir.join(MODULE_FILE);
                let mut module = TrainableCModule::load(&path, vs.root())
                    .map_err(|e| Error::Policy { path: path.clone(), message: e.to_string() })?;
                module.set_train();
                Ok(Net::Scripted(module))
            }
        }
    }

    fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        match self {
            Net::Mlp(net) => Ok(net.forward(obs)),
            Net::Scripted(module) => module
                .forward_ts(&[obs])
                .map_err(|e| Error::Training(format!("scripted policy forward: {e}"))),
        }
    }

    /// Writes `policy.pt` (and the weights of an MLP) into `out`.
    fn save(&self, vs: &mut nn::VarStore, out: &Path, obs_dim: usize) -> Result<()> {
        match self {
            Net::Mlp(net) => net.save(vs, obs_dim, out),
            Net::Scripted(module) => {
                let path = out.join(MODULE_FILE);
                module.save(&path).map_err(|e| Error::Policy { path, message: e.to_string() })
            }
        }
    }
}
