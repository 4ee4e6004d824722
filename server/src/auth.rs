//! Authentication over HTTP: the extractors that turn a bearer token or session cookie into an
//! `Agent` or a `User`, logging in and out (on `credentials`, `accounts` and the login limit).

use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;

use bloodscan_protocol::api::Session;

use crate::accounts::{AccountStore, MicroscopeRecord, SessionRecord};
use crate::http::ApiError;
use crate::state::AppState;

/// Last-seen is written at most this often per microscope, ms (a write per poll would not scale).
const LAST_SEEN_EVERY_MS: i64 = 10_000;

pub use crate::credentials::{
    ACCOUNT_FAILURES, ACCOUNT_LOCK_MS, AGENT_TOKEN_PREFIX, DUMMY_PHC, MAX_PASSWORD_BYTES,
    SESSION_COOKIE, SESSION_MS, USER_TOKEN_PREFIX, enrolment_code_sha256, hash_password,
    new_enrolment_code, new_token, verify_password,
};
use crate::hash::sha256_hex;
use crate::jobs::access::{Access, Member};
pub use bloodscan_protocol::clinics::{ClinicRole, GlobalRole};

/// An authenticated person.
#[derive(Debug, Clone)]
pub struct User {
    /// Row id.
    pub id: i64,
    /// Login name.
    pub username: String,
    /// Their global role, if any.
    pub global: Option<GlobalRole>,
    /// Their role in each clinic, by clinic name.
    pub clinics: Vec<Member>,
}

impl User {
    /// What the jobs domain lets them reach.
    pub fn access(&self) -> Access {
        Access {
            user_id: self.id,
            username: self.username.clone(),
            global: self.global,
            clinics: self.clinics.clone(),
        }
    }

    /// True for a global admin.
    pub fn is_admin(&self) -> bool {
        self.global == Some(GlobalRole::Admin)
    }

    /// Their strongest role's name: `admin`, `programme`, `coordinator`, `reviewer` or `none`.
    pub fn role_name(&self) -> &'static str {
        match (self.global, self.clinics.iter().map(|m| m.role).max()) {
            (Some(global), _) => global.as_str(),
            (None, Some(role)) => role.as_str(),
            (None, None) => "none",
        }
    }

    /// Refuses (403) unless the user is a global admin.
    pub fn require_admin(&self) -> Result<(), ApiError> {
        if self.is_admin() {
            return Ok(());
        }
        Err(ApiError::Forbidden(format!(
            "{} is {}; this needs an admin",
            self.username,
            self.role_name()
        )))
    }

    /// Refuses (403) unless the user holds at least `role` in some clinic (an admin does in
    /// every one); which clinic's job it may touch the jobs domain decides.
    pub fn require(&self, role: ClinicRole) -> Result<(), ApiError> {
        if self.is_admin() || self.clinics.iter().any(|m| m.role >= role) {
            return Ok(());
        }
        Err(ApiError::Forbidden(format!(
            "{} is {} in no clinic; this needs a {}",
            self.username,
            match role {
                ClinicRole::Reviewer => "a reviewer or coordinator",
                ClinicRole::Coordinator => "a coordinator",
            },
            role.as_str()
        )))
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
            clinic_id,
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
            clinic_id,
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
        global_role,
        expires_ms,
        memberships,
    }) = session
    else {
        return Err(ApiError::Unauthorized("unknown session".into()));
    };
    if expires_ms <= state.clock.now_ms() {
        return Err(ApiError::Unauthorized(
            "session expired; log in again".into(),
        ));
    }
    let global = global_role
        .map(|r| GlobalRole::parse(&r).ok_or_else(|| ApiError::Internal(format!("role {r}"))))
        .transpose()?;
    let clinics = memberships
        .into_iter()
        .map(|(clinic_id, clinic, role)| {
            let role = ClinicRole::parse(&role)
                .ok_or_else(|| ApiError::Internal(format!("role {role}")))?;
            Ok(Member {
                clinic_id,
                clinic,
                role,
            })
        })
        .collect::<Result<_, ApiError>>()?;
    Ok(User {
        id,
        username,
        global,
        clinics,
    })
}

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
            return Err(busy.into());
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
    let (id, phc) = match row {
        Some(c) => (Some(c.id), Some(c.password_hash)),
        None => (None, None),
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
    let user = user_for_token(state, &token).await?;
    if user.role_name() == "none" {
        // Every role was revoked: there is nothing to be logged in for.
        state
            .accounts
            .end_session(&sha256_hex(token.as_bytes()))
            .await?;
        tracing::warn!(username, "login of a user with no role refused");
        return Err(ApiError::Forbidden(format!(
            "{username} holds no role in any clinic; ask an admin to grant one"
        )));
    }
    Ok(Session {
        role: user.role_name().to_owned(),
        clinics: user
            .clinics
            .iter()
            .map(|m| bloodscan_protocol::clinics::Membership {
                clinic: m.clinic.clone(),
                role: m.role,
            })
            .collect(),
        token,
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
