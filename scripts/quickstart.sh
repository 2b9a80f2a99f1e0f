#!/usr/bin/env bash
# The main job for a newcomer: sets up the native dependencies (idempotent), builds
# flywheel in release mode, runs `flywheel doctor` (loaded MuJoCo and libtorch, a real
# ALOHA scene stepped), then a small flywheel on the built-in task under
# flywheel-data/quickstart/: paused scripted demonstrations, a behaviour-cloned policy
# and a pause-filtered one, and experiments/quickstart-strategies.toml (the five
# strategies, paired trials) on the embedded coordinator, ending with its result table.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo build --release --locked --bin flywheel
flywheel=./target/release/flywheel
$flywheel doctor
work=flywheel-data/quickstart
rm -rf "$work"
$flywheel demos --task peg-slot --episodes 300 --seed 0 --out "$work/demos"
$flywheel train --task peg-slot --demos "$work/demos" --out "$work/policy" --epochs 20 --seed 0
$flywheel train --task peg-slot --demos "$work/demos" --out "$work/policy-filtered" --epochs 20 --seed 0 \
    --filter-small-actions 0.0015
$flywheel --data-dir "$work" run experiments/quickstart-strategies.toml
