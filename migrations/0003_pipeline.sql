-- Pipeline stages: jobs that record demonstrations or train a policy (besides rollouts
-- and fine-tunes), and the outputs of finished stages by the hash of their input, so
-- that any experiment asking for the same work again reuses the artifact.

CREATE TABLE jobs_pipeline (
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
    -- 'rollout' (trials of an arm), or a job with one output artifact: 'demos' (a
    -- bundle of MCAP demonstrations), 'train' and 'finetune' (a policy bundle).
    kind TEXT NOT NULL DEFAULT 'rollout' CHECK (kind IN ('rollout', 'demos', 'train', 'finetune')),
    -- What the worker runs (flywheel_core::job::{RolloutJob, DemosJob, TrainJob, FineTuneJob}).
    payload_json TEXT,
    output_artifact TEXT,
    report_json TEXT
);

INSERT INTO jobs_pipeline SELECT id, experiment_id, arm, round, trial_start, trial_end, state, attempt,
    worker_id, last_error, kind, payload_json, output_artifact, report_json FROM jobs;
DROP TABLE jobs;
ALTER TABLE jobs_pipeline RENAME TO jobs;
CREATE INDEX jobs_by_experiment ON jobs (experiment_id, state);

CREATE TABLE stage_outputs (
    -- SHA-256 of the job kind and its payload: the whole input, since every input is
    -- named by content hash.
    key TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    output_artifact TEXT NOT NULL,
    report_json TEXT,
    created_unix_ms INTEGER NOT NULL
);
