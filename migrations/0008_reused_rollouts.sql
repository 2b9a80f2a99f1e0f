-- A rollout job can be made by copying a done job of another experiment with the same
-- payload and trials (the points of a sweep that leave some rollouts unchanged): its
-- episodes are copied into this experiment, and the job names its source and no worker.
-- Episodes depend on nothing but the payload and the trial (the determinism invariant).

ALTER TABLE jobs ADD COLUMN reused_from INTEGER REFERENCES jobs (id);
CREATE INDEX jobs_by_trials ON jobs (kind, state, trial_start, trial_end);
