//! The link to the server: the HTTP client, the durable spool, and the run loop that ties the
//! procedures to the job queue.

pub mod client;
pub mod run;
pub mod spool;
