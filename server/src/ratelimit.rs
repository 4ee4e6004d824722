//! The login rate limit: failed logins counted per user name and per client address over a
//! sliding window, so guessing a password costs hours, while a person who mistypes is let back
//! in after minutes. In memory: a restart forgets, which only helps someone who can restart us.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use crate::http::ApiError;

/// The window failures are counted over, ms.
pub const WINDOW_MS: i64 = 15 * 60 * 1000;
/// Failures one user name may have in a window.
pub const PER_USER: usize = 5;
/// Failures one client address may have in a window (several people may share a clinic's NAT).
pub const PER_ADDRESS: usize = 20;
/// Keys tracked at most; past this the oldest windows are dropped (bounds memory under a flood).
const MAX_KEYS: usize = 100_000;

/// Failed-login counters, shared by the web login and `POST /api/v1/sessions`.
#[derive(Debug, Clone, Default)]
pub struct LoginLimiter {
    failures: Arc<Mutex<HashMap<String, VecDeque<i64>>>>,
}

fn user_key(username: &str) -> String {
    format!("user:{}", username.trim().to_lowercase())
}

fn address_key(address: &str) -> String {
    format!("addr:{address}")
}

impl LoginLimiter {
    /// A limiter with nothing counted.
    pub fn new() -> Self {
        Self::default()
    }

    fn keys(username: &str, address: Option<&str>) -> Vec<(String, usize)> {
        let mut keys = vec![(user_key(username), PER_USER)];
        if let Some(a) = address {
            keys.push((address_key(a), PER_ADDRESS));
        }
        keys
    }

    /// Refuses (429) while the user name or the address has used up its failures.
    pub fn check(
        &self,
        username: &str,
        address: Option<&str>,
        now_ms: i64,
    ) -> Result<(), ApiError> {
        let mut map = self.failures.lock().unwrap_or_else(|p| p.into_inner());
        let mut wait_ms = 0;
        for (key, limit) in Self::keys(username, address) {
            if let Some(times) = map.get_mut(&key) {
                while times.front().is_some_and(|&t| now_ms - t >= WINDOW_MS) {
                    times.pop_front();
                }
                if times.len() >= limit {
                    // Free again when the oldest failure that keeps it at the limit ages out.
                    let oldest = times[times.len() - limit];
                    wait_ms = wait_ms.max(oldest + WINDOW_MS - now_ms);
                }
            }
        }
        if wait_ms > 0 {
            let retry_after_s = u64::try_from(wait_ms).unwrap_or(1000).div_ceil(1000).max(1);
            return Err(ApiError::TooManyRequests {
                message: format!(
                    "too many failed logins; try again in {} min",
                    retry_after_s.div_ceil(60)
                ),
                retry_after_s,
            });
        }
        Ok(())
    }

    /// Counts a failed login.
    pub fn failed(&self, username: &str, address: Option<&str>, now_ms: i64) {
        let mut map = self.failures.lock().unwrap_or_else(|p| p.into_inner());
        if map.len() >= MAX_KEYS {
            map.retain(|_, times| times.back().is_some_and(|&t| now_ms - t < WINDOW_MS));
            if map.len() >= MAX_KEYS {
                map.clear();
            }
        }
        for (key, limit) in Self::keys(username, address) {
            let times = map.entry(key).or_default();
            times.push_back(now_ms);
            while times.len() > limit {
                times.pop_front();
            }
        }
    }

    /// Forgets a user name's failures after it logs in (its address keeps its count).
    pub fn succeeded(&self, username: &str) {
        let mut map = self.failures.lock().unwrap_or_else(|p| p.into_inner());
        map.remove(&user_key(username));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locks_a_user_after_five_failures_for_the_window() {
        let limiter = LoginLimiter::new();
        for k in 0..PER_USER as i64 {
            limiter.check("Ada", Some("10.0.0.1"), k).unwrap();
            limiter.failed("Ada", Some("10.0.0.1"), k);
        }
        let Err(ApiError::TooManyRequests { retry_after_s, .. }) =
            limiter.check("ada", Some("10.0.0.9"), 10)
        else {
            panic!("the sixth attempt must be refused, whatever the case or address");
        };
        assert_eq!(retry_after_s, (WINDOW_MS / 1000) as u64);
        // Another user from the same address is still let in.
        limiter.check("cora", Some("10.0.0.1"), 10).unwrap();
        // Once the first failure ages out, one more try is allowed.
        limiter.check("ada", None, WINDOW_MS).unwrap();
    }

    #[test]
    fn an_address_spraying_many_names_is_limited() {
        let limiter = LoginLimiter::new();
        for k in 0..PER_ADDRESS {
            limiter.failed(&format!("user{k}"), Some("10.0.0.2"), 0);
        }
        assert!(limiter.check("someone", Some("10.0.0.2"), 1).is_err());
        assert!(limiter.check("someone", Some("10.0.0.3"), 1).is_ok());
    }

    #[test]
    fn success_clears_the_user_count() {
        let limiter = LoginLimiter::new();
        for _ in 0..PER_USER - 1 {
            limiter.failed("ada", None, 0);
        }
        limiter.succeeded("ada");
        limiter.failed("ada", None, 1);
        assert!(limiter.check("ada", None, 2).is_ok());
    }
}
