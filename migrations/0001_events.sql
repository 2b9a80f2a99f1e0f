-- Append-only log of what the coordinator did: the trail that status views and
-- post-mortems read. Later migrations add experiments, jobs and episodes.
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    at_unix_ms INTEGER NOT NULL,
    kind TEXT NOT NULL,
    detail TEXT NOT NULL
);
