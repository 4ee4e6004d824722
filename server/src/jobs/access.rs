//! Who may reach which job: the one scoping rule of the jobs domain. A job belongs for good to
//! the clinic it was submitted in; a person reaches it only with a role in that clinic, or as a
//! global admin; a global `programme` role sees every clinic's figures and no job. The stores
//! apply the same rule in SQL ([`Scope`]) for what they list, and every per-job operation of the
//! [`super::Queue`] looks the job up through it first, so a job out of reach is the same 404 as
//! one that does not exist.

use bloodscan_protocol::clinics::{ClinicRole, GlobalRole};

use super::error::JobError;
use crate::validate::Invalid;

/// A role someone holds in one clinic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Member {
    /// The clinic's row id.
    pub clinic_id: i64,
    /// Its name.
    pub clinic: String,
    /// The role there.
    pub role: ClinicRole,
}

/// A person as the jobs domain scopes them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Access {
    /// Their row id (what [`Scope`] matches their clinic roles by).
    pub user_id: i64,
    /// Their name, for the event log.
    pub username: String,
    /// Their global role, if any.
    pub global: Option<GlobalRole>,
    /// Their clinic roles, by clinic name.
    pub clinics: Vec<Member>,
}

/// What a store's query may return: every clinic's rows, or those of the clinics `user_id`
/// holds a role in (the same rule as [`Access::role_in`], in SQL).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Scope {
    /// Every clinic's.
    pub all: bool,
    /// Otherwise those of this user's clinics.
    pub user_id: i64,
}

impl Scope {
    /// Every clinic's rows (the server's own work: metrics, the sweep).
    pub const ALL: Scope = Scope {
        all: true,
        user_id: 0,
    };
}

impl Access {
    /// A global admin (the server's own tools acting for one).
    pub fn admin(user_id: i64, username: &str) -> Access {
        Access {
            user_id,
            username: username.to_owned(),
            global: Some(GlobalRole::Admin),
            clinics: Vec::new(),
        }
    }

    /// True for a global admin.
    pub fn is_admin(&self) -> bool {
        self.global == Some(GlobalRole::Admin)
    }

    /// The role this person acts with in `clinic`: an admin coordinates everywhere.
    pub fn role_in(&self, clinic: &str) -> Option<ClinicRole> {
        role_in(self.global, &self.clinics, clinic)
    }

    /// The jobs this person may read: an admin's every clinic, anyone else's own clinics.
    pub fn jobs(&self) -> Scope {
        Scope {
            all: self.is_admin(),
            user_id: self.user_id,
        }
    }

    /// The fleet figures this person may read (no sample ids): every clinic's for a global
    /// role, else their clinics'.
    pub fn figures(&self) -> Scope {
        Scope {
            all: self.global.is_some(),
            user_id: self.user_id,
        }
    }

    /// Refuses (403) unless this person holds `role` in `clinic` (whose job they can already
    /// see: to one who cannot, the job is a 404 before this is asked).
    pub fn require(&self, clinic: &str, role: ClinicRole) -> Result<(), JobError> {
        match self.role_in(clinic) {
            Some(held) if held >= role => Ok(()),
            held => Err(JobError::Forbidden(format!(
                "{} is {} in clinic {clinic}; this needs a {}",
                self.username,
                held.map_or("no one", |r| match r {
                    ClinicRole::Reviewer => "a reviewer",
                    ClinicRole::Coordinator => "a coordinator",
                }),
                role.as_str()
            ))),
        }
    }

    /// The clinics this person coordinates in, by name.
    pub fn coordinates(&self) -> Vec<&Member> {
        self.clinics
            .iter()
            .filter(|m| m.role == ClinicRole::Coordinator)
            .collect()
    }

    /// The clinic a submission goes to: the one asked for, which this person must coordinate
    /// (an admin: any that exists), or, when none is named, the only one they could mean.
    /// `clinics` is every clinic, as (id, name). An unknown clinic and another's read alike.
    pub fn submission_clinic(
        &self,
        asked: Option<&str>,
        clinics: &[(i64, String)],
    ) -> Result<i64, JobError> {
        let mine: Vec<(i64, &str)> = if self.is_admin() {
            clinics.iter().map(|(id, n)| (*id, n.as_str())).collect()
        } else {
            self.coordinates()
                .into_iter()
                .map(|m| (m.clinic_id, m.clinic.as_str()))
                .collect()
        };
        if mine.is_empty() {
            return Err(JobError::Forbidden(format!(
                "{} coordinates no clinic; submitting a scan needs a coordinator",
                self.username
            )));
        }
        match asked {
            Some(name) => mine
                .iter()
                .find(|(_, n)| *n == name)
                .map(|(id, _)| *id)
                .ok_or_else(|| {
                    Invalid::new(
                        "clinic",
                        format!(
                            "you coordinate no clinic named `{name}`; yours: {}",
                            names(&mine)
                        ),
                    )
                    .into()
                }),
            None if mine.len() == 1 => Ok(mine[0].0),
            None => Err(Invalid::new(
                "clinic",
                format!("name the clinic this scan is for: one of {}", names(&mine)),
            )
            .into()),
        }
    }
}

