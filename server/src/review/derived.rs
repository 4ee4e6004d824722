//! One budget for the work made from stored images on a reviewer's request (slides, thumbnails,
//! recordings): at most a few at once, and together within a memory bound, each admitted on an
//! estimate made before it starts. Work that finds no room within a short wait, or a queue
//! already long, is refused with a 503 and `Retry-After`, so requests can only queue, never pile
//! up memory.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// How much derived work may run at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DerivedConfig {
    /// Pieces of work at once.
    pub jobs: usize,
    /// Memory they may use together, bytes (estimated before each starts).
    pub memory_bytes: u64,
    /// Longest a request waits for room before it is refused.
    pub wait: Duration,
    /// Requests waiting at most; past this the next is refused at once.
    pub max_waiting: usize,
}

impl Default for DerivedConfig {
    fn default() -> Self {
        // Two at once keeps both cores busy; 768 MiB leaves the server within 1 GB with its
        // connections, pools and caches. A slide of 10 × 10 preview-size stills takes ~5 s, so
        // a minute's wait covers a reviewer's page behind a dozen others.
        Self {
            jobs: 2,
            memory_bytes: 768 * MIB,
            wait: Duration::from_secs(60),
            max_waiting: 64,
        }
    }
}

const MIB: u64 = 1024 * 1024;

/// The shared budget; clones share it.
#[derive(Debug, Clone)]
pub struct Budget {
    jobs: Arc<Semaphore>,
    memory_mib: Arc<Semaphore>,
    total_mib: u32,
    waiting: Arc<AtomicUsize>,
    config: DerivedConfig,
}

/// Room for one piece of work, given back when dropped.
#[derive(Debug)]
pub struct Admitted {
    _job: OwnedSemaphorePermit,
    _memory: OwnedSemaphorePermit,
    /// The memory it was admitted for, bytes.
    pub estimate_bytes: u64,
}

/// Why work was not admitted.
#[derive(Debug, thiserror::Error)]
#[error("the server is busy making {what} for others; try again shortly")]
pub struct Busy {
    /// What the refused request wanted.
    pub what: String,
}

impl Budget {
    /// An empty budget of `config`.
    pub fn new(config: DerivedConfig) -> Self {
        let total_mib = u32::try_from(config.memory_bytes / MIB)
            .unwrap_or(u32::MAX)
            .max(1);
        Self {
            jobs: Arc::new(Semaphore::new(config.jobs.max(1))),
            memory_mib: Arc::new(Semaphore::new(total_mib as usize)),
            total_mib,
            waiting: Arc::new(AtomicUsize::new(0)),
            config,
        }
    }

    /// The memory all work may use together, bytes.
    pub fn memory_bytes(&self) -> u64 {
        u64::from(self.total_mib) * MIB
    }

    /// Waits (boundedly) for room for `what`, estimated at `estimate_bytes`; an estimate above
    /// the whole budget is admitted alone, when nothing else runs.
    pub async fn admit(&self, what: &str, estimate_bytes: u64) -> Result<Admitted, Busy> {
        let busy = || Busy {
            what: what.to_owned(),
        };
        let need_mib = u32::try_from(estimate_bytes.div_ceil(MIB))
            .unwrap_or(u32::MAX)
            .clamp(1, self.total_mib);
        if self.waiting.fetch_add(1, Ordering::SeqCst) >= self.config.max_waiting {
            self.waiting.fetch_sub(1, Ordering::SeqCst);
            return Err(busy());
        }
        let acquired = tokio::time::timeout(self.config.wait, async {
            // The memory first: a job slot is not held while waiting for room.
            let memory = self.memory_mib.clone().acquire_many_owned(need_mib).await;
            let job = self.jobs.clone().acquire_owned().await;
            (memory, job)
        })
        .await;
        self.waiting.fetch_sub(1, Ordering::SeqCst);
        match acquired {
            Ok((Ok(memory), Ok(job))) => Ok(Admitted {
                _job: job,
                _memory: memory,
                estimate_bytes,
            }),
            _ => Err(busy()),
        }
    }
}

/// Bytes to decode a `width` × `height` JPEG to RGB: the pixels and the decoder's own planes.
pub fn decode_bytes(width: usize, height: usize) -> u64 {
    2 * 3 * width as u64 * height as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(jobs: usize, mib: u64) -> Budget {
        Budget::new(DerivedConfig {
            jobs,
            memory_bytes: mib * MIB,
            wait: Duration::from_millis(50),
            max_waiting: 2,
        })
    }

    #[tokio::test]
    async fn work_is_admitted_within_its_memory_and_count() {
        let budget = small(2, 100);
        let a = budget.admit("a", 60 * MIB).await.unwrap();
        // 60 + 60 > 100: the second waits, then is refused.
        assert!(budget.admit("b", 60 * MIB).await.is_err());
        let b = budget.admit("b", 40 * MIB).await.unwrap();
        // Memory is left (0 MiB) but no job slot.
        assert!(budget.admit("c", 1).await.is_err());
        drop((a, b));
        budget.admit("d", 100 * MIB).await.unwrap();
    }

    #[tokio::test]
    async fn an_estimate_over_the_budget_runs_alone() {
        let budget = small(2, 100);
        let big = budget.admit("big", 10_000 * MIB).await.unwrap();
        assert!(budget.admit("small", MIB).await.is_err());
        drop(big);
        budget.admit("small", MIB).await.unwrap();
    }

    #[tokio::test]
    async fn a_long_queue_is_refused_at_once() {
        let budget = Budget::new(DerivedConfig {
            jobs: 1,
            memory_bytes: 100 * MIB,
            wait: Duration::from_secs(30),
            max_waiting: 2,
        });
        let held = budget.admit("held", MIB).await.unwrap();
        let (b1, b2) = (budget.clone(), budget.clone());
        let w1 = tokio::spawn(async move { b1.admit("w1", MIB).await.is_ok() });
        let w2 = tokio::spawn(async move { b2.admit("w2", MIB).await.is_ok() });
        while budget.waiting.load(Ordering::SeqCst) < 2 {
            tokio::task::yield_now().await;
        }
        // Two wait already: the third is refused without waiting out the 30 s.
        let third = tokio::time::timeout(Duration::from_secs(5), budget.admit("w3", MIB)).await;
        assert!(matches!(third, Ok(Err(_))), "the third waited");
        drop(held);
        let (w1, w2) = (w1.await.unwrap(), w2.await.unwrap());
        assert!(w1 && w2, "both waiters were admitted in turn");
    }
}
