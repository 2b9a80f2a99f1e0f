#!/usr/bin/env bash
# LeRobot's own loader on flywheel's exports: records 5 paused demonstrations and 5 PIP
# rollouts of the shipped policy, exports each with `flywheel export`, and loads each
# with lerobot 0.4.4's LeRobotDataset offline (tests/peers/lerobot_load.py), which
# checks that every frame it yields is the frame in the parquet files, task included.
# CI runs the pyarrow check (tests/it/export.rs) instead: lerobot needs torch and a
# venv of about 7 GB. LEROBOT_PYTHON names a Python with lerobot 0.4.x; without it this
# makes .deps/lerobot with pip (lerobot==0.4.4, numpy<2.4: with numpy 2.4 lerobot's own
# writer fails on shape-[1] features).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo build --release --locked --bin flywheel
py="${LEROBOT_PYTHON:-.deps/lerobot/bin/python}"
if [ ! -x "$py" ]; then
    echo "lerobot-check: making .deps/lerobot (lerobot 0.4.4 and torch: several GB)" >&2
    python3 -m venv .deps/lerobot
    .deps/lerobot/bin/python -m pip install --quiet --no-input 'lerobot==0.4.4' 'numpy<2.4'
    py=.deps/lerobot/bin/python
fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
flywheel=./target/release/flywheel
$flywheel demos --episodes 5 --out "$work/demos"
$flywheel rollout --policy experiments/policies/peg-slot-bc --strategy pip --episodes 5 --out "$work/rollouts"
for what in demos rollouts; do
    $flywheel export "$work/$what" --out "$work/$what-lerobot" --task "insert the peg into the slot"
    HF_HUB_OFFLINE=1 "$py" tests/peers/lerobot_load.py "$work/$what-lerobot"
done
