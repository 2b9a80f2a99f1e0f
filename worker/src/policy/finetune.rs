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
//!
//! Around the objective, after Collect and Infer and the anchors in
//! `../shared/LEARNING-ANCHORS.md`:
//! - **Data** ([`RoundData`]): the round's rollouts, or with the demonstrations
//!   replayed as `demo_share` of every batch (lerobot's `online_ratio`, robomimic's
//!   dataset weights), or those plus every earlier round's rollouts (`accumulate`).
//! - **Init** ([`Init`]): the parent's weights, or fresh ones of its shape.
//! - **KL for BC too**: `kl` weights KL(parent || policy) in the BC recipe, as beta
//!   does in PMPO.
//! - **Selection by rollouts** (`select_trials > 0`, the rounds' default): the parent
//!   (as epoch 0) and every `select_every` epochs the EMA weights are rolled out from
//!   held-out start states with the arm's own strategy ([`super::select`]); a
//!   checkpoint replaces the parent only when its paired gain there is significant
//!   ([`kept_over_parent`]), and the round stops after `patience` evaluations without
//!   a better one. On peg-slot the held-out
//!   NLL rose from the first epoch of every round while success moved either way (a
//!   72% parent: 80% after one epoch at lr 1e-6, 34% after five at 1e-4), so the NLL
//!   cannot choose.
//! - **Early stopping** without rollouts: `val_fraction` of the accepted episodes are
//!   held out by episode; after every epoch their NLL is measured, the weights with the
//!   lowest one (the parent's included, as epoch 0) are kept, and training stops after
//!   `patience` epochs without a new low.
//! - **Perturbed steps are never targets**: the actions a perturbation executed are
//!   masked in every chunk that reaches them ([`Trajectory::imitate`]).
//! - AdamW (weight decay 1e-4, as ACT) with a cosine decay over the most epochs, and
//!   the weights kept are an EMA of the trajectory, as in the BC recipe.

use std::ops::ControlFlow;
use std::path::Path;
use std::time::Instant;

use flywheel_core::dataset::{Samples, Trajectory, chunk_samples, chunk_samples_where, held_out_count};
use flywheel_core::episode::Episode;
use flywheel_core::idle::{Segment, idle_segments};
use flywheel_core::optim::{Checkpoint, REPLACE_Z, evaluates_after, kept_over_parent, warmup_cosine};
use flywheel_core::rng::{Rng, derive_seed};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor, TrainableCModule};

use super::artifact::{self, MODULE_FILE, Policy, PolicyMeta, Source, WEIGHTS_FILE};
use super::model::{Average, Network, Snapshot};
use super::select::Selector;
use super::train::{Split, check_episode, laplace_nll, laplace_nll_capped, shuffle, to_split, trajectory_of};
use crate::kernels::Kernels;
use crate::rollout::RolloutConfig;
use crate::task::Task;
use crate::{Error, Result};

pub use flywheel_core::job::{FineTuneConfig, Init, Recipe, Redetect, RoundData};
use flywheel_core::job::{default_ema_max, default_ema_power};

/// What a fine-tune did; serialised as a fine-tune job's report (`id` as `policy`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FineTuneReport {
    #[serde(rename = "policy")]
    pub id: String,
    /// Accepted samples from rollouts and from demonstrations (training split).
    pub accepted: usize,
    pub demo_samples: usize,
    pub rejected: usize,
    /// Per epoch run: the objective's value, averaged over its batches.
    pub losses: Vec<f64>,
    /// Per epoch, from 0 (the starting weights): the held-out NLL, when there is a
    /// held-out set.
    pub val_losses: Vec<f64>,
    /// The epoch whose weights were kept (0: the starting weights).
    pub kept_epoch: usize,
    /// The selection rollouts' checkpoints, the parent first (empty without them).
    pub checkpoints: Vec<Checkpoint>,
    /// Mean KL(pi_ref || pi) over the states of both sets after training.
    pub kl_to_reference: f64,
    /// Mean NLL of the rejected samples before and after (None without rejected samples).
    pub rejected_nll: Option<(f64, f64)>,
    pub seconds: f64,
    /// Of which selection rollouts.
    pub select_seconds: f64,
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

