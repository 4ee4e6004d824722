//! [`AccountStore`] on SQLite: writes through the group-commit writer, reads off the pool.

use async_trait::async_trait;
use bloodscan_protocol::api::MicroscopeView;

use super::Db;
use crate::accounts::{
    AccountError, AccountStore, Credentials, MicroscopeRecord, NewEnrolment, Renamed, RoleChange,
    RolesRecord, SessionRecord,
};
use crate::storage::rows::{MicroscopeRow, microscope_views};

/// People, sessions and microscopes in the SQLite database.
#[derive(Debug, Clone)]
pub struct SqliteAccountStore {
    db: Db,
}

impl SqliteAccountStore {
    /// The store over an open database.
    pub fn new(db: Db) -> Self {
        Self { db }
    }
}

crate::storage::account_sql::account_store!(SqliteAccountStore, |this| read: this.db.reader(), write: this.db.write());
