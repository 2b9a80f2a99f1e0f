"""The PyTorch peer of `flywheel bench train`: the BC step a PyTorch user writes for
flywheel's network, batch and optimiser, timed the same way. `flywheel bench train`
runs it (embedded in the binary) with the setup's venv and prints both rates.

The network: Linear + ReLU hidden layers, a Linear head to (location, raw scale) of
a chunk, the scale `softplus(raw) + min_scale`; the loss: the Laplace NLL summed over
action dimensions, masked, averaged over steps; AdamW with decoupled weight decay;
an EMA of the weights after every step as diffusion_policy's EMAModel updates it
(`mul_(decay)`, `add_(param, alpha=1 - decay)`), decay `1 - (1 + step)^-0.75`
capped at 0.9999. One thread, float32, a random batch drawn from a fixed set of
random samples each step, `loss.item()` each step (as a training loop logs it).
Prints one JSON line.
"""

import argparse
import copy
import json
import math
import time

import torch


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs-dim", type=int, required=True)
    p.add_argument("--act-dim", type=int, required=True)
    p.add_argument("--chunk", type=int, required=True)
    p.add_argument("--hidden", type=str, required=True)
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--samples", type=int, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--warmup", type=int, required=True)
    p.add_argument("--lr", type=float, required=True)
    p.add_argument("--weight-decay", type=float, required=True)
    p.add_argument("--min-scale", type=float, required=True)
    a = p.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    layers, width = [], a.obs_dim
    for h in [int(x) for x in a.hidden.split(",")]:
        layers += [torch.nn.Linear(width, h), torch.nn.ReLU()]
        width = h
    layers.append(torch.nn.Linear(width, 2 * a.chunk * a.act_dim))
    net = torch.nn.Sequential(*layers)
    ema = copy.deepcopy(net).requires_grad_(False)
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=a.weight_decay)

    obs = torch.randn(a.samples, a.obs_dim)
    actions = torch.randn(a.samples, a.chunk, a.act_dim)
    mask = torch.ones(a.samples, a.chunk)

    def step(n):
        idx = torch.randint(0, a.samples, (a.batch,))
        out = net(obs[idx]).view(-1, 2, a.chunk, a.act_dim)
        loc, log_scale = out[:, 0], (torch.nn.functional.softplus(out[:, 1]) + a.min_scale).log()
        nll = (actions[idx] - loc).abs() * torch.exp(-log_scale) + log_scale + math.log(2.0)
        m = mask[idx]
        loss = (nll.sum(dim=2) * m).sum() / m.sum().clamp_min(1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        decay = min(max(1.0 - (1.0 + n) ** -0.75, 0.0), 0.9999)
        with torch.no_grad():
            for e, w in zip(ema.parameters(), net.parameters()):
                e.mul_(decay)
                e.add_(w.detach(), alpha=1.0 - decay)
        return loss.item()

    for n in range(1, a.warmup + 1):
        step(n)
    started = time.perf_counter()
    for n in range(a.warmup + 1, a.warmup + a.steps + 1):
        step(n)
    seconds = time.perf_counter() - started
    print(json.dumps({"samples_per_s": a.steps * a.batch / seconds, "torch": torch.__version__}))


if __name__ == "__main__":
    main()
