-- The store's identity, written at the first start: the blob store (data directory or bucket
-- prefix) carries the same one, so a server never sweeps a store of images against a database
-- that is not theirs (an empty, lost or swapped database would otherwise orphan every image).
CREATE TABLE store_identity (
    only_row   INTEGER PRIMARY KEY CHECK (only_row = 1),
    store_id   TEXT NOT NULL,
    created_ms INTEGER NOT NULL
);

-- Failed logins in a row per account (reset by a success), and the timed lock they lead to,
-- which an admin can lift: the per-address limits alone let many addresses share the guessing.
ALTER TABLE users ADD COLUMN failed_logins INTEGER NOT NULL DEFAULT 0;
ALTER TABLE users ADD COLUMN locked_until_ms INTEGER;
