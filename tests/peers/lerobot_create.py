"""Writes a dataset with LeRobot's own API (LeRobotDataset.create, add_frame,
save_episode), as a teleoperation recording would be, from the state and action of
the frames of a dataset `flywheel export` wrote (and its camera images, as the arrays a
camera driver hands LeRobot), so that `flywheel import` can be tried on a dataset
flywheel did not write.

    HF_HUB_OFFLINE=1 python3 lerobot_create.py EXPORT_DIR NEW_DIR

Needs lerobot 0.4.x (and so torch); scripts/lerobot-check.sh runs it.
"""

import io
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
from PIL import Image  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def main(source, target):
    source = Path(source)
    info = json.loads((source / "meta/info.json").read_text())
    images = [key for key, f in info["features"].items() if f["dtype"] == "image"]
    features = {
        key: {
            "dtype": info["features"][key]["dtype"] if key in images else "float32",
            "shape": tuple(info["features"][key]["shape"]),
            "names": info["features"][key]["names"],
        }
        for key in ["observation.state", "action", *images]
    }
    ds = LeRobotDataset.create("local/teleop", fps=info["fps"], features=features, root=target, use_videos=False)
    rows = []
    for path in sorted((source / "data").glob("chunk-*/file-*.parquet")):
        rows.extend(pq.read_table(path, columns=["observation.state", "action", "episode_index", *images]).to_pylist())
    episode = rows[0]["episode_index"]
    for row in rows:
        if row["episode_index"] != episode:
            ds.save_episode()
            episode = row["episode_index"]
        frame = {
            "observation.state": np.asarray(row["observation.state"], dtype=np.float32),
            "action": np.asarray(row["action"], dtype=np.float32),
            "task": "insert the peg into the slot",
        }
        for key in images:
            frame[key] = np.asarray(Image.open(io.BytesIO(row[key]["bytes"])).convert("RGB"))
        ds.add_frame(frame)
    ds.save_episode()
    ds.finalize()
    print(f"lerobot wrote {ds.num_episodes} episodes, {ds.num_frames} frames ({len(images)} cameras) to {target}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
