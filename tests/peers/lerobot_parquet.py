"""Reads a LeRobot v3.0 dataset with pyarrow alone and checks it against the rules
LeRobot's loader (lerobot 0.4.x, src/lerobot/datasets/) applies, then prints what it
read as JSON for the caller to compare with the episodes it exported.

    python3 lerobot_parquet.py DATASET_DIR > read.json

Checked, each failure a line on stderr and exit status 1:
- meta/info.json: codebase_version v3.0, the totals, data_path, and every feature's
  dtype, shape and names;
- every data file: its columns are exactly the declared features; a feature of shape
  [1] is a scalar column of its dtype, one of shape [N] a fixed_size_list<N> of it;
  `index` is the global row (0, 1, ... over the files in order), `frame_index` counts
  from 0 in each episode, `episode_index` runs 0..N-1 in order, `timestamp` is
  frame_index / fps in float32;
- meta/episodes: episode_index 0..N-1 in order, `length`, `dataset_from_index` and
  `dataset_to_index` matching the data rows, `tasks` a list of strings;
- meta/tasks.parquet: `task_index` 0..T-1 in order, with the pandas index metadata that
  makes the task text the frame's index (LeRobot reads tasks.iloc[i].name);
- meta/stats.json: every feature, with min, max, mean, std, count and q01..q99 of the
  feature's length;
- an `image` feature (shape [height, width, 3], names height, width, channels) is a
  struct<bytes: binary, path: string> column whose every row is a PNG of that size
  (decoded with the standard library's zlib: 8-bit RGB), and its stats are LeRobot's:
  per channel, shape [3, 1, 1], in [0, 1], `count` the images.

Printed: {"info": ..., "frames": {feature: [rows]}, "episodes": {column: [...]},
"tasks": [...]}, where a row of a list feature is its list, NaN is null and an image
is the sha256 of its bytes.
"""

import hashlib
import json
import math
import struct
import sys
import zlib
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

TYPES = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}
IMAGE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
DEFAULTS = ["timestamp", "frame_index", "episode_index", "index", "task_index"]
STATS = ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]

errors = []


def check(ok, what):
    if not ok:
        errors.append(what)


def plain(value):
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, list):
        return [plain(v) for v in value]
    return value


