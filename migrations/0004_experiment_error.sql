-- Why an experiment failed when no job of it did: a stored spec that this version
-- refuses (a count above its bound) or cannot plan. The coordinator marks such an
-- experiment failed at start-up, with the reason here, and serves the others.

ALTER TABLE experiments ADD COLUMN error TEXT;
