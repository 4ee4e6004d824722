//! Clinics, users and microscopes: what the admin subcommands and the admin API routes do.

use bloodscan_protocol::api::{EnrolRequest, EnrolResponse, Enrolment, MicroscopeView};
use bloodscan_protocol::clinics::{ClinicRole, ClinicView, GlobalRole, Membership, UserRoles};

use crate::accounts::{AccountStore, NewEnrolment, Renamed, RoleChange};

use crate::accounts::AccountError;
use crate::clock::WallClock;
use crate::credentials::{
    AGENT_TOKEN_PREFIX, enrolment_code_sha256, hash_password, new_enrolment_code, new_token,
};
use crate::hash::sha256_hex;
use crate::validate::{self, Invalid};

/// Why an admin action was refused or failed; the HTTP layer gives each its status.
#[derive(Debug, thiserror::Error)]
pub enum AdminError {
    /// A value is not acceptable (409 never: the field and why).
    #[error(transparent)]
    Invalid(#[from] Invalid),
    /// A clinic, user or microscope of that name exists.
    #[error("{0}")]
    Exists(String),
    /// No clinic, user or microscope has that name.
    #[error("{0}")]
    NotFound(String),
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

/// The roles a new user starts with: a role in a clinic, a global role, or both.
#[derive(Debug, Clone, Copy, Default)]
pub struct NewRoles<'a> {
    /// The clinic of `role`; may be left out while the server has one clinic.
    pub clinic: Option<&'a str>,
    /// A role in that clinic.
    pub role: Option<ClinicRole>,
    /// A role across every clinic.
    pub global: Option<GlobalRole>,
}

impl NewRoles<'static> {
    /// A role in the server's only clinic.
    pub fn clinic(role: ClinicRole) -> Self {
        NewRoles {
            role: Some(role),
            ..NewRoles::default()
        }
    }

    /// A role in every clinic.
    pub fn global(role: GlobalRole) -> Self {
        NewRoles {
            global: Some(role),
            ..NewRoles::default()
        }
    }
}

/// A role as the command line names it: a clinic role, or a global one.
pub fn parse_role(name: &str) -> Result<Result<ClinicRole, GlobalRole>, Invalid> {
    match (ClinicRole::parse(name), GlobalRole::parse(name)) {
        (Some(role), _) => Ok(Ok(role)),
        (None, Some(global)) => Ok(Err(global)),
        (None, None) => Err(Invalid::new(
            "role",
            format!(
                "`{name}`: use coordinator or reviewer (in a clinic), or admin or programme (everywhere)"
            ),
        )),
    }
}

