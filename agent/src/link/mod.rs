//! The link to the server: the HTTP client, the durable spool, the sinks a scan's sites go
//! through, and the run loop that ties the procedures to the job queue.

pub mod client;
pub mod run;
pub mod sinks;
pub mod spool;
