//! Long-polling claimers, grouped by what they can take, so that a job that becomes claimable
//! wakes one claimer able to take it rather than the whole fleet (1,000 claimers racing for the
//! writer would delay the one that wins).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use tokio::sync::Notify;

use super::store::JobTarget;

/// The claimers waiting on this server.
#[derive(Debug, Default)]
pub(crate) struct Waiters {
    /// One per microscope name (`m:` keys) and per clinic and objective (`o:` keys).
    by_key: std::sync::Mutex<HashMap<String, Arc<Notify>>>,
    /// Every claimer: shutdown, and changes whose beneficiaries are unknown.
    pub(crate) everyone: Notify,
    /// Claimers waiting now.
    pub(crate) waiting: AtomicUsize,
}

/// Counts a claimer while it waits.
pub(crate) struct Waiting<'a>(&'a AtomicUsize);

impl<'a> Waiting<'a> {
    pub(crate) fn new(count: &'a AtomicUsize) -> Self {
        count.fetch_add(1, Ordering::Relaxed);
        Self(count)
    }
}

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

impl Waiters {
    fn get(&self, key: String) -> Arc<Notify> {
        let mut map = self
            .by_key
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        map.entry(key).or_default().clone()
    }

    /// The two queues a microscope waits on: jobs for it by name, and jobs for its objective.
    pub(crate) fn of(&self, name: &str, clinic_id: i64, objective: &str) -> [Arc<Notify>; 2] {
        [
            self.get(format!("m:{name}")),
            self.get(format!("o:{clinic_id}:{objective}")),
        ]
    }

    /// Wakes one claimer that can take a job with this target (or lets the next one in go
    /// straight to it, if none is waiting).
    pub(crate) fn claimable(&self, target: &JobTarget) {
        match target {
            JobTarget::Microscope(name) => self.get(format!("m:{name}")).notify_one(),
            JobTarget::Objective {
                clinic_id,
                objective,
            } => self.get(format!("o:{clinic_id}:{objective}")).notify_one(),
            JobTarget::Unknown => self.everyone.notify_waiters(),
        }
    }
}
