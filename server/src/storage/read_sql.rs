//! The job store's reads that read the same in every engine's SQL (events, depth, stacks,
//! diagnostics, sites, blob sizes), written once: `job_reads!(Pool)` defines them as free
//! functions over the engine's read pool in the calling module.

/// Defines the shared reads over `$pool` (`&SqlitePool`, `&PgPool`).
macro_rules! job_reads {
    ($pool:ty) => {
        async fn read_events(pool: $pool, id: &str) -> Result<Vec<JobEvent>, JobError> {
            let rows: Vec<(i64, String, Option<i64>, String)> = sqlx::query_as(
                "SELECT at_ms, kind, attempt, detail FROM job_events WHERE job_id = $1 ORDER BY id",
            )
            .bind(id)
            .fetch_all(pool)
            .await?;
            Ok(rows
                .into_iter()
                .map(|(at_ms, kind, attempt, detail)| JobEvent {
                    at_ms,
                    kind,
                    attempt: attempt.and_then(|a| u32::try_from(a).ok()),
                    detail,
                })
                .collect())
        }

        async fn read_oldest_queued_ms(pool: $pool) -> Result<Option<i64>, JobError> {
            let (oldest,): (Option<i64>,) =
                sqlx::query_as("SELECT MIN(created_ms) FROM jobs WHERE state = 'queued'")
                    .fetch_one(pool)
                    .await?;
            Ok(oldest)
        }

        async fn read_stacks(pool: $pool, job_id: &str) -> Result<Vec<StackSummary>, JobError> {
            let rows: Vec<StackRow> = sqlx::query_as(
                "SELECT id, site_index, attempt, x_steps, y_steps, outcome, sharpest_index,
                        fitted_peak_z_steps, warnings_json, modelled_s
                   FROM stacks WHERE job_id = $1 ORDER BY site_index",
            )
            .bind(job_id)
            .fetch_all(pool)
            .await?;
            let images: Vec<(i64, String)> = sqlx::query_as(
                "SELECT i.stack_id, i.sha256 FROM stack_images i JOIN stacks s ON s.id = i.stack_id
                  WHERE s.job_id = $1 ORDER BY i.stack_id, i.stack_index",
            )
            .bind(job_id)
            .fetch_all(pool)
            .await?;
            stack_summaries(rows, images)
        }

        async fn read_diagnostics(
            pool: $pool,
            job_id: &str,
            site_index: u32,
        ) -> Result<Option<StackDiagnostics>, JobError> {
            let row: Option<(String,)> = sqlx::query_as(
                "SELECT diagnostics_json FROM stacks WHERE job_id = $1 AND site_index = $2",
            )
            .bind(job_id)
            .bind(i64::from(site_index))
            .fetch_optional(pool)
            .await?;
            row.map(|(json,)| diagnostics_of(&json)).transpose()
        }

        async fn read_site_records(
            pool: $pool,
            job_id: &str,
            site: Option<u32>,
        ) -> Result<Vec<SiteRecord>, JobError> {
            let site = site.map(i64::from);
            let rows: Vec<SiteRow> = sqlx::query_as(
                "SELECT id, site_index, attempt, x_steps, y_steps, diagnostics_json, created_ms FROM stacks
                  WHERE job_id = $1 AND (CAST($2 AS BIGINT) IS NULL OR site_index = $2) ORDER BY site_index",
            )
            .bind(job_id)
            .bind(site)
            .fetch_all(pool)
            .await?;
            let images: Vec<(i64, i64, i64, String)> = sqlx::query_as(
                "SELECT i.stack_id, i.stack_index, i.z_steps, i.sha256 FROM stack_images i
                   JOIN stacks s ON s.id = i.stack_id
                  WHERE s.job_id = $1 AND (CAST($2 AS BIGINT) IS NULL OR s.site_index = $2)
                  ORDER BY i.stack_id, i.stack_index",
            )
            .bind(job_id)
            .bind(site)
            .fetch_all(pool)
            .await?;
            site_records(rows, images)
        }

        async fn read_blob_size(
            pool: $pool,
            sha256: &str) -> Result<Option<u64>, JobError> {
            let row: Option<(i64,)> = sqlx::query_as("SELECT size_bytes FROM blobs WHERE sha256 = $1")
                .bind(sha256)
                .fetch_optional(pool)
                .await?;
            Ok(row.map(|(n,)| u64::try_from(n).unwrap_or(0)))
        }

        async fn read_held_blob_size(
            pool: $pool,
            job_id: &str, sha256: &str) -> Result<Option<u64>, JobError> {
            let row: Option<(i64,)> = sqlx::query_as(
                "SELECT b.size_bytes FROM job_blobs h JOIN blobs b ON b.sha256 = h.sha256
                  WHERE h.job_id = $1 AND h.sha256 = $2",
            )
            .bind(job_id)
            .bind(sha256)
            .fetch_optional(pool)
            .await?;
            Ok(row.map(|(n,)| u64::try_from(n).unwrap_or(0)))
        }

        async fn read_store_identity(pool: $pool) -> Result<Option<String>, JobError> {
            let row: Option<(String,)> =
                sqlx::query_as("SELECT store_id FROM store_identity WHERE only_row = 1")
                    .fetch_optional(pool)
                    .await?;
            Ok(row.map(|(id,)| id))
        }

        async fn read_recorded_blobs(pool: $pool) -> Result<u64, JobError> {
            let (n,): (i64,) = sqlx::query_as("SELECT COUNT(*) FROM blobs")
                .fetch_one(pool)
                .await?;
            Ok(u64::try_from(n).unwrap_or(0))
        }

        async fn read_site_positions(
            pool: $pool,
            job_id: &str,
            around: u32,
        ) -> Result<Option<crate::jobs::grid::Neighbourhood>, JobError> {
            // Two rows either side of the widest grid (100 columns); the caller narrows it to the
            // job's own grid.
            let reach = 2 * i64::from(bloodscan_protocol::MAX_GRID_SIDE) + 1;
            let rows: Vec<(String, Option<i64>, Option<i64>, Option<i64>)> = sqlx::query_as(
                "SELECT j.spec_json, s.site_index, s.x_steps, s.y_steps FROM jobs j
                   LEFT JOIN stacks s ON s.job_id = j.id AND s.site_index BETWEEN $2 AND $3
                  WHERE j.id = $1 ORDER BY s.site_index",
            )
            .bind(job_id)
            .bind(i64::from(around) - reach)
            .bind(i64::from(around) + reach)
            .fetch_all(pool)
            .await?;
            let Some((spec_json, ..)) = rows.first() else {
                return Ok(None);
            };
            let spec = crate::storage::rows::spec_of(job_id, spec_json)?;
            let grid = spec.grid;
            let range = crate::jobs::grid::neighbourhood(&grid, around);
            let placed = rows
                .iter()
                .filter_map(|&(_, site, x_steps, y_steps)| {
                    let site_index = u32::try_from(site?).ok()?;
                    range.contains(&site_index).then_some(crate::jobs::grid::Placed {
                        site_index,
                        x_steps: x_steps?,
                        y_steps: y_steps?,
                    })
                })
                .collect();
            Ok(Some(crate::jobs::grid::Neighbourhood {
                grid,
                placed,
                sites: spec.sites,
            }))
        }
    };
}
pub(crate) use job_reads;
