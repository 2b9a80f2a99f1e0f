//! The policy network flywheel builds from scratch: an MLP from the normalised
//! observation to the Laplace location and log scale of an action chunk.

use tch::Tensor;
use tch::nn::{self, Module};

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
