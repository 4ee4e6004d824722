//! The interface auth and admin call to keep people, sessions and microscopes: one
//! implementation per engine (`storage::sqlite::accounts`, `storage::postgres::accounts`), so
//! that sessions live in the database every replica shares. Tokens and codes arrive already
//! hashed; no secret reaches a store.

use async_trait::async_trait;
use bloodscan_protocol::api::MicroscopeView;

/// The store failed.
#[derive(Debug, thiserror::Error)]
pub enum AccountError {
    /// The store cannot be reached now (a lost database); trying again later may succeed.
    #[error("account store unavailable: {0}")]
    Unavailable(String),
    /// Anything else; details for the log.
    #[error("account store: {0}")]
    Failed(String),
}

/// A user's stored credentials.
#[derive(Debug, Clone)]
pub struct Credentials {
    /// Row id.
    pub id: i64,
    /// Argon2id PHC string.
    pub password_hash: String,
    /// Failed logins since the last success.
    pub failed_logins: i64,
    /// Locked against logins until then, ms.
    pub locked_until_ms: Option<i64>,
}

/// A live or expired session and whose it is.
#[derive(Debug, Clone)]
pub struct SessionRecord {
    /// The user's row id.
    pub user_id: i64,
    /// Their name.
    pub username: String,
    /// Their global role's stored name, if any.
    pub global_role: Option<String>,
    /// When the session ends.
    pub expires_ms: i64,
    /// Their role in each clinic: the clinic's id, its name and the role's stored name.
    pub memberships: Vec<(i64, String, String)>,
}

/// A person's roles, by name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RolesRecord {
    /// Their global role's stored name, if any.
    pub global_role: Option<String>,
    /// Their role in each clinic: the clinic's name and the role's stored name, by clinic name.
    pub memberships: Vec<(String, String)>,
}

/// A change to a person's roles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoleChange<'a> {
    /// Grants (Some: a stored role name) or revokes (None) their role in the clinic of this id.
    Clinic(i64, Option<&'a str>),
    /// Grants (Some) or revokes (None) their global role.
    Global(Option<&'a str>),
}

/// What a rename of a clinic found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Renamed {
    /// Done.
    Done,
    /// No clinic has the old name.
    NoClinic,
    /// A clinic has the new name.
    NameTaken,
}

/// A microscope as its token finds it.
#[derive(Debug, Clone)]
pub struct MicroscopeRecord {
    /// Row id.
    pub id: i64,
    /// Its name.
    pub name: String,
    /// `pending`, `active` or `revoked`.
    pub status: String,
    /// The clinic it belongs to now.
    pub clinic_id: i64,
    /// Its objective, once enrolled.
    pub objective: Option<String>,
    /// When it was last heard from.
    pub last_seen_ms: Option<i64>,
}

/// An enrolment to record: the code's hash it answers, the token's hash it grants.
#[derive(Debug, Clone, Copy)]
pub struct NewEnrolment<'a> {
    /// SHA-256 of the normalised one-time code.
    pub code_sha256: &'a str,
    /// SHA-256 of the new token.
    pub token_sha256: &'a str,
    /// The microscope's objective.
    pub objective: &'a str,
    /// The agent's version.
    pub agent_version: &'a str,
    /// Now.
    pub now_ms: i64,
}

