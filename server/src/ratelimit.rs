//! The login rate limit: failed logins counted per user name *and* client address, and per
//! address, over a sliding window, so guessing a password costs hours while a person who mistypes
//! is let back in after minutes, and nobody can lock another person out from their own address.
//!
//! A login reserves its place before its password is checked (the check is the expensive part),
//! so parallel guesses cannot all pass the count first; a success gives the place back. Keys are
//! fixed-size digests, never the names sent, and their number is bounded without forgetting a
//! lockout. Password checks run under a semaphore of as many permits as the machine has cores,
//! so a flood of logins costs a bounded amount of CPU and Argon2 memory. In memory: a restart
//! forgets, which only helps someone who can restart us. Replicas on one PostgreSQL database
//! also count each failure there ([`LoginFailures`]), so guesses spread over replicas meet one
//! limit; the memory count stays in front of it, keeping a flood off the database.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use sha2::{Digest, Sha256};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::accounts::{LoginFailures, Reserved};

/// The window failures are counted over, ms.
pub const WINDOW_MS: i64 = 15 * 60 * 1000;
/// Failures one user name may have from one address in a window.
pub const PER_USER: usize = 5;
/// Failures one client address may have in a window (several people may share a clinic's NAT).
pub const PER_ADDRESS: usize = 20;
/// Keys tracked at most (each under 100 bytes): past this, windows that have expired or hold no
/// lockout are dropped; lockouts never are.
pub const MAX_KEYS: usize = 100_000;
/// Longest a login waits for a password check before it is told to come back, s.
const VERIFY_WAIT: Duration = Duration::from_secs(10);

/// A counted thing, as a digest of what it names: the same size whatever was sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
struct Key([u8; 16]);

impl Key {
    fn of(kind: &str, parts: &[&str]) -> Key {
        let mut h = Sha256::new();
        h.update(kind.as_bytes());
        for p in parts {
            h.update([0]);
            h.update(p.as_bytes());
        }
        let digest = h.finalize();
        let mut key = [0; 16];
        key.copy_from_slice(&digest[..16]);
        Key(key)
    }
}

/// Failures of one key in the window, oldest first (at most its limit).
#[derive(Debug)]
struct Window {
    limit: usize,
    times_ms: VecDeque<i64>,
}

impl Window {
    fn locked(&self) -> bool {
        self.times_ms.len() >= self.limit
    }

    fn expire(&mut self, now_ms: i64) {
        while self
            .times_ms
            .front()
            .is_some_and(|&t| now_ms - t >= WINDOW_MS)
        {
            self.times_ms.pop_front();
        }
    }
}

#[derive(Debug, Default)]
struct Windows {
    by_key: HashMap<Key, Window>,
}

impl Windows {
    /// Room for `n` more keys: drops expired windows, then ones below their limit (a forgiven
    /// partial count), the stalest first; `false` if only lockouts are left.
    fn make_room(&mut self, n: usize, now_ms: i64) -> bool {
        if self.by_key.len() + n <= MAX_KEYS {
            return true;
        }
        self.by_key.retain(|_, w| {
            w.expire(now_ms);
            !w.times_ms.is_empty()
        });
        // Free a tenth at once, so a flood does not sweep on every failure.
        let target = (MAX_KEYS - MAX_KEYS / 10).min(MAX_KEYS - n);
        if self.by_key.len() > target {
            let mut unlocked: Vec<(i64, Key)> = self
                .by_key
                .iter()
                .filter(|(_, w)| !w.locked())
                .map(|(k, w)| (w.times_ms.back().copied().unwrap_or(i64::MIN), *k))
                .collect();
            unlocked.sort_unstable();
            let excess = self.by_key.len() - target;
            for (_, k) in unlocked.into_iter().take(excess) {
                self.by_key.remove(&k);
            }
        }
        self.by_key.len() + n <= MAX_KEYS
    }
}

