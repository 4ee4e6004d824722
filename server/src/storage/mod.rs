//! Where the server keeps its state: the SQLite database (the engine and the jobs domain's store
//! on it) and the blob store for images.

pub(crate) mod account_sql;
pub mod blobs;
pub(crate) mod clinic_sql;
pub(crate) mod lifecycle_sql;
pub mod objects;
pub mod postgres;
pub(crate) mod read_sql;
pub(crate) mod review_sql;
pub mod rows;
pub mod sqlite;
