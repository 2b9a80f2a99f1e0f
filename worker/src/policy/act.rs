//! ACT (Zhao et al. 2023, "Learning Fine-Grained Bimanual Manipulation with Low-Cost
//! Hardware"), state-only, with flywheel's Laplace head: the network `model = "act"`
//! trains.
//!
//! As in `tonyzhaozh/act` (`detr/models/detr_vae.py`) and LeRobot's `ACTPolicy`
//! (`policies/act/modeling_act.py`):
//! - **CVAE encoder** (training only): a transformer encoder over `[CLS, observation,
//!   action chunk]` with fixed sinusoidal positions and the chunk's padded steps masked
//!   out of attention; the CLS output gives the mean and log variance of a latent `z`
//!   of `latent` floats, sampled by reparameterisation.
//! - **Encoder**: a transformer encoder over two tokens, the projected latent and the
//!   projected observation, with learned positions added to queries and keys at every
//!   layer (DETR's convention).
//! - **Decoder**: `chunk` learned queries (zeros plus learned positions) attending to
//!   themselves and to the encoder's output, then a final layer norm. Layers are
//!   post-norm with ReLU feed-forward blocks, as LeRobot's defaults.
//! - **At inference the latent is the prior's mean**, `z = 0`, so the policy is
//!   deterministic and its traced module is an ordinary flywheel policy:
//!   `[B, obs_dim] -> [B, 2, chunk, act_dim]`.
//!
//! The one change is the head: each query outputs a Laplace location and a log scale
//! (`log(softplus(raw) + min_scale)`, as the MLP's), so that PIP, RND, sampling, the
//! variance columns and the fine-tunes' likelihoods work on ACT policies too. The
//! objective keeps ACT's: the location is trained by ACT's L1 loss (the Laplace NLL at
//! a fixed scale), the scale by the Laplace NLL with the location held fixed (beta-NLL
//! with beta = 1: the location's gradient is the L1's whatever the scale), plus
//! `kl_weight` times the KL of the latent's posterior to `N(0, I)`.
//!
//! Training noise (the latent's draw, dropout) comes from flywheel's [`Rng`], never from
//! libtorch's process-wide generator, so that a training's bits depend only on its seed.

use flywheel_core::job::ActConfig;
use flywheel_core::rng::Rng;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// Everything that fixes an [`Act`]'s parameters and function.
#[derive(Debug, Clone, PartialEq)]
pub struct ActShape {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub chunk: usize,
    pub sizes: ActConfig,
    pub min_scale: f64,
}

/// The randomness of one training step: dropout masks and the latent's draw.
#[derive(Debug)]
pub struct Noise<'a> {
    pub rng: &'a mut Rng,
    pub dropout: f64,
}

impl Noise<'_> {
    /// Inverted dropout: each element kept with probability `1 - p` and scaled by
    /// `1 / (1 - p)`.
    fn drop(&mut self, x: &Tensor) -> Tensor {
        if self.dropout <= 0.0 {
            return x.shallow_clone();
        }
        let keep = 1.0 - self.dropout;
        let scale = (1.0 / keep) as f32;
        let n = x.numel();
        let mask: Vec<f32> = (0..n).map(|_| if self.rng.next_f64() < keep { scale } else { 0.0 }).collect();
        x * Tensor::from_slice(&mask).view(x.size().as_slice()).to_device(x.device())
    }

    /// Standard normal draws of `shape`.
    fn normal(&mut self, shape: [i64; 2], device: Device) -> Tensor {
        let n = (shape[0] * shape[1]) as usize;
        let draws: Vec<f32> = (0..n).map(|_| self.rng.normal() as f32).collect();
        Tensor::from_slice(&draws).view(shape).to_device(device)
    }
}

/// Applies dropout when training (`noise` given), nothing at inference.
fn drop(x: Tensor, noise: &mut Option<&mut Noise<'_>>) -> Tensor {
    match noise {
        Some(noise) => noise.drop(&x),
        None => x,
    }
}

/// Xavier-uniform weights (LeRobot's `_reset_parameters` for the transformer), biases
/// as given.
fn xavier(p: nn::Path<'_>, fan_in: i64, fan_out: i64, zero_bias: bool) -> nn::Linear {
    let bound = (6.0 / (fan_in + fan_out) as f64).sqrt();
    let mut config =
        nn::LinearConfig { ws_init: nn::Init::Uniform { lo: -bound, up: bound }, ..Default::default() };
    if zero_bias {
        config.bs_init = Some(nn::Init::Const(0.0));
    }
    nn::linear(p, fan_in, fan_out, config)
}

