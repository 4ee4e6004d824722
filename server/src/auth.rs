//! Credentials: agent tokens and user sessions (random bearer tokens stored as SHA-256),
//! one-time enrolment codes, Argon2id passwords, and the extractors that authenticate a request.

use argon2::{Argon2, PasswordHasher};
use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;

use bloodscan_protocol::api::Session;

use crate::accounts::{AccountStore, MicroscopeRecord, SessionRecord};
use crate::http::ApiError;
use crate::state::AppState;

/// Prefix of a microscope's token.
pub const AGENT_TOKEN_PREFIX: &str = "bsm_";
/// Prefix of a user session token.
pub const USER_TOKEN_PREFIX: &str = "bsu_";
/// How long a user session lasts, ms.
pub const SESSION_MS: i64 = 12 * 3600 * 1000;
/// The cookie that carries a web session's token.
pub const SESSION_COOKIE: &str = "bloodscan_session";
/// Last-seen is written at most this often per microscope, ms (a write per poll would not scale).
const LAST_SEEN_EVERY_MS: i64 = 10_000;

/// Failed logins in a row after which an account is locked (NIST SP 800-63B §5.2.2 allows at
/// most 100), whatever addresses they came from.
pub const ACCOUNT_FAILURES: i64 = 100;
/// How long such a lock lasts, ms; each failure after it locks the account again.
pub const ACCOUNT_LOCK_MS: i64 = 15 * 60 * 1000;

/// A real Argon2id hash to verify against when the user is unknown, so a login's timing does
/// not reveal which user names exist.
pub static DUMMY_PHC: std::sync::LazyLock<String> =
    std::sync::LazyLock::new(|| hash_password("no such user").unwrap_or_default());

use crate::hash::sha256_hex;

/// A new 256-bit bearer token with a recognisable prefix.
pub fn new_token(prefix: &str) -> String {
    let mut bytes = [0u8; 32];
    rand::fill(&mut bytes);
    format!("{prefix}{}", hex::encode(bytes))
}

/// A one-time enrolment code a technician can type: 20 characters of Crockford base32 (100 bits)
/// in groups of five.
pub fn new_enrolment_code() -> String {
    const ALPHABET: &[u8; 32] = b"0123456789ABCDEFGHJKMNPQRSTVWXYZ";
    let mut bytes = [0u8; 20];
    rand::fill(&mut bytes);
    let chars: Vec<char> = bytes
        .iter()
        .map(|b| char::from(ALPHABET[usize::from(b & 31)]))
        .collect();
    chars
        .chunks(5)
        .map(|group| group.iter().collect::<String>())
        .collect::<Vec<_>>()
        .join("-")
}

/// The stored form of an enrolment code: case and dashes do not matter when typed.
pub fn enrolment_code_sha256(code: &str) -> String {
    let normal: String = code
        .chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .map(|c| c.to_ascii_uppercase())
        .collect();
    sha256_hex(normal.as_bytes())
}

/// Argon2id with OWASP's minimum parameters (19 MiB, t = 2, p = 1), as a PHC string.
pub fn hash_password(password: &str) -> Result<String, ApiError> {
    Argon2::default()
        .hash_password(password.as_bytes())
        .map(|hash| hash.to_string())
        .map_err(|e| ApiError::Internal(format!("hashing a password: {e}")))
}

/// True when `password` matches the stored PHC string. Argon2's memory (19 MiB a check) comes
/// from a pool of blocks reused from check to check: allocated fresh each time, the allocator
/// kept every freed block resident (about 19 MiB more per check, never returned). At most as
/// many blocks exist as checks run at once, which the login limiter bounds.
pub fn verify_password(password: &str, phc: &str) -> bool {
    let mut memory = VERIFY_MEMORY
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .pop()
        .unwrap_or_default();
    let ok = verify_password_in(password, phc, &mut memory).is_some();
    VERIFY_MEMORY
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .push(memory);
    ok
}

/// Argon2 memory blocks of earlier checks, for the next (one per check running at once).
static VERIFY_MEMORY: std::sync::Mutex<Vec<Vec<argon2::Block>>> = std::sync::Mutex::new(Vec::new());

/// [`verify_password`] with `memory` as Argon2's working memory (grown as the hash needs);
/// Some when the password matches.
fn verify_password_in(password: &str, phc: &str, memory: &mut Vec<argon2::Block>) -> Option<()> {
    let hash = argon2::PasswordHash::new(phc).ok()?;
    let (salt, expected) = (hash.salt.as_ref()?, hash.hash.as_ref()?);
    let params = argon2::Params::try_from(&hash).ok()?;
    let algorithm = argon2::Algorithm::try_from(hash.algorithm.as_str()).ok()?;
    let version = match hash.version {
        Some(v) => argon2::Version::try_from(v).ok()?,
        None => argon2::Version::default(),
    };
    let blocks = params.block_count();
    if memory.len() < blocks {
        memory.resize(blocks, argon2::Block::new());
    }
    let mut out = vec![0u8; expected.len()];
    Argon2::new(algorithm, version, params)
        .hash_password_into_with_memory(password.as_bytes(), salt, &mut out, &mut memory[..blocks])
        .ok()?;
    // Output's comparison takes the same time whatever the bytes.
    (argon2::password_hash::phc::Output::new(&out).ok()? == *expected).then_some(())
}

