#!/bin/bash
# One flywheel worker per array task, each using its task's CPUs as slots.
#   sbatch --array=0-31 deploy/slurm/workers.sbatch      (or without --array: one worker)
# Set FLYWHEEL_COORDINATOR and FLYWHEEL_TOKEN (a worker token) in the environment that
# submits the job, and FLYWHEEL_BIN when `flywheel` is neither on PATH nor built in the
# submit directory (target/release/flywheel).
#
# Slurm sends SIGTERM --signal's lead before the time limit, and up to 60 s earlier
# than asked; the worker then leases nothing more, finishes the episodes under way and
# gives back the rest (a training or fine-tune goes back at its next epoch). 30 s is
# enough to drain; keep --time at 3 minutes or more with it (shorter jobs: submit with
# --signal=TERM@5, and rely on Slurm's own SIGTERM at the limit and its KillWait).
#SBATCH --job-name=flywheel-worker
#SBATCH --cpus-per-task=16
#SBATCH --mem=16G
#SBATCH --time=04:00:00
#SBATCH --signal=TERM@30
#SBATCH --output=flywheel-worker-%A_%a.log
set -euo pipefail
: "${FLYWHEEL_COORDINATOR:?set FLYWHEEL_COORDINATOR=http://host:50051}"
: "${FLYWHEEL_TOKEN:?set FLYWHEEL_TOKEN to a worker token}"
job="${SLURM_ARRAY_JOB_ID:-${SLURM_JOB_ID:?not running under Slurm}}"
task="${SLURM_ARRAY_TASK_ID:-0}"
bin="${FLYWHEEL_BIN:-$(command -v flywheel || echo "${SLURM_SUBMIT_DIR:-.}/target/release/flywheel")}"
[ -x "$bin" ] || { echo "workers.sbatch: no flywheel at $bin: set FLYWHEEL_BIN" >&2; exit 2; }
# The policy cache of this task; removed when the worker ends (not after a SIGKILL).
cache="${TMPDIR:-/tmp}/flywheel-${job}-${task}"
cleanup() { rm -rf "$cache"; }
trap cleanup EXIT
# Not exec: the shell stays to remove the cache. --signal without B: reaches the step.
srun --kill-on-bad-exit=1 "$bin" --data-dir "$cache" worker \
    --slots "${SLURM_CPUS_PER_TASK:-1}" --name "slurm-${job}-${task}"
