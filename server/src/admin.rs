//! Users and microscopes: what the admin subcommands and the admin API routes do.

use bloodscan_protocol::api::{EnrolRequest, EnrolResponse, Enrolment, MicroscopeView};

use crate::accounts::{AccountStore, NewEnrolment};

use crate::accounts::AccountError;
use crate::clock::WallClock;
use crate::credentials::{
    AGENT_TOKEN_PREFIX, Role, enrolment_code_sha256, hash_password, new_enrolment_code, new_token,
};
use crate::hash::sha256_hex;
use crate::validate::{self, Invalid};

/// Why an admin action was refused or failed; the HTTP layer gives each its status.
#[derive(Debug, thiserror::Error)]
pub enum AdminError {
    /// A value is not acceptable (409 never: the field and why).
    #[error(transparent)]
    Invalid(#[from] Invalid),
    /// A user or microscope of that name exists.
    #[error("{0}")]
    Exists(String),
    /// The enrolment code is unknown or was used.
    #[error("{0}")]
    BadCode(String),
    /// The account store failed.
    #[error(transparent)]
    Accounts(#[from] AccountError),
    /// Hashing or its worker failed.
    #[error("{0}")]
    Internal(String),
}

/// Adds a user; the password is hashed with Argon2id and never stored.
pub async fn add_user(
    accounts: &dyn AccountStore,
    clock: &dyn WallClock,
    username: &str,
    role: Role,
    password: &str,
) -> Result<(), AdminError> {
    validate::name("username", username)?;
    password_policy(username, password)?;
    let password = password.to_owned();
    let phc = tokio::task::spawn_blocking(move || hash_password(&password))
        .await
        .map_err(|e| AdminError::Internal(e.to_string()))?
        .map_err(|e| AdminError::Internal(e.to_string()))?;
    let created = accounts
        .add_user(username, &phc, role.as_str(), clock.now_ms())
        .await?;
    if !created {
        return Err(AdminError::Exists(format!(
            "a user named {username} exists"
        )));
    }
    Ok(())
}

/// Shortest password accepted, characters (NIST SP 800-63B asks for at least 8; a clinic's
/// server faces the internet behind a proxy, so 12).
pub const MIN_PASSWORD_CHARS: usize = 12;

/// A microscope counts as online when it was heard from this recently, ms (agents long-poll for
/// 30 s and heartbeat every 10 s while scanning).
pub const ONLINE_MS: i64 = 90_000;

/// True when `m` is active and was heard from within [`ONLINE_MS`] of `now_ms` (the fleet page's
/// badge and the `/metrics` count).
pub fn is_online(m: &MicroscopeView, now_ms: i64) -> bool {
    m.status == "active" && m.last_seen_ms.is_some_and(|t| now_ms - t < ONLINE_MS)
}

/// A password as NIST SP 800-63B asks to check it: long enough, not too long to hash, and not
/// one an attacker guesses early: zxcvbn's blocklist of common passwords, names and words, its
/// repeats, sequences and keyboard walks, and the user's own name (under 10⁸ guesses is
/// refused). No composition rules.
pub fn password_policy(username: &str, password: &str) -> Result<(), Invalid> {
    let chars = password.chars().count();
    if chars < MIN_PASSWORD_CHARS {
        return Err(Invalid::new(
            "password",
            format!("use at least {MIN_PASSWORD_CHARS} characters (a few words will do)"),
        ));
    }
    if password.len() > crate::credentials::MAX_PASSWORD_BYTES {
        return Err(Invalid::new(
            "password",
            format!(
                "use at most {} bytes",
                crate::credentials::MAX_PASSWORD_BYTES
            ),
        ));
    }
    if username.chars().count() >= 3 && password.to_lowercase().contains(&username.to_lowercase()) {
        return Err(Invalid::new(
            "password",
            "do not build it on your user name",
        ));
    }
    let estimate = zxcvbn::zxcvbn(password, &[username, "bloodscan", "openflexure"]);
    if estimate.score() < zxcvbn::Score::Three {
        let hint = estimate
            .feedback()
            .and_then(|f| f.warning())
            .map(|w| format!(": {w}"))
            .unwrap_or_default();
        return Err(Invalid::new(
            "password",
            format!("too easy to guess{hint}; add another uncommon word"),
        ));
    }
    Ok(())
}

/// Registers a microscope and returns its one-time enrolment code.
pub async fn add_microscope(
    accounts: &dyn AccountStore,
    clock: &dyn WallClock,
    name: &str,
) -> Result<Enrolment, AdminError> {
    validate::name("name", name)?;
    let code = new_enrolment_code();
    let created = accounts
        .add_microscope(name, &enrolment_code_sha256(&code), clock.now_ms())
        .await?;
    if !created {
        return Err(AdminError::Exists(format!(
            "a microscope named {name} exists"
        )));
    }
    Ok(Enrolment {
        name: name.to_owned(),
        enrolment_code: code,
    })
}

/// Trades a one-time enrolment code for the microscope's token.
pub async fn enrol(
    accounts: &dyn AccountStore,
    clock: &dyn WallClock,
    request: &EnrolRequest,
) -> Result<EnrolResponse, AdminError> {
    validate::name("capabilities.objective", &request.capabilities.objective)?;
    validate::text("agent_version", &request.agent_version, 64)?;
    let token = new_token(AGENT_TOKEN_PREFIX);
    let token_sha256 = sha256_hex(token.as_bytes());
    let enrolled = accounts
        .enrol(NewEnrolment {
            code_sha256: &enrolment_code_sha256(&request.code),
            token_sha256: &token_sha256,
            objective: &request.capabilities.objective,
            agent_version: &request.agent_version,
            now_ms: clock.now_ms(),
        })
        .await?;
    let Some(microscope) = enrolled else {
        return Err(AdminError::BadCode(
            "unknown or already used enrolment code".into(),
        ));
    };
    Ok(EnrolResponse { microscope, token })
}

/// Every microscope, by name.
pub async fn microscopes(accounts: &dyn AccountStore) -> Result<Vec<MicroscopeView>, AdminError> {
    Ok(accounts.microscopes().await?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_password_policy_refuses_short_common_and_patterned_passwords() {
        for weak in [
            "12345678",
            "        ",
            "            ",
            "passwordpassword",
            "123456789012",
            "qwertyuiopasdf",
            "aaaaaaaaaaaaaaaa",
            "alice-password",
            "Alice 2026 rocks",
            "bloodscan2026",
            "iloveyou1234",
        ] {
            assert!(
                password_policy("alice", weak).is_err(),
                "{weak:?} was accepted"
            );
        }
        for fine in [
            "a long password",
            "giemsa stained smear",
            "bench password",
            "correct horse battery staple",
            "correct horse battery",
            "a long password for measuring",
            "Ubuntu giraffe 47 lanterns",
        ] {
            assert!(
                password_policy("alice", fine).is_ok(),
                "{fine:?}: {:?}",
                password_policy("alice", fine)
            );
        }
    }
}