/// A user's role; each includes the rights of those before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// Reads jobs, stacks and images.
    Reviewer,
    /// Also submits and cancels scans.
    Coordinator,
    /// Also manages microscopes and users.
    Admin,
}

impl Role {
    /// Parses the stored name.
    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "reviewer" => Some(Role::Reviewer),
            "coordinator" => Some(Role::Coordinator),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }

    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Reviewer => "reviewer",
            Role::Coordinator => "coordinator",
            Role::Admin => "admin",
        }
    }
}

/// An authenticated person.
#[derive(Debug, Clone)]
pub struct User {
    /// Row id.
    pub id: i64,
    /// Login name.
    pub username: String,
    /// What they may do.
    pub role: Role,
}

impl User {
    /// Refuses (403) unless the user has at least `role`.
    pub fn require(&self, role: Role) -> Result<(), ApiError> {
        if self.role >= role {
            Ok(())
        } else {
            Err(ApiError::Forbidden(format!(
                "{} is a {}; this needs a {}",
                self.username,
                self.role.as_str(),
                role.as_str()
            )))
        }
    }
}

pub use crate::jobs::Agent;

/// The bearer token of a request, if it has one.
fn bearer(parts: &Parts) -> Result<&str, ApiError> {
    bearer_token(&parts.headers)
}

/// The bearer token in these headers, if they carry one.
pub fn bearer_token(headers: &axum::http::HeaderMap) -> Result<&str, ApiError> {
    let header = headers
        .get(AUTHORIZATION)
        .ok_or_else(|| ApiError::Unauthorized("no Authorization header".into()))?;
    header
        .to_str()
        .ok()
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim)
        .ok_or_else(|| ApiError::Unauthorized("Authorization must be `Bearer TOKEN`".into()))
}

impl FromRequestParts<AppState> for Agent {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let token = bearer(parts)?;
        if !token.starts_with(AGENT_TOKEN_PREFIX) {
            return Err(ApiError::Unauthorized(
                "this route needs a microscope token".into(),
            ));
        }
        // Looked up by hash: the token itself is never stored, and equality of two hashes
        // leaks nothing useful about the token.
        let record = state
            .accounts
            .microscope_by_token(&sha256_hex(token.as_bytes()))
            .await?;
        let Some(MicroscopeRecord {
            id,
            name,
            status,
            objective,
            last_seen_ms,
        }) = record
        else {
            return Err(ApiError::Unauthorized("unknown microscope token".into()));
        };
        if status != "active" {
            return Err(ApiError::Forbidden(format!(
                "microscope {name} is {status}"
            )));
        }
        let now_ms = state.clock.now_ms();
        if last_seen_ms.is_none_or(|seen| now_ms - seen >= LAST_SEEN_EVERY_MS) {
            state.accounts.seen(id, now_ms).await?;
        }
        Ok(Agent {
            id,
            name,
            objective: objective.unwrap_or_default(),
        })
    }
}

/// The session cookie's token, if the request has one.
pub fn session_cookie(parts: &Parts) -> Option<String> {
    axum_extra::extract::CookieJar::from_headers(&parts.headers)
        .get(SESSION_COOKIE)
        .map(|c| c.value().to_owned())
}

impl FromRequestParts<AppState> for User {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        // A browser's session cookie counts only for reads: a cross-site form cannot then make
        // the API change anything on a logged-in reviewer's behalf (the web forms carry a CSRF
        // token instead). Images and live progress on the pages load this way.
        if !parts.headers.contains_key(AUTHORIZATION)
            && parts.method.is_safe()
            && let Some(token) = session_cookie(parts)
        {
            return user_for_token(state, &token).await;
        }
        let token = bearer(parts)?;
        if !token.starts_with(USER_TOKEN_PREFIX) {
            return Err(ApiError::Unauthorized(
                "this route needs a user session".into(),
            ));
        }
        user_for_token(state, token).await
    }
}

/// The user a session token belongs to, if the session is live.
pub async fn user_for_token(state: &AppState, token: &str) -> Result<User, ApiError> {
    let session = state
        .accounts
        .session(&sha256_hex(token.as_bytes()))
        .await?;
    let Some(SessionRecord {
        user_id: id,
        username,
        role,
        expires_ms,
    }) = session
    else {
        return Err(ApiError::Unauthorized("unknown session".into()));
    };
    if expires_ms <= state.clock.now_ms() {
        return Err(ApiError::Unauthorized(
            "session expired; log in again".into(),
        ));
    }
    let role = Role::parse(&role).ok_or_else(|| ApiError::Internal(format!("role {role}")))?;
    Ok(User { id, username, role })
}

/// Longest password checked, bytes: NIST SP 800-63B asks for at least 64 characters to be
/// allowed; past this a login is refused without hashing what was sent.
pub const MAX_PASSWORD_BYTES: usize = 1024;