/// Trajectories with the names of their episodes.
pub type Named = Vec<(String, Trajectory)>;

/// The accepted (with their names) and rejected transitions of a set of rollouts.
pub fn preference_data(episodes: &[(String, Episode)], recipe: &Recipe) -> Result<(Named, Vec<Rejected>)> {
    let mut accepted = Vec::new();
    let mut rejected = Vec::new();
    for (name, episode) in episodes {
        let trajectory = trajectory_of(name, episode)?;
        if episode.meta.success {
            accepted.push((name.clone(), trajectory));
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

/// Splits named trajectories into (train, held out) by episode: a seeded share
/// `fraction` held out ([`held_out_count`]), both sides in their original order.
fn split_episodes(items: Named, fraction: f64, rng: &mut Rng) -> (Named, Named) {
    let n_val = held_out_count(items.len(), fraction);
    let mut order: Vec<usize> = (0..items.len()).collect();
    shuffle(&mut order, rng);
    let held: std::collections::BTreeSet<usize> = order[..n_val].iter().copied().collect();
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (i, item) in items.into_iter().enumerate() {
        if held.contains(&i) { val.push(item) } else { train.push(item) }
    }
    (train, val)
}

fn trajectories(items: &[(String, Trajectory)]) -> Vec<Trajectory> {
    items.iter().map(|(_, t)| t.clone()).collect()
}

/// One source of rows for the batches: a split, its share of each batch, the sign and
/// weight of its NLL, its cap, and its shuffled order.
struct Rows<'a> {
    split: &'a Split,
    rows: usize,
    sign: f64,
    weight: f64,
    cap: Option<f64>,
    order: Vec<i64>,
    rng: Rng,
}

/// Fine-tunes the policy in `parent` on the rollouts `episodes` (and the
/// demonstrations `demos`, when the round's data replays them) and writes the new
/// artifact to `out` (same architecture and normalisers, `parent` recorded). With
/// `config.select_trials > 0`, `select` is the task and the execution the selection
/// rollouts run (the arm's own strategy).
pub fn fine_tune(
    parent: &Path,
    episodes: &[(String, Episode)],
    demos: &[(String, Episode)],
    config: &FineTuneConfig,
    select: Option<(&mut dyn Task, &RolloutConfig)>,
    out: &Path,
    progress: &mut dyn FnMut(usize, f64) -> ControlFlow<()>,
) -> Result<FineTuneReport> {
    let started = Instant::now();
    config.validate().map_err(Error::Training)?;
    let reference = Policy::load(parent)?;
    if !reference.has_distribution() {
        return Err(Error::Policy {
            path: parent.to_path_buf(),
            message:
                "this policy returns actions only; fine-tuning (BC's and PMPO's Laplace likelihood) needs a \
                      distribution"
                    .to_owned(),
        });
    }
    let meta = reference.meta.clone();
    // With selection rollouts they choose, the parent first (epoch 0); else the
    // held-out NLL does.
    let mut selection = selection(config, select, &reference, out)?;
    let data = Data::prepare(episodes, demos, config, &meta)?;
    let device = data.device;

    let Nets { reference: ref_net, _reference_vs, net, vs } = Nets::load(parent, &meta, config, device)?;
    let mut opt = nn::AdamW { wd: 1e-4, ..nn::AdamW::default() }
        .build(&vs, config.lr)
        .map_err(|e| Error::Training(e.to_string()))?;

    let nll_of = |split: &Split| -> Result<Option<f64>> {
        if split.n == 0 {
            return Ok(None);
        }
        let out = tch::no_grad(|| net.forward(&split.obs))?;
        Ok(Some(laplace_nll(&out, &split.actions, &split.mask).double_value(&[])))
    };
    let rejected_before = nll_of(&data.rejected)?;
    let (mut sources, batches_per_epoch) = batch_sources(&data, config);
    let total_steps = (batches_per_epoch * config.epochs) as u64;
    let mut step = 0u64;
    let mut losses = Vec::with_capacity(config.epochs);
    let mut val_losses = Vec::new();
    // The weights evaluated and saved are an EMA of the trajectory (the parent's BC
    // recipe ends on one too): a fresh optimiser's first steps move every weight by
    // about the learning rate whatever its gradient, and on their own those steps
    // undid the parent's fit (see the module docs).
    let mut average = Average::detached(&vs, default_ema_power(), default_ema_max());
    let mut best: Option<(usize, f64, Snapshot)> = None;
    let keep_best = |epoch: usize, loss: f64, best: &mut Option<(usize, f64, Snapshot)>| {
        if best.as_ref().is_none_or(|(_, b, _)| loss < *b) {
            *best = Some((epoch, loss, Snapshot::of(&vs)));
        }
    };
    let save = |dir: &Path| net.save(&vs, dir);
    let first = nll_of(&data.held_out)?;
    if let Some(v) = first {
        val_losses.push(v);
        if selection.is_none() {
            keep_best(0, v, &mut best);
        }
    }
    if let Some((selector, task, rollout)) = &mut selection {
        selector.evaluate(&mut **task, &meta, &save, &vs, 0, first, rollout)?;
    }
    for epoch in 1..=config.epochs {
        for source in &mut sources {
            shuffle(&mut source.order, &mut source.rng);
        }
        let mut total = 0.0;
        for b in 0..batches_per_epoch {
            opt.set_lr(warmup_cosine(step, 0, total_steps, config.lr));
            let loss = batch_loss(&net, &ref_net, &sources, b, data.beta, device)?;
            opt.backward_step(&loss);
            step += 1;
            average.update(step);
            total += loss.double_value(&[]);
        }
        let mean = total / batches_per_epoch as f64;
        if !mean.is_finite() {
            return Err(Error::Training(format!("epoch {epoch}: the objective became {mean}")));
        }
        if progress(epoch, mean).is_break() {
            return Err(Error::Stopped);
        }
        losses.push(mean);
        average.swap();
        let held_out = nll_of(&data.held_out)?;
        if let Some(v) = held_out {
            val_losses.push(v);
            if selection.is_none() {
                keep_best(epoch, v, &mut best);
            }
        }
        if let Some((selector, task, rollout)) = &mut selection
            && evaluates_after(epoch as u32, config.epochs as u32, config.select_every)
        {
            selector.evaluate(&mut **task, &meta, &save, &vs, epoch as u32, held_out, rollout)?;
        }
        average.swap();
        let stale = match &selection {
            Some((selector, ..)) => selector.since_best(),
            None if held_out.is_some() => epoch - best.as_ref().map_or(epoch, |(e, _, _)| *e),
            None => 0,
        };
        if config.patience > 0 && stale >= config.patience as usize {
            break;
        }
    }
    let kept_epoch = match (&selection, best) {
        (Some((selector, ..)), _) => selector.restore(&vs)?.expect("the parent was evaluated").epoch as usize,
        (None, Some((epoch, _, weights))) => {
            weights.restore(&vs)?;
            epoch
        }
        (None, None) => {
            average.swap();
            losses.len()
        }
    };
    let rejected_nll = rejected_before.zip(nll_of(&data.rejected)?);
    let kl_to_reference = kl_to_reference(&ref_net, &net, &[&data.accepted, &data.demos, &data.rejected])?;

    std::fs::create_dir_all(out).map_err(|source| Error::Io { path: out.to_path_buf(), source })?;
    net.save(&vs, out)?;
    let new_meta = PolicyMeta {
        parent: Some(reference.id().to_owned()),
        recipe: serde_json::json!({
            "fine_tune": config,
            "validation": data.validation,
            "kept_epoch": kept_epoch,
            "selection": selection.as_ref().map(|(s, task, rollout)| s.record(rollout, task.spec().max_steps)),
            "kernels": Kernels::record(),
        }),
        data: episodes.iter().map(|(name, _)| name.clone()).chain(data.demo_names).collect(),
        ..meta
    };
    artifact::write_meta(out, &new_meta)?;
    Ok(FineTuneReport {
        id: artifact::artifact_id(out)?,
        accepted: data.accepted.n,
        demo_samples: data.demos.n,
        rejected: data.rejected.n,
        losses,
        val_losses,
        kept_epoch,
        checkpoints: selection.as_ref().map(|(s, ..)| s.checkpoints.clone()).unwrap_or_default(),
        kl_to_reference,
        rejected_nll,
        seconds: started.elapsed().as_secs_f64(),
        select_seconds: selection.as_ref().map_or(0.0, |(s, ..)| s.seconds),
    })
}

/// The frozen reference (the parent) and the network trained, with their variables.
struct Nets {
    reference: Net,
    _reference_vs: nn::VarStore,
    net: Net,
    vs: nn::VarStore,
}

impl Nets {
    /// Both from the parent; with `init = scratch` the trained one gets fresh weights
    /// of the parent's shape.
    fn load(parent: &Path, meta: &PolicyMeta, config: &FineTuneConfig, device: Device) -> Result<Nets> {
        let mut ref_vs = nn::VarStore::new(device);
        let reference = Net::load(parent, meta, &mut ref_vs)?;
        ref_vs.freeze();
        let mut vs = nn::VarStore::new(device);
        let net = Net::load(parent, meta, &mut vs)?;
        if config.init == Init::Scratch {
            let Net::Built(built) = &net else {
                return Err(Error::Training(
                    "init = scratch needs a flywheel-built policy (MLP or ACT)".into(),
                ));
            };
            let mut fresh = nn::VarStore::new(device);
            let _ = Network::seeded(&fresh.root(), &built.arch(), config.seed as i64);
            fresh.freeze();
            vs.copy(&fresh).map_err(|e| Error::Training(format!("fresh weights: {e}")))?;
        }
        Ok(Nets { reference, _reference_vs: ref_vs, net, vs })
    }
}

/// A selector with the task and the execution its rollouts run.
type Selection<'a, 'b, 't> = (Selector, &'a mut (dyn Task + 't), &'b RolloutConfig);

/// The selection rollouts' selector with the task and execution they run, when
/// `select_trials > 0` (checked against the parent before any training).
fn selection<'a, 'b, 't>(
    config: &FineTuneConfig,
    select: Option<(&'a mut (dyn Task + 't), &'b RolloutConfig)>,
    reference: &Policy,
    out: &Path,
) -> Result<Option<Selection<'a, 'b, 't>>> {
    if config.select_trials == 0 {
        return Ok(None);
    }
    let Some((task, rollout)) = select else {
        return Err(Error::Training(format!(
            "select_trials = {}: selection rollouts need a task and an execution",
            config.select_trials
        )));
    };
    crate::rollout::check(&*task, reference, rollout)?;
    let rule: super::select::Rule = |_, outcomes| kept_over_parent(outcomes, REPLACE_Z);
    Ok(Some((Selector::new(out, config.select_trials, rule), task, rollout)))
}

