//! Clinics on the wire: the health facilities one server serves, the roles people hold in each,
//! and the admin requests that manage them.

use serde::{Deserialize, Serialize};

#[cfg(feature = "openapi")]
use crate::api::schemas;

/// A role held in one clinic; a coordinator may do all a reviewer may.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ClinicRole {
    /// Reads the clinic's scans and marks their fields.
    Reviewer,
    /// Also submits, cancels and rescans them.
    Coordinator,
}

impl ClinicRole {
    /// Both, weakest first.
    pub const ALL: [ClinicRole; 2] = [ClinicRole::Reviewer, ClinicRole::Coordinator];

    /// The name on the wire and in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            ClinicRole::Reviewer => "reviewer",
            ClinicRole::Coordinator => "coordinator",
        }
    }

    /// Parses the wire name.
    pub fn parse(s: &str) -> Option<ClinicRole> {
        ClinicRole::ALL.into_iter().find(|r| r.as_str() == s)
    }
}

/// A role held across every clinic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum GlobalRole {
    /// A national programme's read-only view: every clinic's figures, no sample ids.
    Programme,
    /// Everything, in every clinic, and the management of clinics, people and microscopes.
    Admin,
}

impl GlobalRole {
    /// Both.
    pub const ALL: [GlobalRole; 2] = [GlobalRole::Programme, GlobalRole::Admin];

    /// The name on the wire and in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            GlobalRole::Programme => "programme",
            GlobalRole::Admin => "admin",
        }
    }

    /// Parses the wire name.
    pub fn parse(s: &str) -> Option<GlobalRole> {
        GlobalRole::ALL.into_iter().find(|r| r.as_str() == s)
    }
}

/// A role in one clinic.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Membership {
    /// The clinic's name.
    pub clinic: String,
    /// The role there.
    pub role: ClinicRole,
}

/// A clinic, as an admin lists it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ClinicView {
    /// Its name.
    pub name: String,
    /// Microscopes registered to it.
    pub microscopes: u32,
    /// People holding a role in it.
    pub people: u32,
    /// Scans submitted in it.
    pub jobs: u32,
}

/// An admin adding a clinic, or renaming one (the new name).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ClinicName {
    /// 1–64 of `A-Z a-z 0-9 . _ -`, not starting with a dot.
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::name))]
    pub name: String,
}

/// An admin adding a person: a clinic role, a global role, or both.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct NewUser {
    /// Login name.
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::name))]
    pub username: String,
    /// At least 12 characters, not easy to guess.
    pub password: String,
    /// The clinic of `role` (may be left out while the server has one clinic).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::optional_name))]
    pub clinic: Option<String>,
    /// A role in `clinic`.
    #[serde(default)]
    pub role: Option<ClinicRole>,
    /// A role across every clinic.
    #[serde(default)]
    pub global_role: Option<GlobalRole>,
}

/// An admin granting a role in a clinic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct GrantRole {
    /// The role.
    pub role: ClinicRole,
}

/// An admin granting a global role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct GrantGlobalRole {
    /// The role.
    pub role: GlobalRole,
}

/// A person's roles after a change.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct UserRoles {
    /// Login name.
    pub username: String,
    /// Their global role, if any.
    pub global_role: Option<GlobalRole>,
    /// Their role in each clinic.
    pub clinics: Vec<Membership>,
    /// Sessions the change ended (a person left with no role cannot stay logged in).
    pub sessions_ended: u64,
}

/// An admin moving a microscope to another clinic.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct MoveMicroscope {
    /// The clinic it now belongs to.
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::name))]
    pub clinic: String,
}

/// What a move did.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Moved {
    /// The microscope.
    pub microscope: String,
    /// The clinic it left.
    pub from: String,
    /// The clinic it joined.
    pub to: String,
    /// The job it was running, which finishes under `from`.
    pub running_job: Option<String>,
}