/// The role someone with `global` and `clinics` acts with in `clinic`: an admin coordinates
/// everywhere (the rule [`Access::role_in`] and the pages both ask).
pub fn role_in(global: Option<GlobalRole>, clinics: &[Member], clinic: &str) -> Option<ClinicRole> {
    if global == Some(GlobalRole::Admin) {
        return Some(ClinicRole::Coordinator);
    }
    clinics.iter().find(|m| m.clinic == clinic).map(|m| m.role)
}

fn names(clinics: &[(i64, &str)]) -> String {
    clinics
        .iter()
        .map(|(_, n)| *n)
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn person(global: Option<GlobalRole>, clinics: &[(i64, &str, ClinicRole)]) -> Access {
        Access {
            user_id: 7,
            username: "ana".into(),
            global,
            clinics: clinics
                .iter()
                .map(|&(clinic_id, clinic, role)| Member {
                    clinic_id,
                    clinic: clinic.into(),
                    role,
                })
                .collect(),
        }
    }

    const ALL: [(i64, &str); 3] = [(1, "default"), (2, "kisumu"), (3, "lodwar")];

    fn every() -> Vec<(i64, String)> {
        ALL.iter().map(|&(id, n)| (id, n.to_owned())).collect()
    }

    #[test]
    fn roles_hold_in_their_clinic_only_and_admins_everywhere() {
        let rita = person(None, &[(2, "kisumu", ClinicRole::Reviewer)]);
        assert_eq!(rita.role_in("kisumu"), Some(ClinicRole::Reviewer));
        assert_eq!(rita.role_in("lodwar"), None);
        assert!(rita.require("kisumu", ClinicRole::Reviewer).is_ok());
        assert!(matches!(
            rita.require("kisumu", ClinicRole::Coordinator),
            Err(JobError::Forbidden(_))
        ));
        assert_eq!(
            rita.jobs(),
            Scope {
                all: false,
                user_id: 7
            }
        );
        let admin = person(Some(GlobalRole::Admin), &[]);
        assert_eq!(admin.role_in("lodwar"), Some(ClinicRole::Coordinator));
        assert!(admin.jobs().all && admin.figures().all);
        let programme = person(Some(GlobalRole::Programme), &[]);
        assert_eq!(programme.role_in("kisumu"), None);
        assert!(!programme.jobs().all && programme.figures().all);
    }

    #[test]
    fn a_submission_goes_to_the_one_clinic_meant_or_names_the_choice() {
        let one = person(
            None,
            &[
                (2, "kisumu", ClinicRole::Coordinator),
                (3, "lodwar", ClinicRole::Reviewer),
            ],
        );
        assert_eq!(one.submission_clinic(None, &every()).unwrap(), 2);
        assert_eq!(one.submission_clinic(Some("kisumu"), &every()).unwrap(), 2);
        // Reviewing there is not coordinating there; and an unknown clinic reads the same.
        for asked in ["lodwar", "nowhere"] {
            match one.submission_clinic(Some(asked), &every()) {
                Err(JobError::Invalid(i)) => {
                    assert_eq!(i.field, "clinic");
                    assert!(i.message.contains("yours: kisumu"), "{}", i.message);
                }
                other => panic!("{asked}: {other:?}"),
            }
        }
        let two = person(
            None,
            &[
                (2, "kisumu", ClinicRole::Coordinator),
                (3, "lodwar", ClinicRole::Coordinator),
            ],
        );
        match two.submission_clinic(None, &every()) {
            Err(JobError::Invalid(i)) => assert!(i.message.contains("kisumu, lodwar")),
            other => panic!("{other:?}"),
        }
        let reviewer = person(None, &[(2, "kisumu", ClinicRole::Reviewer)]);
        assert!(matches!(
            reviewer.submission_clinic(None, &every()),
            Err(JobError::Forbidden(_))
        ));
        let admin = person(Some(GlobalRole::Admin), &[]);
        assert_eq!(
            admin.submission_clinic(Some("lodwar"), &every()).unwrap(),
            3
        );
        assert!(admin.submission_clinic(None, &every()).is_err());
        assert_eq!(
            admin
                .submission_clinic(None, &[(1, "default".into())])
                .unwrap(),
            1
        );
    }
}
