#!/usr/bin/env bash
# CI check of the shipped Slurm array script on a real single-node Slurm (22.05 from
# Debian, with munge), everything on loopback and in a temporary directory:
#   1. a coordinator from the bundle takes an experiment of 2 arms x TRIALS trials;
#   2. `sbatch --array=0-1 --time=1` of the bundle's workers.sbatch: both workers get
#      Slurm's SIGTERM before the limit, drain (finish the episodes under way, give the
#      rest back) and exit 0 (job state COMPLETED, not TIMEOUT), the experiment unfinished;
#   3. a second array without a time limit finishes it, and `scancel` drains it;
#   4. every trial of every arm is recorded exactly once.
# Usage: tests/deploy/slurm.sh BUNDLE_DIR (tests/deploy/bundle.sh runs it on its copy of
# the bundle, with the build tree's .deps hidden). Installs slurm-wlm and munge with apt
# when they are missing. Stops what it started by PID and removes its directory, however
# it ends. Every wait is on a condition, with a generous cap so that a broken cluster
# fails the check instead of hanging CI.
set -euo pipefail
bundle="$(cd "${1:?usage: slurm.sh BUNDLE_DIR}" && pwd)"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
bin="$bundle/bin/flywheel"
script="$bundle/share/flywheel/deploy/slurm/workers.sbatch"
trials="${FLYWHEEL_SLURM_TRIALS:-1000}"
started=$SECONDS
say() { echo "slurm check [$((SECONDS - started)) s]: $*"; }
fail() { echo "slurm check: FAILED: $*" >&2; exit 1; }
[ -x "$bin" ] || fail "no flywheel binary at $bin"
[ -f "$script" ] || fail "the bundle ships no $script"

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    say "installing slurm-wlm and munge with apt"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null ||
        { apt-get update -qq && apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null; }
fi

