//! The SQL of the [`AccountStore`](crate::accounts::AccountStore), written once for every
//! engine: the statements are plain SQL both SQLite and PostgreSQL speak (`$N` parameters,
//! `ON CONFLICT … DO NOTHING`, `RETURNING`), and each engine supplies only how it reads (a
//! pool) and how it opens a writing transaction (SQLite's group-commit writer, PostgreSQL's
//! pool), as `account_store!(Type, |this| read, |this| write)`.

/// Implements `AccountStore` for `$store` with the engine's read executor and transaction.
macro_rules! account_store {
    ($store:ty, |$this:ident| read: $read:expr, write: $write:expr) => {
        #[async_trait]
        impl AccountStore for $store {
            async fn add_user(
                &self,
                username: &str,
                password_hash: &str,
                global_role: Option<&str>,
                clinic_role: Option<(i64, &str)>,
                now_ms: i64,
            ) -> Result<bool, AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                let id: Option<(i64,)> = sqlx::query_as(
                    "INSERT INTO users (username, password_hash, global_role, created_ms) VALUES ($1, $2, $3, $4)
                     ON CONFLICT (username) DO NOTHING RETURNING id",
                )
                .bind(username)
                .bind(password_hash)
                .bind(global_role)
                .bind(now_ms)
                .fetch_optional(&mut *tx)
                .await?;
                let Some((id,)) = id else {
                    tx.rollback().await?;
                    return Ok(false);
                };
                if let Some((clinic_id, role)) = clinic_role {
                    sqlx::query("INSERT INTO user_roles (user_id, clinic_id, role) VALUES ($1, $2, $3)")
                        .bind(id)
                        .bind(clinic_id)
                        .bind(role)
                        .execute(&mut *tx)
                        .await?;
                }
                tx.commit().await?;
                Ok(true)
            }

            async fn change_role(
                &self,
                username: &str,
                change: RoleChange<'_>,
            ) -> Result<Option<u64>, AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                let user: Option<(i64,)> = sqlx::query_as("SELECT id FROM users WHERE username = $1")
                    .bind(username)
                    .fetch_optional(&mut *tx)
                    .await?;
                let Some((id,)) = user else {
                    tx.rollback().await?;
                    return Ok(None);
                };
                match change {
                    RoleChange::Clinic(clinic_id, Some(role)) => {
                        sqlx::query(
                            "INSERT INTO user_roles (user_id, clinic_id, role) VALUES ($1, $2, $3)
                             ON CONFLICT (user_id, clinic_id) DO UPDATE SET role = excluded.role",
                        )
                        .bind(id)
                        .bind(clinic_id)
                        .bind(role)
                        .execute(&mut *tx)
                        .await?;
                    }
                    RoleChange::Clinic(clinic_id, None) => {
                        sqlx::query("DELETE FROM user_roles WHERE user_id = $1 AND clinic_id = $2")
                            .bind(id)
                            .bind(clinic_id)
                            .execute(&mut *tx)
                            .await?;
                    }
                    RoleChange::Global(role) => {
                        sqlx::query("UPDATE users SET global_role = $1 WHERE id = $2")
                            .bind(role)
                            .bind(id)
                            .execute(&mut *tx)
                            .await?;
                    }
                }
                // Someone with no role left has nothing to be logged in for.
                let ended = sqlx::query(
                    "DELETE FROM user_sessions WHERE user_id = $1
                        AND NOT EXISTS (SELECT 1 FROM users WHERE id = $1 AND global_role IS NOT NULL)
                        AND NOT EXISTS (SELECT 1 FROM user_roles WHERE user_id = $1)",
                )
                .bind(id)
                .execute(&mut *tx)
                .await?
                .rows_affected();
                tx.commit().await?;
                Ok(Some(ended))
            }

            async fn roles(&self, username: &str) -> Result<Option<RolesRecord>, AccountError> {
                let pool = $crate::storage::account_sql::read!(self, $this, $read);
                let user: Option<(i64, Option<String>)> =
                    sqlx::query_as("SELECT id, global_role FROM users WHERE username = $1")
                        .bind(username)
                        .fetch_optional(pool)
                        .await?;
                let Some((id, global_role)) = user else {
                    return Ok(None);
                };
                let memberships: Vec<(String, String)> = sqlx::query_as(
                    "SELECT c.name, r.role FROM user_roles r JOIN clinics c ON c.id = r.clinic_id
                      WHERE r.user_id = $1 ORDER BY c.name",
                )
                .bind(id)
                .fetch_all(pool)
                .await?;
                Ok(Some(RolesRecord { global_role, memberships }))
            }

            async fn add_clinic(&self, name: &str, now_ms: i64) -> Result<bool, AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                let done = sqlx::query(
                    "INSERT INTO clinics (name, created_ms) VALUES ($1, $2) ON CONFLICT (name) DO NOTHING",
                )
                .bind(name)
                .bind(now_ms)
                .execute(&mut *tx)
                .await?
                .rows_affected();
                tx.commit().await?;
                Ok(done > 0)
            }

            async fn rename_clinic(&self, name: &str, new_name: &str) -> Result<Renamed, AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                let taken: Option<(i64,)> = sqlx::query_as("SELECT id FROM clinics WHERE name = $1")
                    .bind(new_name)
                    .fetch_optional(&mut *tx)
                    .await?;
                if taken.is_some() {
                    tx.rollback().await?;
                    return Ok(Renamed::NameTaken);
                }
                let done = sqlx::query("UPDATE clinics SET name = $1 WHERE name = $2")
                    .bind(new_name)
                    .bind(name)
                    .execute(&mut *tx)
                    .await?
                    .rows_affected();
                if done == 0 {
                    tx.rollback().await?;
                    return Ok(Renamed::NoClinic);
                }
                tx.commit().await?;
                Ok(Renamed::Done)
            }

            async fn clinic_ids(&self) -> Result<Vec<(i64, String)>, AccountError> {
                Ok(sqlx::query_as($crate::storage::clinic_sql::CLINICS)
                    .fetch_all($crate::storage::account_sql::read!(self, $this, $read))
                    .await?)
            }

            async fn clinics(&self) -> Result<Vec<bloodscan_protocol::clinics::ClinicView>, AccountError> {
                let rows: Vec<(String, i64, i64, i64)> = sqlx::query_as(
                    "SELECT c.name,
                            (SELECT COUNT(*) FROM microscopes m WHERE m.clinic_id = c.id),
                            (SELECT COUNT(*) FROM user_roles r WHERE r.clinic_id = c.id),
                            (SELECT COUNT(*) FROM jobs j WHERE j.clinic_id = c.id)
                       FROM clinics c ORDER BY c.name",
                )
                .fetch_all($crate::storage::account_sql::read!(self, $this, $read))
                .await?;
                Ok(rows
                    .into_iter()
                    .map(|(name, microscopes, people, jobs)| bloodscan_protocol::clinics::ClinicView {
                        name,
                        microscopes: u32::try_from(microscopes).unwrap_or(0),
                        people: u32::try_from(people).unwrap_or(0),
                        jobs: u32::try_from(jobs).unwrap_or(0),
                    })
                    .collect())
            }

            async fn credentials(&self, username: &str) -> Result<Option<Credentials>, AccountError> {
                let row: Option<(i64, String, i64, Option<i64>)> = sqlx::query_as(
                    "SELECT id, password_hash, CAST(failed_logins AS BIGINT), locked_until_ms
                       FROM users WHERE username = $1",
                )
                .bind(username)
                .fetch_optional($crate::storage::account_sql::read!(self, $this, $read))
                .await?;
                Ok(row.map(|(id, password_hash, failed_logins, locked_until_ms)| Credentials {
                    id,
                    password_hash,
                    failed_logins,
                    locked_until_ms,
                }))
            }

            async fn note_failed_login(
                &self,
                id: i64,
                limit: i64,
                lock_until_ms: i64,
            ) -> Result<(), AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                sqlx::query(
                    "UPDATE users SET failed_logins = failed_logins + 1,
                            locked_until_ms = CASE WHEN failed_logins + 1 >= $2 THEN $3
                                                   ELSE locked_until_ms END
                      WHERE id = $1",
                )
                .bind(id)
                .bind(limit)
                .bind(lock_until_ms)
                .execute(&mut *tx)
                .await?;
                tx.commit().await?;
                Ok(())
            }

            async fn clear_failed_logins(&self, id: i64) -> Result<(), AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                sqlx::query("UPDATE users SET failed_logins = 0, locked_until_ms = NULL WHERE id = $1")
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
                Ok(())
            }

            async fn unlock_user(&self, username: &str) -> Result<bool, AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                let done = sqlx::query(
                    "UPDATE users SET failed_logins = 0, locked_until_ms = NULL WHERE username = $1",
                )
                .bind(username)
                .execute(&mut *tx)
                .await?
                .rows_affected();
                tx.commit().await?;
                Ok(done > 0)
            }

            async fn open_session(
                &self,
                token_sha256: &str,
                user_id: i64,
                now_ms: i64,
                expires_ms: i64,
            ) -> Result<(), AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                sqlx::query(
                    "INSERT INTO user_sessions (token_sha256, user_id, created_ms, expires_ms)
                     VALUES ($1, $2, $3, $4)",
                )
                .bind(token_sha256)
                .bind(user_id)
                .bind(now_ms)
                .bind(expires_ms)
                .execute(&mut *tx)
                .await?;
                tx.commit().await?;
                Ok(())
            }

            async fn session(&self, token_sha256: &str) -> Result<Option<SessionRecord>, AccountError> {
                // One read: the session's user with a row per clinic role (none: one row of NULLs).
                let rows: Vec<(i64, String, Option<String>, i64, Option<i64>, Option<String>, Option<String>)> =
                    sqlx::query_as(
                        "SELECT u.id, u.username, u.global_role, s.expires_ms, c.id, c.name, r.role
                           FROM user_sessions s JOIN users u ON u.id = s.user_id
                           LEFT JOIN user_roles r ON r.user_id = u.id
                           LEFT JOIN clinics c ON c.id = r.clinic_id
                          WHERE s.token_sha256 = $1 ORDER BY c.name",
                    )
                    .bind(token_sha256)
                    .fetch_all($crate::storage::account_sql::read!(self, $this, $read))
                    .await?;
                let Some((user_id, username, global_role, expires_ms, ..)) = rows.first().cloned() else {
                    return Ok(None);
                };
                let memberships = rows
                    .into_iter()
                    .filter_map(|(.., id, name, role)| Some((id?, name?, role?)))
                    .collect();
                Ok(Some(SessionRecord {
                    user_id,
                    username,
                    global_role,
                    expires_ms,
                    memberships,
                }))
            }

            async fn end_session(&self, token_sha256: &str) -> Result<(), AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                sqlx::query("DELETE FROM user_sessions WHERE token_sha256 = $1")
                    .bind(token_sha256)
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
                Ok(())
            }

            async fn end_sessions_of(&self, username: &str) -> Result<Option<u64>, AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                let user: Option<(i64,)> = sqlx::query_as("SELECT id FROM users WHERE username = $1")
                    .bind(username)
                    .fetch_optional(&mut *tx)
                    .await?;
                let Some((id,)) = user else {
                    tx.rollback().await?;
                    return Ok(None);
                };
                let ended = sqlx::query("DELETE FROM user_sessions WHERE user_id = $1")
                    .bind(id)
                    .execute(&mut *tx)
                    .await?
                    .rows_affected();
                tx.commit().await?;
                Ok(Some(ended))
            }

            async fn add_microscope(
                &self,
                name: &str,
                code_sha256: &str,
                clinic_id: i64,
                now_ms: i64,
            ) -> Result<bool, AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                let done = sqlx::query(
                    "INSERT INTO microscopes (name, status, enrol_sha256, created_ms, clinic_id)
                     VALUES ($1, 'pending', $2, $3, $4) ON CONFLICT (name) DO NOTHING",
                )
                .bind(name)
                .bind(code_sha256)
                .bind(now_ms)
                .bind(clinic_id)
                .execute(&mut *tx)
                .await?
                .rows_affected();
                tx.commit().await?;
                Ok(done > 0)
            }

            async fn enrol(&self, e: NewEnrolment<'_>) -> Result<Option<String>, AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                let row: Option<(String,)> = sqlx::query_as(
                    "UPDATE microscopes SET status = 'active', enrol_sha256 = NULL, token_sha256 = $1,
                            objective = $2, agent_version = $3, last_seen_ms = $4
                      WHERE enrol_sha256 = $5 AND status = 'pending' RETURNING name",
                )
                .bind(e.token_sha256)
                .bind(e.objective)
                .bind(e.agent_version)
                .bind(e.now_ms)
                .bind(e.code_sha256)
                .fetch_optional(&mut *tx)
                .await?;
                tx.commit().await?;
                Ok(row.map(|(name,)| name))
            }

            async fn microscope_by_token(
                &self,
                token_sha256: &str,
            ) -> Result<Option<MicroscopeRecord>, AccountError> {
                let row: Option<(i64, String, String, i64, Option<String>, Option<i64>)> = sqlx::query_as(
                    "SELECT id, name, status, clinic_id, objective, last_seen_ms FROM microscopes
                      WHERE token_sha256 = $1",
                )
                .bind(token_sha256)
                .fetch_optional($crate::storage::account_sql::read!(self, $this, $read))
                .await?;
                Ok(row.map(
                    |(id, name, status, clinic_id, objective, last_seen_ms)| MicroscopeRecord {
                        id,
                        name,
                        status,
                        clinic_id,
                        objective,
                        last_seen_ms,
                    },
                ))
            }

            async fn seen(&self, microscope_id: i64, now_ms: i64) -> Result<(), AccountError> {
                let mut tx = $crate::storage::account_sql::write!(self, $this, $write);
                sqlx::query("UPDATE microscopes SET last_seen_ms = $1 WHERE id = $2")
                    .bind(now_ms)
                    .bind(microscope_id)
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
                Ok(())
            }

            async fn microscopes(&self) -> Result<Vec<MicroscopeView>, AccountError> {
                let rows: Vec<MicroscopeRow> = sqlx::query_as(
                    "SELECT m.name, m.status, m.objective, m.agent_version, m.last_seen_ms, c.name AS clinic
                       FROM microscopes m JOIN clinics c ON c.id = m.clinic_id ORDER BY m.name",
                )
                .fetch_all($crate::storage::account_sql::read!(self, $this, $read))
                .await?;
                Ok(microscope_views(rows))
            }

            async fn ping(&self) -> Result<(), AccountError> {
                sqlx::query("SELECT 1").execute($crate::storage::account_sql::read!(self, $this, $read)).await?;
                Ok(())
            }
        }
    };
}
pub(crate) use account_store;

/// The engine's read executor, from `self`.
macro_rules! read {
    ($self:ident, $this:ident, $read:expr) => {{
        let $this = $self;
        $read
    }};
}
pub(crate) use read;

/// A new writing transaction of the engine, from `self`.
macro_rules! write {
    ($self:ident, $this:ident, $write:expr) => {{
        let $this = $self;
        $write.await?
    }};
}
pub(crate) use write;
