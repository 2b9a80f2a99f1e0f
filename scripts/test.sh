#!/usr/bin/env bash
# Sets up the native dependencies (idempotent, see scripts/setup.sh) and runs every
# test of the workspace: unit tests and the integration tests in tests/it, against
# real MuJoCo and real libtorch. Extra arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo test --workspace --locked "$@"
