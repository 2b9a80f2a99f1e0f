#!/usr/bin/env bash
# CI check of the release bundle (scripts/bundle.sh): copied to a path it was not built
# at, with the build tree's .deps hidden and an empty environment, `flywheel doctor`
# passes (MuJoCo and libtorch load from the bundle, an ALOHA scene steps) and a policy
# rolls out. Restores .deps and removes the copy and dist/ whatever happens.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
root="$PWD"
started=$SECONDS
bash scripts/bundle.sh --no-tar
bundle="$(ls -d dist/flywheel-*-linux-x86_64)"
copy="$(mktemp -d "${TMPDIR:-/tmp}/flywheel-bundle-XXXXXX")"
restore() {
    [ -e "$root/.deps.hidden" ] && mv "$root/.deps.hidden" "$root/.deps"
    rm -rf "$copy" "$root/dist"
}
trap restore EXIT
# The container recipe's inputs: every COPY source is in the bundle (no image is built
# here: this machine runs no container engine).
grep -E '^COPY ' deploy/container/Containerfile | while read -r _ source _; do
    [ -e "$bundle/$source" ] || { echo "bundle check: Containerfile copies $source, which the bundle lacks" >&2; exit 1; }
done
cp -r "$bundle" "$copy/flywheel"
mv .deps .deps.hidden
cd "$copy"
env -i "$copy/flywheel/bin/flywheel" doctor
env -i "$copy/flywheel/bin/flywheel" --data-dir "$copy/data" rollout \
    --policy "$root/tests/fixtures/scripted-policy" --episodes 2 --open-loop 5 --strategy base --strategy pip --threads 1
echo "bundle check: passed in $((SECONDS - started)) s; the bundle is $(du -sh "$copy/flywheel" | cut -f1)"
# The shipped Slurm array script, from the same copy, on a real one-node Slurm.
bash "$root/tests/deploy/slurm.sh" "$copy/flywheel"