/// Failed-login counters and the password-check semaphore, shared by the web login and
/// `POST /api/v1/sessions`.
#[derive(Debug, Clone)]
pub struct LoginLimiter {
    windows: Arc<Mutex<Windows>>,
    verifying: Arc<Semaphore>,
    shared: Option<Arc<dyn LoginFailures>>,
}

impl Default for LoginLimiter {
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self::with_verifiers(cores)
    }
}

/// A login's reserved place: counted as a failure unless [`Attempt::succeeded`] or
/// [`Attempt::withdrawn`] says otherwise.
#[derive(Debug)]
pub struct Attempt {
    limiter: LoginLimiter,
    keys: Vec<Key>,
    at_ms: i64,
    /// The rows counted in the shared log, if there is one.
    shared_ids: Vec<i64>,
}

impl LoginLimiter {
    /// A limiter with nothing counted and a password check per core.
    pub fn new() -> Self {
        Self::default()
    }

    /// A limiter running at most `verifiers` password checks at once.
    pub fn with_verifiers(verifiers: usize) -> Self {
        Self {
            windows: Arc::new(Mutex::new(Windows::default())),
            verifying: Arc::new(Semaphore::new(verifiers.max(1))),
            shared: None,
        }
    }

    /// This limiter, also counting every failure in `log`, which other replicas share.
    pub fn with_shared(mut self, log: Arc<dyn LoginFailures>) -> Self {
        self.shared = Some(log);
        self
    }

    /// [`LoginLimiter::reserve`], then the same in the shared log when there is one: refused
    /// (429) when either has used up its failures.
    pub async fn reserve_everywhere(
        &self,
        username: &str,
        address: Option<&str>,
        now_ms: i64,
    ) -> Result<Attempt, LoginRefused> {
        let mut attempt = self.reserve(username, address, now_ms)?;
        let Some(log) = &self.shared else {
            return Ok(attempt);
        };
        let keys: Vec<_> = Self::keys(username, address)
            .into_iter()
            .map(|(k, limit)| (k.0, limit))
            .collect();
        match log.reserve(&keys, now_ms, now_ms - WINDOW_MS).await {
            Ok(Reserved::Placed(ids)) => {
                attempt.shared_ids = ids;
                Ok(attempt)
            }
            Ok(Reserved::Locked { until_ms }) => {
                attempt.withdrawn().await;
                Err(too_many(until_ms - now_ms))
            }
            Err(e) => {
                attempt.withdrawn().await;
                Err(e.into())
            }
        }
    }

    fn keys(username: &str, address: Option<&str>) -> Vec<(Key, usize)> {
        let user = username.trim().to_lowercase();
        let address = address.unwrap_or("-");
        vec![
            (Key::of("user@addr", &[&user, address]), PER_USER),
            (Key::of("addr", &[address]), PER_ADDRESS),
        ]
    }

    /// Refuses (429) while the user name from this address, or the address, has used up its
    /// failures; otherwise counts this login as failed until it is settled.
    pub fn reserve(
        &self,
        username: &str,
        address: Option<&str>,
        now_ms: i64,
    ) -> Result<Attempt, LoginRefused> {
        let keys = Self::keys(username, address);
        let mut windows = self.windows.lock().unwrap_or_else(|p| p.into_inner());
        let mut wait_ms = 0;
        let mut new_keys = 0;
        for (key, limit) in &keys {
            match windows.by_key.get_mut(key) {
                Some(w) => {
                    w.expire(now_ms);
                    if w.locked() {
                        // Free again when the oldest failure that keeps it at the limit ages out.
                        let oldest = w.times_ms[w.times_ms.len() - limit];
                        wait_ms = wait_ms.max(oldest + WINDOW_MS - now_ms);
                    }
                }
                None => new_keys += 1,
            }
        }
        if wait_ms > 0 {
            return Err(too_many(wait_ms));
        }
        if !windows.make_room(new_keys, now_ms) {
            return Err(LoginRefused::Busy(
                "too many failed logins from too many places; try again later".into(),
            ));
        }
        for (key, limit) in &keys {
            let w = windows.by_key.entry(*key).or_insert_with(|| Window {
                limit: *limit,
                times_ms: VecDeque::new(),
            });
            w.times_ms.push_back(now_ms);
            while w.times_ms.len() > *limit {
                w.times_ms.pop_front();
            }
        }
        Ok(Attempt {
            limiter: self.clone(),
            keys: keys.into_iter().map(|(k, _)| k).collect(),
            at_ms: now_ms,
            shared_ids: Vec::new(),
        })
    }

