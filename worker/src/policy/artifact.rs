//! Policy artifacts on disk, their content hash, and the runtime that queries them.

use std::path::{Path, PathBuf};

use flywheel_core::dataset::Normalizer;
use flywheel_core::rng::Rng;
use serde::{Deserialize, Serialize};
use tch::{CModule, Device, Kind, Tensor};

use crate::remote::served::Served;
use crate::task::TaskSpec;
use crate::{Error, Result};

pub const MODULE_FILE: &str = "policy.pt";
pub const META_FILE: &str = "policy.json";
pub const WEIGHTS_FILE: &str = "weights.safetensors";

/// Where a policy's trainable weights live.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Source {
    /// Built by flywheel: an [`super::Mlp`] with these hidden widths, weights in
    /// `weights.safetensors`. `min_scale`: the softplus head's scale floor; absent in
    /// policies trained before it, whose head clamps the log scale.
    Mlp {
        hidden: Vec<usize>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        min_scale: Option<f64>,
    },
    /// Built by flywheel: an [`super::act::Act`] of these sizes with the softplus head's
    /// scale floor `min_scale`, weights in `weights.safetensors`.
    Act { act: flywheel_core::job::ActConfig, min_scale: f64 },
    /// A module scripted in Python (`torch.jit.script`): it holds its own parameters.
    Scripted,
    /// Served over the policy service at `url` ([`crate::remote::served`]): nothing on disk.
    Served { url: String },
}

/// `policy.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyMeta {
    pub task: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub chunk: usize,
    pub obs_norm: Normalizer,
    pub act_norm: Normalizer,
    pub source: Source,
    /// Id of the policy this one was fine-tuned from.
    pub parent: Option<String>,
    /// The training recipe and its parameters, as JSON.
    pub recipe: serde_json::Value,
    /// The episodes it was trained on (file names; held-out ones are in the recipe).
    pub data: Vec<String>,
}

impl PolicyMeta {
    /// The network of a flywheel-built policy; `None` for a scripted or served one.
    pub fn arch(&self) -> Option<super::model::Arch> {
        use super::model::Arch;
        match &self.source {
            Source::Mlp { hidden, min_scale } => Some(Arch::Mlp(super::model::MlpShape {
                obs_dim: self.obs_dim,
                hidden: hidden.clone(),
                chunk: self.chunk,
                act_dim: self.act_dim,
                head: super::model::ScaleHead::of(*min_scale),
            })),
            Source::Act { act, min_scale } => Some(Arch::Act(super::act::ActShape {
                obs_dim: self.obs_dim,
                act_dim: self.act_dim,
                chunk: self.chunk,
                sizes: act.clone(),
                min_scale: *min_scale,
            })),
            Source::Scripted | Source::Served { .. } => None,
        }
    }
}

/// One query's result, in action units: `chunk * act_dim` values each, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    pub loc: Vec<f64>,
    pub scale: Vec<f64>,
}

impl Prediction {
    /// Draws a chunk from the Laplace distribution (inverse CDF with `rng`).
    pub fn sample(&self, rng: &mut Rng) -> Vec<f64> {
        self.loc
            .iter()
            .zip(&self.scale)
            .map(|(&mu, &b)| {
                let u = rng.next_f64() - 0.5;
                mu - b * u.signum() * (1.0 - 2.0 * u.abs()).ln()
            })
            .collect()
    }
}

impl Prediction {
    /// Draws a chunk whose actions share one standard Laplace draw per action
    /// coordinate: `loc[t][d] + scale[t][d] z[d]`. Each entry has the same Laplace
    /// marginal as in [`Prediction::sample`], but the chunk is a smooth trajectory
    /// instead of white noise around the location.
    pub fn sample_coherent(&self, act_dim: usize, rng: &mut Rng) -> Vec<f64> {
        let z: Vec<f64> = (0..act_dim)
            .map(|_| {
                let u = rng.next_f64() - 0.5;
                -u.signum() * (1.0 - 2.0 * u.abs()).ln()
            })
            .collect();
        self.loc.iter().zip(&self.scale).enumerate().map(|(i, (&mu, &b))| mu + b * z[i % act_dim]).collect()
    }
}

