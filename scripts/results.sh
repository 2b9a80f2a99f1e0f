#!/usr/bin/env bash
# docs/results: runs the paper's protocol on both ALOHA tasks and publishes it.
#
#   bash scripts/results.sh              # the full specs into docs/results (hours on 2 cores)
#   bash scripts/results.sh --smoke OUT  # the smoke specs into OUT, in minutes
#
# Each spec runs on the embedded coordinator under flywheel-data/NAME/, resumably: run
# it again after an interruption and it goes on where it stopped (or, when done, only
# publishes). `flywheel publish` then writes OUT/TASK/ (the report and its record) and
# rewrites OUT/README.md and OUT/claims.md from every task published there. CI runs
# the same two commands on the smoke specs and checks that the committed pages have
# the headings and columns they write (tests/it/pipeline.rs).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
suffix="" out=docs/results
if [ "${1:-}" = --smoke ]; then
    suffix=-smoke out=${2:?usage: scripts/results.sh --smoke OUT}
fi
bash scripts/setup.sh
cargo build --release --locked --bin flywheel
flywheel=./target/release/flywheel
for task in aloha-insertion aloha-transfer-cube; do
    name=$task$suffix spec=experiments/$task$suffix.toml
    $flywheel --data-dir "flywheel-data/$name" run "$spec"
    $flywheel --data-dir "flywheel-data/$name" publish "$name" --spec "$spec" --out "$out"
done
# Both rounds of the transfer cube in about an hour of a 2-core machine (its own folder,
# since a folder holds one experiment a task); the smoke specs above run every stage.
if [ -z "$suffix" ]; then
    name=aloha-transfer-cube-rounds spec=experiments/$name.toml
    $flywheel --data-dir "flywheel-data/$name" run "$spec"
    $flywheel --data-dir "flywheel-data/$name" publish "$name" --spec "$spec" --out docs/results/rounds
    # The same in the regime study's long-pause regime, in the data directory of the
    # regime draws, whose demonstrations, training and round-0 evaluations it reuses.
    draws=experiments/regime-transfer-cube-draws.toml
    name=aloha-transfer-cube-rounds-long spec=experiments/$name.toml
    $flywheel --data-dir flywheel-data/regime-draws run "$draws"
    $flywheel --data-dir flywheel-data/regime-draws run "$spec"
    $flywheel --data-dir flywheel-data/regime-draws publish "$name" --spec "$spec" --out docs/results/rounds-long
    # ACT base policies on the transfer cube, three training draws (issue 40); PIP on
    # them again with the idle detector's T at 60 (chosen on held-out start states,
    # docs/results/act/selection), reusing the trainings; and results.json (every
    # training, its recipe, time and results) from both records.
    name=act-transfer-cube
    for spec in experiments/$name.toml experiments/$name-t60.toml; do
        $flywheel --data-dir "flywheel-data/$name" run "$spec"
    done
    $flywheel --data-dir "flywheel-data/$name" publish "$name" --spec "experiments/$name.toml" --out docs/results/act
    $flywheel --data-dir "flywheel-data/$name" publish "$name-t60" --spec "experiments/$name-t60.toml" \
        --out docs/results/act/t60
    python3 scripts/act_results.py "flywheel-data/$name" docs/results/act/aloha-transfer-cube/published.json \
        docs/results/act/t60/aloha-transfer-cube/published.json >docs/results/act/results.json
    # The next lever on the same demonstrations, trials and draws: 7 epochs instead of 5
    # (chosen from the held-out curves above), PIP at T 60.
    name=act-transfer-cube-e7
    $flywheel --data-dir "flywheel-data/$name" run "experiments/$name.toml"
    # Its confirmation on 200 fresh trials (the database's first), once.
    $flywheel --data-dir "flywheel-data/$name" results "$name" --format json |
        python3 -c 'import json, sys; sys.exit(0 if json.load(sys.stdin).get("confirmations") else 1)' ||
        $flywheel --data-dir "flywheel-data/$name" confirm "$name" --trials 200
    $flywheel --data-dir "flywheel-data/$name" publish "$name" --spec "experiments/$name.toml" \
        --out docs/results/act/e7
    python3 scripts/act_results.py "flywheel-data/$name" docs/results/act/e7/aloha-transfer-cube/published.json \
        >docs/results/act/e7/results.json
    # The same recipe on insertion, three draws; its spec confirms it on 200 fresh
    # trials as its last stage.
    name=act-insertion
    $flywheel --data-dir "flywheel-data/$name" run "experiments/$name.toml"
    $flywheel --data-dir "flywheel-data/$name" publish "$name" --spec "experiments/$name.toml" \
        --out docs/results/act/insertion
    python3 scripts/act_results.py "flywheel-data/$name" docs/results/act/insertion/aloha-insertion/published.json \
        >docs/results/act/insertion/results.json
fi
echo "results: $out/README.md, $out/claims.md"
