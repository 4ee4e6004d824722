-- The first schema: users and their sessions, microscopes, jobs and their attempts, stacks and
-- their images, content-addressed blobs, and a per-job event log. Times are ms since the epoch.

CREATE TABLE users (
    id            INTEGER PRIMARY KEY,
    username      TEXT NOT NULL UNIQUE,
    password_hash TEXT NOT NULL,              -- Argon2id PHC string
    role          TEXT NOT NULL CHECK (role IN ('coordinator', 'reviewer', 'admin')),
    created_ms    INTEGER NOT NULL
);

CREATE TABLE user_sessions (
    token_sha256  TEXT PRIMARY KEY,           -- hex SHA-256 of the bearer token
    user_id       INTEGER NOT NULL REFERENCES users (id) ON DELETE CASCADE,
    created_ms    INTEGER NOT NULL,
    expires_ms    INTEGER NOT NULL
);

CREATE TABLE microscopes (
    id              INTEGER PRIMARY KEY,
    name            TEXT NOT NULL UNIQUE,
    status          TEXT NOT NULL CHECK (status IN ('pending', 'active', 'revoked')),
    enrol_sha256    TEXT UNIQUE,              -- one-time code, cleared once used
    token_sha256    TEXT UNIQUE,
    objective       TEXT,
    agent_version   TEXT,
    created_ms      INTEGER NOT NULL,
    last_seen_ms    INTEGER
);

CREATE TABLE jobs (
    id                TEXT PRIMARY KEY,       -- UUID
    idempotency_key   TEXT UNIQUE,
    submitted_by      INTEGER REFERENCES users (id),
    sample_id         TEXT NOT NULL,
    spec_json         TEXT NOT NULL,
    target_microscope TEXT,                   -- a name, or NULL for "any with the objective"
    target_objective  TEXT,
    sites_total       INTEGER NOT NULL,
    priority          INTEGER NOT NULL DEFAULT 0,
    state             TEXT NOT NULL CHECK (state IN
                        ('queued', 'running', 'succeeded', 'failed', 'cancelled', 'timed_out')),
    attempt           INTEGER NOT NULL DEFAULT 0,  -- the fencing number of the latest attempt
    max_attempts      INTEGER NOT NULL,
    microscope_id     INTEGER REFERENCES microscopes (id),
    lease_expires_ms  INTEGER,
    cancel_requested  INTEGER NOT NULL DEFAULT 0,
    reason            TEXT,
    progress_json     TEXT,
    created_ms        INTEGER NOT NULL,
    started_ms        INTEGER,
    finished_ms       INTEGER
);

-- The claim's search: queued jobs by priority then age.
CREATE INDEX jobs_queue ON jobs (state, priority DESC, created_ms);

CREATE TABLE attempts (
    job_id         TEXT NOT NULL REFERENCES jobs (id),
    attempt        INTEGER NOT NULL,
    microscope_id  INTEGER NOT NULL REFERENCES microscopes (id),
    started_ms     INTEGER NOT NULL,
    ended_ms       INTEGER,
    outcome        TEXT,                       -- succeeded, failed, lease_expired, cancelled, timed_out
    PRIMARY KEY (job_id, attempt)
);

CREATE TABLE blobs (
    sha256      TEXT PRIMARY KEY,
    size_bytes  INTEGER NOT NULL,
    created_ms  INTEGER NOT NULL
);

-- One stack per (job, site): the attempt-independent key that makes uploads idempotent.
CREATE TABLE stacks (
    id                   INTEGER PRIMARY KEY,
    job_id               TEXT NOT NULL REFERENCES jobs (id),
    site_index           INTEGER NOT NULL,
    attempt              INTEGER NOT NULL,
    x_steps              INTEGER NOT NULL,
    y_steps              INTEGER NOT NULL,
    outcome              TEXT NOT NULL,
    sharpest_index       INTEGER,
    focused_index        INTEGER,
    fitted_peak_z_steps  REAL,
    warnings_json        TEXT NOT NULL,
    modelled_s           REAL NOT NULL,
    wall_s               REAL NOT NULL,
    diagnostics_json     TEXT NOT NULL,
    content_sha256       TEXT NOT NULL,        -- of the upload body, to tell a retry from a conflict
    created_ms           INTEGER NOT NULL,
    UNIQUE (job_id, site_index)
);

CREATE TABLE stack_images (
    stack_id     INTEGER NOT NULL REFERENCES stacks (id),
    stack_index  INTEGER NOT NULL,
    z_steps      INTEGER NOT NULL,
    sha256       TEXT NOT NULL REFERENCES blobs (sha256),
    PRIMARY KEY (stack_id, stack_index)
);

CREATE TABLE job_events (
    id        INTEGER PRIMARY KEY,
    job_id    TEXT NOT NULL REFERENCES jobs (id),
    at_ms     INTEGER NOT NULL,
    kind      TEXT NOT NULL,
    attempt   INTEGER,
    detail    TEXT NOT NULL
);

CREATE INDEX job_events_by_job ON job_events (job_id, id);
