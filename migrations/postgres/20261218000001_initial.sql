-- The schema on PostgreSQL: the same tables, columns and rules as the SQLite migrations above
-- (folded into one, since no PostgreSQL deployment predates it), in PostgreSQL's own types.
-- Times are ms since the epoch. `seq` columns give rows the insertion order SQLite's rowid gives.

CREATE TABLE users (
    id            BIGSERIAL PRIMARY KEY,
    username      TEXT NOT NULL UNIQUE,
    password_hash TEXT NOT NULL,              -- Argon2id PHC string
    role          TEXT NOT NULL CHECK (role IN ('coordinator', 'reviewer', 'admin')),
    created_ms    BIGINT NOT NULL
);

CREATE TABLE user_sessions (
    token_sha256  TEXT PRIMARY KEY,           -- hex SHA-256 of the bearer token
    user_id       BIGINT NOT NULL REFERENCES users (id) ON DELETE CASCADE,
    created_ms    BIGINT NOT NULL,
    expires_ms    BIGINT NOT NULL
);

CREATE TABLE microscopes (
    id              BIGSERIAL PRIMARY KEY,
    name            TEXT NOT NULL UNIQUE,
    status          TEXT NOT NULL CHECK (status IN ('pending', 'active', 'revoked')),
    enrol_sha256    TEXT UNIQUE,              -- one-time code, cleared once used
    token_sha256    TEXT UNIQUE,
    objective       TEXT,
    agent_version   TEXT,
    created_ms      BIGINT NOT NULL,
    last_seen_ms    BIGINT
);

CREATE TABLE jobs (
    id                TEXT PRIMARY KEY,       -- UUID
    seq               BIGSERIAL NOT NULL UNIQUE,
    idempotency_key   TEXT UNIQUE,            -- `<submitted_by>:<key>`: each user's own
    submitted_by      BIGINT REFERENCES users (id),
    sample_id         TEXT NOT NULL,
    spec_json         TEXT NOT NULL,
    target_microscope TEXT,                   -- a name, or NULL for "any with the objective"
    target_objective  TEXT,
    sites_total       BIGINT NOT NULL,
    priority          BIGINT NOT NULL DEFAULT 0,
    state             TEXT NOT NULL CHECK (state IN
                        ('queued', 'running', 'succeeded', 'failed', 'cancelled', 'timed_out')),
    attempt           BIGINT NOT NULL DEFAULT 0,  -- the fencing number of the latest attempt
    max_attempts      BIGINT NOT NULL,
    microscope_id     BIGINT REFERENCES microscopes (id),
    lease_expires_ms  BIGINT,
    cancel_requested  BOOLEAN NOT NULL DEFAULT FALSE,
    reason            TEXT,
    progress_json     TEXT,
    created_ms        BIGINT NOT NULL,
    started_ms        BIGINT,
    finished_ms       BIGINT
);

-- The claim's search: queued jobs by priority then age (a partial index: only queued rows).
CREATE INDEX jobs_queue ON jobs (priority DESC, created_ms, seq) WHERE state = 'queued';
-- The reaper's and the holder's searches.
CREATE INDEX jobs_running ON jobs (lease_expires_ms) WHERE state = 'running';
CREATE INDEX jobs_by_microscope ON jobs (microscope_id) WHERE state = 'running';

CREATE TABLE attempts (
    job_id         TEXT NOT NULL REFERENCES jobs (id),
    attempt        BIGINT NOT NULL,
    microscope_id  BIGINT NOT NULL REFERENCES microscopes (id),
    started_ms     BIGINT NOT NULL,
    ended_ms       BIGINT,
    outcome        TEXT,                       -- succeeded, failed, lease_expired, cancelled, ...
    PRIMARY KEY (job_id, attempt)
);

CREATE TABLE blobs (
    sha256      TEXT PRIMARY KEY,
    size_bytes  BIGINT NOT NULL,
    created_ms  BIGINT NOT NULL
);

-- Blobs belong to the jobs that uploaded them.
CREATE TABLE job_blobs (
    job_id  TEXT NOT NULL REFERENCES jobs (id),
    sha256  TEXT NOT NULL REFERENCES blobs (sha256),
    PRIMARY KEY (job_id, sha256)
);

-- One stack per (job, site): the attempt-independent key that makes uploads idempotent.
CREATE TABLE stacks (
    id                   BIGSERIAL PRIMARY KEY,
    job_id               TEXT NOT NULL REFERENCES jobs (id),
    site_index           BIGINT NOT NULL,
    attempt              BIGINT NOT NULL,
    x_steps              BIGINT NOT NULL,
    y_steps              BIGINT NOT NULL,
    outcome              TEXT NOT NULL,
    sharpest_index       BIGINT,
    focused_index        BIGINT,
    fitted_peak_z_steps  DOUBLE PRECISION,
    warnings_json        TEXT NOT NULL,
    modelled_s           DOUBLE PRECISION NOT NULL,
    wall_s               DOUBLE PRECISION NOT NULL,
    diagnostics_json     TEXT NOT NULL,
    content_sha256       TEXT NOT NULL,        -- of the upload body, to tell a retry from a conflict
    created_ms           BIGINT NOT NULL,
    UNIQUE (job_id, site_index)
);

CREATE TABLE stack_images (
    stack_id     BIGINT NOT NULL REFERENCES stacks (id),
    stack_index  BIGINT NOT NULL,
    z_steps      BIGINT NOT NULL,
    sha256       TEXT NOT NULL REFERENCES blobs (sha256),
    PRIMARY KEY (stack_id, stack_index)
);

CREATE TABLE job_events (
    id        BIGSERIAL PRIMARY KEY,
    job_id    TEXT NOT NULL REFERENCES jobs (id),
    at_ms     BIGINT NOT NULL,
    kind      TEXT NOT NULL,
    attempt   BIGINT,
    detail    TEXT NOT NULL
);

CREATE INDEX job_events_by_job ON job_events (job_id, id);