/// A camera image passed to a policy that sees: row-major RGB, 8 bits a channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraImage {
    pub camera: String,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// A loaded policy, ready for queries: a TorchScript module in this process, or a
/// connection to a policy server.
#[derive(Debug)]
pub struct Policy {
    pub meta: PolicyMeta,
    backend: Backend,
    id: String,
    /// The artifact directory, or the server's URL (what errors name).
    dir: PathBuf,
}

#[derive(Debug)]
enum Backend {
    /// `distribution`: whether the module returns a Laplace scale with its actions
    /// (`[B, 2, chunk, act_dim]`) or actions only (`[B, chunk, act_dim]`).
    Module {
        module: CModule,
        distribution: bool,
    },
    Served(Served),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io { path: path.to_path_buf(), source }
}

fn policy_err(path: &Path, message: impl std::fmt::Display) -> Error {
    Error::Policy { path: path.to_path_buf(), message: message.to_string() }
}

/// libtorch's error without the C++ backtrace it appends (some 20 lines of frames):
/// its first line says what went wrong.
pub(crate) fn torch_message(e: &tch::TchError) -> String {
    let text = e.to_string();
    text.lines().next().unwrap_or_default().trim_end().to_owned()
}

impl Policy {
    /// Loads the artifact in `dir` and checks its module against its metadata.
    pub fn load(dir: &Path) -> Result<Policy> {
        let meta_path = dir.join(META_FILE);
        let meta_text = std::fs::read_to_string(&meta_path).map_err(io_err(&meta_path))?;
        let meta: PolicyMeta = serde_json::from_str(&meta_text).map_err(|e| policy_err(&meta_path, e))?;
        if meta.obs_norm.dim() != meta.obs_dim || meta.act_norm.dim() != meta.act_dim {
            return Err(policy_err(
                &meta_path,
                format!(
                    "normalisers have {} and {} dimensions, expected obs_dim {} and act_dim {}",
                    meta.obs_norm.dim(),
                    meta.act_norm.dim(),
                    meta.obs_dim,
                    meta.act_dim
                ),
            ));
        }
        let module_path = dir.join(MODULE_FILE);
        let mut module =
            CModule::load(&module_path).map_err(|e| policy_err(&module_path, torch_message(&e)))?;
        module.set_eval();
        let id = artifact_id(dir)?;
        let out = forward_module(
            &module,
            &module_path,
            &Tensor::zeros([1, meta.obs_dim as i64], (Kind::Float, Device::Cpu)),
        )?;
        let (chunk, act) = (meta.chunk as i64, meta.act_dim as i64);
        let distribution = match out.size().as_slice() {
            [1, 2, c, a] if (*c, *a) == (chunk, act) => true,
            [1, c, a] if (*c, *a) == (chunk, act) => false,
            other => {
                return Err(policy_err(
                    &module_path,
                    format!(
                        "forward gives shape {other:?}; the contract (policy.json) says [1, 2, {chunk}, {act}] (Laplace \
                         location and log scale) or [1, {chunk}, {act}] (actions only)"
                    ),
                ));
            }
        };
        Ok(Policy { meta, backend: Backend::Module { module, distribution }, id, dir: dir.to_path_buf() })
    }

    /// The policy a server serves (see [`Served`]). Its id is the one the server's
    /// `Describe` gave. It takes and returns the task's units, so its observation
    /// normaliser is the identity; its action normaliser is the server's when it gave
    /// one (RND reads it), else the identity.
    pub fn served(served: Served) -> Policy {
        let d = served.description().clone();
        let identity = |n: usize| Normalizer { mean: vec![0.0; n], std: vec![1.0; n] };
        let url = served.url().to_owned();
        let meta = PolicyMeta {
            task: d.task.clone(),
            obs_dim: d.state_dim,
            act_dim: d.action_dim,
            chunk: d.chunk,
            obs_norm: identity(d.state_dim),
            act_norm: match &d.action_norm {
                Some((mean, std)) => Normalizer { mean: mean.clone(), std: std.clone() },
                None => identity(d.action_dim),
            },
            source: Source::Served { url: url.clone() },
            parent: None,
            recipe: serde_json::json!({ "served": { "url": url, "id": d.id } }),
            data: vec![],
        };
        Policy { meta, id: d.id, dir: PathBuf::from(url), backend: Backend::Served(served) }
    }

