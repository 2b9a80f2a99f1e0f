//! The policy networks flywheel builds from scratch: an MLP from the normalised
//! observation to the Laplace location and log scale of an action chunk, or ACT
//! ([`super::act`]); [`Network`] is either, as training, fine-tuning and export see it.

use std::path::Path;

use tch::nn::{self, Module};
use tch::{CModule, Device, Kind, Tensor};

use flywheel_core::rng::Rng;

use super::act::{Act, ActShape, Noise};
use super::artifact::{MODULE_FILE, WEIGHTS_FILE};
use crate::{Error, Result};

/// Log scales of the legacy head are clamped to this range (scales from 1e-3 to 7
/// normalised units). Below the floor the clamp passes no gradient.
pub const LOG_SCALE_RANGE: (f64, f64) = (-7.0, 2.0);

/// How the head's second output becomes a log scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScaleHead {
    /// `clamp(raw, -7, 2)`: policies trained before the softplus head (their
    /// `policy.json` names no `min_scale`).
    Clamp,
    /// `log(softplus(raw) + min_scale)`: an additive floor that keeps the gradient
    /// everywhere, as robomimic's GMM head (`softplus + min_std`) and beta-NLL's
    /// variance head (`softplus + 1e-8`) do.
    Softplus { min_scale: f64 },
}

impl ScaleHead {
    pub fn of(min_scale: Option<f64>) -> ScaleHead {
        min_scale.map_or(ScaleHead::Clamp, |min_scale| ScaleHead::Softplus { min_scale })
    }
}

/// Everything that fixes an [`Mlp`]'s parameters and function.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpShape {
    pub obs_dim: usize,
    pub hidden: Vec<usize>,
    pub chunk: usize,
    pub act_dim: usize,
    pub head: ScaleHead,
}

#[derive(Debug)]
pub struct Mlp {
    net: nn::Sequential,
    shape: MlpShape,
}

/// libtorch's initialisers draw from its one process-wide generator, so two trainings
/// on two slots of one worker would interleave their draws, and a policy's bits would
/// depend on timing. Every [`Mlp`] is built holding this lock, and a seeded one is
/// seeded inside it.
static GLOBAL_GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs `build` holding [`GLOBAL_GENERATOR`], after seeding libtorch's generator when
/// `seed` is given.
fn with_generator<T>(seed: Option<i64>, build: impl FnOnce() -> T) -> T {
    let _generator = GLOBAL_GENERATOR.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some(seed) = seed {
        tch::manual_seed(seed);
    }
    build()
}

impl Mlp {
    fn build(vs: &nn::Path<'_>, shape: &MlpShape) -> Mlp {
        let mut net = nn::seq();
        let mut width = shape.obs_dim as i64;
        for (i, &h) in shape.hidden.iter().enumerate() {
            net = net
                .add(nn::linear(vs / format!("hidden{i}"), width, h as i64, Default::default()))
                .add_fn(|x| x.relu());
            width = h as i64;
        }
        let out = 2 * shape.chunk as i64 * shape.act_dim as i64;
        net = net.add(nn::linear(vs / "head", width, out, Default::default()));
        Mlp { net, shape: shape.clone() }
    }

    /// `[B, obs_dim] -> [B, 2, chunk, act_dim]` (location, log scale).
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let out = self.net.forward(obs).view([-1, 2, self.shape.chunk as i64, self.shape.act_dim as i64]);
        let loc = out.select(1, 0);
        let raw = out.select(1, 1);
        let log_scale = match self.shape.head {
            ScaleHead::Clamp => raw.clamp(LOG_SCALE_RANGE.0, LOG_SCALE_RANGE.1),
            ScaleHead::Softplus { min_scale } => (raw.softplus() + min_scale).log(),
        };
        Tensor::stack(&[loc, log_scale], 1)
    }
}

/// Everything that fixes a [`Network`]'s parameters and function.
#[derive(Debug, Clone, PartialEq)]
pub enum Arch {
    Mlp(MlpShape),
    Act(ActShape),
}