    /// A permit to check one password, waiting for a free one (503 after a bounded wait).
    pub async fn verifier(&self) -> Result<OwnedSemaphorePermit, LoginRefused> {
        let busy = || LoginRefused::Busy("too many logins being checked; try again".into());
        match tokio::time::timeout(VERIFY_WAIT, self.verifying.clone().acquire_owned()).await {
            Ok(Ok(permit)) => Ok(permit),
            _ => Err(busy()),
        }
    }

    /// Keys tracked now (for tests and figures).
    pub fn keys_tracked(&self) -> usize {
        let windows = self.windows.lock().unwrap_or_else(|p| p.into_inner());
        windows.by_key.len()
    }

    /// Takes back the failure `attempt` reserved under `key`.
    fn unreserve(&self, key: &Key, at_ms: i64, clear: bool) {
        let mut windows = self.windows.lock().unwrap_or_else(|p| p.into_inner());
        let Some(w) = windows.by_key.get_mut(key) else {
            return;
        };
        if clear {
            w.times_ms.clear();
        } else if let Some(i) = w.times_ms.iter().rposition(|&t| t == at_ms) {
            w.times_ms.remove(i);
        }
        if w.times_ms.is_empty() {
            windows.by_key.remove(key);
        }
    }
}

/// Why a login was refused before its password was checked; the HTTP layer gives each its
/// status (429 and 503).
#[derive(Debug, thiserror::Error)]
pub enum LoginRefused {
    /// Too many failures from this name or address: free again in `retry_after_s`.
    #[error("{message}")]
    TooMany {
        /// For the person.
        message: String,
        /// When to come back, s.
        retry_after_s: u64,
    },
    /// Too many logins at once, or the limiter's memory is full.
    #[error("{0}")]
    Busy(String),
    /// The shared failure log failed.
    #[error(transparent)]
    Accounts(#[from] crate::accounts::AccountError),
}

/// Refused, free again in `wait_ms`.
fn too_many(wait_ms: i64) -> LoginRefused {
    let retry_after_s = u64::try_from(wait_ms).unwrap_or(1000).div_ceil(1000).max(1);
    LoginRefused::TooMany {
        message: format!(
            "too many failed logins; try again in {} min",
            retry_after_s.div_ceil(60)
        ),
        retry_after_s,
    }
}

impl Attempt {
    /// The password was right: the user's failures from this address are forgotten, and the
    /// address's count loses this attempt.
    pub async fn succeeded(self) {
        let (user, rest) = self.keys.split_at(1);
        self.limiter.unreserve(&user[0], self.at_ms, true);
        for k in rest {
            self.limiter.unreserve(k, self.at_ms, false);
        }
        self.release_shared(Some(user[0])).await;
    }

    /// The password was never checked (the server was busy): the attempt does not count.
    pub async fn withdrawn(self) {
        for k in &self.keys {
            self.limiter.unreserve(k, self.at_ms, false);
        }
        self.release_shared(None).await;
    }

