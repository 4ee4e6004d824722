-- A microscope holds at most one running job, as the database's own rule: the claim's one-statement
-- path (no microscope lock) relies on it, and a second concurrent claim by the same microscope
-- fails here instead of leaving it holding two jobs.
DROP INDEX jobs_by_microscope;
CREATE UNIQUE INDEX jobs_one_running_per_microscope ON jobs (microscope_id) WHERE state = 'running';
