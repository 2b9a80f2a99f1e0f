#!/usr/bin/env bash
# Builds a relocatable release bundle of flywheel:
#   dist/flywheel-VERSION-linux-x86_64/
#     bin/flywheel                 runpath $ORIGIN/../lib:$ORIGIN/../lib/torch/lib
#     lib/libmujoco.so.3.17.0
#     lib/torch/lib/               libtorch's CPU set (libtorch_cpu, libc10, libgomp), and
#     lib/torch/version.py         the version file `flywheel doctor` reads beside it
#     lib/nvidia/cu13/lib/         the CUDA runtime pieces libtorch_cpu loads (its own
#                                  rpath, $ORIGIN/../../nvidia/cu13/lib, finds them)
#     share/flywheel/assets/       gym-aloha's scenes (found relative to the binary)
#     share/flywheel/experiments/  the shipped specs
#     share/flywheel/deploy/       the Slurm array script, systemd units, Kubernetes
#                                  manifests and container recipe (deploy/README.md)
#     LICENSES/                    the licenses of what is redistributed
# and, unless --no-tar, dist/flywheel-VERSION-linux-x86_64.tar.gz. Copy the directory
# (or unpack the tarball) anywhere: nothing in it points back at the build tree.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
tar=1
[ "${1:-}" = --no-tar ] && tar=0

say() { printf 'bundle: %s\n' "$*" >&2; }
die() {
    printf 'bundle: error: %s\n' "$*" >&2
    exit 1
}

bash scripts/setup.sh
cargo build --release --locked --bin flywheel
site="$(.deps/venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
patchelf=.deps/venv/bin/patchelf
[ -x "$patchelf" ] || die "no patchelf in .deps/venv: run scripts/setup.sh (scripts/requirements.txt pins it)"

version="$(sed -n '/^\[workspace.package\]/,/^\[/s/^version = "\(.*\)"/\1/p' Cargo.toml)"
name="flywheel-${version}-linux-x86_64"
out="dist/$name"
rm -rf "$out" "dist/$name.tar.gz"
mkdir -p "$out"/{bin,lib/torch/lib,lib/nvidia/cu13/lib,share/flywheel,LICENSES}

# The binary without its debug sections (line tables: 100 MB of the release build).
objcopy --strip-debug target/release/flywheel "$out/bin/flywheel"
"$patchelf" --set-rpath '$ORIGIN/../lib:$ORIGIN/../lib/torch/lib' "$out/bin/flywheel"

cp -L "$site/mujoco/libmujoco.so.3.17.0" "$out/lib/"
for lib in libtorch_cpu.so libc10.so libgomp.so.1; do
    cp -L "$site/torch/lib/$lib" "$out/lib/torch/lib/"
done
cp -L "$site/torch/version.py" "$out/lib/torch/"
for lib in libcudart.so.13 libcupti.so.13; do
    cp -L "$site/nvidia/cu13/lib/$lib" "$out/lib/nvidia/cu13/lib/"
done
cp -rL "$site/gym_aloha/assets" "$out/share/flywheel/assets"
cp -r experiments "$out/share/flywheel/experiments"
cp -r deploy "$out/share/flywheel/deploy"
for dist in mujoco-3.17.0 torch-2.13.0 nvidia_cuda_runtime-13.0.96 nvidia_cuda_cupti-13.0.85 gym_aloha-0.1.3; do
    [ -d "$site/$dist.dist-info/licenses" ] || die "$site/$dist.dist-info has no licenses/"
    cp -rL "$site/$dist.dist-info/licenses" "$out/LICENSES/$dist"
done
cat >"$out/LICENSES/README" <<'TEXT'
flywheel is Apache-2.0 (Cargo.toml). Redistributed here, each under its own license:
MuJoCo 3.17.0 (lib/libmujoco.so.3.17.0), libtorch 2.13.0 (lib/torch), the NVIDIA CUDA
runtime 13.0.96 and CUPTI 13.0.85 (lib/nvidia), gym-aloha 0.1.3's scenes
(share/flywheel/assets), from their PyPI wheels.
TEXT

# Nothing may point back at the build tree.
links="$(find "$out" -type l)"
[ -z "$links" ] || die "symbolic links in the bundle: $links"
runpath="$(readelf -d "$out/bin/flywheel" | sed -n 's/.*(RUNPATH).*\[\(.*\)\]/\1/p')"
[ "$runpath" = '$ORIGIN/../lib:$ORIGIN/../lib/torch/lib' ] || die "bin/flywheel's runpath is $runpath"

say "$out: $(du -sh "$out" | cut -f1)"
if [ "$tar" = 1 ]; then
    tar -C dist -czf "dist/$name.tar.gz" "$name"
    say "dist/$name.tar.gz: $(du -sh "dist/$name.tar.gz" | cut -f1)"
fi