def png_size(data):
    """(height, width) of an 8-bit RGB PNG, after checking that its pixels inflate to
    that size; None when it is not one."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    at, idat, header = 8, b"", None
    while at < len(data):
        (length,) = struct.unpack(">I", data[at:at + 4])
        kind, body = data[at + 4:at + 8], data[at + 8:at + 8 + length]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        at += 12 + length
    if header is None or header[2:4] != (8, 2):
        return None
    width, height = header[0], header[1]
    if len(zlib.decompress(idat)) != height * (1 + 3 * width):
        return None
    return height, width


def main(root):
    root = Path(root)
    info = json.loads((root / "meta/info.json").read_text())
    check(info.get("codebase_version") == "v3.0", f"codebase_version {info.get('codebase_version')!r}")
    features = info["features"]
    for key in DEFAULTS:
        check(key in features, f"info.json: no default feature {key}")
    for key, f in features.items():
        if f["dtype"] == "image":
            shape = f["shape"]
            ok = isinstance(shape, list) and len(shape) == 3 and shape[2] == 3 and min(shape) >= 1
            check(ok, f"{key}: image shape {shape}")
            check(f["names"] == ["height", "width", "channels"], f"{key}: image names {f['names']}")
            check(key.startswith("observation.images."), f"{key}: not an observation.images. key")
            continue
        check(f["dtype"] in TYPES, f"{key}: dtype {f['dtype']!r}")
        check(isinstance(f["shape"], list) and len(f["shape"]) == 1 and f["shape"][0] >= 1, f"{key}: shape {f['shape']}")
        if f["names"] is not None:
            check(len(f["names"]) == f["shape"][0], f"{key}: {len(f['names'])} names for shape {f['shape']}")
        check("/" not in key, f"{key}: LeRobot refuses '/' in a feature name")

    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    check(len(files) > 0, "no data files")
    check(info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", f"data_path {info['data_path']}")
    frames = {key: [] for key in features}
    for path in files:
        table = pq.read_table(path)
        names = table.schema.names
        check(sorted(names) == sorted(features), f"{path}: columns {names} are not the features {list(features)}")
        for key, f in features.items():
            if key not in names:
                continue
            t = table.schema.field(key).type
            if f["dtype"] == "image":
                check(t == IMAGE, f"{path}: {key} is {t}, expected {IMAGE}")
                for value in table.column(key).to_pylist():
                    size = png_size(value["bytes"])
                    check(size == tuple(f["shape"][:2]), f"{path}: {key}: an image of {size}, not {f['shape']}")
                    check(value["path"] is None, f"{path}: {key}: an image with a path {value['path']!r}")
                    frames[key].append(hashlib.sha256(value["bytes"]).hexdigest())
                continue
            element = TYPES[f["dtype"]]
            n = f["shape"][0]
            if n == 1:
                check(t == element, f"{path}: {key} is {t}, expected a scalar {element}")
            else:
                ok = pa.types.is_fixed_size_list(t) and t.list_size == n and t.value_type == element
                check(ok, f"{path}: {key} is {t}, expected fixed_size_list<{element}>[{n}]")
            frames[key].extend(plain(v) for v in table.column(key).to_pylist())
    total = info["total_frames"]
    check(len(frames["index"]) == total, f"{len(frames['index'])} rows, total_frames {total}")
    check(frames["index"] == list(range(total)), "index is not the global row")
    fps = info["fps"]

    episodes = pq.read_table(sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))[0])
    for column, kind in [("episode_index", pa.int64()), ("length", pa.int64()), ("dataset_from_index", pa.int64()),
                         ("dataset_to_index", pa.int64()), ("data/chunk_index", pa.int64()), ("data/file_index", pa.int64())]:
        check(episodes.schema.field(column).type == kind, f"episodes: {column} is {episodes.schema.field(column).type}")
    check(pa.types.is_list(episodes.schema.field("tasks").type), "episodes: tasks is not a list")
    e = {name: episodes.column(name).to_pylist() for name in episodes.schema.names}
    check(e["episode_index"] == list(range(info["total_episodes"])), "episodes: not 0..N-1 in order")
    check(sum(e["length"]) == total, "episodes: lengths do not add up to total_frames")
    for i, (start, end, length) in enumerate(zip(e["dataset_from_index"], e["dataset_to_index"], e["length"])):
        check(end - start == length, f"episode {i}: rows {start}..{end} for length {length}")
        check(frames["episode_index"][start:end] == [i] * length, f"episode {i}: its rows carry other episode indices")
        check(frames["frame_index"][start:end] == list(range(length)), f"episode {i}: frame_index does not count from 0")
        expected = [float(pa.scalar(k / fps, pa.float32()).as_py()) for k in range(length)]
        check(frames["timestamp"][start:end] == expected, f"episode {i}: timestamp is not frame_index / fps")
        check(all(isinstance(t, str) for t in e["tasks"][i]), f"episode {i}: tasks {e['tasks'][i]}")
    check(info["total_episodes"] == len(e["episode_index"]), "total_episodes")

    tasks = pq.read_table(root / "meta/tasks.parquet")
    pandas = json.loads(tasks.schema.metadata[b"pandas"])
    index = pandas["index_columns"]
    check(len(index) == 1 and index[0] in tasks.schema.names, f"tasks.parquet: pandas index {index}")
    check(tasks.column("task_index").to_pylist() == list(range(tasks.num_rows)), "tasks: task_index not 0..T-1")
    check(tasks.num_rows == info["total_tasks"], "total_tasks")
    task_texts = tasks.column(index[0]).to_pylist()
    check(sorted(set(frames["task_index"])) == list(range(len(task_texts))), "frames name tasks that are not listed")

    stats = json.loads((root / "meta/stats.json").read_text())
    for key, f in features.items():
        s = stats.get(key)
        check(s is not None, f"stats.json: no {key}")
        if s is None:
            continue
        for name in STATS:
            if f["dtype"] == "image":
                value = s.get(name)
                if name == "count":
                    check(value is not None and len(value) == 1, f"stats.json: {key}.count")
                    continue
                ok = value is not None and len(value) == 3 and all(len(c) == 1 and len(c[0]) == 1 for c in value)
                check(ok and all(0.0 <= c[0][0] <= 1.0 for c in value), f"stats.json: {key}.{name} {value}")
                continue
            want = 1 if name == "count" else f["shape"][0]
            check(name in s and len(s[name]) == want, f"stats.json: {key}.{name}")

    for line in errors:
        print(line, file=sys.stderr)
    if errors:
        sys.exit(1)
    json.dump({"info": info, "frames": frames, "episodes": e, "tasks": task_texts}, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