/// Multi-head attention (PyTorch's `nn.MultiheadAttention`: projections with biases,
/// softmax of scaled dot products, dropout on the attention weights).
#[derive(Debug)]
struct Attention {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    out: nn::Linear,
    heads: i64,
    d: i64,
}

impl Attention {
    fn new(p: &nn::Path<'_>, d: i64, heads: i64) -> Attention {
        Attention {
            q: xavier(p / "q", d, d, true),
            k: xavier(p / "k", d, d, true),
            v: xavier(p / "v", d, d, true),
            out: xavier(p / "out", d, d, true),
            heads,
            d,
        }
    }

    /// `query [B, Lq, d]`, `key` and `value [B, Lk, d]`; `pad [B, Lk]` (true: ignored).
    fn forward(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        pad: Option<&Tensor>,
        noise: &mut Option<&mut Noise<'_>>,
    ) -> Tensor {
        let (h, dh) = (self.heads, self.d / self.heads);
        let split = |x: Tensor| {
            let l = x.size()[1];
            x.view([-1, l, h, dh]).transpose(1, 2)
        };
        let q = split(self.q.forward(query));
        let k = split(self.k.forward(key));
        let v = split(self.v.forward(value));
        let mut scores = q.matmul(&k.transpose(-2, -1)) * (1.0 / (dh as f64).sqrt());
        if let Some(pad) = pad {
            scores = scores.masked_fill(&pad.unsqueeze(1).unsqueeze(1), f64::NEG_INFINITY);
        }
        let weights = drop(scores.softmax(-1, Kind::Float), noise);
        let lq = query.size()[1];
        let mixed = weights.matmul(&v).transpose(1, 2).contiguous().view([-1, lq, self.d]);
        self.out.forward(&mixed)
    }
}

/// `linear2(dropout(relu(linear1(x))))`.
#[derive(Debug)]
struct FeedForward {
    up: nn::Linear,
    down: nn::Linear,
}

impl FeedForward {
    fn new(p: &nn::Path<'_>, d: i64, ff: i64) -> FeedForward {
        FeedForward { up: xavier(p / "up", d, ff, false), down: xavier(p / "down", ff, d, false) }
    }

    fn forward(&self, x: &Tensor, noise: &mut Option<&mut Noise<'_>>) -> Tensor {
        self.down.forward(&drop(self.up.forward(x).relu(), noise))
    }
}

fn norm(p: nn::Path<'_>, d: i64) -> nn::LayerNorm {
    nn::layer_norm(p, vec![d], Default::default())
}

#[derive(Debug)]
struct EncoderLayer {
    attention: Attention,
    ff: FeedForward,
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
}

impl EncoderLayer {
    fn new(p: &nn::Path<'_>, d: i64, heads: i64, ff: i64) -> EncoderLayer {
        EncoderLayer {
            attention: Attention::new(&(p / "attention"), d, heads),
            ff: FeedForward::new(&(p / "ff"), d, ff),
            norm1: norm(p / "norm1", d),
            norm2: norm(p / "norm2", d),
        }
    }

    /// `x [B, L, d]` with positions `pos [1, L, d]` added to queries and keys.
    fn forward(
        &self,
        x: &Tensor,
        pos: &Tensor,
        pad: Option<&Tensor>,
        noise: &mut Option<&mut Noise<'_>>,
    ) -> Tensor {
        let qk = x + pos;
        let attended = self.attention.forward(&qk, &qk, x, pad, noise);
        let x = self.norm1.forward(&(x + drop(attended, noise)));
        let fed = self.ff.forward(&x, noise);
        self.norm2.forward(&(&x + drop(fed, noise)))
    }
}

#[derive(Debug)]
struct DecoderLayer {
    attention: Attention,
    cross: Attention,
    ff: FeedForward,
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
    norm3: nn::LayerNorm,
}

impl DecoderLayer {
    fn new(p: &nn::Path<'_>, d: i64, heads: i64, ff: i64) -> DecoderLayer {
        DecoderLayer {
            attention: Attention::new(&(p / "attention"), d, heads),
            cross: Attention::new(&(p / "cross"), d, heads),
            ff: FeedForward::new(&(p / "ff"), d, ff),
            norm1: norm(p / "norm1", d),
            norm2: norm(p / "norm2", d),
            norm3: norm(p / "norm3", d),
        }
    }

    fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        query_pos: &Tensor,
        memory_pos: &Tensor,
        noise: &mut Option<&mut Noise<'_>>,
    ) -> Tensor {
        let qk = x + query_pos;
        let attended = self.attention.forward(&qk, &qk, x, None, noise);
        let x = self.norm1.forward(&(x + drop(attended, noise)));
        let crossed = self.cross.forward(&(&x + query_pos), &(memory + memory_pos), memory, None, noise);
        let x = self.norm2.forward(&(&x + drop(crossed, noise)));
        let fed = self.ff.forward(&x, noise);
        self.norm3.forward(&(&x + drop(fed, noise)))
    }
}

