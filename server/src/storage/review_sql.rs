//! The review's reads and writing steps, in SQL both engines speak (a status change, a field
//! mark, a rescan's link, the marks set against the machine's verdicts), written once:
//! `review_steps!(Conn, Pool, lock: …)` defines them as free functions in the calling module,
//! beside `lifecycle_steps!`'s `event`. Each write judges by the domain's rules
//! ([`crate::jobs::review`]) what it read under the job's lock.

/// Defines `read_review`, `set_review_in`, `mark_field_in`, `link_rescan_in`, `read_objective`
/// and `read_marked_stacks`; `$lock` ends the statement that reads the job a write judges
/// (PostgreSQL's row lock, empty on SQLite, whose one writer already serialises them).
macro_rules! review_steps {
    ($conn:ty, $pool:ty, lock: $lock:literal) => {
        /// A job's review with its marks and rescans, if the job exists.
        async fn read_review(
            pool: $pool,
            job_id: &str,
        ) -> Result<Option<bloodscan_protocol::review::ReviewView>, JobError> {
            use bloodscan_protocol::review::{FieldMark, FieldMarkView, ReviewView};
            type ReviewRow = (String, Option<String>, Option<i64>, Option<String>, Option<String>);
            let row: Option<ReviewRow> = sqlx::query_as(
                "SELECT review_status, reviewed_by, reviewed_ms, review_comment, rescan_of
                   FROM jobs WHERE id = $1",
            )
            .bind(job_id)
            .fetch_optional(pool)
            .await?;
            let Some((status, reviewer, at_ms, comment, rescan_of)) = row else {
                return Ok(None);
            };
            let marks: Vec<(i64, String, Option<String>, String, i64)> = sqlx::query_as(
                "SELECT site_index, mark, note, marked_by, marked_ms FROM field_marks
                  WHERE job_id = $1 ORDER BY site_index",
            )
            .bind(job_id)
            .fetch_all(pool)
            .await?;
            let rescans: Vec<(String,)> = sqlx::query_as(
                "SELECT id FROM jobs WHERE rescan_of = $1 ORDER BY created_ms, id",
            )
            .bind(job_id)
            .fetch_all(pool)
            .await?;
            let marks = marks
                .into_iter()
                .map(|(site, mark, note, by, at_ms)| {
                    Ok(FieldMarkView {
                        site_index: crate::storage::rows::count(site),
                        mark: FieldMark::parse(&mark)
                            .ok_or_else(|| JobError::Store(format!("field mark `{mark}`")))?,
                        note,
                        by,
                        at_ms,
                    })
                })
                .collect::<Result<Vec<_>, JobError>>()?;
            Ok(Some(ReviewView {
                job_id: job_id.to_owned(),
                status: crate::storage::rows::review_status_of(&status)?,
                reviewer,
                at_ms,
                comment,
                marks,
                rescan_of,
                rescans: rescans.into_iter().map(|(id,)| id).collect(),
            }))
        }

        /// The job's state under its lock; not found for no such job.
        async fn review_state(conn: &mut $conn, job_id: &str) -> Result<JobState, JobError> {
            let row: Option<(String,)> =
                sqlx::query_as(concat!("SELECT state FROM jobs WHERE id = $1", $lock))
                    .bind(job_id)
                    .fetch_optional(&mut *conn)
                    .await?;
            match row {
                Some((state,)) => crate::storage::rows::state_of(&state),
                None => Err(JobError::NotFound(format!("no job {job_id}"))),
            }
        }

        /// Sets a job's review status as the rule allows, with its event.
        async fn set_review_in(
            conn: &mut $conn,
            change: &crate::jobs::review::StatusChange<'_>,
        ) -> Result<(), JobError> {
            use crate::jobs::review::{ReviewFacts, judge_status, status_event};
            let state = review_state(conn, change.job_id).await?;
            let open: Vec<(String,)> = sqlx::query_as(
                "SELECT id FROM jobs WHERE rescan_of = $1 AND state IN ('queued', 'running')
                  ORDER BY created_ms, id",
            )
            .bind(change.job_id)
            .fetch_all(&mut *conn)
            .await?;
            let facts = ReviewFacts {
                state,
                open_rescans: open.into_iter().map(|(id,)| id).collect(),
            };
            judge_status(&facts, change.status)?;
            sqlx::query(
                "UPDATE jobs SET review_status = $1, reviewed_by = $2, reviewed_ms = $3,
                        review_comment = $4 WHERE id = $5",
            )
            .bind(change.status.as_str())
            .bind(change.by)
            .bind(change.now_ms)
            .bind(change.comment)
            .bind(change.job_id)
            .execute(&mut *conn)
            .await?;
            event(
                conn,
                change.job_id,
                change.now_ms,
                EventKind::Reviewed,
                None,
                &status_event(change),
            )
            .await?;
            Ok(())
        }

        /// Sets or clears a stored field's mark, with its event; the first mark on an
        /// unreviewed scan puts it in review.
        async fn mark_field_in(
            conn: &mut $conn,
            change: &crate::jobs::review::MarkChange<'_>,
        ) -> Result<(), JobError> {
            use crate::jobs::review::{judge_mark, mark_event};
            review_state(conn, change.job_id).await?;
            let (stored,): (i64,) = sqlx::query_as(
                "SELECT COUNT(*) FROM stacks WHERE job_id = $1 AND site_index = $2",
            )
            .bind(change.job_id)
            .bind(i64::from(change.site_index))
            .fetch_one(&mut *conn)
            .await?;
            judge_mark(change.job_id, change.site_index, stored > 0)?;
            match change.mark {
                Some(mark) => {
                    sqlx::query(
                        "INSERT INTO field_marks (job_id, site_index, mark, note, marked_by,
                                                  marked_ms)
                         VALUES ($1, $2, $3, $4, $5, $6)
                         ON CONFLICT (job_id, site_index) DO UPDATE
                            SET mark = excluded.mark, note = excluded.note,
                                marked_by = excluded.marked_by, marked_ms = excluded.marked_ms",
                    )
                    .bind(change.job_id)
                    .bind(i64::from(change.site_index))
                    .bind(mark.as_str())
                    .bind(change.note)
                    .bind(change.by)
                    .bind(change.now_ms)
                    .execute(&mut *conn)
                    .await?;
                    sqlx::query(
                        "UPDATE jobs SET review_status = 'in_review', reviewed_by = $2,
                                reviewed_ms = $3
                          WHERE id = $1 AND review_status = 'unreviewed'",
                    )
                    .bind(change.job_id)
                    .bind(change.by)
                    .bind(change.now_ms)
                    .execute(&mut *conn)
                    .await?;
                }
                None => {
                    sqlx::query("DELETE FROM field_marks WHERE job_id = $1 AND site_index = $2")
                        .bind(change.job_id)
                        .bind(i64::from(change.site_index))
                        .execute(&mut *conn)
                        .await?;
                }
            }
            event(
                conn,
                change.job_id,
                change.now_ms,
                EventKind::FieldMarked,
                None,
                &mark_event(change),
            )
            .await?;
            Ok(())
        }

        /// Links a new rescan to the scan it redoes fields of, in the submission's transaction:
        /// the original's review waits for the rescan, and both logs say so.
        async fn link_rescan_in(
            conn: &mut $conn,
            job: &NewJob<'_>,
            original: &str,
        ) -> Result<(), JobError> {
            review_state(conn, original).await?;
            let sites = crate::jobs::review::site_list(job.spec.sites.as_deref().unwrap_or(&[]));
            sqlx::query(
                "UPDATE jobs SET review_status = 'rescan_requested', reviewed_by = $2,
                        reviewed_ms = $3 WHERE id = $1",
            )
            .bind(original)
            .bind(job.username)
            .bind(job.now_ms)
            .execute(&mut *conn)
            .await?;
            let detail = format!("{sites} to be scanned again as job {} by {}", job.id, job.username);
            event(conn, original, job.now_ms, EventKind::RescanRequested, None, &detail).await?;
            let detail = format!("rescan of {sites} of job {original}");
            event(conn, job.id, job.now_ms, EventKind::RescanRequested, None, &detail).await?;
            Ok(())
        }

        /// The objective a microscope was enrolled with, if it is known.
        async fn read_objective(pool: $pool, microscope: &str) -> Result<Option<String>, JobError> {
            let row: Option<(Option<String>,)> =
                sqlx::query_as("SELECT objective FROM microscopes WHERE name = $1")
                    .bind(microscope)
                    .fetch_optional(pool)
                    .await?;
            Ok(row.and_then(|(objective,)| objective))
        }

        /// Every marked field with the machine's verdict on it and the microscope whose attempt
        /// stored it (optionally only that microscope's), newest mark first.
        async fn read_marked_stacks(
            pool: $pool,
            scope: crate::jobs::access::Scope,
            microscope: Option<&str>,
        ) -> Result<Vec<crate::jobs::store::MarkedStack>, JobError> {
            use bloodscan_protocol::review::FieldMark;
            type MarkedRow = (String, String, String, i64, String, String, String, i64);
            let rows: Vec<MarkedRow> = sqlx::query_as(concat!(
                "SELECT m.name, c.name, s.job_id, s.site_index, s.outcome, s.warnings_json, f.mark,
                        f.marked_ms
                   FROM field_marks f
                   JOIN stacks s ON s.job_id = f.job_id AND s.site_index = f.site_index
                   JOIN attempts a ON a.job_id = s.job_id AND a.attempt = s.attempt
                   JOIN microscopes m ON m.id = a.microscope_id
                   JOIN jobs j ON j.id = s.job_id
                   JOIN clinics c ON c.id = j.clinic_id
                  WHERE (CAST($1 AS TEXT) IS NULL OR m.name = $1) AND ",
                crate::storage::clinic_sql::in_scope!("$2", "$3"),
                " ORDER BY f.marked_ms DESC, s.job_id, s.site_index"
            ))
            .bind(microscope)
            .bind(scope.all)
            .bind(scope.user_id)
            .fetch_all(pool)
            .await?;
            rows.into_iter()
                .map(|(microscope, clinic, job_id, site, outcome, warnings_json, mark, marked_ms)| {
                    Ok(crate::jobs::store::MarkedStack {
                        microscope,
                        clinic,
                        job_id,
                        site_index: crate::storage::rows::count(site),
                        machine_flagged: crate::jobs::review::machine_flagged(
                            &outcome,
                            warnings_json != "[]",
                        ),
                        machine_usable: !matches!(outcome.as_str(), "failed" | "no_sample"),
                        mark: FieldMark::parse(&mark)
                            .ok_or_else(|| JobError::Store(format!("field mark `{mark}`")))?,
                        marked_ms,
                    })
                })
                .collect()
        }
    };
}
pub(crate) use review_steps;
