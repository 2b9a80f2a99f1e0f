"""Checks that two LeRobot datasets hold the same images: every image feature of A is
in B, with as many frames, and each frame decodes (PIL) to the same pixels, whatever
encoder wrote it.

    python3 same_images.py A B

Needs numpy and PIL (lerobot's venv has both); scripts/lerobot-check.sh runs it.
"""

import io
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from PIL import Image


def images(root):
    root = Path(root)
    info = json.loads((root / "meta/info.json").read_text())
    keys = [k for k, f in info["features"].items() if f["dtype"] == "image"]
    rows = {k: [] for k in keys}
    for path in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        table = pq.read_table(path, columns=keys)
        for k in keys:
            rows[k].extend(r["bytes"] for r in table.column(k).to_pylist())
    return rows


def main(a, b):
    a, b = images(a), images(b)
    assert a, "the first dataset has no image feature"
    for key, frames in a.items():
        assert key in b, f"{key}: not in the second dataset"
        assert len(frames) == len(b[key]), f"{key}: {len(frames)} frames against {len(b[key])}"
        for i, (x, y) in enumerate(zip(frames, b[key])):
            px = np.asarray(Image.open(io.BytesIO(x)).convert("RGB"))
            py = np.asarray(Image.open(io.BytesIO(y)).convert("RGB"))
            assert np.array_equal(px, py), f"{key} frame {i}: other pixels"
    print(f"same images: {', '.join(f'{k} ({len(v)} frames)' for k, v in a.items())}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
