-- The policy's action variance per action coordinate at idle and non-idle query steps
-- (`flywheel_core::metrics::CoordinateMeans` as JSON), beside the pooled sums and
-- counts; NULL for episodes recorded before it was kept.

ALTER TABLE episodes ADD COLUMN variance_by_coordinate TEXT;
