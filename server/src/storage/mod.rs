//! Where the server keeps its state: the SQLite database (the engine and the jobs domain's store
//! on it) and the blob store for images.

pub(crate) mod account_sql;
pub mod blobs;
pub mod objects;
pub mod postgres;
pub mod rows;
pub mod sqlite;
