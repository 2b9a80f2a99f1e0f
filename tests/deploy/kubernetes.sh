#!/usr/bin/env bash
# CI check of the Kubernetes manifests against the API schemas (kubernetes-validate,
# pinned, from PyPI, in its own venv under .deps; --strict refuses unknown fields),
# after making sure the validator refuses a manifest that is wrong.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
venv=.deps/kubernetes-validate
if [ ! -x "$venv/bin/kubernetes-validate" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --no-cache-dir kubernetes-validate==1.37.0
fi
bad="$(mktemp "${TMPDIR:-/tmp}/flywheel-bad-manifest-XXXXXX.yaml")"
trap 'rm -f "$bad"' EXIT
sed 's/^\(  *\)replicas: .*/\1replicas: "one"/' deploy/kubernetes/worker.yaml >"$bad"
if "$venv/bin/kubernetes-validate" --strict --quiet "$bad" >/dev/null 2>&1; then
    echo "kubernetes check: the validator accepted replicas: \"one\"" >&2
    exit 1
fi
"$venv/bin/kubernetes-validate" --strict deploy/kubernetes/*.yaml
