#!/bin/bash
# One flywheel worker per array task, each using its task's CPUs as slots.
#   sbatch --array=0-31 deploy/slurm/workers.sbatch
# Set FLYWHEEL_COORDINATOR and FLYWHEEL_TOKEN (a worker token) in the environment
# that submits the job. Slurm sends SIGTERM before the time limit (--signal), and the
# worker gives back what it has not finished.
#SBATCH --job-name=flywheel-worker
#SBATCH --cpus-per-task=16
#SBATCH --mem=16G
#SBATCH --time=04:00:00
#SBATCH --signal=TERM@120
#SBATCH --output=flywheel-worker-%A_%a.log
set -euo pipefail
: "${FLYWHEEL_COORDINATOR:?set FLYWHEEL_COORDINATOR=http://host:50051}"
: "${FLYWHEEL_TOKEN:?set FLYWHEEL_TOKEN to a worker token}"
cache="${TMPDIR:-/tmp}/flywheel-${SLURM_ARRAY_JOB_ID}-${SLURM_ARRAY_TASK_ID}"
exec srun --kill-on-bad-exit=1 ./target/release/flywheel --data-dir "$cache" worker \
    --slots "${SLURM_CPUS_PER_TASK}" --name "slurm-${SLURM_ARRAY_JOB_ID}-${SLURM_ARRAY_TASK_ID}"
