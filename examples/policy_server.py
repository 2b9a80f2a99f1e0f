#!/usr/bin/env python3
"""A policy server in Python for flywheel's policy service (proto/policy.proto).

It shows what a server in any language needs: answer Describe with what the policy
is, answer Infer with one action chunk per observation, in the task's units. Here the
policy is a flywheel MLP artifact (policy.json + weights.safetensors, as `flywheel
train` writes it), evaluated with numpy alone, so this runs without torch. To serve
your own model, subclass `Policy` (describe what it is, map a batch of states to
actions and scales) and pass it to `serve`.

    python examples/policy_server.py --policy experiments/policies/peg-slot-bc \
        --listen 127.0.0.1:50061

Needs grpcio, grpcio-tools and protobuf (scripts/setup.sh installs them into
.deps/venv). The stubs are generated from proto/policy.proto at start-up.
"""

import argparse
import hashlib
import importlib
import json
import os
import struct
import subprocess
import sys
import tempfile
from concurrent import futures

import numpy as np

PROTOCOL = "flywheel.policy.v1"
HERE = os.path.dirname(os.path.abspath(__file__))
PROTO_DIR = os.path.join(os.path.dirname(HERE), "proto")


def load_stubs(out_dir):
    """Generates policy_pb2 and policy_pb2_grpc from proto/policy.proto into out_dir."""
    subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", f"-I{PROTO_DIR}", f"--python_out={out_dir}",
         f"--grpc_python_out={out_dir}", os.path.join(PROTO_DIR, "policy.proto")],
        check=True,
    )
    sys.path.insert(0, out_dir)
    return importlib.import_module("policy_pb2"), importlib.import_module("policy_pb2_grpc")


class Policy:
    """What a served policy is; subclass it to serve your own model."""

    id = ""                # names the weights (a content hash, a version)
    task = ""              # the flywheel task, e.g. "peg-slot"
    state_dim = 0
    action_dim = 0
    chunk = 0
    distribution = False   # whether infer returns a Laplace scale per action
    action_mean = ()       # the action normaliser, when there is one (RND reads it)
    action_std = ()

    def infer(self, states):
        """states: float64 [B, state_dim] -> (actions [B, chunk, action_dim], scales or None)."""
        raise NotImplementedError


