"""Writes `weights.safetensors` for a flywheel MLP policy that has only its traced
`policy.pt` (policies from before flywheel kept the weights beside the module), so that
it can be fine-tuned: a traced module stores the weights as constants, c0..c{2L+1} in
layer order (weight, bias), which become `hidden{i}.weight/bias` and `head.weight/bias`
as `worker/src/policy/model.rs` names them. Standard library only.

    python3 scripts/weights_from_module.py POLICY_DIR

The test `policy::model::tests::shipped_weights_are_the_module` checks, bit for bit,
that a network built from the written weights is the module.
"""

import json
import pickle
import struct
import sys
import zipfile
from pathlib import Path


class _Tensor:
    def __init__(self, key, size, stride):
        self.key, self.size, self.stride = key, list(size), list(stride)


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            def rebuild(storage, offset, size, stride, *_):
                assert offset == 0, "a constant that starts inside its storage"
                return _Tensor(storage, size, stride)
            return rebuild
        if (module, name) == ("torch", "FloatStorage"):
            return "float32"
        if (module, name) == ("collections", "OrderedDict"):
            return dict
        raise pickle.UnpicklingError(f"unexpected {module}.{name}")

    def persistent_load(self, pid):
        _, dtype, key, _, _ = pid
        assert dtype == "float32", f"a {dtype} constant"
        return key


def main(policy_dir):
    policy_dir = Path(policy_dir)
    meta = json.loads((policy_dir / "policy.json").read_text())
    hidden = meta["source"]["hidden"]
    with zipfile.ZipFile(policy_dir / "policy.pt") as z:
        root = z.namelist()[0].split("/")[0]
        constants = _Unpickler(z.open(f"{root}/constants.pkl")).load()
        data = {c.key: z.read(f"{root}/constants/{c.key}") for c in constants}
    names = [f"hidden{i}" for i in range(len(hidden))] + ["head"]
    assert len(constants) == 2 * len(names), f"{len(constants)} constants for {len(names)} layers"
    tensors = {}
    for i, name in enumerate(names):
        for j, part in enumerate(["weight", "bias"]):
            c = constants[2 * i + j]
            contiguous = [c.size[1], 1] if len(c.size) == 2 else [1]
            assert c.stride == contiguous, f"{name}.{part}: strides {c.stride}"
            tensors[f"{name}.{part}"] = (c.size, data[c.key])
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        size, blob = tensors[name]
        header[name] = {"dtype": "F32", "shape": size, "data_offsets": [offset, offset + len(blob)]}
        blobs.append(blob)
        offset += len(blob)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    out = policy_dir / "weights.safetensors"
    out.write_bytes(struct.pack("<Q", len(text)) + text + b"".join(blobs))
    print(f"{out}: {', '.join(f'{n} {tensors[n][0]}' for n in sorted(tensors))}")


if __name__ == "__main__":
    main(sys.argv[1])
