"""Loads a dataset written by `flywheel export` with LeRobot's own loader, offline, and
checks that every frame it yields is the frame in the parquet files (read with pyarrow
alone), with the task text of its episode.

    HF_HUB_OFFLINE=1 python3 lerobot_load.py DATASET_DIR

Needs lerobot 0.4.x (and so torch); scripts/lerobot-check.sh makes such a venv.
"""

import math
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pyarrow.parquet as pq  # noqa: E402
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
    for i, row in enumerate(rows):
        item = ds[i]
        for key, value in row.items():
            got = item[key].tolist()
            assert same(value, got), f"frame {i}: {key} is {got} through LeRobot, {value} in the file"
        task = episodes[row["episode_index"]]["tasks"][0]
        assert item["task"] == task, f"frame {i}: task {item['task']!r}, the episode's is {task!r}"
    print(f"lerobot {__import__('lerobot').__version__}: {len(ds)} frames of {ds.num_episodes} episodes "
          f"at {ds.fps} fps agree with the parquet files, every feature and the task")


if __name__ == "__main__":
    main(sys.argv[1])
