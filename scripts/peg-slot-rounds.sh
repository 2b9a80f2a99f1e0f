#!/usr/bin/env bash
# The README's round table: peg-slot's 1000 paused demos, three 60-epoch BC policies
# (training seeds 0, 1, 2), and experiments/peg-slot-rounds.toml run with each.
# Resumable: a finished step is skipped, and `flywheel run` resumes where it stopped.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo build --release --locked --bin flywheel
flywheel=./target/release/flywheel
work=flywheel-data/peg-slot-rounds
[ -d "$work/demos" ] || $flywheel demos --task peg-slot --episodes 1000 --seed 11 --out "$work/demos"
for seed in 0 1 2; do
  dir="$work/seed-$seed"
  mkdir -p "$dir"
  [ -f "$dir/policy/policy.json" ] ||
    $flywheel train --task peg-slot --demos "$work/demos" --seed "$seed" --threads 1 --out "$dir/policy"
  cp experiments/peg-slot-rounds.toml "$dir/spec.toml"
  $flywheel --data-dir "$dir" run "$dir/spec.toml"
done
