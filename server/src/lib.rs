//! The bloodscan server: job queue with leases, agent API, image and diagnostics storage, web UI.
//!
//! Not built yet beyond this crate's place in the workspace; the queue, storage and API arrive
//! with their own issue. It depends only inward, on `bloodscan-protocol`.

pub use bloodscan_protocol::API_PREFIX;
