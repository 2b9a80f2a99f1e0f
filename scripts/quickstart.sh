#!/usr/bin/env bash
# The main job for a newcomer: sets up the native dependencies (idempotent), builds
# flywheel in release mode, runs `flywheel doctor` (loaded MuJoCo and libtorch, a real
# ALOHA scene stepped), then a small flywheel on the built-in task: paused scripted
# demonstrations, a behaviour-cloned policy, and rollouts of it, under
# flywheel-data/quickstart/.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo build --release --locked --bin flywheel
flywheel=./target/release/flywheel
$flywheel doctor
work=flywheel-data/quickstart
rm -rf "$work"
$flywheel demos --task peg-slot --episodes 100 --seed 0 --out "$work/demos"
$flywheel train --task peg-slot --demos "$work/demos" --out "$work/policy" --epochs 15 --seed 0
$flywheel rollout --task peg-slot --policy "$work/policy" --episodes 100 --open-loop 20 --out "$work/rollouts"
