#!/usr/bin/env python3
r"""Serves a LeRobot ACT checkpoint through flywheel's policy service (proto/policy.proto).

A LeRobot user evaluates their own policy in flywheel with it: train LeRobot's ACT on a
`flywheel export` of demonstrations, serve the checkpoint with this script, and point
`flywheel rollout --policy http://HOST:PORT` (or an experiment's policy) at it. It is
examples/policy_server.py's `serve` with a `Policy` that runs LeRobot itself: the
checkpoint's pre-processor (normalisation), `predict_action_chunk`, and its
post-processor, which unnormalises the chunk into the task's units (joint targets).

The checkpoint is LeRobot's `pretrained_model/` directory (config.json,
model.safetensors, policy_preprocessor*.json and policy_postprocessor*.json with their
stats files), as `lerobot-train` writes it under OUTPUT/checkpoints/STEP/; --policy
takes that directory, a checkpoint directory above it, or the training's output
directory (its checkpoints/last).

Train and serve (lerobot 0.4.4, in its venv; what was run, on 2 CPU cores, in under a
minute: training 50 steps takes about 2 s):

    flywheel demos --task aloha-transfer-cube --episodes 4 --seed 21 --out demos
    flywheel export demos --out export --no-images
    # `flywheel export` writes the whole observation as `observation.state` (35 floats
    # on aloha-transfer-cube: 14 joint positions, 14 joint velocities, the box's pose of
    # 7), and LeRobot refuses a state-only ACT without `observation.environment_state`:
    # split it, the first 28 and the last 7, in the data files, info.json and stats.json.
    python - export 28 <<'EOF'
    import json, sys
    from pathlib import Path
    import pyarrow as pa, pyarrow.parquet as pq
    root, k = Path(sys.argv[1]), int(sys.argv[2])
    for path in (root / "data").glob("chunk-*/file-*.parquet"):
        t = pq.read_table(path)
        rows = t.column("observation.state").to_pylist()
        part = lambda a, b: pa.array([r[a:b] for r in rows], pa.list_(pa.float32(), len(rows[0][a:b])))
        t = t.set_column(t.schema.get_field_index("observation.state"), "observation.state", part(0, k))
        pq.write_table(t.append_column("observation.environment_state", part(k, None)), path)
    info = json.loads((root / "meta/info.json").read_text())
    n = info["features"]["observation.state"]["shape"][0]
    info["features"]["observation.state"]["shape"] = [k]
    info["features"]["observation.environment_state"] = {"dtype": "float32", "shape": [n - k], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    stats = json.loads((root / "meta/stats.json").read_text())
    s = stats["observation.state"]
    stats["observation.state"] = {m: v if m == "count" else v[:k] for m, v in s.items()}
    stats["observation.environment_state"] = {m: v if m == "count" else v[k:] for m, v in s.items()}
    (root / "meta/stats.json").write_text(json.dumps(stats, indent=4))
    EOF
    HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 lerobot-train --dataset.repo_id=local/flywheel-transfer-cube \
        --dataset.root=$PWD/export --policy.type=act --policy.device=cpu \
        --policy.push_to_hub=false --policy.dim_model=64 --policy.n_heads=4 \
        --policy.dim_feedforward=128 --policy.n_encoder_layers=1 \
        --policy.n_decoder_layers=1 --policy.n_vae_encoder_layers=1 \
        --policy.chunk_size=10 --policy.n_action_steps=10 --batch_size=8 --steps=50 \
        --save_freq=50 --log_freq=10 --eval_freq=0 --num_workers=0 --wandb.enable=false \
        --output_dir=$PWD/train-act
    python examples/lerobot_policy_server.py --policy train-act --task aloha-transfer-cube \
        --listen 127.0.0.1:50062
    flywheel rollout --task aloha-transfer-cube --policy http://127.0.0.1:50062 \
        --open-loop 10 --episodes 3 --max-steps 100 --out rollouts

What a flywheel chunk is here: the actions one query returns, so `chunk` is the
config's chunk_size (all that ACT predicts); flywheel executes --open-loop of them
before it asks again (at most chunk_size). LeRobot's own `select_action` executes
n_action_steps of each chunk: give --open-loop n_action_steps to run the policy as
LeRobot does, or --ensemble M for ACT's temporal ensembling (it needs the whole chunk).
Each observation is evaluated on its own (a batch of one), so that its chunk does not
depend on what else shares its Infer call, as the protocol asks.

The state: flywheel sends the task's whole state vector; the server splits it into the
checkpoint's `observation.state` then `observation.environment_state`, at the sizes its
config.json gives their input features (28 and 7 above). It refuses to start when:

- config.json's type is not `act` (predict_action_chunk of one observation is ACT's);
- the checkpoint needs an image feature (`observation.images.*`): this server is
  state-only (the policy service sends cameras only when Describe asks for them, and
  this one asks for none), so train on an export made with --no-images;
- an input feature is neither `observation.state` nor `observation.environment_state`,
  or their sizes do not add up to the task's state size (e.g. served with
  --task peg-slot: "observation.state [28] + observation.environment_state [7] = 35
  floats, but task peg-slot observes 17");
- the `action` output feature is not of the task's action size.

The policy id names the weights: the SHA-256 (hex) of config.json's bytes followed by
model.safetensors' bytes, the same as `cat config.json model.safetensors | sha256sum`
in the pretrained_model directory. distribution is false (ACT returns actions only); the
action normaliser (action_mean, action_std, for RND) is the post-processor's MEAN_STD
stats of `action`, when it normalises that way (and none when a std is 0).

Needs the venv with lerobot (and so torch) plus grpcio, grpcio-tools and protobuf:
`pip install grpcio grpcio-tools` into it. The stubs come from proto/policy.proto at
start-up, as in examples/policy_server.py.
"""