/// Checks a user name and password (rate-limited per name and address) and opens a session.
pub async fn log_in(
    state: &AppState,
    username: &str,
    password: &str,
    address: Option<&str>,
) -> Result<Session, ApiError> {
    let wrong = || ApiError::Unauthorized("wrong user name or password".into());
    // No user can have such a name or password: refused before any counting or hashing, so a
    // huge or strange name costs nothing and reaches neither the limiter nor the log.
    if crate::validate::name("username", username).is_err() || password.len() > MAX_PASSWORD_BYTES {
        return Err(wrong());
    }
    let now_ms = state.clock.now_ms();
    let attempt = state
        .logins
        .reserve_everywhere(username, address, now_ms)
        .await?;
    let permit = match state.logins.verifier().await {
        Ok(permit) => permit,
        Err(busy) => {
            attempt.withdrawn().await;
            return Err(busy);
        }
    };
    let row = state.accounts.credentials(username).await?;
    // An account locked by failures in a row is refused unchecked, however many addresses the
    // guesses come from, until the lock runs out or an admin lifts it.
    if let Some(until_ms) = row
        .as_ref()
        .and_then(|c| c.locked_until_ms)
        .filter(|&until| until > now_ms)
    {
        drop(permit);
        attempt.withdrawn().await;
        tracing::warn!(username, address, "login to a locked account refused");
        return Err(ApiError::TooManyRequests {
            message: format!(
                "this account is locked after {ACCOUNT_FAILURES} failed logins in a row; try again in {} min or ask an admin to unlock it",
                (until_ms - now_ms + 59_999) / 60_000
            ),
            retry_after_s: u64::try_from(until_ms - now_ms)
                .unwrap_or(0)
                .div_ceil(1000)
                .max(1),
        });
    }
    let failed_before = row.as_ref().map_or(0, |c| c.failed_logins);
    // Verify against a fixed hash when the user is unknown, so timing does not tell.
    let (id, phc, role) = match row {
        Some(c) => (Some(c.id), Some(c.password_hash), c.role),
        None => (None, None, String::new()),
    };
    let password = password.to_owned();
    // Argon2 costs tens of ms and 19 MiB: off the async threads, one per permit.
    let ok = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        let phc = phc.unwrap_or_else(|| DUMMY_PHC.clone());
        verify_password(&password, &phc)
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))?;
    let Some(id) = id.filter(|_| ok) else {
        // The attempt stays counted (it was reserved as a failure), and the account's count
        // of failures in a row grows.
        drop(attempt);
        if let Some(id) = id {
            state
                .accounts
                .note_failed_login(id, ACCOUNT_FAILURES, now_ms + ACCOUNT_LOCK_MS)
                .await?;
        }
        tracing::warn!(username, address, "failed login");
        return Err(wrong());
    };
    attempt.succeeded().await;
    if failed_before > 0 {
        state.accounts.clear_failed_logins(id).await?;
    }
    let token = new_token(USER_TOKEN_PREFIX);
    let expires_ms = now_ms + SESSION_MS;
    state
        .accounts
        .open_session(&sha256_hex(token.as_bytes()), id, now_ms, expires_ms)
        .await?;
    Ok(Session {
        token,
        role,
        expires_ms,
    })
}

/// Ends every session of a user (an admin's revocation: a leaked token stops working now);
/// how many there were.
pub async fn revoke_sessions(accounts: &dyn AccountStore, username: &str) -> Result<u64, ApiError> {
    let Some(revoked) = accounts.end_sessions_of(username).await? else {
        return Err(ApiError::NotFound(format!("no user named {username}")));
    };
    tracing::info!(username, revoked, "sessions revoked");
    Ok(revoked)
}

/// Ends a session (logging out); unknown tokens are ignored.
pub async fn log_out(state: &AppState, token: &str) -> Result<(), ApiError> {
    Ok(state
        .accounts
        .end_session(&sha256_hex(token.as_bytes()))
        .await?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_are_checked_as_argon2_checks_them_in_reused_memory() {
        use argon2::PasswordVerifier;
        let phc = hash_password("giemsa stained smear").unwrap();
        for (password, right) in [
            ("giemsa stained smear", true),
            ("giemsa stained smeaR", false),
        ] {
            assert_eq!(verify_password(password, &phc), right, "{password}");
            let theirs = Argon2::default()
                .verify_password(
                    password.as_bytes(),
                    &argon2::PasswordHash::new(&phc).unwrap(),
                )
                .is_ok();
            assert_eq!(theirs, right);
        }
        assert!(!verify_password("x", "not a phc string"));
        // One check at a time leaves one block of memory, sized to the hash, however many.
        let mut memory = Vec::new();
        for _ in 0..3 {
            verify_password_in("x", &phc, &mut memory);
        }
        let params = argon2::Params::default();
        assert_eq!(memory.len(), params.block_count());
        let pool = VERIFY_MEMORY
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .len();
        assert!(pool <= 2, "{pool} blocks pooled by sequential checks");
    }
}
