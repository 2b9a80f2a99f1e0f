"""The LeRobot peer of `flywheel bench train --model act`: LeRobot's own `ACTPolicy`
with flywheel's ACT sizes, state-only, one training step timed the way flywheel's is.
`flywheel bench train --model act --python VENV/bin/python` runs it (embedded in the
binary) with a venv that has `lerobot` (0.4.4 was measured).

The observation's first `--state-dim` floats are `observation.state`, the rest
`observation.environment_state` (LeRobot refuses a state-only ACT without one of an
image or an environment state); the chunk is `action`. LeRobot's loss is ACT's: the
L1 of the chunk, masked by `action_is_pad`, plus `kl_weight` times the latent's KL.
flywheel's step computes a Laplace scale head beside it (twice the head's outputs);
the rest (CVAE encoder, encoder, decoder, AdamW) is the same work. The EMA flywheel
keeps is also kept here, as diffusion_policy's EMAModel updates it, so both sides do
the same per-step work. One thread, float32, a random batch each step, `loss.item()`
each step. Prints one JSON line.
"""

import argparse
import copy
import json
import time

import torch


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs-dim", type=int, required=True)
    p.add_argument("--state-dim", type=int, required=True)
    p.add_argument("--act-dim", type=int, required=True)
    p.add_argument("--chunk", type=int, required=True)
    p.add_argument("--d-model", type=int, required=True)
    p.add_argument("--heads", type=int, required=True)
    p.add_argument("--ff", type=int, required=True)
    p.add_argument("--vae-layers", type=int, required=True)
    p.add_argument("--enc-layers", type=int, required=True)
    p.add_argument("--dec-layers", type=int, required=True)
    p.add_argument("--latent", type=int, required=True)
    p.add_argument("--kl-weight", type=float, required=True)
    p.add_argument("--dropout", type=float, required=True)
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--samples", type=int, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--warmup", type=int, required=True)
    p.add_argument("--lr", type=float, required=True)
    p.add_argument("--weight-decay", type=float, required=True)
    a = p.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    import lerobot
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    env_dim = a.obs_dim - a.state_dim
    config = ACTConfig(
        chunk_size=a.chunk,
        n_action_steps=a.chunk,
        dim_model=a.d_model,
        n_heads=a.heads,
        dim_feedforward=a.ff,
        n_vae_encoder_layers=a.vae_layers,
        n_encoder_layers=a.enc_layers,
        n_decoder_layers=a.dec_layers,
        latent_dim=a.latent,
        kl_weight=a.kl_weight,
        dropout=a.dropout,
        optimizer_lr=a.lr,
        optimizer_weight_decay=a.weight_decay,
        device="cpu",
        # flywheel normalises before the network: identity here on both sides.
        normalization_mapping={
            "STATE": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        },
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(a.state_dim,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(env_dim,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(a.act_dim,))},
    )
    policy = ACTPolicy(config)
    policy.train()
    ema = copy.deepcopy(policy).requires_grad_(False)
    opt = torch.optim.AdamW(policy.parameters(), lr=a.lr, weight_decay=a.weight_decay)
    parameters = sum(p.numel() for p in policy.parameters())

    obs = torch.randn(a.samples, a.obs_dim)
    actions = torch.randn(a.samples, a.chunk, a.act_dim)
    pad = torch.zeros(a.samples, a.chunk, dtype=torch.bool)

    def step(n):
        idx = torch.randint(0, a.samples, (a.batch,))
        o = obs[idx]
        batch = {
            "observation.state": o[:, : a.state_dim],
            "observation.environment_state": o[:, a.state_dim :],
            "action": actions[idx],
            "action_is_pad": pad[idx],
        }
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        decay = min(1.0 - (1.0 + n) ** -0.75, 0.9999)
        with torch.no_grad():
            for e, q in zip(ema.parameters(), policy.parameters()):
                e.mul_(decay).add_(q, alpha=1.0 - decay)
        return loss.item()

    for n in range(a.warmup):
        step(n + 1)
    started = time.perf_counter()
    for n in range(a.steps):
        step(a.warmup + n + 1)
    seconds = time.perf_counter() - started
    print(
        json.dumps(
            {
                "samples_per_s": a.steps * a.batch / seconds,
                "torch": torch.__version__,
                "lerobot": lerobot.__version__,
                "parameters": parameters,
            }
        )
    )


if __name__ == "__main__":
    main()
