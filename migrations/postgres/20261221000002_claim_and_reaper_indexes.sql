-- The claim's two searches, each an ordered index walk that stops at the first job it can lock:
-- jobs for any microscope with the objective, and jobs named for one microscope. With one index
-- over every queued job and a filter on the target, a planner whose statistics saw a short queue
-- sorts the whole queue instead (3 ms a claim at 1,500 queued jobs).
CREATE INDEX jobs_queue_by_objective ON jobs (target_objective, priority DESC, created_ms, seq)
    WHERE state = 'queued' AND target_microscope IS NULL;
CREATE INDEX jobs_queue_by_microscope ON jobs (target_microscope, priority DESC, created_ms, seq)
    WHERE state = 'queued' AND target_microscope IS NOT NULL;
-- The reaper's search for jobs past the running-time cap, without reading every finished job.
CREATE INDEX jobs_unfinished_by_start ON jobs (started_ms)
    WHERE state IN ('queued', 'running') AND started_ms IS NOT NULL;
