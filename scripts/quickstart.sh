#!/usr/bin/env bash
# The main job for a newcomer: sets up the native dependencies (idempotent), builds
# flywheel in release mode, and runs `flywheel doctor`, which reports the loaded
# MuJoCo and libtorch and steps a real ALOHA scene.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo build --release --locked --bin flywheel
./target/release/flywheel doctor "$@"
