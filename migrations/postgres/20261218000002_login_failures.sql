-- Failed logins counted where every replica sees them (server/src/ratelimit.rs): one row per
-- failure and key (a digest of user name and address, or of the address), dropped once older
-- than the window.
CREATE TABLE login_failures (
    id BIGSERIAL PRIMARY KEY,
    key BYTEA NOT NULL,
    at_ms BIGINT NOT NULL
);
CREATE INDEX login_failures_by_key ON login_failures (key, at_ms);
CREATE INDEX login_failures_by_age ON login_failures (at_ms);