    async fn release_shared(&self, clear: Option<Key>) {
        let Some(log) = &self.limiter.shared else {
            return;
        };
        if self.shared_ids.is_empty() && clear.is_none() {
            return;
        }
        // Not fatal: a failure left counted only delays that user a little.
        if let Err(e) = log.release(&self.shared_ids, clear.map(|k| k.0)).await {
            tracing::warn!(error = %e, "taking back a login's shared failure count");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fail(limiter: &LoginLimiter, user: &str, address: &str, at_ms: i64) {
        drop(limiter.reserve(user, Some(address), at_ms).unwrap());
    }

    #[tokio::test]
    async fn locks_a_user_from_one_address_after_five_failures_for_the_window() {
        let limiter = LoginLimiter::new();
        for k in 0..PER_USER as i64 {
            fail(&limiter, "Ada", "10.0.0.1", k);
        }
        let Err(LoginRefused::TooMany { retry_after_s, .. }) =
            limiter.reserve("ada", Some("10.0.0.1"), 10)
        else {
            panic!("the sixth attempt must be refused, whatever the case");
        };
        assert_eq!(retry_after_s, (WINDOW_MS / 1000) as u64);
        // The same user from elsewhere is not locked out by this address's failures.
        limiter
            .reserve("ada", Some("10.0.0.9"), 10)
            .unwrap()
            .succeeded()
            .await;
        // Another user from the same address is still let in.
        limiter
            .reserve("cora", Some("10.0.0.1"), 10)
            .unwrap()
            .succeeded()
            .await;
        // Once the first failure ages out, one more try is allowed.
        limiter.reserve("ada", Some("10.0.0.1"), WINDOW_MS).unwrap();
    }

    #[test]
    fn parallel_attempts_each_take_a_place_before_any_is_checked() {
        let limiter = LoginLimiter::new();
        let pending: Vec<Attempt> = (0..PER_USER)
            .map(|_| limiter.reserve("ada", Some("10.0.0.1"), 0).unwrap())
            .collect();
        // None has been settled yet, and still the next is refused.
        assert!(limiter.reserve("ada", Some("10.0.0.1"), 0).is_err());
        drop(pending);
    }

    #[test]
    fn an_address_spraying_many_names_is_limited() {
        let limiter = LoginLimiter::new();
        for k in 0..PER_ADDRESS {
            fail(&limiter, &format!("user{k}"), "10.0.0.2", 0);
        }
        assert!(limiter.reserve("someone", Some("10.0.0.2"), 1).is_err());
        assert!(limiter.reserve("someone", Some("10.0.0.3"), 1).is_ok());
    }

    #[tokio::test]
    async fn success_clears_the_user_count_and_a_withdrawn_attempt_does_not_count() {
        let limiter = LoginLimiter::new();
        for _ in 0..PER_USER - 1 {
            fail(&limiter, "ada", "a", 0);
        }
        limiter
            .reserve("ada", Some("a"), 1)
            .unwrap()
            .succeeded()
            .await;
        for _ in 0..PER_USER - 1 {
            fail(&limiter, "ada", "a", 2);
        }
        for _ in 0..10 {
            limiter
                .reserve("ada", Some("a"), 3)
                .unwrap()
                .withdrawn()
                .await;
        }
        assert!(limiter.reserve("ada", Some("a"), 4).is_ok());
    }

    #[test]
    fn memory_is_bounded_and_no_lockout_is_forgotten_to_bound_it() {
        let limiter = LoginLimiter::new();
        for k in 0..PER_USER {
            fail(&limiter, "admin", "10.9.9.9", k as i64);
        }
        // A flood of single failures from ever new addresses and names.
        for k in 0..(MAX_KEYS + 5_000) {
            fail(&limiter, &format!("u{k}"), &format!("a{k}"), 10);
        }
        assert!(
            limiter.keys_tracked() <= MAX_KEYS,
            "{}",
            limiter.keys_tracked()
        );
        assert!(
            limiter.reserve("admin", Some("10.9.9.9"), 11).is_err(),
            "the lockout survived the flood"
        );
    }
}
