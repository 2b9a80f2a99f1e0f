#!/usr/bin/env bash
# Rerun's own MCAP loader on flywheel's episode files: records a rendered paused demo
# and a PIP rollout of the shipped policy, loads each with rerun-sdk 0.41
# (tests/peers/rerun_load.py) and checks that Rerun decoded /joint_states as
# foxglove.JointStates (not an opaque McapMessage blob) with every step's joint names,
# positions and time, /step as flywheel.episode.Step (decoded from the file's own
# descriptors), and /camera as encoded PNG images, the same bytes that the
# official MCAP reader (tests/peers/mcap_reader.py, which CI runs) decodes.
# Not in CI: the rerun-sdk wheel is about 170 MB. RERUN_PYTHON names a Python with
# rerun-sdk 0.41; without it this makes .deps/rerun with pip.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo build --release --locked --bin flywheel
py="${RERUN_PYTHON:-.deps/rerun/bin/python}"
if [ ! -x "$py" ]; then
    echo "rerun-check: making .deps/rerun (rerun-sdk 0.41.0, about 170 MB)" >&2
    python3 -m venv .deps/rerun
    .deps/rerun/bin/python -m pip install --quiet --no-input 'rerun-sdk==0.41.0'
    py=.deps/rerun/bin/python
fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
flywheel=./target/release/flywheel
$flywheel demos --episodes 1 --render --render-size 64x48 --render-every 50 --out "$work/demos"
$flywheel rollout --policy experiments/policies/peg-slot-bc --strategy pip --episodes 1 --out "$work/rollouts"
for file in "$work"/demos/*.mcap "$work"/rollouts/*.mcap; do
    .deps/venv/bin/python3 tests/peers/mcap_reader.py "$file" > "$work/mcap.json"
    RERUN_ANALYTICS=0 "$py" tests/peers/rerun_load.py "$file" > "$work/rerun.json"
    python3 - "$file" "$work/mcap.json" "$work/rerun.json" <<'PY'
import json, sys
path, mcap, rerun = sys.argv[1], *(json.load(open(p)) for p in sys.argv[2:])
components = set(rerun["components"])
assert "/joint_states foxglove.JointStates:message" in components, sorted(components)
assert "/joint_states McapMessage:data" not in components, "an opaque blob"
assert "/step flywheel.episode.Step:message" in components, sorted(components)
want = [{k: m[k] for k in ("sec", "nsec", "names", "positions")} for m in mcap["joint_states"]]
assert rerun["joint_states"] == want, "joint states differ"
assert rerun["images"] == sorted(m["data"] for m in mcap["camera"]), "images differ"
if mcap["camera"]:
    assert rerun["media_types"] == ["image/png"], rerun["media_types"]
print(f"rerun-check: {path.rsplit('/', 1)[-1]}: Rerun decoded {len(want)} joint states "
      f"({len(want[0]['names'])} joints each) and {len(rerun['images'])} PNG images, as the MCAP reader did")
PY
done