/// The fixed sinusoidal table `[n, d]` of the CVAE encoder's positions
/// (`create_sinusoidal_pos_embedding` in LeRobot, `get_sinusoid_encoding_table` in ACT).
fn sinusoids(n: usize, d: usize) -> Tensor {
    let mut table = vec![0f32; n * d];
    for pos in 0..n {
        for j in 0..d {
            let angle = pos as f64 / 10000f64.powf(2.0 * (j / 2) as f64 / d as f64);
            table[pos * d + j] = if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32;
        }
    }
    Tensor::from_slice(&table).view([n as i64, d as i64])
}

/// ACT with a Laplace head (see the module docs).
#[derive(Debug)]
pub struct Act {
    shape: ActShape,
    // The CVAE encoder.
    vae_cls: Tensor,
    vae_obs: nn::Linear,
    vae_action: nn::Linear,
    vae_layers: Vec<EncoderLayer>,
    vae_out: nn::Linear,
    vae_pos: Tensor,
    // The encoder.
    latent_in: nn::Linear,
    obs_in: nn::Linear,
    enc_pos: Tensor,
    enc_layers: Vec<EncoderLayer>,
    // The decoder.
    query_pos: Tensor,
    dec_layers: Vec<DecoderLayer>,
    dec_norm: nn::LayerNorm,
    head: nn::Linear,
}