import argparse
import hashlib
import json
import os
import sys
import threading

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from policy_server import Policy, serve  # noqa: E402

# The state and action sizes of flywheel's tasks (their TaskSpec's obs_dim and act_dim).
TASKS = {"peg-slot": (17, 4), "aloha-insertion": (42, 14), "aloha-transfer-cube": (35, 14)}
STATE_KEYS = ("observation.state", "observation.environment_state")


def pretrained_dir(path):
    """The pretrained_model directory that `path` is or holds."""
    for candidate in [path, os.path.join(path, "pretrained_model"),
                      os.path.join(path, "checkpoints", "last", "pretrained_model")]:
        if os.path.isfile(os.path.join(candidate, "config.json")):
            return candidate
    raise ValueError(f"{path}: no config.json in it, in pretrained_model/ or in checkpoints/last/pretrained_model/ "
                     "(expected a LeRobot checkpoint, as lerobot-train writes it)")


def weights_id(directory):
    """SHA-256 of config.json then model.safetensors: `cat config.json model.safetensors | sha256sum`."""
    digest = hashlib.sha256()
    for name in ["config.json", "model.safetensors"]:
        path = os.path.join(directory, name)
        if not os.path.isfile(path):
            raise ValueError(f"{path}: missing")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


class LeRobotAct(Policy):
    """A LeRobot ACT checkpoint: pre-processor, predict_action_chunk, post-processor."""

    def __init__(self, path, task, device="cpu"):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.configs.types import FeatureType, NormalizationMode
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        directory = pretrained_dir(path)
        config_path = os.path.join(directory, "config.json")
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r} (expected one of {', '.join(TASKS)})")
        state_dim, action_dim = TASKS[task]
        with open(config_path) as f:
            kind = json.load(f).get("type")
        if kind != "act":
            raise ValueError(f"{config_path}: type {kind!r}: this server serves ACT checkpoints (type \"act\")")
        cfg = PreTrainedConfig.from_pretrained(directory)
        for key, feature in cfg.input_features.items():
            shape = list(feature.shape)
            if feature.type is FeatureType.VISUAL:
                raise ValueError(f"{config_path}: input feature {key} is an image of shape {shape}: this server is "
                                 "state-only (train on `flywheel export --no-images`, with the object state in "
                                 "observation.environment_state)")
            if key not in STATE_KEYS:
                raise ValueError(f"{config_path}: input feature {key} ({feature.type.value}, shape {shape}): expected "
                                 f"only {' and '.join(STATE_KEYS)}")
            if len(shape) != 1:
                raise ValueError(f"{config_path}: input feature {key} has shape {shape}; expected one dimension")
        # The incoming state, split in this order at these sizes.
        self.split = [(key, cfg.input_features[key].shape[0]) for key in STATE_KEYS if key in cfg.input_features]
        if sum(n for _, n in self.split) != state_dim:
            parts = " + ".join(f"{key} [{n}]" for key, n in self.split)
            raise ValueError(f"{config_path}: {parts} = {sum(n for _, n in self.split)} floats, but task {task} "
                             f"observes {state_dim}")
        action = cfg.output_features.get("action")
        if action is None or list(action.shape) != [action_dim]:
            got = "none" if action is None else f"shape {list(action.shape)}"
            raise ValueError(f"{config_path}: output feature action: {got}, but task {task} acts with {action_dim} "
                             "floats")

        cfg.device = device
        self.model = get_policy_class(cfg.type).from_pretrained(directory, config=cfg)
        override = {"device_processor": {"device": device}}
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            cfg, pretrained_path=directory, preprocessor_overrides=override, postprocessor_overrides=override)
        self.torch, self.device, self.lock = torch, device, threading.Lock()

        self.id = weights_id(directory)
        self.task, self.state_dim, self.action_dim = task, state_dim, action_dim
        self.chunk = cfg.chunk_size
        self.n_action_steps = cfg.n_action_steps
        self.distribution = False
        self.action_mean, self.action_std = (), ()
        for step in self.postprocessor.steps:
            stats = step.state_dict() if hasattr(step, "state_dict") else {}
            if (getattr(step, "norm_map", {}).get(FeatureType.ACTION) == NormalizationMode.MEAN_STD
                    and "action.mean" in stats and "action.std" in stats):
                mean, std = stats["action.mean"].double().tolist(), stats["action.std"].double().tolist()
                # flywheel refuses a std that is not positive (a constant action coordinate).
                if all(np.isfinite(v) and v > 0 for v in std):
                    self.action_mean, self.action_std = mean, std
        self.directory = directory

    def infer(self, states):
        torch = self.torch
        out = np.empty((len(states), self.chunk, self.action_dim))
        with self.lock, torch.inference_mode():
            for i, state in enumerate(states):
                x = torch.as_tensor(state, dtype=torch.float32)
                batch, start = {}, 0
                for key, n in self.split:
                    batch[key] = x[start:start + n].unsqueeze(0)
                    start += n
                chunk = self.postprocessor(self.model.predict_action_chunk(self.preprocessor(batch)))
                if tuple(chunk.shape) != (1, self.chunk, self.action_dim):
                    raise RuntimeError(f"{self.directory}: predict_action_chunk gave shape {list(chunk.shape)}; "
                                       f"expected [1, {self.chunk}, {self.action_dim}]")
                out[i] = chunk[0].double().cpu().numpy()
        return out, None


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", required=True,
                        help="a LeRobot checkpoint: pretrained_model/, a checkpoint above it, or "
                             "lerobot-train's output directory")
    parser.add_argument("--task", default="aloha-transfer-cube", help=f"the flywheel task ({', '.join(TASKS)})")
    parser.add_argument("--listen", default="127.0.0.1:50062")
    parser.add_argument("--token", default=os.environ.get("FLYWHEEL_POLICY_TOKEN"),
                        help="refuse calls without this bearer token (default: $FLYWHEEL_POLICY_TOKEN)")
    parser.add_argument("--device", default="cpu", help="torch device to run the policy on (cpu, cuda, ...)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--max-batch", type=int, default=1024, help="most observations in one Infer call")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    try:
        policy = LeRobotAct(args.policy, args.task, args.device)
    except ValueError as e:
        raise SystemExit(f"lerobot_policy_server: {e}")
    split = " + ".join(f"{key} [{n}]" for key, n in policy.split)
    print(f"lerobot_policy_server: {policy.directory}: state {split}, chunk_size {policy.chunk} "
          f"(LeRobot executes n_action_steps {policy.n_action_steps}: flywheel rollout --open-loop "
          f"{policy.n_action_steps} does the same)", file=sys.stderr, flush=True)
    serve(policy, args.listen, args.token, args.max_batch)


if __name__ == "__main__":
    main()
