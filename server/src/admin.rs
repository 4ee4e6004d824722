//! Users and microscopes: what the admin subcommands and the admin API routes do.

use bloodscan_protocol::api::{
    Capabilities, EnrolRequest, EnrolResponse, Enrolment, MicroscopeView,
};

use crate::auth::{
    AGENT_TOKEN_PREFIX, Role, enrolment_code_sha256, hash_password, new_enrolment_code, new_token,
};
use crate::clock::Clock;
use crate::hash::sha256_hex;
use crate::http::ApiError;
use crate::storage::sqlite::Db;
use crate::validate::{self, Invalid};

/// Adds a user; the password is hashed with Argon2id and never stored.
pub async fn add_user(
    db: &Db,
    clock: &dyn Clock,
    username: &str,
    role: Role,
    password: &str,
) -> Result<(), ApiError> {
    validate::name("username", username)?;
    if password.chars().count() < 8 {
        return Err(Invalid::new("password", "use at least 8 characters").into());
    }
    let password = password.to_owned();
    let phc = tokio::task::spawn_blocking(move || hash_password(&password))
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))??;
    let mut tx = db.write().await?;
    let done = sqlx::query(
        "INSERT INTO users (username, password_hash, role, created_ms) VALUES (?, ?, ?, ?)
         ON CONFLICT (username) DO NOTHING",
    )
    .bind(username)
    .bind(phc)
    .bind(role.as_str())
    .bind(clock.now_ms())
    .execute(&mut *tx)
    .await?
    .rows_affected();
    tx.commit().await?;
    if done == 0 {
        return Err(ApiError::Conflict {
            code: "exists",
            message: format!("a user named {username} exists"),
        });
    }
    Ok(())
}

/// Registers a microscope and returns its one-time enrolment code.
pub async fn add_microscope(db: &Db, clock: &dyn Clock, name: &str) -> Result<Enrolment, ApiError> {
    validate::name("name", name)?;
    let code = new_enrolment_code();
    let mut tx = db.write().await?;
    let done = sqlx::query(
        "INSERT INTO microscopes (name, status, enrol_sha256, created_ms) VALUES (?, 'pending', ?, ?)
         ON CONFLICT (name) DO NOTHING",
    )
    .bind(name)
    .bind(enrolment_code_sha256(&code))
    .bind(clock.now_ms())
    .execute(&mut *tx)
    .await?
    .rows_affected();
    tx.commit().await?;
    if done == 0 {
        return Err(ApiError::Conflict {
            code: "exists",
            message: format!("a microscope named {name} exists"),
        });
    }
    Ok(Enrolment {
        name: name.to_owned(),
        enrolment_code: code,
    })
}

/// Trades a one-time enrolment code for the microscope's token.
pub async fn enrol(
    db: &Db,
    clock: &dyn Clock,
    request: &EnrolRequest,
) -> Result<EnrolResponse, ApiError> {
    validate::name("capabilities.objective", &request.capabilities.objective)?;
    validate::text("agent_version", &request.agent_version, 64)?;
    let token = new_token(AGENT_TOKEN_PREFIX);
    let mut tx = db.write().await?;
    let row: Option<(String,)> = sqlx::query_as(
        "UPDATE microscopes SET status = 'active', enrol_sha256 = NULL, token_sha256 = ?,
                objective = ?, agent_version = ?, last_seen_ms = ?
          WHERE enrol_sha256 = ? AND status = 'pending' RETURNING name",
    )
    .bind(sha256_hex(token.as_bytes()))
    .bind(&request.capabilities.objective)
    .bind(&request.agent_version)
    .bind(clock.now_ms())
    .bind(enrolment_code_sha256(&request.code))
    .fetch_optional(&mut *tx)
    .await?;
    let Some((microscope,)) = row else {
        return Err(ApiError::Unauthorized(
            "unknown or already used enrolment code".into(),
        ));
    };
    tx.commit().await?;
    Ok(EnrolResponse { microscope, token })
}

/// Every microscope, by name.
pub async fn microscopes(db: &Db) -> Result<Vec<MicroscopeView>, ApiError> {
    let rows: Vec<MicroscopeRow> = sqlx::query_as(
        "SELECT name, status, objective, agent_version, last_seen_ms FROM microscopes ORDER BY name",
    )
    .fetch_all(db.reader())
    .await?;
    Ok(rows
        .into_iter()
        .map(|m| MicroscopeView {
            name: m.name,
            status: m.status,
            capabilities: m.objective.map(|objective| Capabilities { objective }),
            agent_version: m.agent_version,
            last_seen_ms: m.last_seen_ms,
        })
        .collect())
}

#[derive(sqlx::FromRow)]
struct MicroscopeRow {
    name: String,
    status: String,
    objective: Option<String>,
    agent_version: Option<String>,
    last_seen_ms: Option<i64>,
}