    /// The artifact's content hash (hex SHA-256), or the id a server gave.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The cameras the policy wants with each observation (name, width, height): none
    /// for a module, whatever its server asked for a served policy.
    pub fn cameras(&self) -> &[(String, u32, u32)] {
        match &self.backend {
            Backend::Module { .. } => &[],
            Backend::Served(served) => &served.description().cameras,
        }
    }

    /// Whether each prediction comes with a Laplace scale (a served policy may return
    /// actions only).
    pub fn has_distribution(&self) -> bool {
        match &self.backend {
            Backend::Module { distribution, .. } => *distribution,
            Backend::Served(served) => served.description().distribution,
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Refuses a task whose observation or action size differs from the policy's.
    pub fn check_task(&self, spec: &TaskSpec) -> Result<()> {
        let (m, s) = (&self.meta, spec);
        if m.task != s.name || m.obs_dim != s.obs_dim || m.act_dim != s.act_dim {
            return Err(Error::PolicyMismatch {
                path: self.dir.clone(),
                policy: format!("{} obs [{}] -> action [{}]", m.task, m.obs_dim, m.act_dim),
                task: format!("{} obs [{}] -> action [{}]", s.name, s.obs_dim, s.act_dim),
            });
        }
        Ok(())
    }

    /// The module's raw output for normalised observations `[B, obs_dim]`.
    pub(crate) fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        match &self.backend {
            Backend::Module { module, .. } => forward_module(module, &self.dir.join(MODULE_FILE), obs),
            Backend::Served(_) => Err(policy_err(&self.dir, "a served policy has no module in this process")),
        }
    }

    /// Queries the policy for one observation (raw units in, action units out).
    pub fn predict(&self, obs: &[f64]) -> Result<Prediction> {
        self.predict_seeing(obs, Vec::new())
    }

    /// [`Policy::predict`] with the images of [`Policy::cameras`], in that order.
    pub fn predict_seeing(&self, obs: &[f64], images: Vec<CameraImage>) -> Result<Prediction> {
        if let Backend::Served(served) = &self.backend {
            return served.infer(obs, images).map_err(|message| Error::Served { message });
        }
        let mut normalized = vec![0f32; self.meta.obs_dim];
        self.meta.obs_norm.normalize(obs, &mut normalized);
        let input = Tensor::from_slice(&normalized).view([1, self.meta.obs_dim as i64]);
        let out = self.forward(&input)?;
        let flat: Vec<f32> = Vec::try_from(out.flatten(0, -1)).map_err(|e| policy_err(&self.dir, e))?;
        let n = self.meta.chunk * self.meta.act_dim;
        let (loc_n, log_scale) = flat.split_at(n);
        // An actions-only module's chunk has no scale: zeros, which sample to the
        // location (the strategies that need a distribution refuse it beforehand).
        let log_scale: &[f32] = if self.has_distribution() { log_scale } else { &[] };
        let mut loc = vec![0.0; n];
        let d = self.meta.act_dim;
        for (row, out) in loc_n.chunks(d).zip(loc.chunks_mut(d)) {
            self.meta.act_norm.denormalize(row, out);
        }
        let scale = match log_scale {
            [] => vec![0.0; n],
            _ => log_scale
                .iter()
                .enumerate()
                .map(|(i, &ls)| f64::from(ls).exp() * self.meta.act_norm.std[i % d])
                .collect(),
        };
        Ok(Prediction { loc, scale })
    }
}

/// `module`'s output for `obs` (loaded from `path`, which errors name), without gradients.
fn forward_module(module: &CModule, path: &Path, obs: &Tensor) -> Result<Tensor> {
    tch::no_grad(|| module.forward_ts(&[obs])).map_err(|e| policy_err(path, e))
}

/// The files that make up the artifact in `dir`, in hashing order.
fn artifact_files(dir: &Path) -> Vec<PathBuf> {
    let mut files = vec![dir.join(META_FILE), dir.join(MODULE_FILE)];
    let weights = dir.join(WEIGHTS_FILE);
    if weights.is_file() {
        files.push(weights);
    }
    files
}

/// The artifact in `dir` as one bundle (see `flywheel_core::bundle`): what is
/// uploaded to a coordinator, and what its id hashes.
pub fn bundle(dir: &Path) -> Result<Vec<u8>> {
    let mut files = Vec::new();
    for file in artifact_files(dir) {
        let bytes = std::fs::read(&file).map_err(io_err(&file))?;
        let name = file.file_name().expect("artifact files have names").to_string_lossy().into_owned();
        files.push((name, bytes));
    }
    flywheel_core::bundle::pack(&files).map_err(|e| policy_err(dir, e))
}

/// Writes a policy bundle's files into `dir` (created if missing).
pub fn unbundle(bytes: &[u8], dir: &Path) -> Result<()> {
    let files = flywheel_core::bundle::unpack(bytes).map_err(|e| policy_err(dir, e))?;
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    for (name, data) in files {
        let path = dir.join(name);
        std::fs::write(&path, data).map_err(io_err(&path))?;
    }
    Ok(())
}

/// Unpacks the policy bundle `bytes`, whose hash is `hash`, into
/// `cache/policies/HASH` unless a policy is there already; returns that directory. The
/// files land in a `.partial` sibling first and are renamed into place, so a crash
/// never leaves half a policy under its hash.
pub fn cache_bundle(bytes: &[u8], hash: &str, cache: &Path) -> Result<PathBuf> {
    let dir = cache.join("policies").join(hash);
    if dir.join(META_FILE).is_file() {
        return Ok(dir);
    }
    let tmp = cache.join("policies").join(format!("{hash}.partial"));
    let _ = std::fs::remove_dir_all(&tmp);
    unbundle(bytes, &tmp)?;
    std::fs::rename(&tmp, &dir)
        .or_else(|e| if dir.is_dir() { Ok(()) } else { Err(e) })
        .map_err(io_err(&dir))?;
    Ok(dir)
}

/// The artifact directory that `path` names: `path` itself when it is a directory (from
/// `flywheel train`), else the policy bundle it holds (a run's artifact, as
/// `DATA_DIR/artifacts/HASH` stores it) unpacked into `cache` by [`cache_bundle`].
pub fn artifact_dir(path: &Path, cache: &Path) -> Result<PathBuf> {
    if path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let files = flywheel_core::bundle::unpack(&bytes)
        .map_err(|e| policy_err(path, format!("neither an artifact directory nor a policy bundle ({e})")))?;
    if !files.iter().any(|(name, _)| name == META_FILE) {
        return Err(policy_err(path, format!("a bundle without {META_FILE}: not a policy")));
    }
    cache_bundle(&bytes, &flywheel_core::bundle::sha256_hex(&bytes), cache)
}

/// The content hash of the artifact in `dir`: the SHA-256 of its bundle.
pub fn artifact_id(dir: &Path) -> Result<String> {
    Ok(flywheel_core::bundle::sha256_hex(&bundle(dir)?))
}

/// Writes `policy.json` for an artifact whose module (and weights) are already in `dir`.
pub fn write_meta(dir: &Path, meta: &PolicyMeta) -> Result<()> {
    let path = dir.join(META_FILE);
    let text = serde_json::to_string_pretty(meta).map_err(|e| policy_err(&path, e))?;
    std::fs::write(&path, text + "\n").map_err(io_err(&path))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two actions of two coordinates: a coherent sample moves every action of a
    /// coordinate by the same number of scales; zero scale gives the location.
    #[test]
    fn coherent_samples_share_one_draw_per_coordinate() {
        let p = Prediction { loc: vec![1.0, 2.0, 3.0, 4.0], scale: vec![0.1, 0.0, 0.2, 0.0] };
        let mut rng = Rng::new(5);
        for _ in 0..20 {
            let s = p.sample_coherent(2, &mut rng);
            assert_eq!((s[1], s[3]), (2.0, 4.0));
            let (z0, z1) = ((s[0] - 1.0) / 0.1, (s[2] - 3.0) / 0.2);
            assert!((z0 - z1).abs() < 1e-9, "{z0} vs {z1}");
        }
        // The independent sampler draws each entry on its own.
        let s = p.sample(&mut Rng::new(5));
        assert!(((s[0] - 1.0) / 0.1 - (s[2] - 3.0) / 0.2).abs() > 1e-6);
    }
}