impl Arch {
    /// The name `flywheel bench` and progress lines give it.
    pub fn name(&self) -> &'static str {
        match self {
            Arch::Mlp(_) => "mlp",
            Arch::Act(_) => "act",
        }
    }

    /// Floats of the observation the network reads.
    pub fn obs_dim(&self) -> usize {
        match self {
            Arch::Mlp(shape) => shape.obs_dim,
            Arch::Act(shape) => shape.obs_dim,
        }
    }
}

/// A network flywheel builds, trains and exports.
#[derive(Debug)]
pub enum Network {
    Mlp(Mlp),
    /// Boxed: ACT holds many more layers than the MLP.
    Act(Box<Act>),
}

impl Network {
    /// Fresh weights seeded with `seed`: the same weights for the same seed and
    /// architecture, whatever else runs in the process.
    pub fn seeded(vs: &nn::Path<'_>, arch: &Arch, seed: i64) -> Network {
        with_generator(Some(seed), || Network::build(vs, arch))
    }

    /// A network whose weights are overwritten next (loaded, copied): its initial draws
    /// still take the lock, so as not to disturb a seeded one's.
    pub fn new(vs: &nn::Path<'_>, arch: &Arch) -> Network {
        with_generator(None, || Network::build(vs, arch))
    }

    fn build(vs: &nn::Path<'_>, arch: &Arch) -> Network {
        match arch {
            Arch::Mlp(shape) => Network::Mlp(Mlp::build(vs, shape)),
            Arch::Act(shape) => Network::Act(Box::new(Act::build(vs, shape))),
        }
    }

    pub fn arch(&self) -> Arch {
        match self {
            Network::Mlp(net) => Arch::Mlp(net.shape.clone()),
            Network::Act(net) => Arch::Act(net.shape().clone()),
        }
    }

    /// The policy: `[B, obs_dim] -> [B, 2, chunk, act_dim]` (location, log scale).
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        match self {
            Network::Mlp(net) => net.forward(obs),
            Network::Act(net) => net.forward(obs),
        }
    }

    /// Behaviour cloning's objective on a batch: the MLP's masked Laplace NLL, or ACT's
    /// CVAE objective with its training noise (dropout `dropout`, the latent's draw)
    /// from `rng`; the MLP draws nothing.
    pub fn objective(&self, obs: &Tensor, actions: &Tensor, mask: &Tensor, rng: &mut Rng) -> Tensor {
        match self {
            Network::Mlp(net) => super::train::laplace_nll(&net.forward(obs), actions, mask),
            Network::Act(net) => {
                let dropout = net.shape().sizes.dropout;
                net.objective(obs, actions, mask, &mut Noise { rng, dropout })
            }
        }
    }

    /// Writes the artifact's `policy.pt` (traced, for the CPU) and `weights.safetensors`
    /// into `out`, from the weights in `weights` (this network's store or one of the same
    /// architecture, such as its EMA), which stays as it is: the export is a CPU copy.
    pub fn save(&self, weights: &nn::VarStore, out: &Path) -> Result<()> {
        let save_err = |path: &Path, e: tch::TchError| Error::Policy {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let mut vs = nn::VarStore::new(Device::Cpu);
        let arch = self.arch();
        let copy = Network::new(&vs.root(), &arch);
        vs.copy(weights).map_err(|e| Error::Training(format!("copying the weights for export: {e}")))?;
        vs.freeze();
        let example = Tensor::zeros([1, arch.obs_dim() as i64], (Kind::Float, Device::Cpu));
        let name = match arch {
            Arch::Mlp(_) => "FlywheelMlp",
            Arch::Act(_) => "FlywheelAct",
        };
        let traced =
            CModule::create_by_tracing(name, "forward", &[example], &mut |x| vec![copy.forward(&x[0])])
                .map_err(|e| Error::Training(format!("tracing the policy: {e}")))?;
        let module_path = out.join(MODULE_FILE);
        traced.save(&module_path).map_err(|e| save_err(&module_path, e))?;
        let weights = out.join(WEIGHTS_FILE);
        vs.save(&weights).map_err(|e| save_err(&weights, e))
    }
}

