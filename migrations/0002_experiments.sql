-- Experiments, their arms, the jobs that run their trials, and one row per recorded
-- trial. Episode rows are unique per (experiment, arm, round, trial): accounting is
-- exactly once whatever the workers send.

CREATE TABLE experiments (
    -- Content hash of the canonical spec: re-submitting the same spec finds it.
    id TEXT PRIMARY KEY,
    -- Submission order, for the scheduler's hand-out order.
    seq INTEGER NOT NULL UNIQUE,
    name TEXT NOT NULL,
    spec_json TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('running', 'done', 'failed', 'cancelled')),
    created_unix_ms INTEGER NOT NULL,
    finished_unix_ms INTEGER
);

CREATE TABLE arms (
    experiment_id TEXT NOT NULL REFERENCES experiments (id),
    arm INTEGER NOT NULL,
    name TEXT NOT NULL,
    strategy_json TEXT NOT NULL,
    policy_artifact TEXT NOT NULL,
    PRIMARY KEY (experiment_id, arm)
);

CREATE TABLE jobs (
    id INTEGER PRIMARY KEY,
    experiment_id TEXT NOT NULL REFERENCES experiments (id),
    arm INTEGER NOT NULL,
    round INTEGER NOT NULL,
    trial_start INTEGER NOT NULL,
    trial_end INTEGER NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('queued', 'leased', 'done', 'failed', 'cancelled')),
    attempt INTEGER NOT NULL DEFAULT 0,
    worker_id TEXT,
    last_error TEXT,
    -- 'rollout' (trials of an arm) or 'finetune' (payload_json is its FineTuneJob).
    kind TEXT NOT NULL DEFAULT 'rollout' CHECK (kind IN ('rollout', 'finetune')),
    payload_json TEXT,
    -- A finished fine-tune: its new policy and its report.
    output_artifact TEXT,
    report_json TEXT
);

CREATE INDEX jobs_by_experiment ON jobs (experiment_id, state);

CREATE TABLE episodes (
    experiment_id TEXT NOT NULL REFERENCES experiments (id),
    arm INTEGER NOT NULL,
    round INTEGER NOT NULL,
    trial INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    success INTEGER NOT NULL,
    steps INTEGER NOT NULL,
    max_reward INTEGER NOT NULL,
    end_reason TEXT NOT NULL,
    idle_segments INTEGER NOT NULL,
    idle_steps INTEGER NOT NULL,
    first_idle INTEGER,
    perturbations INTEGER NOT NULL,
    perturbed_steps INTEGER NOT NULL,
    variance_idle_sum REAL NOT NULL,
    variance_idle_n INTEGER NOT NULL,
    variance_active_sum REAL NOT NULL,
    variance_active_n INTEGER NOT NULL,
    job_id INTEGER NOT NULL,
    attempt INTEGER NOT NULL,
    worker_id TEXT NOT NULL,
    wall_ms INTEGER NOT NULL,
    episode_artifact TEXT,
    recorded_unix_ms INTEGER NOT NULL,
    PRIMARY KEY (experiment_id, arm, round, trial)
) WITHOUT ROWID;

CREATE TABLE workers (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    slots INTEGER NOT NULL,
    can_train INTEGER NOT NULL,
    has_gpu INTEGER NOT NULL,
    versions TEXT NOT NULL,
    registered_unix_ms INTEGER NOT NULL,
    last_seen_unix_ms INTEGER NOT NULL
);

CREATE TABLE artifacts (
    hash TEXT PRIMARY KEY,
    size INTEGER NOT NULL,
    created_unix_ms INTEGER NOT NULL
);