impl Act {
    /// The network with fresh weights drawn from libtorch's generator; callers hold
    /// [`super::model`]'s generator lock.
    pub(crate) fn build(vs: &nn::Path<'_>, shape: &ActShape) -> Act {
        let s = &shape.sizes;
        let (d, heads, ff) = (i64::from(s.d_model), i64::from(s.heads), i64::from(s.ff));
        let (obs, act, chunk) = (shape.obs_dim as i64, shape.act_dim as i64, shape.chunk as i64);
        let latent = i64::from(s.latent);
        let embedding = nn::Init::Randn { mean: 0.0, stdev: 1.0 };
        let vae = vs / "vae";
        let encoder = vs / "encoder";
        let decoder = vs / "decoder";
        let layers = |p: &nn::Path<'_>, n: u32| -> Vec<EncoderLayer> {
            (0..n).map(|i| EncoderLayer::new(&(p / format!("layer{i}")), d, heads, ff)).collect()
        };
        Act {
            vae_cls: vae.var("cls", &[1, d], embedding),
            vae_obs: nn::linear(&vae / "obs", obs, d, Default::default()),
            vae_action: nn::linear(&vae / "action", act, d, Default::default()),
            vae_layers: layers(&vae, s.vae_layers),
            vae_out: nn::linear(&vae / "out", d, 2 * latent, Default::default()),
            vae_pos: sinusoids(shape.chunk + 2, d as usize).to_device(vs.device()),
            latent_in: nn::linear(&encoder / "latent", latent, d, Default::default()),
            obs_in: nn::linear(&encoder / "obs", obs, d, Default::default()),
            enc_pos: encoder.var("pos", &[2, d], embedding),
            enc_layers: layers(&encoder, s.enc_layers),
            query_pos: decoder.var("pos", &[chunk, d], embedding),
            dec_layers: (0..s.dec_layers)
                .map(|i| DecoderLayer::new(&(&decoder / format!("layer{i}")), d, heads, ff))
                .collect(),
            dec_norm: norm(&decoder / "norm", d),
            head: nn::linear(vs / "head", d, 2 * act, Default::default()),
            shape: shape.clone(),
        }
    }

    pub fn shape(&self) -> &ActShape {
        &self.shape
    }

    /// The policy: `[B, obs_dim] -> [B, 2, chunk, act_dim]` with the latent at the
    /// prior's mean. Every shape it builds follows `obs`'s batch, so the traced module
    /// answers any batch.
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let latent = i64::from(self.shape.sizes.latent);
        let z = obs.narrow(1, 0, 1).zeros_like().expand([-1, latent], false);
        self.decode(&z, obs, &mut None)
    }

    /// The head's output for latent `z [B, latent]`.
    fn decode(&self, z: &Tensor, obs: &Tensor, noise: &mut Option<&mut Noise<'_>>) -> Tensor {
        let tokens = Tensor::stack(&[self.latent_in.forward(z), self.obs_in.forward(obs)], 1);
        let enc_pos = self.enc_pos.unsqueeze(0);
        let mut memory = tokens;
        for layer in &self.enc_layers {
            memory = layer.forward(&memory, &enc_pos, None, noise);
        }
        let query_pos = self.query_pos.unsqueeze(0);
        let d = i64::from(self.shape.sizes.d_model);
        let mut x = memory.narrow(1, 0, 1).zeros_like().expand([-1, self.shape.chunk as i64, d], false);
        for layer in &self.dec_layers {
            x = layer.forward(&x, &memory, &query_pos, &enc_pos, noise);
        }
        let out = self.head.forward(&self.dec_norm.forward(&x));
        let act = self.shape.act_dim as i64;
        let loc = out.narrow(2, 0, act);
        let log_scale = (out.narrow(2, act, act).softplus() + self.shape.min_scale).log();
        Tensor::stack(&[loc, log_scale], 1)
    }

    /// The CVAE posterior's mean and log variance `[B, latent]` each, from the
    /// observation and the chunk `actions [B, chunk, act]` with `mask [B, chunk]`
    /// (0: a padded step, which attention ignores).
    fn posterior(
        &self,
        obs: &Tensor,
        actions: &Tensor,
        mask: &Tensor,
        noise: &mut Option<&mut Noise<'_>>,
    ) -> (Tensor, Tensor) {
        let b = obs.size()[0];
        let d = i64::from(self.shape.sizes.d_model);
        let cls = self.vae_cls.unsqueeze(0).expand([b, 1, d], false);
        let obs_token = self.vae_obs.forward(obs).unsqueeze(1);
        let x = Tensor::cat(&[cls, obs_token, self.vae_action.forward(actions)], 1);
        let pad = Tensor::cat(&[Tensor::zeros([b, 2], (Kind::Bool, obs.device())), mask.eq(0.0)], 1);
        let pos = self.vae_pos.unsqueeze(0);
        let mut x = x;
        for layer in &self.vae_layers {
            x = layer.forward(&x, &pos, Some(&pad), noise);
        }
        let stats = self.vae_out.forward(&x.select(1, 0));
        let latent = i64::from(self.shape.sizes.latent);
        (stats.narrow(1, 0, latent), stats.narrow(1, latent, latent))
    }

    /// ACT's training objective on a batch (see the module docs): the location's L1 and
    /// the scale's Laplace NLL, each averaged over the unmasked action coordinates, plus
    /// `kl_weight` times the latent's KL (summed over its dimensions, averaged over the
    /// batch).
    pub fn objective(&self, obs: &Tensor, actions: &Tensor, mask: &Tensor, noise: &mut Noise<'_>) -> Tensor {
        let mut noise = Some(noise);
        let (mu, log_var) = self.posterior(obs, actions, mask, &mut noise);
        let b = obs.size()[0];
        let latent = i64::from(self.shape.sizes.latent);
        let eps = noise.as_mut().expect("training noise").normal([b, latent], obs.device());
        let z = &mu + (&log_var * 0.5).exp() * eps;
        let out = self.decode(&z, obs, &mut noise);
        let (loc, log_scale) = (out.select(1, 0), out.select(1, 1));
        let weights = mask.unsqueeze(-1);
        let coordinates = (mask.sum(Kind::Float) * self.shape.act_dim as f64).clamp_min(1.0);
        let l1 = ((actions - &loc).abs() * &weights).sum(Kind::Float) / &coordinates;
        let scale_nll = ((actions - loc.detach()).abs() * (-&log_scale).exp() + &log_scale) * &weights;
        let scale_nll = scale_nll.sum(Kind::Float) / &coordinates;
        let inner: Tensor = (&log_var + 1.0) - mu.pow_tensor_scalar(2) - log_var.exp();
        let kl = (inner * -0.5).sum_dim_intlist([1].as_slice(), false, Kind::Float).mean(Kind::Float);
        l1 + scale_nll + kl * self.shape.sizes.kl_weight
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape() -> ActShape {
        ActShape {
            obs_dim: 5,
            act_dim: 3,
            chunk: 4,
            sizes: ActConfig { d_model: 16, heads: 2, ff: 32, ..ActConfig::default() },
            min_scale: 0.01,
        }
    }

    /// Hand-computed: position 1 of a 4-wide table is (sin 1, cos 1, sin 0.01, cos 0.01).
    #[test]
    fn sinusoids_follow_act() {
        let table = sinusoids(2, 4);
        let row: Vec<f32> = Vec::try_from(table.get(1)).unwrap();
        let want = [1f64.sin(), 1f64.cos(), 0.01f64.sin(), 0.01f64.cos()];
        for (got, want) in row.iter().zip(want) {
            assert!((f64::from(*got) - want).abs() < 1e-6, "{row:?}");
        }
        let first: Vec<f32> = Vec::try_from(table.get(0)).unwrap();
        assert_eq!(first, vec![0.0, 1.0, 0.0, 1.0]);
    }

    /// The policy's output has the contract's shape at any batch, and a row's answer does
    /// not depend on the other rows (no batch statistics, the latent at 0).
    #[test]
    fn forward_is_per_row() {
        let vs = nn::VarStore::new(Device::Cpu);
        tch::manual_seed(1);
        let net = Act::build(&vs.root(), &shape());
        let obs = Tensor::randn([3, 5], (Kind::Float, Device::Cpu));
        let all = tch::no_grad(|| net.forward(&obs));
        assert_eq!(all.size(), vec![3, 2, 4, 3]);
        let one = tch::no_grad(|| net.forward(&obs.narrow(0, 1, 1)));
        let diff = (all.narrow(0, 1, 1) - one).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "{diff}");
        let log_scale = all.select(1, 1);
        assert!(log_scale.ge(0.01f64.ln() - 1e-6).all().int64_value(&[]) == 1);
    }

    /// A padded step of the chunk changes nothing the CVAE encoder sees.
    #[test]
    fn padded_steps_are_ignored() {
        let vs = nn::VarStore::new(Device::Cpu);
        tch::manual_seed(2);
        let net = Act::build(&vs.root(), &shape());
        let obs = Tensor::randn([2, 5], (Kind::Float, Device::Cpu));
        let actions = Tensor::randn([2, 4, 3], (Kind::Float, Device::Cpu));
        let mask = Tensor::from_slice(&[1f32, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0]).view([2, 4]);
        let other = actions.copy();
        let _ = other.narrow(1, 3, 1).fill_(100.0);
        let (mu, _) = tch::no_grad(|| net.posterior(&obs, &actions, &mask, &mut None));
        let (mu2, _) = tch::no_grad(|| net.posterior(&obs, &other, &mask, &mut None));
        assert!((mu - mu2).abs().max().double_value(&[]) < 1e-6);
    }

    /// The objective by hand: with the CVAE's output layer zeroed the posterior is
    /// N(0, I) (KL 0, `z` the seed's normal draws), and without dropout the objective is
    /// the decoder's L1 at that `z` plus the scale's NLL, recomputed here from its
    /// output. The same noise seed gives the same bits, another seed other ones.
    #[test]
    fn objective_is_the_l1_the_scale_nll_and_the_kl() {
        let vs = nn::VarStore::new(Device::Cpu);
        tch::manual_seed(3);
        let mut net = Act::build(&vs.root(), &shape());
        tch::no_grad(|| {
            let _ = net.vae_out.ws.zero_();
            let _ = net.vae_out.bs.as_mut().unwrap().zero_();
        });
        let obs = Tensor::randn([4, 5], (Kind::Float, Device::Cpu));
        let actions = Tensor::randn([4, 4, 3], (Kind::Float, Device::Cpu));
        let mask = Tensor::from_slice(&[
            1f32, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
        ])
        .view([4, 4]);
        let run = |seed, dropout| {
            let mut rng = Rng::new(seed);
            let mut noise = Noise { rng: &mut rng, dropout };
            tch::no_grad(|| net.objective(&obs, &actions, &mask, &mut noise)).double_value(&[])
        };
        let mut rng = Rng::new(5);
        let z: Vec<f32> = (0..4 * 32).map(|_| rng.normal() as f32).collect();
        let out = tch::no_grad(|| net.decode(&Tensor::from_slice(&z).view([4, 32]), &obs, &mut None));
        let (mut l1, mut nll, mut n) = (0.0, 0.0, 0.0);
        for b in 0..4 {
            for t in 0..4 {
                if mask.double_value(&[b, t]) == 0.0 {
                    continue;
                }
                for a in 0..3 {
                    let e = (actions.double_value(&[b, t, a]) - out.double_value(&[b, 0, t, a])).abs();
                    let ls = out.double_value(&[b, 1, t, a]);
                    l1 += e;
                    nll += e * (-ls).exp() + ls;
                    n += 1.0;
                }
            }
        }
        let want = (l1 + nll) / n;
        let got = run(5, 0.0);
        assert!((got - want).abs() < 1e-5 * want.abs().max(1.0), "{got} vs {want}");
        assert_eq!(run(5, 0.1).to_bits(), run(5, 0.1).to_bits());
        assert_ne!(run(5, 0.1).to_bits(), run(6, 0.1).to_bits());
    }
}