/// The clinic `name` names, or with no name the server's only clinic: (id, name), from one
/// read of the clinics' ids (no counts).
pub async fn clinic(
    accounts: &dyn AccountStore,
    name: Option<&str>,
) -> Result<(i64, String), AdminError> {
    let clinics = accounts.clinic_ids().await?;
    if let Some(name) = name {
        return clinics
            .into_iter()
            .find(|(_, n)| n == name)
            .ok_or_else(|| AdminError::NotFound(format!("no clinic named {name}")));
    }
    match clinics.as_slice() {
        [only] => Ok(only.clone()),
        _ => Err(Invalid::new(
            "clinic",
            format!(
                "this server has {} clinics: name one ({})",
                clinics.len(),
                clinics
                    .iter()
                    .map(|(_, name)| name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )
        .into()),
    }
}

/// Adds a user with their first roles; the password is hashed with Argon2id and never stored.
pub async fn add_user(
    accounts: &dyn AccountStore,
    clock: &dyn WallClock,
    username: &str,
    roles: NewRoles<'_>,
    password: &str,
) -> Result<(), AdminError> {
    validate::name("username", username)?;
    if roles.role.is_none() && roles.global.is_none() {
        return Err(Invalid::new(
            "role",
            "give a role: coordinator or reviewer in a clinic, or admin or programme",
        )
        .into());
    }
    if roles.clinic.is_some() && roles.role.is_none() {
        return Err(Invalid::new("role", "a clinic needs the role held in it").into());
    }
    password_policy(username, password)?;
    let clinic_role = match roles.role {
        Some(role) => Some((clinic(accounts, roles.clinic).await?.0, role.as_str())),
        None => None,
    };
    let password = password.to_owned();
    let phc = tokio::task::spawn_blocking(move || hash_password(&password))
        .await
        .map_err(|e| AdminError::Internal(e.to_string()))?
        .map_err(|e| AdminError::Internal(e.to_string()))?;
    let created = accounts
        .add_user(
            username,
            &phc,
            roles.global.map(GlobalRole::as_str),
            clinic_role,
            clock.now_ms(),
        )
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

/// Grants (`Some`) or revokes (`None`) a user's role in a clinic; one left with no role loses
/// every session at once.
pub async fn set_clinic_role(
    accounts: &dyn AccountStore,
    username: &str,
    clinic_name: &str,
    role: Option<ClinicRole>,
) -> Result<UserRoles, AdminError> {
    let (id, _) = clinic(accounts, Some(clinic_name)).await?;
    let ended = accounts
        .change_role(
            username,
            RoleChange::Clinic(id, role.map(ClinicRole::as_str)),
        )
        .await?;
    roles_after(accounts, username, ended).await
}

/// Grants (`Some`) or revokes (`None`) a user's global role; one left with no role loses every
/// session at once.
pub async fn set_global_role(
    accounts: &dyn AccountStore,
    username: &str,
    role: Option<GlobalRole>,
) -> Result<UserRoles, AdminError> {
    let ended = accounts
        .change_role(username, RoleChange::Global(role.map(GlobalRole::as_str)))
        .await?;
    roles_after(accounts, username, ended).await
}

/// A user's roles.
pub async fn user_roles(
    accounts: &dyn AccountStore,
    username: &str,
) -> Result<UserRoles, AdminError> {
    roles_after(accounts, username, Some(0)).await
}

/// A user's roles after a change that ended `ended` sessions (None: no such user).
async fn roles_after(
    accounts: &dyn AccountStore,
    username: &str,
    ended: Option<u64>,
) -> Result<UserRoles, AdminError> {
    let no_user = || AdminError::NotFound(format!("no user named {username}"));
    let ended = ended.ok_or_else(no_user)?;
    let record = accounts.roles(username).await?.ok_or_else(no_user)?;
    if ended > 0 {
        tracing::info!(username, ended, "no role left: sessions ended");
    }
    Ok(UserRoles {
        username: username.to_owned(),
        global_role: record.global_role.as_deref().and_then(GlobalRole::parse),
        clinics: record
            .memberships
            .into_iter()
            .filter_map(|(clinic, role)| {
                Some(Membership {
                    clinic,
                    role: ClinicRole::parse(&role)?,
                })
            })
            .collect(),
        sessions_ended: ended,
    })
}

/// Adds a clinic.
pub async fn add_clinic(
    accounts: &dyn AccountStore,
    clock: &dyn WallClock,
    name: &str,
) -> Result<(), AdminError> {
    validate::name("name", name)?;
    if !accounts.add_clinic(name, clock.now_ms()).await? {
        return Err(AdminError::Exists(format!("a clinic named {name} exists")));
    }
    Ok(())
}

/// Renames a clinic; its scans, microscopes and people stay with it.
pub async fn rename_clinic(
    accounts: &dyn AccountStore,
    name: &str,
    new_name: &str,
) -> Result<(), AdminError> {
    validate::name("name", new_name)?;
    match accounts.rename_clinic(name, new_name).await? {
        Renamed::Done => Ok(()),
        Renamed::NoClinic => Err(AdminError::NotFound(format!("no clinic named {name}"))),
        Renamed::NameTaken => Err(AdminError::Exists(format!(
            "a clinic named {new_name} exists"
        ))),
    }
}

/// Every clinic with its counts, by name.
pub async fn clinics(accounts: &dyn AccountStore) -> Result<Vec<ClinicView>, AdminError> {
    Ok(accounts.clinics().await?)
}

/// Registers a microscope in a clinic (with none named, the server's only one) and returns its
/// one-time enrolment code.
pub async fn add_microscope(
    accounts: &dyn AccountStore,
    clock: &dyn WallClock,
    name: &str,
    clinic_name: Option<&str>,
) -> Result<Enrolment, AdminError> {
    validate::name("name", name)?;
    let (clinic_id, _) = clinic(accounts, clinic_name).await?;
    let code = new_enrolment_code();
    let created = accounts
        .add_microscope(
            name,
            &enrolment_code_sha256(&code),
            clinic_id,
            clock.now_ms(),
        )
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

/// The microscopes `who` may see, by name: every clinic's for a global role (admin,
/// programme), else those of the clinics they hold a role in.
pub async fn microscopes_for(
    accounts: &dyn AccountStore,
    who: &crate::jobs::Access,
) -> Result<Vec<MicroscopeView>, AdminError> {
    let mut all = accounts.microscopes().await?;
    if who.global.is_none() {
        all.retain(|m| who.clinics.iter().any(|c| c.clinic == m.clinic));
    }
    Ok(all)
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