/// A fine-tune's data, as samples on its device: the accepted rollouts, the
/// demonstrations, the rejected windows and the held-out trajectories, with the
/// objective's weights and the names the artifact records.
struct Data {
    device: Device,
    accepted: Split,
    demos: Split,
    rejected: Split,
    held_out: Split,
    /// Weight of the accepted NLL (1 - alpha weights the rejected one), of the KL, and
    /// the rejected NLL's cap.
    alpha: f64,
    beta: f64,
    cap: Option<f64>,
    /// The held-out episodes, accepted then demonstrations.
    validation: Vec<String>,
    /// The demonstrations trained on.
    demo_names: Vec<String>,
}

impl Data {
    fn prepare(
        episodes: &[(String, Episode)],
        demos: &[(String, Episode)],
        config: &FineTuneConfig,
        meta: &PolicyMeta,
    ) -> Result<Data> {
        for (name, episode) in episodes.iter().chain(demos) {
            check_episode(name, episode, &meta.task, meta.obs_dim, meta.act_dim)?;
        }
        let (accepted, rejected) = preference_data(episodes, &config.recipe)?;
        let (alpha, beta, window, cap) = match config.recipe {
            Recipe::Bc => (1.0, config.kl, 0, None),
            Recipe::Pmpo { alpha, beta, window, reject_cap, .. } => (alpha, beta, window, Some(reject_cap)),
        };
        let demos: Named = if config.data.uses_demos() && config.demo_share > 0.0 {
            demos
                .iter()
                .map(|(name, e)| Ok((name.clone(), trajectory_of(name, e)?)))
                .collect::<Result<_>>()?
        } else {
            Vec::new()
        };
        if accepted.is_empty() && rejected.is_empty() {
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
        let mut split_rng = Rng::new(derive_seed(config.seed, 2));
        let (accepted, val_accepted) = split_episodes(accepted, config.val_fraction, &mut split_rng);
        let (demos, val_demos) = split_episodes(demos, config.val_fraction, &mut split_rng);
        let held_out: Vec<Trajectory> =
            trajectories(&val_accepted).into_iter().chain(trajectories(&val_demos)).collect();

        // Flywheel's networks train on CUDA when libtorch sees a GPU; scripted modules
        // stay on the CPU they were loaded on. Artifacts are always saved for the CPU.
        let device = match meta.source {
            Source::Mlp { .. } | Source::Act { .. } => Device::cuda_if_available(),
            Source::Scripted | Source::Served { .. } => Device::Cpu,
        };
        let split = |t: &[Trajectory], keep: Option<(&[Rejected], u32)>| {
            let samples = match keep {
                None => chunk_samples(t, meta.chunk),
                Some((rejected, window)) => rejected_samples(rejected, window, meta.chunk),
            };
            to_split(&samples, &meta.obs_norm, &meta.act_norm).into_device(device)
        };
        let names = |items: &[(String, Trajectory)]| items.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
        Ok(Data {
            device,
            accepted: split(&trajectories(&accepted), None),
            demos: split(&trajectories(&demos), None),
            rejected: split(&[], Some((&rejected, window))),
            held_out: split(&held_out, None),
            alpha,
            beta,
            cap,
            validation: names(&val_accepted).into_iter().chain(names(&val_demos)).collect(),
            demo_names: names(&demos),
        })
    }
}

/// The sources of every batch and the batches in an epoch. Each batch takes
/// `demo_share` of its rows from the demonstrations (when there are any and there are
/// accepted rollouts to mix them with), the rest from the accepted rollouts, and as
/// many rejected rows. An epoch is a pass over the accepted rollouts (the other
/// sources cycle within it), else over the rejected ones, else over the demos: so that
/// with alpha = 1, beta = 0 and no demos the updates are exactly those of BC on the
/// successes.
fn batch_sources<'a>(data: &'a Data, config: &FineTuneConfig) -> (Vec<Rows<'a>>, usize) {
    let (ds, dd, df) = (&data.accepted, &data.demos, &data.rejected);
    let demo_rows = if dd.n > 0 {
        if ds.n > 0 {
            ((config.batch as f64 * config.demo_share).round() as usize).min(config.batch)
        } else {
            config.batch
        }
    } else {
        0
    };
    let mut sources: Vec<Rows<'_>> = Vec::new();
    for (i, (split, rows, sign, weight, cap)) in [
        (ds, config.batch - demo_rows, 1.0, data.alpha, None),
        (dd, demo_rows, 1.0, data.alpha, None),
        (df, config.batch, -1.0, 1.0 - data.alpha, data.cap),
    ]
    .into_iter()
    .enumerate()
    {
        if split.n > 0 && rows > 0 {
            let rng = Rng::new(derive_seed(config.seed, [0, 3, 1][i]));
            sources.push(Rows { split, rows, sign, weight, cap, order: (0..split.n as i64).collect(), rng });
        }
    }
    let lead = [ds, df, dd]
        .into_iter()
        .find_map(|split| sources.iter().find(|s| std::ptr::eq(s.split, split)))
        .expect("something to learn from");
    let batches_per_epoch = lead.split.n.div_ceil(lead.rows).max(1);
    (sources, batches_per_epoch)
}

