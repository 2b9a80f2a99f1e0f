#!/usr/bin/env bash
# Sets up the native dependencies (idempotent, see scripts/setup.sh) and runs every
# test of the workspace: unit tests and the integration tests in tests/it, against
# real MuJoCo and real libtorch. Extra arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
# tests/it/dashboard.rs loads the dashboard in headless Chromium (Debian's chromium).
# Without it that check is skipped and says so, unless FLYWHEEL_REQUIRE_BROWSER=1
# (CI sets it), so a failed install is not fatal here.
if ! command -v chromium >/dev/null && command -v apt-get >/dev/null; then
    echo "test: installing chromium for the dashboard's browser test" >&2
    apt=(env DEBIAN_FRONTEND=noninteractive apt-get -qq -y --no-install-recommends)
    [ "$(id -u)" -eq 0 ] || apt=(sudo -n "${apt[@]}")
    { "${apt[@]}" install chromium || { "${apt[@]}" update && "${apt[@]}" install chromium; }; } >/dev/null ||
        echo "test: could not install chromium: the dashboard's browser check is skipped" >&2
fi
cargo test --workspace --locked "$@"
