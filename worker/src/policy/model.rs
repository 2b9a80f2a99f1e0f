//! The policy network flywheel builds from scratch: an MLP from the normalised
//! observation to the Laplace location and log scale of an action chunk.

use std::path::Path;

use tch::nn::{self, Module};
use tch::{CModule, Device, Kind, Tensor};

use super::artifact::{MODULE_FILE, WEIGHTS_FILE};
use crate::{Error, Result};

/// Log scales are clamped to this range (scales from 1e-3 to 7 normalised units).
pub const LOG_SCALE_RANGE: (f64, f64) = (-7.0, 2.0);

#[derive(Debug)]
pub struct Mlp {
    net: nn::Sequential,
    chunk: i64,
    act_dim: i64,
}

impl Mlp {
    pub fn new(vs: &nn::Path<'_>, obs_dim: usize, hidden: &[usize], chunk: usize, act_dim: usize) -> Mlp {
        let mut net = nn::seq();
        let mut width = obs_dim as i64;
        for (i, &h) in hidden.iter().enumerate() {
            net = net
                .add(nn::linear(vs / format!("hidden{i}"), width, h as i64, Default::default()))
                .add_fn(|x| x.relu());
            width = h as i64;
        }
        let out = 2 * chunk as i64 * act_dim as i64;
        net = net.add(nn::linear(vs / "head", width, out, Default::default()));
        Mlp { net, chunk: chunk as i64, act_dim: act_dim as i64 }
    }

    /// `[B, obs_dim] -> [B, 2, chunk, act_dim]` (location, clamped log scale).
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let out = self.net.forward(obs).view([-1, 2, self.chunk, self.act_dim]);
        let loc = out.select(1, 0);
        let log_scale = out.select(1, 1).clamp(LOG_SCALE_RANGE.0, LOG_SCALE_RANGE.1);
        Tensor::stack(&[loc, log_scale], 1)
    }
}

impl Mlp {
    /// Writes the artifact's `policy.pt` (traced, for the CPU) and `weights.safetensors`
    /// into `out`. Moves `vs` to the CPU and freezes it.
    pub fn save(&self, vs: &mut nn::VarStore, obs_dim: usize, out: &Path) -> Result<()> {
        let save_err = |path: &Path, e: tch::TchError| Error::Policy {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        vs.set_device(Device::Cpu);
        vs.freeze();
        let example = Tensor::zeros([1, obs_dim as i64], (Kind::Float, Device::Cpu));
        let traced = CModule::create_by_tracing("FlywheelMlp", "forward", &[example], &mut |x| {
            vec![self.forward(&x[0])]
        })
        .map_err(|e| Error::Training(format!("tracing the policy: {e}")))?;
        let module_path = out.join(MODULE_FILE);
        traced.save(&module_path).map_err(|e| save_err(&module_path, e))?;
        let weights = out.join(WEIGHTS_FILE);
        vs.save(&weights).map_err(|e| save_err(&weights, e))
    }
}