/// A store's variables (sharing its storage), in name order: one fixed order for
/// every copy and average of them.
fn by_name(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

/// A deep copy of a store's weights, by name: to keep a checkpoint while training goes on.
#[derive(Debug)]
pub struct Snapshot(Vec<(String, Tensor)>);

impl Snapshot {
    pub fn of(vs: &nn::VarStore) -> Snapshot {
        Snapshot(by_name(vs).into_iter().map(|(name, t)| (name, t.detach().copy())).collect())
    }

    /// Writes the weights back into `vs` (the store they were taken from, or one with
    /// the same variables).
    pub fn restore(&self, vs: &nn::VarStore) -> Result<()> {
        let mut live = vs.variables();
        tch::no_grad(|| {
            for (name, weights) in &self.0 {
                let target = live
                    .get_mut(name)
                    .ok_or_else(|| Error::Training(format!("restoring weights: no variable {name}")))?;
                target.copy_(weights);
            }
            Ok(())
        })
    }
}

/// An exponential moving average of a store's weights (diffusion_policy's `EMAModel`
/// decay, [`flywheel_core::optim::ema_decay`]).
#[derive(Debug)]
pub struct Average {
    /// (average, live) pairs, in name order.
    pairs: Vec<(Tensor, Tensor)>,
    power: f64,
    max: f64,
}

impl Average {
    /// Averages `live`'s weights into `average`'s variables of the same names, which
    /// start as a copy of them.
    pub fn into_store(
        average: &mut nn::VarStore,
        live: &nn::VarStore,
        power: f64,
        max: f64,
    ) -> Result<Average> {
        average.copy(live).map_err(|e| Error::Training(format!("starting the average: {e}")))?;
        average.freeze();
        let averages = average.variables();
        let pairs =
            by_name(live).into_iter().map(|(name, live)| (averages[&name].shallow_clone(), live)).collect();
        Ok(Average { pairs, power, max })
    }

    /// Averages `live`'s weights into copies of their own.
    pub fn detached(live: &nn::VarStore, power: f64, max: f64) -> Average {
        let pairs = by_name(live).into_iter().map(|(_, live)| (live.detach().copy(), live)).collect();
        Average { pairs, power, max }
    }

    /// After optimiser step `step` (1-based).
    pub fn update(&mut self, step: u64) {
        let decay = flywheel_core::optim::ema_decay(step, self.power, self.max);
        tch::no_grad(|| {
            for (average, live) in &mut self.pairs {
                let mixed = &*average * decay + &*live * (1.0 - decay);
                average.copy_(&mixed);
            }
        });
    }

    /// Exchanges the averaged and the live weights: the live store then holds the
    /// average, until the next swap.
    pub fn swap(&mut self) {
        tch::no_grad(|| {
            for (average, live) in &mut self.pairs {
                let kept = live.detach().copy();
                live.copy_(average);
                average.copy_(&kept);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::Policy;

    /// The policy the main job starts from (`experiments/policies/peg-slot-bc`) keeps
    /// its weights beside its traced module (written by
    /// `scripts/weights_from_module.py`): rounds fine-tune from them, so the network
    /// built from them must be the module, bit for bit.
    #[test]
    fn shipped_weights_are_the_module() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/policies/peg-slot-bc");
        let policy = Policy::load(&dir).unwrap();
        let arch = policy.meta.arch().expect("a flywheel-built policy");
        assert!(matches!(arch, Arch::Mlp(_)), "{arch:?}");
        let mut vs = nn::VarStore::new(Device::Cpu);
        let net = Network::new(&vs.root(), &arch);
        vs.load(dir.join(WEIGHTS_FILE)).unwrap();
        tch::manual_seed(7);
        let obs = Tensor::randn([64, arch.obs_dim() as i64], (Kind::Float, Device::Cpu)) * 2.0;
        let built = tch::no_grad(|| net.forward(&obs));
        let traced = policy.forward(&obs).unwrap();
        assert_eq!(built.size(), traced.size());
        assert!(built.equal(&traced), "max difference {}", (&built - &traced).abs().max().double_value(&[]));
    }
}