def read_safetensors(path):
    """The tensors of a safetensors file, as float32 numpy arrays by name."""
    with open(path, "rb") as f:
        (size,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(size))
        data = f.read()
    tensors = {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        if entry["dtype"] != "F32":
            raise ValueError(f"{path}: {name} is {entry['dtype']}, expected F32")
        start, end = entry["data_offsets"]
        tensors[name] = np.frombuffer(data[start:end], dtype="<f4").reshape(entry["shape"])
    return tensors


def bundle_id(directory, names):
    """flywheel's artifact id: the SHA-256 of the bundle of these files (core/src/bundle.rs)."""
    blob = bytearray(b"FWB1") + struct.pack("<I", len(names))
    for name in sorted(names):
        with open(os.path.join(directory, name), "rb") as f:
            content = f.read()
        blob += struct.pack("<I", len(name.encode())) + name.encode()
        blob += struct.pack("<Q", len(content)) + content
    return hashlib.sha256(bytes(blob)).hexdigest()


class FlywheelMlp(Policy):
    """A flywheel MLP artifact: normalise, ReLU layers, a head of location and log scale."""

    def __init__(self, directory):
        with open(os.path.join(directory, "policy.json")) as f:
            meta = json.load(f)
        source = meta["source"]
        if source.get("kind") != "mlp":
            raise ValueError(f"{directory}: source {source!r}: this server evaluates flywheel MLPs only")
        weights = read_safetensors(os.path.join(directory, "weights.safetensors"))
        self.layers = [(weights[f"hidden{i}.weight"], weights[f"hidden{i}.bias"]) for i in range(len(source["hidden"]))]
        self.head = (weights["head.weight"], weights["head.bias"])
        self.min_scale = source.get("min_scale")
        self.id = bundle_id(directory, ["policy.json", "policy.pt", "weights.safetensors"])
        self.task = meta["task"]
        self.state_dim, self.action_dim, self.chunk = meta["obs_dim"], meta["act_dim"], meta["chunk"]
        self.distribution = True
        self.obs_mean = np.asarray(meta["obs_norm"]["mean"])
        self.obs_std = np.asarray(meta["obs_norm"]["std"])
        self.action_mean = list(meta["act_norm"]["mean"])
        self.action_std = list(meta["act_norm"]["std"])

    def infer(self, states):
        x = ((states - self.obs_mean) / self.obs_std).astype(np.float32)
        for weight, bias in self.layers:
            x = np.maximum(x @ weight.T + bias, np.float32(0))
        out = (x @ self.head[0].T + self.head[1]).reshape(len(states), 2, self.chunk, self.action_dim)
        loc, raw = out[:, 0], out[:, 1]
        if self.min_scale is None:
            log_scale = np.clip(raw, -7.0, 2.0)
        else:
            # torch's softplus: log(1 + e^x), and x itself above 20.
            softplus = np.where(raw > 20, raw, np.log1p(np.exp(np.minimum(raw, 20))))
            log_scale = np.log(softplus + np.float32(self.min_scale))
        std = np.asarray(self.action_std)
        actions = loc.astype(np.float64) * std + np.asarray(self.action_mean)
        scales = np.exp(log_scale.astype(np.float64)) * std
        return actions, scales


def serve(policy, listen, token=None, max_batch=1024):
    """Serves `policy` on `listen` (host:port; port 0 picks one) until interrupted."""
    import grpc

    with tempfile.TemporaryDirectory(prefix="flywheel-policy-stubs-") as stubs:
        pb, pb_grpc = load_stubs(stubs)

    class Service(pb_grpc.PolicyServiceServicer):
        def _authorize(self, context):
            if token is None:
                return
            given = dict(context.invocation_metadata()).get("authorization", "")
            if given != f"Bearer {token}":
                context.abort(grpc.StatusCode.UNAUTHENTICATED, "unknown or missing bearer token")

        def Describe(self, request, context):
            self._authorize(context)
            return pb.PolicyDescription(
                protocol=PROTOCOL, id=policy.id, task=policy.task, state_dim=policy.state_dim,
                action_dim=policy.action_dim, chunk=policy.chunk, distribution=policy.distribution,
                max_batch=max_batch, action_mean=list(policy.action_mean), action_std=list(policy.action_std),
            )

        def Infer(self, request, context):
            self._authorize(context)
            if request.policy_id and request.policy_id != policy.id:
                context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                              f"this server serves policy {policy.id}, not {request.policy_id}")
            if len(request.observations) > max_batch:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                              f"{len(request.observations)} observations in one call; at most {max_batch}")
            for i, o in enumerate(request.observations):
                if len(o.state) != policy.state_dim:
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                  f"observation {i} has {len(o.state)} state values; the policy's state_dim is "
                                  f"{policy.state_dim}")
            if not request.observations:
                return pb.InferReply()
            states = np.array([list(o.state) for o in request.observations], dtype=np.float64)
            actions, scales = policy.infer(states)
            chunks = []
            for i in range(len(states)):
                scale = scales[i].ravel().tolist() if policy.distribution else []
                chunks.append(pb.ActionChunk(actions=actions[i].ravel().tolist(), scale=scale))
            return pb.InferReply(chunks=chunks)

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4),
                         options=[("grpc.max_receive_message_length", 4 << 20),
                                  ("grpc.max_send_message_length", 4 << 20)])
    pb_grpc.add_PolicyServiceServicer_to_server(Service(), server)
    port = server.add_insecure_port(listen)
    if port == 0:
        raise SystemExit(f"policy_server: cannot listen on {listen}")
    server.start()
    host = listen.rsplit(":", 1)[0]
    print(f"policy_server: listening on {host}:{port}, policy {policy.id} ({policy.task}: state "
          f"{policy.state_dim} -> chunk {policy.chunk} x action {policy.action_dim})", file=sys.stderr, flush=True)
    try:
        server.wait_for_termination()
    except KeyboardInterrupt:
        server.stop(grace=2)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", required=True, help="a flywheel MLP artifact directory")
    parser.add_argument("--listen", default="127.0.0.1:50061")
    parser.add_argument("--token", default=os.environ.get("FLYWHEEL_POLICY_TOKEN"),
                        help="refuse calls without this bearer token (default: $FLYWHEEL_POLICY_TOKEN)")
    args = parser.parse_args()
    serve(FlywheelMlp(args.policy), args.listen, args.token)


if __name__ == "__main__":
    main()
