//! The job store's clinic steps that read the same in every engine's SQL, written once: the
//! scoping rule of `jobs::access` as a SQL condition ([`in_scope!`]), and
//! `clinic_steps!(Conn, Pool, lock: …)`, which defines the clinic list, a blob's visibility,
//! the depth by clinic and a microscope's move as free functions in the calling module.

/// The condition that job `j` is within the scope bound at parameters `$all` (every clinic's)
/// and `$user` (else the clinics that user holds a role in): `jobs::access::Scope` in SQL.
macro_rules! in_scope {
    ($all:literal, $user:literal) => {
        concat!(
            "(",
            $all,
            " OR j.clinic_id IN (SELECT r.clinic_id FROM user_roles r WHERE r.user_id = ",
            $user,
            "))"
        )
    };
}
pub(crate) use in_scope;

/// Every clinic as (id, name), by name: the one statement both stores list clinics with.
pub(crate) const CLINICS: &str = "SELECT id, name FROM clinics ORDER BY name";

/// Defines `read_clinics`, `read_blob_visible`, `read_depth`, `target_in_clinic` and `move_in` over the engine's
/// pool `$pool` and connection `$conn`; `$lock` ends the statements that pick rows to change
/// (PostgreSQL's row locks, empty on SQLite).
macro_rules! clinic_steps {
    ($conn:ty, $pool:ty, lock: $lock:literal) => {
        async fn read_clinics(pool: $pool) -> Result<Vec<(i64, String)>, JobError> {
            Ok(sqlx::query_as(crate::storage::clinic_sql::CLINICS)
                .fetch_all(pool)
                .await?)
        }

        async fn read_blob_visible(
            pool: $pool,
            sha256: &str,
            scope: crate::jobs::access::Scope,
        ) -> Result<bool, JobError> {
            let (n,): (i64,) = sqlx::query_as(concat!(
                "SELECT COUNT(*) FROM job_blobs h JOIN jobs j ON j.id = h.job_id
                  WHERE h.sha256 = $1 AND ",
                crate::storage::clinic_sql::in_scope!("$2", "$3")
            ))
            .bind(sha256)
            .bind(scope.all)
            .bind(scope.user_id)
            .fetch_one(pool)
            .await?;
            Ok(n > 0)
        }

        async fn read_depth(pool: $pool) -> Result<Vec<(String, JobState, i64)>, JobError> {
            let rows: Vec<(String, String, i64)> = sqlx::query_as(
                "SELECT c.name, j.state, COUNT(*) FROM jobs j JOIN clinics c ON c.id = j.clinic_id
                  GROUP BY c.name, j.state",
            )
            .fetch_all(pool)
            .await?;
            let clinics = read_clinics(pool).await?;
            Ok(crate::storage::rows::depth_by_clinic(&clinics, &rows))
        }

        /// Refuses a target microscope that is not registered in the job's clinic (an unknown
        /// one reads the same: no clinic learns another's microscopes' names).
        async fn target_in_clinic(
            conn: &mut $conn,
            microscope: Option<&str>,
            clinic_id: i64,
        ) -> Result<(), JobError> {
            let Some(name) = microscope else {
                return Ok(());
            };
            let found: Option<(i64,)> =
                sqlx::query_as("SELECT id FROM microscopes WHERE name = $1 AND clinic_id = $2")
                    .bind(name)
                    .bind(clinic_id)
                    .fetch_optional(&mut *conn)
                    .await?;
            match found {
                Some(_) => Ok(()),
                None => Err(crate::validate::Invalid::new(
                    "spec.target.microscope",
                    format!("no microscope named `{name}` is registered in this scan's clinic"),
                )
                .into()),
            }
        }

        /// Moves a microscope to another clinic, logging it on the job it runs.
        async fn move_in(
            conn: &mut $conn,
            name: &str,
            clinic_id: i64,
            now_ms: i64,
        ) -> Result<Option<bloodscan_protocol::clinics::Moved>, JobError> {
            let row: Option<(i64, String)> = sqlx::query_as(concat!(
                "SELECT m.id, c.name FROM microscopes m JOIN clinics c ON c.id = m.clinic_id
                  WHERE m.name = $1",
                $lock
            ))
            .bind(name)
            .fetch_optional(&mut *conn)
            .await?;
            let Some((id, from)) = row else {
                return Ok(None);
            };
            let (to,): (String,) = sqlx::query_as("SELECT name FROM clinics WHERE id = $1")
                .bind(clinic_id)
                .fetch_one(&mut *conn)
                .await?;
            sqlx::query("UPDATE microscopes SET clinic_id = $1 WHERE id = $2")
                .bind(clinic_id)
                .bind(id)
                .execute(&mut *conn)
                .await?;
            let running: Option<(String, i64)> = sqlx::query_as(concat!(
                "SELECT id, attempt FROM jobs WHERE state = 'running' AND microscope_id = $1",
                $lock
            ))
            .bind(id)
            .fetch_optional(&mut *conn)
            .await?;
            if let Some((job_id, attempt)) = &running
                && from != to
            {
                let detail = format!(
                    "microscope {name} moved from clinic {from} to clinic {to}; this scan finishes under {from}"
                );
                event(
                    &mut *conn,
                    job_id,
                    now_ms,
                    EventKind::MicroscopeMoved,
                    Some(*attempt),
                    &detail,
                )
                .await?;
            }
            Ok(Some(bloodscan_protocol::clinics::Moved {
                microscope: name.to_owned(),
                from,
                to,
                running_job: running.map(|(job_id, _)| job_id),
            }))
        }
    };
}
pub(crate) use clinic_steps;
