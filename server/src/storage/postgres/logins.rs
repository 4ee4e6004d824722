//! [`LoginFailures`] on PostgreSQL: a row per failure and key; a reservation takes each key's
//! advisory lock (in key order, so two logins never wait on each other in a circle), judges the
//! counts and writes its rows in one transaction.

use async_trait::async_trait;
use sqlx::PgPool;

use crate::accounts::{AccountError, LoginFailures, LoginKey, Reserved};

/// Failed logins in a PostgreSQL database.
#[derive(Debug, Clone)]
pub struct PostgresLoginFailures {
    pool: PgPool,
}

impl PostgresLoginFailures {
    /// The log over a migrated pool ([`super::open`]).
    pub fn new(pool: PgPool) -> Self {
        Self { pool }
    }
}

/// The advisory lock of a key: its first eight bytes.
fn lock_id(key: &LoginKey) -> i64 {
    let mut head = [0; 8];
    head.copy_from_slice(&key[..8]);
    i64::from_be_bytes(head)
}

#[async_trait]
impl LoginFailures for PostgresLoginFailures {
    async fn reserve(
        &self,
        keys: &[(LoginKey, usize)],
        now_ms: i64,
        since_ms: i64,
    ) -> Result<Reserved, AccountError> {
        let mut sorted = keys.to_vec();
        sorted.sort_unstable();
        let mut tx = self.pool.begin().await?;
        for (key, _) in &sorted {
            sqlx::query("SELECT pg_advisory_xact_lock($1)")
                .bind(lock_id(key))
                .execute(&mut *tx)
                .await?;
        }
        // What has aged out goes, whoever's it was (the index on at_ms keeps this cheap).
        sqlx::query("DELETE FROM login_failures WHERE at_ms <= $1")
            .bind(since_ms)
            .execute(&mut *tx)
            .await?;
        let mut until_ms = None::<i64>;
        for (key, limit) in &sorted {
            let limit = i64::try_from(*limit).unwrap_or(i64::MAX);
            let recent: Vec<i64> = sqlx::query_scalar(
                "SELECT at_ms FROM login_failures WHERE key = $1 ORDER BY at_ms DESC LIMIT $2",
            )
            .bind(&key[..])
            .bind(limit)
            .fetch_all(&mut *tx)
            .await?;
            if i64::try_from(recent.len()).unwrap_or(i64::MAX) >= limit
                && let Some(&oldest) = recent.last()
            {
                let free_ms = oldest + (now_ms - since_ms);
                until_ms = Some(until_ms.map_or(free_ms, |u| u.max(free_ms)));
            }
        }
        if let Some(until_ms) = until_ms {
            tx.rollback().await?;
            return Ok(Reserved::Locked { until_ms });
        }
        // In the caller's order, so the ids line up with its keys.
        let mut ids = Vec::with_capacity(keys.len());
        for (key, _) in keys {
            let id: i64 = sqlx::query_scalar(
                "INSERT INTO login_failures (key, at_ms) VALUES ($1, $2) RETURNING id",
            )
            .bind(&key[..])
            .bind(now_ms)
            .fetch_one(&mut *tx)
            .await?;
            ids.push(id);
        }
        tx.commit().await?;
        Ok(Reserved::Placed(ids))
    }

    async fn release(&self, ids: &[i64], clear: Option<LoginKey>) -> Result<(), AccountError> {
        sqlx::query("DELETE FROM login_failures WHERE id = ANY($1) OR key = $2")
            .bind(ids)
            .bind(clear.as_ref().map(|k| &k[..]))
            .execute(&self.pool)
            .await?;
        Ok(())
    }
}
