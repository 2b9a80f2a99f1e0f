#!/usr/bin/env bash
# Installs flywheel's native dependencies into the project-local, git-ignored .deps/:
#   .deps/venv     a Python venv holding the pinned PyPI wheels (scripts/requirements.txt)
#   .deps/mujoco   libmujoco.so and libmujoco.so.3.17.0, symlinks into the mujoco wheel
#   .deps/libtorch symlink to the torch wheel's package dir (include/ and lib/)
#   .deps/assets   symlink to gym-aloha's MJCF scenes and meshes
# .cargo/config.toml points cargo at these paths; nothing needs exporting.
#
# Idempotent: a second run compares a stamp with the pinned requirements and returns
# in well under a second. Run it again after editing scripts/requirements.txt.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
deps="$root/.deps"
requirements="$root/scripts/requirements.txt"
stamp="$deps/.setup-stamp"

say() { printf 'setup: %s\n' "$*" >&2; }
die() {
    printf 'setup: error: %s\n' "$*" >&2
    exit 1
}

# The PNG figures (flywheel-report) draw their text with DejaVu Sans; FLYWHEEL_FONT
# names another font instead. Not fatal: only the PNGs need it.
font=/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf
if [ ! -f "$font" ] && [ -z "${FLYWHEEL_FONT:-}" ] && command -v apt-get >/dev/null; then
    say "installing fonts-dejavu-core for the figures' text"
    apt=(env DEBIAN_FRONTEND=noninteractive apt-get -qq -y)
    [ "$(id -u)" -eq 0 ] || apt=(sudo "${apt[@]}")
    { "${apt[@]}" install fonts-dejavu-core || { "${apt[@]}" update && "${apt[@]}" install fonts-dejavu-core; }; } >/dev/null ||
        say "warning: could not install fonts-dejavu-core: PNG figures will fail until it is installed or FLYWHEEL_FONT names a .ttf file"
fi

want_stamp="$(sha256sum "$requirements" | cut -d' ' -f1)"
links_ok() {
    [ -e "$deps/mujoco/libmujoco.so" ] && [ -e "$deps/libtorch/lib/libtorch_cpu.so" ] &&
        [ -e "$deps/assets/bimanual_viperx_insertion.xml" ]
}
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want_stamp" ] && links_ok; then
    exit 0
fi

python="${PYTHON:-python3}"
command -v "$python" >/dev/null ||
    die "no $python on PATH: install Python 3.9+ (Debian: apt-get install python3 python3-venv) or set PYTHON"

mkdir -p "$deps"
if [ ! -x "$deps/venv/bin/python" ]; then
    say "creating the venv in $deps/venv"
    "$python" -m venv "$deps/venv" ||
        die "'$python -m venv' failed: install the venv module (Debian: apt-get install python3-venv)"
fi
# No wheel cache (the torch wheel alone is 526 MB, kept again in ~/.cache/pip otherwise),
# and pip's temporary files on the same disk as .deps, not on a small /tmp.
pip=("$deps/venv/bin/python" -m pip --disable-pip-version-check --no-input --no-cache-dir)
mkdir -p "$deps/tmp"
export TMPDIR="$deps/tmp"

# One package at a time so that a failure names the package that failed.
installed="$("${pip[@]}" list --format=freeze 2>/dev/null | tr '[:upper:]_' '[:lower:]-')"
grep -Ev '^\s*(#|$)' "$requirements" | while read -r spec; do
    name="${spec%%==*}"
    version="${spec##*==}"
    norm="$(printf '%s' "$name" | tr '[:upper:]_' '[:lower:]-')"
    if printf '%s\n' "$installed" | grep -qx "$norm==${version//\*/.*}"; then
        continue
    fi
    # torch needs its 526 MB wheel and 1.2 GB unpacked at once: say so before pip fails
    # halfway with ENOSPC ("No space left on device") deep in a traceback.
    if [ "$norm" = torch ]; then
        free_mb="$(df -Pm "$deps" | awk 'NR == 2 { print $4 }')"
        [ "${free_mb:-0}" -ge 2048 ] ||
            die "installing $spec needs about 2 GB free on the disk holding $deps; df reports ${free_mb:-?} MB free there"
    fi
    say "installing $spec"
    "${pip[@]}" install --quiet --no-deps "$spec" ||
        die "pip could not install $spec: check that PyPI is reachable (pip's own message is above), then run scripts/setup.sh again"
done

site="$("$deps/venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
mujoco_so="$(ls "$site"/mujoco/libmujoco.so.3.17.0 2>/dev/null)" ||
    die "the mujoco wheel has no libmujoco.so.3.17.0 under $site/mujoco: remove $deps and run scripts/setup.sh again"
[ -f "$site/torch/lib/libtorch_cpu.so" ] ||
    die "the torch wheel has no lib/libtorch_cpu.so under $site/torch: remove $deps and run scripts/setup.sh again"
[ -f "$site/gym_aloha/assets/bimanual_viperx_insertion.xml" ] ||
    die "the gym-aloha wheel has no assets under $site/gym_aloha/assets: remove $deps and run scripts/setup.sh again"

mkdir -p "$deps/mujoco"
ln -sfn "$mujoco_so" "$deps/mujoco/libmujoco.so.3.17.0"
ln -sfn "$mujoco_so" "$deps/mujoco/libmujoco.so"
ln -sfn "$site/torch" "$deps/libtorch"
ln -sfn "$site/gym_aloha/assets" "$deps/assets"
links_ok || die "the links in $deps are broken: remove $deps and run scripts/setup.sh again"

rm -rf "$deps/tmp"
printf '%s\n' "$want_stamp" >"$stamp"
say "native dependencies ready in $deps"
