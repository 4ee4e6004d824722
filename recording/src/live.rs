//! Live streaming of sites to a Rerun viewer for a technician at the microscope. Sites go
//! through a short queue to a thread of their own: a slow or vanished viewer costs dropped
//! sites in the viewer, never time in the scan.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError, sync_channel};

use crate::{RecordingError, SiteInput, log_site, rerun_err};

/// Sites waiting to be logged at most; more are dropped.
const QUEUE: usize = 4;

/// A connection to a viewer that sites are sent to without waiting.
#[derive(Debug)]
pub struct LiveStream {
    queue: SyncSender<(SiteInput, f64)>,
    dropped: Arc<AtomicU64>,
}

impl LiveStream {
    /// Connects to the viewer at `url` (`rerun+http://host:9876/proxy`).
    pub fn connect(url: &str, recording_id: &str) -> Result<LiveStream, RecordingError> {
        let rec = rerun::RecordingStreamBuilder::new("bloodscan-agent")
            .recording_id(recording_id)
            .connect_grpc_opts(url.to_owned())
            .map_err(rerun_err)?;
        let (queue, rx) = sync_channel::<(SiteInput, f64)>(QUEUE);
        let dropped = Arc::new(AtomicU64::new(0));
        std::thread::Builder::new()
            .name("rerun-live".into())
            .spawn(move || {
                for (site, t0_s) in rx {
                    // A failure here is the viewer's problem, not the scan's.
                    let _ = log_site(&rec, &site, t0_s);
                }
            })
            .map_err(|source| RecordingError::Io {
                path: "rerun-live thread".into(),
                source,
            })?;
        Ok(LiveStream { queue, dropped })
    }

    /// Queues a finished site that began at scan time `t0_s`; drops it if the queue is full.
    pub fn send(&self, site: SiteInput, t0_s: f64) {
        match self.queue.try_send((site, t0_s)) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Sites dropped so far because the viewer could not keep up.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}
