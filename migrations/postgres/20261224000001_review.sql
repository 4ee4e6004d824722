-- A scan's review as data: its status, who set it, when and why (each change also in the event
-- log); the rescan it is of, if any; and how many sites its grid has, which a rescan's site list
-- (sites_total) no longer says.
ALTER TABLE jobs ADD COLUMN review_status TEXT NOT NULL DEFAULT 'unreviewed'
    CHECK (review_status IN ('unreviewed', 'in_review', 'accepted', 'rescan_requested'));
ALTER TABLE jobs ADD COLUMN reviewed_by TEXT;
ALTER TABLE jobs ADD COLUMN reviewed_ms BIGINT;
ALTER TABLE jobs ADD COLUMN review_comment TEXT;
ALTER TABLE jobs ADD COLUMN rescan_of TEXT REFERENCES jobs (id);
ALTER TABLE jobs ADD COLUMN grid_sites BIGINT;
UPDATE jobs SET grid_sites = sites_total;

CREATE INDEX jobs_rescans ON jobs (rescan_of) WHERE rescan_of IS NOT NULL;

-- A reviewer's mark on one field of a scan: one per field, the latest wins (each change is in
-- the event log).
CREATE TABLE field_marks (
    job_id      TEXT NOT NULL REFERENCES jobs (id),
    site_index  BIGINT NOT NULL,
    mark        TEXT NOT NULL
                  CHECK (mark IN ('in_focus', 'out_of_focus', 'artefact', 'no_sample', 'other')),
    note        TEXT,
    marked_by   TEXT NOT NULL,
    marked_ms   BIGINT NOT NULL,
    PRIMARY KEY (job_id, site_index)
);
