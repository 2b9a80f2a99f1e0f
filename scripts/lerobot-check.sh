#!/usr/bin/env bash
# LeRobot's own loader on flywheel's exports: records 5 paused demonstrations (with a
# 64x48 camera image at every step) and 5 PIP rollouts of the shipped policy, exports
# each with `flywheel export`, and loads each with lerobot 0.4.4's LeRobotDataset
# offline (tests/peers/lerobot_load.py), which checks that every frame it yields is the
# frame in the parquet files, task and images included, and the images' stats; then
# writes the demos again through LeRobot's own API (tests/peers/lerobot_create.py),
# images included, imports that dataset with `flywheel import`, checks that its images
# come back as the same pixels (tests/peers/same_images.py), and trains on it.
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
$flywheel demos --episodes 5 --out "$work/demos" --render --render-size 64x48 --render-every 1
$flywheel rollout --policy experiments/policies/peg-slot-bc --strategy pip --episodes 5 --out "$work/rollouts"
for what in demos rollouts; do
    $flywheel export "$work/$what" --out "$work/$what-lerobot" --task "insert the peg into the slot"
    HF_HUB_OFFLINE=1 "$py" tests/peers/lerobot_load.py "$work/$what-lerobot"
done
# A dataset written by LeRobot's own API (create, add_frame, save_episode), as a
# teleoperation recording is, imports and trains.
HF_HUB_OFFLINE=1 "$py" tests/peers/lerobot_create.py "$work/demos-lerobot" "$work/by-lerobot"
$flywheel import "$work/by-lerobot" --out "$work/imported"
$flywheel import "$work/demos-lerobot" --out "$work/exported"
# The camera frames came through LeRobot's writer (its own PNG encoder) and the import.
$flywheel export "$work/imported" --out "$work/imported-lerobot"
"$py" tests/peers/same_images.py "$work/demos-lerobot" "$work/imported-lerobot"
# The same float32 values, so the same policy bits as training on flywheel's own export.
for what in imported exported; do
    $flywheel train --demos "$work/$what" --out "$work/$what-policy" --epochs 3 --hidden 64,64 --select-trials 5
done
cmp "$work/imported-policy/weights.safetensors" "$work/exported-policy/weights.safetensors"
echo "lerobot-check: LeRobot's own dataset trained the same policy bits as flywheel's export of the same demos"
