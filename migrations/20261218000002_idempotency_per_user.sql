-- Idempotency keys are each user's own: two coordinators may both use "form-1". The column keeps
-- its UNIQUE constraint and holds `<submitted_by>:<key>` (SQLite cannot change a column's
-- constraint in place).
UPDATE jobs SET idempotency_key = submitted_by || ':' || idempotency_key
 WHERE idempotency_key IS NOT NULL;
