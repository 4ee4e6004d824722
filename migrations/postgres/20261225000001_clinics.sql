-- Clinics: one server for many health facilities. Every microscope and every job belongs to one
-- clinic; people hold a role per clinic (coordinator or reviewer) and may hold a global one
-- (admin: everything; programme: every clinic's figures, no sample ids). What a single-clinic
-- server held moves into the clinic `default` (id 1), and each user keeps what they could do:
-- a coordinator or reviewer holds that role in it, an admin stays a global admin.
CREATE TABLE clinics (
    id          BIGSERIAL PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE,
    created_ms  BIGINT NOT NULL
);
INSERT INTO clinics (id, name, created_ms) VALUES (1, 'default', 0);
SELECT setval(pg_get_serial_sequence('clinics', 'id'), 1);

ALTER TABLE microscopes ADD COLUMN clinic_id BIGINT NOT NULL DEFAULT 1 REFERENCES clinics (id);
-- The clinic a job was submitted in: fixed for good, whatever later happens to its microscope.
ALTER TABLE jobs ADD COLUMN clinic_id BIGINT NOT NULL DEFAULT 1 REFERENCES clinics (id);
CREATE INDEX jobs_by_clinic ON jobs (clinic_id, created_ms);

CREATE TABLE user_roles (
    user_id     BIGINT NOT NULL REFERENCES users (id) ON DELETE CASCADE,
    clinic_id   BIGINT NOT NULL REFERENCES clinics (id),
    role        TEXT NOT NULL CHECK (role IN ('coordinator', 'reviewer')),
    PRIMARY KEY (user_id, clinic_id)
);
CREATE INDEX user_roles_by_clinic ON user_roles (clinic_id);
INSERT INTO user_roles (user_id, clinic_id, role)
     SELECT id, 1, role FROM users WHERE role IN ('coordinator', 'reviewer');

ALTER TABLE users ADD COLUMN global_role TEXT CHECK (global_role IN ('admin', 'programme'));
UPDATE users SET global_role = 'admin' WHERE role = 'admin';
ALTER TABLE users DROP COLUMN role;
