//! The lifecycle's writing steps that read the same in every engine's SQL (an event, a final
//! state, an attempt's end, a re-queue, the retry rule, a reported attempt's end, cancellation, the reaper's batch,
//! revocation, and the stored site a refused stack is judged by), written once: `lifecycle_steps!(Conn)`
//! defines them as free functions over the engine's connection type in the calling module.
//! The statements use only what SQLite and PostgreSQL share (`$N` parameters, `RETURNING`).

/// Defines `event`, `finish`, `end_attempt`, `open_attempt`, `requeue`, `end_unsuccessful`,
/// `end_each`, `end_reported`, `cancel_in`, `reap_in`, `revoke_in` and `stored_stack` over
/// `&mut $conn`; `$lock` and
/// `$skip_locked` end the statements that pick rows to change (PostgreSQL's row locks, empty
/// on SQLite, whose one writer already serialises them).
macro_rules! lifecycle_steps {
    ($conn:ty, lock: $lock:literal, skip_locked: $skip_locked:literal) => {
        /// The site's stored stack, if any: the facts `jobs::uploads::judge_unstored` weighs
        /// when a stack's insert wrote nothing.
        async fn stored_stack(
            conn: &mut $conn,
            job_id: &str,
            site_index: u32,
        ) -> Result<Option<StoredSite>, sqlx::Error> {
            let row: Option<(i64, String, String, i64)> = sqlx::query_as(
                "SELECT id, content_sha256, outcome, attempt FROM stacks
                  WHERE job_id = $1 AND site_index = $2",
            )
            .bind(job_id)
            .bind(i64::from(site_index))
            .fetch_optional(conn)
            .await?;
            Ok(
                row.map(|(stack_id, content_sha256, outcome, attempt)| StoredSite {
                    stack_id,
                    content_sha256,
                    outcome,
                    attempt,
                }),
            )
        }

        /// Appends to a job's event log inside the caller's transaction.
        async fn event(
            conn: &mut $conn,
            job_id: &str,
            at_ms: i64,
            kind: EventKind,
            attempt: Option<i64>,
            detail: &str,
        ) -> Result<(), sqlx::Error> {
            sqlx::query(
                "INSERT INTO job_events (job_id, at_ms, kind, attempt, detail)
                 VALUES ($1, $2, $3, $4, $5)",
            )
            .bind(job_id)
            .bind(at_ms)
            .bind(kind.as_str())
            .bind(attempt)
            .bind(detail)
            .execute(conn)
            .await?;
            Ok(())
        }

        /// Puts a job in a final state with its reason; the lease ends and the finishing time is
        /// recorded.
        async fn finish(
            conn: &mut $conn,
            job_id: &str,
            state: JobState,
            now_ms: i64,
            reason: Option<&str>,
        ) -> Result<(), sqlx::Error> {
            sqlx::query(
                "UPDATE jobs SET state = $1, lease_expires_ms = NULL, finished_ms = $2,
                        reason = COALESCE($3, reason) WHERE id = $4",
            )
            .bind(state.as_str())
            .bind(now_ms)
            .bind(reason)
            .bind(job_id)
            .execute(conn)
            .await?;
            Ok(())
        }

        /// Ends an attempt's row, if it has not ended.
        async fn end_attempt(
            conn: &mut $conn,
            job_id: &str,
            attempt: i64,
            now_ms: i64,
            end: AttemptEnd,
        ) -> Result<(), sqlx::Error> {
            sqlx::query(
                "UPDATE attempts SET ended_ms = $1, outcome = $2
                  WHERE job_id = $3 AND attempt = $4 AND ended_ms IS NULL",
            )
            .bind(now_ms)
            .bind(end.as_str())
            .bind(job_id)
            .bind(attempt)
            .execute(conn)
            .await?;
            Ok(())
        }

        /// Opens attempt `attempt` of a job for `agent` with its `claimed` event.
        async fn open_attempt(
            conn: &mut $conn,
            job_id: &str,
            attempt: i64,
            agent: &Agent,
            now_ms: i64,
        ) -> Result<(), sqlx::Error> {
            sqlx::query(
                "INSERT INTO attempts (job_id, attempt, microscope_id, started_ms) VALUES ($1, $2, $3, $4)",
            )
            .bind(job_id)
            .bind(attempt)
            .bind(agent.id)
            .bind(now_ms)
            .execute(&mut *conn)
            .await?;
            let by = format!("by {}", agent.name);
            event(conn, job_id, now_ms, EventKind::Claimed, Some(attempt), &by).await
        }

        /// Back to the queue, stored sites kept; returns whom to wake.
        async fn requeue(conn: &mut $conn, job_id: &str) -> Result<JobTarget, sqlx::Error> {
            let row: Option<(Option<String>, Option<String>, i64)> = sqlx::query_as(
                "UPDATE jobs SET state = 'queued', lease_expires_ms = NULL WHERE id = $1
                 RETURNING target_microscope, target_objective, clinic_id",
            )
            .bind(job_id)
            .fetch_optional(conn)
            .await?;
            Ok(row.map_or(JobTarget::Unknown, |(m, o, clinic)| JobTarget::of(m, o, clinic)))
        }

        /// Ends the attempt of a running job without success and applies the retry rule: back in the
        /// queue, or failed at the limit. Returns whom to wake.
        async fn end_unsuccessful(
            conn: &mut $conn,
            (job_id, attempt, max_attempts): (&str, i64, i64),
            end: AttemptEnd,
            why: &str,
            requeue_detail: &str,
            now_ms: i64,
        ) -> Result<Option<JobTarget>, sqlx::Error> {
            end_attempt(&mut *conn, job_id, attempt, now_ms, end).await?;
            let [a, b, c] = FAILURES.map(AttemptEnd::as_str);
            let (failed,): (i64,) = sqlx::query_as(
                "SELECT COUNT(*) FROM attempts WHERE job_id = $1 AND outcome IN ($2, $3, $4)",
            )
            .bind(job_id)
            .bind(a)
            .bind(b)
            .bind(c)
            .fetch_one(&mut *conn)
            .await?;
            match after_attempt(end, attempt, failed, max_attempts, why) {
                AfterAttempt::Requeue(kind) => {
                    let target = requeue(&mut *conn, job_id).await?;
                    event(conn, job_id, now_ms, kind, Some(attempt), requeue_detail).await?;
                    Ok(Some(target))
                }
                AfterAttempt::Fail(why) => {
                    finish(&mut *conn, job_id, JobState::Failed, now_ms, Some(&why)).await?;
                    event(conn, job_id, now_ms, EventKind::Failed, Some(attempt), &why).await?;
                    Ok(None)
                }
            }
        }

        /// Ends the attempt of each running job `(id, attempt, max_attempts)` the same way.
        async fn end_each(
            conn: &mut $conn,
            jobs: Vec<(String, i64, i64)>,
            end: AttemptEnd,
            why: &str,
            requeue_detail: &str,
            now_ms: i64,
        ) -> Result<Ended, sqlx::Error> {
            let mut ended = Ended::default();
            for (job_id, attempt, max_attempts) in jobs {
                let job = (job_id.as_str(), attempt, max_attempts);
                ended.count(end_unsuccessful(&mut *conn, job, end, why, requeue_detail, now_ms).await?);
            }
            Ok(ended)
        }
        /// Cancels a queued or running job with the reason given, inside the caller's
        /// transaction.
        async fn cancel_in(
            conn: &mut $conn,
            job_id: &str,
            why: &str,
            now_ms: i64,
        ) -> Result<(), JobError> {
            let row: Option<(String, i64)> = sqlx::query_as(concat!(
                "SELECT state, attempt FROM jobs WHERE id = $1",
                $lock
            ))
            .bind(job_id)
            .fetch_optional(&mut *conn)
            .await?;
            let Some((state, attempt)) = row else {
                return Err(JobError::NotFound(format!("no job {job_id}")));
            };
            let state = state_of(&state)?;
            if state.is_final() {
                return Err(JobError::conflict(
                    Conflict::JobFinished,
                    format!("job {job_id} is already {}", state.as_str()),
                ));
            }
            finish(&mut *conn, job_id, JobState::Cancelled, now_ms, Some(why)).await?;
            if state == JobState::Running {
                end_attempt(&mut *conn, job_id, attempt, now_ms, AttemptEnd::Cancelled).await?;
            }
            event(conn, job_id, now_ms, EventKind::Cancelled, None, why).await?;
            Ok(())
        }

        /// One batch of the reaper's work inside the caller's transaction (rows another
        /// transaction holds are skipped where the engine can lock rows).
        async fn reap_in(
            conn: &mut $conn,
            now_ms: i64,
            max_run_ms: i64,
            limit: u32,
        ) -> Result<ReapBatch, JobError> {
            let mut batch = ReapBatch::default();
            let limit_rows = i64::from(limit);
            let over: Vec<(String, String, i64)> = sqlx::query_as(concat!(
                "SELECT id, state, attempt FROM jobs
                  WHERE state IN ('queued', 'running') AND started_ms IS NOT NULL
                    AND started_ms < $2 - $1
                  ORDER BY started_ms LIMIT $3",
                $skip_locked
            ))
            .bind(max_run_ms)
            .bind(now_ms)
            .bind(limit_rows)
            .fetch_all(&mut *conn)
            .await?;
            batch.more |= over.len() >= limit as usize;
            let why = format!(
                "ran past the {} min cap on a job's running time",
                max_run_ms / 60_000
            );
            for (id, state, attempt) in over {
                finish(&mut *conn, &id, JobState::TimedOut, now_ms, Some(&why)).await?;
                if state == JobState::Running.as_str() {
                    end_attempt(&mut *conn, &id, attempt, now_ms, AttemptEnd::TimedOut).await?;
                }
                event(&mut *conn, &id, now_ms, EventKind::TimedOut, None, &why).await?;
                batch.timed_out += 1;
            }
            let expired: Vec<(String, i64, i64)> = sqlx::query_as(concat!(
                "SELECT id, attempt, max_attempts FROM jobs
                  WHERE state = 'running' AND lease_expires_ms < $1
                  ORDER BY lease_expires_ms LIMIT $2",
                $skip_locked
            ))
            .bind(now_ms)
            .bind(limit_rows)
            .fetch_all(&mut *conn)
            .await?;
            batch.more |= expired.len() >= limit as usize;
            batch.expired = end_each(
                conn,
                expired,
                AttemptEnd::LeaseExpired,
                "lease expired",
                "re-queued; completed sites kept",
                now_ms,
            )
            .await?;
            Ok(batch)
        }

        /// Revokes microscope `name` and ends its jobs' attempts under the retry rule, inside
        /// the caller's transaction.
        async fn revoke_in(conn: &mut $conn, name: &str, now_ms: i64) -> Result<Ended, JobError> {
            let row: Option<(i64,)> = sqlx::query_as(
                "UPDATE microscopes SET status = 'revoked' WHERE name = $1 RETURNING id",
            )
            .bind(name)
            .fetch_optional(&mut *conn)
            .await?;
            let Some((id,)) = row else {
                return Err(JobError::NotFound(format!("no microscope named {name}")));
            };
            let held: Vec<(String, i64, i64)> = sqlx::query_as(concat!(
                "SELECT id, attempt, max_attempts FROM jobs
                  WHERE microscope_id = $1 AND state = 'running'",
                $lock
            ))
            .bind(id)
            .fetch_all(&mut *conn)
            .await?;
            let why = format!("microscope {name} was revoked");
            Ok(end_each(conn, held, AttemptEnd::Revoked, &why, &why, now_ms).await?)
        }
        /// Ends attempt `attempt` of a running job that `fence` let through, as its holder
        /// reports: success needs every site stored, and what the sites found decides the job;
        /// a failure goes under the retry rule. Returns whom to wake when the job went back in
        /// the queue.
        async fn end_reported(
            conn: &mut $conn,
            job_id: &str,
            attempt: u32,
            outcome: AttemptOutcome,
            reason: &str,
            fence: &Fenced,
            now_ms: i64,
        ) -> Result<Option<JobTarget>, JobError> {
            let attempt = i64::from(attempt);
            Ok(match outcome {
                AttemptOutcome::Succeeded => {
                    if fence.sites_stored < fence.sites_total {
                        return Err(JobError::conflict(
                            Conflict::SitesMissing,
                            format!(
                                "job {job_id} has {} of {} sites stored; upload the rest first",
                                fence.sites_stored, fence.sites_total
                            ),
                        ));
                    }
                    // The attempt did its work; what its sites found decides the job.
                    let (failed, no_sample): (i64, i64) = sqlx::query_as(
                        "SELECT COUNT(*) FILTER (WHERE outcome = 'failed'),
                                COUNT(*) FILTER (WHERE outcome = 'no_sample')
                           FROM stacks WHERE job_id = $1",
                    )
                    .bind(job_id)
                    .fetch_one(&mut *conn)
                    .await?;
                    let usable = fence
                        .sites_stored
                        .saturating_sub($crate::storage::rows::count(failed))
                        .saturating_sub($crate::storage::rows::count(no_sample));
                    end_attempt(&mut *conn, job_id, attempt, now_ms, AttemptEnd::Succeeded).await?;
                    let (state, kind, why) =
                        match when_every_site_is_stored(usable, $crate::storage::rows::count(failed), $crate::storage::rows::count(no_sample)) {
                            None => (JobState::Succeeded, EventKind::Succeeded, None),
                            Some(why) => (JobState::Failed, EventKind::Failed, Some(why)),
                        };
                    finish(&mut *conn, job_id, state, now_ms, why.as_deref()).await?;
                    let detail = why.as_deref().unwrap_or("");
                    event(&mut *conn, job_id, now_ms, kind, Some(attempt), detail).await?;
                    None
                }
                AttemptOutcome::Failed => {
                    let (max_attempts,): (i64,) =
                        sqlx::query_as("SELECT max_attempts FROM jobs WHERE id = $1")
                            .bind(job_id)
                            .fetch_one(&mut *conn)
                            .await?;
                    let job = (job_id, attempt, max_attempts);
                    end_unsuccessful(&mut *conn, job, AttemptEnd::Failed, reason, reason, now_ms).await?
                }
            })
        }
    };
}
pub(crate) use lifecycle_steps;