/// People, sessions and microscopes.
#[async_trait]
pub trait AccountStore: Send + Sync + std::fmt::Debug + 'static {
    /// Adds a user with a global role and a role in one clinic (its id), either optional, as
    /// stored names; false when the name is taken.
    async fn add_user(
        &self,
        username: &str,
        password_hash: &str,
        global_role: Option<&str>,
        clinic_role: Option<(i64, &str)>,
        now_ms: i64,
    ) -> Result<bool, AccountError>;

    /// Changes a person's roles; a person left with none loses every session in the same step.
    /// The sessions ended, or None when there is no such user.
    async fn change_role(
        &self,
        username: &str,
        change: RoleChange<'_>,
    ) -> Result<Option<u64>, AccountError>;

    /// A person's roles, or None when there is no such user.
    async fn roles(&self, username: &str) -> Result<Option<RolesRecord>, AccountError>;

    /// Adds a clinic; false when the name is taken.
    async fn add_clinic(&self, name: &str, now_ms: i64) -> Result<bool, AccountError>;

    /// Renames a clinic (its jobs, microscopes and people stay with it).
    async fn rename_clinic(&self, name: &str, new_name: &str) -> Result<Renamed, AccountError>;

    /// Every clinic as (id, name), by name: no counts (what a command naming a clinic reads).
    async fn clinic_ids(&self) -> Result<Vec<(i64, String)>, AccountError>;

    /// Every clinic with its counts, by name.
    async fn clinics(&self) -> Result<Vec<bloodscan_protocol::clinics::ClinicView>, AccountError>;

    /// A user's credentials, by name.
    async fn credentials(&self, username: &str) -> Result<Option<Credentials>, AccountError>;

    /// Counts a failed login of user `id`; the count reaching `limit` locks the account until
    /// `lock_until_ms`.
    async fn note_failed_login(
        &self,
        id: i64,
        limit: i64,
        lock_until_ms: i64,
    ) -> Result<(), AccountError>;

    /// Forgets user `id`'s failed logins and lock (a success).
    async fn clear_failed_logins(&self, id: i64) -> Result<(), AccountError>;

    /// Lifts a user's login lock and failure count (an admin's); false when there is no such
    /// user.
    async fn unlock_user(&self, username: &str) -> Result<bool, AccountError>;

    /// Opens a session.
    async fn open_session(
        &self,
        token_sha256: &str,
        user_id: i64,
        now_ms: i64,
        expires_ms: i64,
    ) -> Result<(), AccountError>;

    /// The session a token's hash names.
    async fn session(&self, token_sha256: &str) -> Result<Option<SessionRecord>, AccountError>;

    /// Ends one session; an unknown one is no error.
    async fn end_session(&self, token_sha256: &str) -> Result<(), AccountError>;

    /// Ends every session of a user: how many, or None when there is no such user.
    async fn end_sessions_of(&self, username: &str) -> Result<Option<u64>, AccountError>;

    /// Registers a microscope awaiting enrolment in the clinic of this id; false when the name
    /// is taken.
    async fn add_microscope(
        &self,
        name: &str,
        code_sha256: &str,
        clinic_id: i64,
        now_ms: i64,
    ) -> Result<bool, AccountError>;

    /// Trades a pending microscope's code for its token: the microscope's name, or None for
    /// an unknown or used code.
    async fn enrol(&self, enrolment: NewEnrolment<'_>) -> Result<Option<String>, AccountError>;

    /// The microscope a token's hash names.
    async fn microscope_by_token(
        &self,
        token_sha256: &str,
    ) -> Result<Option<MicroscopeRecord>, AccountError>;

    /// Records that a microscope was heard from.
    async fn seen(&self, microscope_id: i64, now_ms: i64) -> Result<(), AccountError>;

    /// Every microscope, by name, each with its clinic.
    async fn microscopes(&self) -> Result<Vec<MicroscopeView>, AccountError>;

    /// Fails unless the database answers (the readiness check).
    async fn ping(&self) -> Result<(), AccountError>;
}

/// A login failure's key: a fixed-size digest of what it counts (user name and address, or
/// address), never the names themselves.
pub type LoginKey = [u8; 16];

/// What [`LoginFailures::reserve`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Reserved {
    /// A failure was counted under each key; these rows, to take back on success.
    Placed(Vec<i64>),
    /// A key has used up its failures; free again at this time, ms.
    Locked {
        /// When the oldest failure that keeps it at its limit ages out.
        until_ms: i64,
    },
}

/// Failed logins counted in the database every replica shares, so guesses spread over
/// replicas meet one limit; each place is taken before the password is checked.
#[async_trait]
pub trait LoginFailures: Send + Sync + std::fmt::Debug {
    /// Unless a key already has its limit of failures after `since_ms`, counts one now under
    /// each key.
    async fn reserve(
        &self,
        keys: &[(LoginKey, usize)],
        now_ms: i64,
        since_ms: i64,
    ) -> Result<Reserved, AccountError>;

    /// Takes back the rows `ids`, and every failure of `clear` when given (a success).
    async fn release(&self, ids: &[i64], clear: Option<LoginKey>) -> Result<(), AccountError>;
}
