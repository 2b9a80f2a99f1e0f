"""Loads a dataset written by `flywheel export` with LeRobot's own loader, offline, and
checks that every frame it yields is the frame in the parquet files (read with pyarrow
alone), with the task text of its episode; an image feature's frame is LeRobot's
channel-first float tensor of the PNG in the file (decoded here with PIL), in [0, 1].

    HF_HUB_OFFLINE=1 python3 lerobot_load.py DATASET_DIR

Needs lerobot 0.4.x (and so torch); scripts/lerobot-check.sh makes such a venv.
"""

import io
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
from PIL import Image  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def same(a, b):
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def main(root):
    root = Path(root)
    ds = LeRobotDataset("flywheel/export", root=root)
    rows = []
    for path in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        rows.extend(pq.read_table(path).to_pylist())
    episodes = pq.read_table(sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))[0]).to_pylist()
    assert len(ds) == len(rows), f"LeRobot sees {len(ds)} frames, the files hold {len(rows)}"
    assert ds.num_episodes == len(episodes), f"{ds.num_episodes} episodes, the files list {len(episodes)}"
    images = [key for key, f in ds.meta.features.items() if f["dtype"] == "image"]
    for i, row in enumerate(rows):
        item = ds[i]
        for key, value in row.items():
            if key in images:
                pixels = np.asarray(Image.open(io.BytesIO(value["bytes"])).convert("RGB"))
                got = item[key].numpy()
                assert got.shape == (3, *pixels.shape[:2]), f"frame {i}: {key} has shape {got.shape}"
                assert np.array_equal(np.rint(got * 255).astype(np.uint8), pixels.transpose(2, 0, 1)), \
                    f"frame {i}: {key} is not the file's image"
                continue
            got = item[key].tolist()
            assert same(value, got), f"frame {i}: {key} is {got} through LeRobot, {value} in the file"
        task = episodes[row["episode_index"]]["tasks"][0]
        assert item["task"] == task, f"frame {i}: task {item['task']!r}, the episode's is {task!r}"
    # An image feature's stats are numpy's over every pixel of every image (LeRobot's
    # own compute the same on a sample of about 100 images an episode).
    for key in images:
        pixels = np.stack([np.asarray(Image.open(io.BytesIO(r[key]["bytes"])).convert("RGB")) for r in rows])
        channels = pixels.reshape(-1, 3).T.astype(np.float64) / 255.0
        want = {"min": channels.min(axis=1), "max": channels.max(axis=1), "mean": channels.mean(axis=1),
                "std": channels.std(axis=1)}
        for name, q in [("q01", 0.01), ("q10", 0.1), ("q50", 0.5), ("q90", 0.9), ("q99", 0.99)]:
            want[name] = np.quantile(channels, q, axis=1)
        stats = ds.meta.stats[key]
        assert stats["count"].tolist() == [len(rows)], f"{key}: count {stats['count']}"
        for name, value in want.items():
            got = np.asarray(stats[name]).reshape(3)
            assert np.allclose(got, value, rtol=0, atol=1e-9), f"{key}: {name} {got}, numpy says {value}"
    print(f"lerobot {__import__('lerobot').__version__}: {len(ds)} frames of {ds.num_episodes} episodes "
          f"at {ds.fps} fps agree with the parquet files, every feature (image features: {', '.join(images) or 'none'}) and the task")


if __name__ == "__main__":
    main(sys.argv[1])
