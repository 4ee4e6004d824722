//! [`AccountStore`] on PostgreSQL: each step one statement or one short transaction.

use async_trait::async_trait;
use bloodscan_protocol::api::MicroscopeView;
use sqlx::PgPool;

use crate::accounts::{
    AccountError, AccountStore, Credentials, MicroscopeRecord, NewEnrolment, Renamed, RoleChange,
    RolesRecord, SessionRecord,
};
use crate::storage::rows::{MicroscopeRow, microscope_views};

/// People, sessions and microscopes in a PostgreSQL database.
#[derive(Debug, Clone)]
pub struct PostgresAccountStore {
    pool: PgPool,
}

impl PostgresAccountStore {
    /// The store over a migrated pool ([`super::open`]).
    pub fn new(pool: PgPool) -> Self {
        Self { pool }
    }
}

crate::storage::account_sql::account_store!(PostgresAccountStore, |this| read: &this.pool, write: this.pool.begin());
