-- Anytime stopping: a job whose arm the stopping rule stopped before its first trial
-- ends as 'skipped' (done with nothing to do, not failed). SQLite cannot alter a CHECK
-- constraint, so the table is rebuilt as 0003 did.

CREATE TABLE jobs_skipped (
    id INTEGER PRIMARY KEY,
    experiment_id TEXT NOT NULL REFERENCES experiments (id),
    arm INTEGER NOT NULL,
    round INTEGER NOT NULL,
    trial_start INTEGER NOT NULL,
    trial_end INTEGER NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('queued', 'leased', 'done', 'failed', 'cancelled', 'skipped')),
    attempt INTEGER NOT NULL DEFAULT 0,
    worker_id TEXT,
    last_error TEXT,
    kind TEXT NOT NULL DEFAULT 'rollout' CHECK (kind IN ('rollout', 'demos', 'train', 'finetune')),
    payload_json TEXT,
    output_artifact TEXT,
    report_json TEXT
);

INSERT INTO jobs_skipped SELECT id, experiment_id, arm, round, trial_start, trial_end, state, attempt,
    worker_id, last_error, kind, payload_json, output_artifact, report_json FROM jobs;
DROP TABLE jobs;
ALTER TABLE jobs_skipped RENAME TO jobs;
CREATE INDEX jobs_by_experiment ON jobs (experiment_id, state);
