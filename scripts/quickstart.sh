#!/usr/bin/env bash
# The main job for a newcomer: sets up the native dependencies (idempotent), builds
# flywheel in release mode, runs `flywheel doctor` (loaded MuJoCo and libtorch, a real
# ALOHA scene stepped), then the whole flywheel of experiments/quickstart.toml on the
# embedded coordinator under flywheel-data/quickstart/: paused scripted demonstrations
# on the built-in task, a pause-filtered BC policy trained on them beside the shipped
# BC policy experiments/policies/peg-slot-bc, the five strategies on paired trials, one
# improvement round (BC on successes, PIP + PMPO), every policy again on 500 fresh
# trials ([confirm]), ending with the result table, its confirmation and the figures in
# flywheel-data/quickstart/report/. Run it again and it
# resumes (or, when done, prints the same table).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo build --release --locked --bin flywheel
flywheel=./target/release/flywheel
$flywheel doctor
work=flywheel-data/quickstart
$flywheel --data-dir "$work" run experiments/quickstart.toml --report "$work/report"
echo "report: $work/report/README.md"
