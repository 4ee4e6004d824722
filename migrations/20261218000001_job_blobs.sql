-- Blobs belong to the jobs that uploaded them: a stack may name only images its own job holds,
-- and the "already stored" shortcut answers only for those (another job's images stay secret).
CREATE TABLE job_blobs (
    job_id  TEXT NOT NULL REFERENCES jobs (id),
    sha256  TEXT NOT NULL REFERENCES blobs (sha256),
    PRIMARY KEY (job_id, sha256)
) WITHOUT ROWID;

-- Images already attached to stacks stay their jobs'.
INSERT OR IGNORE INTO job_blobs (job_id, sha256)
    SELECT s.job_id, i.sha256 FROM stack_images i JOIN stacks s ON s.id = i.stack_id;