work="$(mktemp -d "${TMPDIR:-/tmp}/flywheel-slurm-XXXXXX")"
chmod 700 "$work"
jobs_started=()
# Stops one process we started: SIGTERM, then SIGKILL after 20 s.
stop() {
    local pid="${1:-}" since=$SECONDS
    [ -n "$pid" ] && kill "$pid" 2>/dev/null || return 0
    while kill -0 "$pid" 2>/dev/null; do
        (( SECONDS - since < 20 )) || { kill -9 "$pid" 2>/dev/null; break; }
        sleep 0.5
    done
    wait "$pid" 2>/dev/null || true
}
# Jobs first (while the controller and munge still run), then the daemons in reverse.
cleanup() {
    local code=$?
    if [ "${#jobs_started[@]}" -gt 0 ]; then
        scancel "${jobs_started[@]}" 2>/dev/null || true
        for _ in $(seq 60); do
            [ -z "$(squeue -h 2>/dev/null)" ] && break
            sleep 1
        done
    fi
    stop "${coordinator_pid:-}"
    stop "${slurmd_pid:-}"
    stop "${slurmctld_pid:-}"
    stop "${munged_pid:-}"
    if [ "$code" -ne 0 ]; then
        for log in "$work"/*.log "$work"/log/*; do
            [ -f "$log" ] && { echo "--- $log"; tail -n 20 "$log"; }
        done
    fi
    rm -rf "$work"
}
trap cleanup EXIT

# Waits until `$1` (a shell condition) holds, checking every `$4` s (default 1), for at
# most $2 s.
wait_for() {
    local condition="$1" cap="$2" what="$3" every="${4:-1}" since=$SECONDS
    until eval "$condition"; do
        (( SECONDS - since < cap )) || fail "$what: not after $cap s"
        sleep "$every"
    done
}

# munge and a one-node cluster, on ports of their own.
mkdir -p "$work"/{state,spool,log}
mungekey -c -k "$work/munge.key"
chmod 600 "$work/munge.key"
munged -F -f --key-file="$work/munge.key" --socket="$work/munge.sock" --pid-file="$work/munged.pid" \
    --log-file="$work/log/munged.log" --seed-file="$work/munged.seed" >"$work/log/munged.out" 2>&1 &
munged_pid=$!
wait_for "[ -S '$work/munge.sock' ]" 30 "munged's socket"
node="$(hostname)"
cpus="$(nproc)"
export SLURM_CONF="$work/slurm.conf"
cat > "$SLURM_CONF" <<EOF
ClusterName=flywheel-ci
SlurmctldHost=$node
SlurmctldPort=16817
SlurmdPort=16818
SlurmUser=root
AuthType=auth/munge
AuthInfo=socket=$work/munge.sock
CredType=cred/munge
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
SlurmctldLogFile=$work/log/slurmctld.log
SlurmdLogFile=$work/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
KillWait=20
MinJobAge=600
NodeName=$node CPUs=$cpus RealMemory=4000 State=UNKNOWN
PartitionName=ci Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
slurmctld -D -f "$SLURM_CONF" >"$work/log/slurmctld.out" 2>&1 &
slurmctld_pid=$!
slurmd -D -f "$SLURM_CONF" >"$work/log/slurmd.out" 2>&1 &
slurmd_pid=$!
wait_for "sinfo -h -o %t 2>/dev/null | grep -qx idle" 60 "the node to come up idle"
say "Slurm $(sinfo -V | cut -d' ' -f2) is up on $node with $cpus CPUs"

# The coordinator, from the bundle.
admin="$(head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n')"
worker="$(head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n')"
echo "$admin" >"$work/admin.tokens"
echo "$worker" >"$work/worker.tokens"
url="http://127.0.0.1:16851"
"$bin" --data-dir "$work/coordinator" coordinator --listen 127.0.0.1:16851 --lease-ttl 10 \
    --admin-token-file "$work/admin.tokens" --worker-token-file "$work/worker.tokens" \
    >"$work/coordinator.log" 2>&1 &
coordinator_pid=$!
wait_for "'$bin' status --coordinator '$url' --token '$worker' >/dev/null 2>&1" 60 "the coordinator to answer"

cat >"$work/spec.toml" <<EOF
name = "slurm-ci"
task = "peg-slot"
seed = 9
trials = $trials
batch = 20

[policies]
bc = "$root/experiments/policies/peg-slot-bc"

[[arms]]
name = "base"
policy = "bc"
strategy = { name = "base" }

[[arms]]
name = "pip"
policy = "bc"
strategy = { name = "pip", sigma = 0.9 }
EOF
id="$("$bin" --data-dir "$work/submit" submit --coordinator "$url" --token "$admin" "$work/spec.toml")"
say "submitted experiment ${id:0:12}: 2 arms x $trials trials"

export FLYWHEEL_COORDINATOR="$url" FLYWHEEL_TOKEN="$worker" FLYWHEEL_BIN="$bin"
results() { "$bin" results --coordinator "$url" --token "$worker" "$id" --format json; }
state() { results | python3 -c 'import json, sys; print(json.load(sys.stdin)["state"])'; }
recorded() {
    results | python3 -c 'import json, sys; print(sum(r["summary"]["episodes"] for r in json.load(sys.stdin)["rows"]))'
}
array_gone() { [ -z "$(squeue -h -j "$1" 2>/dev/null)" ]; }
# Each array task's state and exit code, from the controller (accounting is off).
task_states() { scontrol -o show job "$1" | grep -o 'JobState=[A-Z]* .*ExitCode=[0-9:]*' | sed 's/ .*ExitCode=/ /'; }
submit_array() {
    sbatch --parsable --chdir="$work" --array=0-1 --cpus-per-task=1 --mem=1G \
        --output="$work/worker-%A_%a.log" "$@" "$script" | cut -d';' -f1
}

# 2. A time-limited array: SIGTERM 10 s before its 1-minute limit (Slurm may send it
# up to a minute earlier), a drain, exit 0.
first="$(submit_array --time=1 --signal=TERM@10)"
jobs_started+=("$first")
say "sbatch --array=0-1 --time=1 --signal=TERM@10: job $first"
wait_for "array_gone $first" 240 "job $first to end"
states="$(task_states "$first")"
echo "$states" | sed 's/^/    /'
[ "$(echo "$states" | grep -c '^JobState=COMPLETED 0:0$')" -eq 2 ] ||
    fail "job $first: both tasks should drain and end COMPLETED 0:0"
for log in "$work"/worker-"$first"_*.log; do
    grep -q 'worker: stopping: finishing the episodes under way' "$log" || fail "$log: no drain"
    grep 'worker: .* jobs, .* episodes recorded' "$log" | sed "s|^|    $(basename "$log"): |"
done
[ "$(state)" = running ] || fail "the experiment ended within the first job: raise FLYWHEEL_SLURM_TRIALS"
partial="$(recorded)"
say "the time-limited array drained with $partial of $((2 * trials)) episodes in"

# 3. A second array finishes the experiment; scancel drains it.
second="$(submit_array)"
jobs_started+=("$second")
say "sbatch --array=0-1: job $second"
# Every 5 s: each look starts a flywheel process, which would take CPU from the workers.
wait_for "[ \"\$(state)\" = done ]" 1200 "the experiment to finish" 5
say "the experiment is done"
scancel "$second"
wait_for "array_gone $second" 120 "job $second to end after scancel"
for log in "$work"/worker-"$second"_*.log; do
    grep -q 'worker: stopping' "$log" || fail "$log: scancel did not drain it"
done

# 4. Every trial once: each arm's row counts exactly its trials (a trial is one row,
# its primary key), and the coordinator still runs.
rows="$(results | python3 -c 'import json, sys; print(" ".join(str(r["summary"]["episodes"]) for r in json.load(sys.stdin)["rows"]))')"
[ "$rows" = "$trials $trials" ] || fail "episodes per arm: $rows, expected $trials each"
kill -0 "$coordinator_pid" || fail "the coordinator died"
"$bin" status --coordinator "$url" --token "$worker" "$id" | sed 's/^/    /'
say "passed: every trial recorded once ($((2 * trials)) episodes) across a drained time-limited array and a second one"