/// Batch `b`'s objective: each source's signed, weighted (capped) NLL on its rows,
/// plus `beta` times the KL to the reference averaged over the sources.
fn batch_loss(
    net: &Net,
    ref_net: &Net,
    sources: &[Rows<'_>],
    b: usize,
    beta: f64,
    device: Device,
) -> Result<Tensor> {
    let mut loss = Tensor::zeros([], (Kind::Float, device));
    let mut kl_terms = Vec::new();
    for source in sources {
        let rows: Vec<i64> =
            (0..source.rows).map(|i| source.order[(b * source.rows + i) % source.split.n]).collect();
        let rows = Tensor::from_slice(&rows).to_device(device);
        let split = source.split;
        let obs = split.obs.index_select(0, &rows);
        let mask = split.mask.index_select(0, &rows);
        let out = net.forward(&obs)?;
        let nll = laplace_nll_capped(&out, &split.actions.index_select(0, &rows), &mask, source.cap);
        loss += nll * (source.sign * source.weight);
        if beta > 0.0 {
            let reference = tch::no_grad(|| ref_net.forward(&obs))?;
            kl_terms.push(laplace_kl(&reference, &out, &mask));
        }
    }
    if !kl_terms.is_empty() {
        let n = kl_terms.len() as f64;
        let kl = kl_terms.into_iter().fold(Tensor::zeros([], (Kind::Float, device)), |a, k| a + k) / n;
        loss += kl * beta;
    }
    Ok(loss)
}

/// Mean KL(reference || policy) over the non-empty `splits`.
fn kl_to_reference(ref_net: &Net, net: &Net, splits: &[&Split]) -> Result<f64> {
    let mut kls = Vec::new();
    for split in splits.iter().filter(|s| s.n > 0) {
        let (p, q) =
            tch::no_grad(|| Ok::<_, Error>((ref_net.forward(&split.obs)?, net.forward(&split.obs)?)))?;
        kls.push(laplace_kl(&p, &q, &split.mask).double_value(&[]));
    }
    Ok(kls.iter().sum::<f64>() / kls.len().max(1) as f64)
}

/// The trainable network behind either kind of policy.
enum Net {
    /// Built by flywheel (an MLP or ACT): weights from `weights.safetensors`, saved as a
    /// traced module. Its likelihood is the policy's own, ACT's at the latent's prior
    /// mean: the distribution the rollouts act with.
    Built(Network),
    /// Scripted in Python: the module holds its parameters and is saved as itself.
    Scripted(TrainableCModule),
}

impl Net {
    fn load(dir: &Path, meta: &PolicyMeta, vs: &mut nn::VarStore) -> Result<Net> {
        match &meta.source {
            Source::Mlp { .. } | Source::Act { .. } => {
                let arch = meta.arch().expect("a built source has an architecture");
                let net = Network::new(&vs.root(), &arch);
                let weights = dir.join(WEIGHTS_FILE);
                vs.load(&weights).map_err(|e| Error::Policy { path: weights, message: e.to_string() })?;
                Ok(Net::Built(net))
            }
            Source::Scripted => {
                let path = dir.join(MODULE_FILE);
                let mut module = TrainableCModule::load(&path, vs.root()).map_err(|e| Error::Policy {
                    path: path.clone(),
                    message: artifact::torch_message(&e),
                })?;
                module.set_train();
                Ok(Net::Scripted(module))
            }
            Source::Served { url } => Err(Error::Policy {
                path: dir.to_path_buf(),
                message: format!(
                    "a policy served at {url} cannot be fine-tuned here: flywheel trains only the policies it holds"
                ),
            }),
        }
    }

    fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        match self {
            Net::Built(net) => Ok(net.forward(obs)),
            Net::Scripted(module) => module
                .forward_ts(&[obs])
                .map_err(|e| Error::Training(format!("scripted policy forward: {e}"))),
        }
    }

    /// Writes `policy.pt` (and the weights of a built network) into `out`.
    fn save(&self, vs: &nn::VarStore, out: &Path) -> Result<()> {
        match self {
            Net::Built(net) => net.save(vs, out),
            Net::Scripted(module) => {
                let path = out.join(MODULE_FILE);
                module.save(&path).map_err(|e| Error::Policy { path, message: e.to_string() })
            }
        }
    }
}
