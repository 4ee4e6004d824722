//! Whether a database and a blob store belong together. Both carry one store identity, written
//! at the first start; a server that finds them disagreeing, or an empty database over a store
//! of images, refuses to start: its sweep would otherwise take every image for an orphan. A pure
//! judgement over facts; `state` fetches them and applies the verdict.

/// What the database and the blob store say of themselves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Facts {
    /// The database's store identity.
    pub database_id: Option<String>,
    /// The blob store's.
    pub store_id: Option<String>,
    /// Blobs the database records.
    pub recorded_blobs: u64,
    /// Whether the blob store holds any blob.
    pub store_holds_blobs: bool,
}

/// What to do about the facts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// They belong together.
    Matched,
    /// Write this identity wherever it is missing (a first start, an upgrade from before
    /// identities, or one side's mark lost while it held nothing).
    Mark(String),
    /// New: neither holds anything; mint an identity and write it to both.
    Mint,
    /// They do not belong together: refuse to start, for this reason.
    Refuse(Mismatch),
}

/// Why a database and a blob store do not belong together.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Mismatch {
    /// Each carries another identity.
    #[error(
        "the database belongs to store {database_id} but the blob store is store {store_id}: this server is pointed at another deployment's database or images"
    )]
    Different {
        /// The database's.
        database_id: String,
        /// The blob store's.
        store_id: String,
    },
    /// The database records no blob, yet the store holds images.
    #[error(
        "the database is new or empty but the blob store holds images: the database was lost, truncated or swapped. Restore it from its backup (README: Operations), or move the images aside to start a new store"
    )]
    EmptyDatabase,
    /// The database names images, but the store is empty and unmarked.
    #[error(
        "the database records {recorded_blobs} images but the blob store is empty and unmarked: wrong blob location, or the images were lost; restore them from a backup"
    )]
    EmptyStore {
        /// Blobs the database records.
        recorded_blobs: u64,
    },
    /// The store holds images but carries no identity, while the database does.
    #[error(
        "the blob store holds images but no store identity, while the database belongs to store {database_id}: not the store this database was made with"
    )]
    UnmarkedStore {
        /// The database's.
        database_id: String,
    },
}

/// Judges whether the two belong together.
pub fn judge(facts: &Facts) -> Verdict {
    let Facts {
        database_id,
        store_id,
        recorded_blobs,
        store_holds_blobs,
    } = facts;
    match (database_id, store_id) {
        (Some(d), Some(s)) if d == s => Verdict::Matched,
        (Some(d), Some(s)) => Verdict::Refuse(Mismatch::Different {
            database_id: d.clone(),
            store_id: s.clone(),
        }),
        (Some(d), None) if *store_holds_blobs => Verdict::Refuse(Mismatch::UnmarkedStore {
            database_id: d.clone(),
        }),
        (Some(_), None) if *recorded_blobs > 0 => Verdict::Refuse(Mismatch::EmptyStore {
            recorded_blobs: *recorded_blobs,
        }),
        (Some(d), None) => Verdict::Mark(d.clone()),
        // The store's images with a database that records none: the database is not theirs.
        (None, _) if *store_holds_blobs && *recorded_blobs == 0 => {
            Verdict::Refuse(Mismatch::EmptyDatabase)
        }
        // A database restored from a backup older than identities, over its own store.
        (None, Some(s)) => Verdict::Mark(s.clone()),
        (None, None) if *recorded_blobs > 0 && !*store_holds_blobs => {
            Verdict::Refuse(Mismatch::EmptyStore {
                recorded_blobs: *recorded_blobs,
            })
        }
        (None, None) => Verdict::Mint,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts(d: Option<&str>, s: Option<&str>, recorded: u64, holds: bool) -> Facts {
        Facts {
            database_id: d.map(str::to_owned),
            store_id: s.map(str::to_owned),
            recorded_blobs: recorded,
            store_holds_blobs: holds,
        }
    }

    #[test]
    fn a_fresh_install_mints_and_a_matched_pair_starts() {
        assert_eq!(judge(&facts(None, None, 0, false)), Verdict::Mint);
        assert_eq!(
            judge(&facts(Some("a"), Some("a"), 5, true)),
            Verdict::Matched
        );
    }

    #[test]
    fn an_empty_database_over_a_store_of_images_is_refused() {
        // The truncated or deleted database, with and without the store's mark.
        for s in [Some("a"), None] {
            assert_eq!(
                judge(&facts(None, s, 0, true)),
                Verdict::Refuse(Mismatch::EmptyDatabase)
            );
        }
    }

    #[test]
    fn swapped_or_lost_halves_are_refused() {
        assert!(matches!(
            judge(&facts(Some("a"), Some("b"), 5, true)),
            Verdict::Refuse(Mismatch::Different { .. })
        ));
        assert!(matches!(
            judge(&facts(Some("a"), None, 5, true)),
            Verdict::Refuse(Mismatch::UnmarkedStore { .. })
        ));
        assert!(matches!(
            judge(&facts(Some("a"), None, 5, false)),
            Verdict::Refuse(Mismatch::EmptyStore { recorded_blobs: 5 })
        ));
        assert!(matches!(
            judge(&facts(None, None, 5, false)),
            Verdict::Refuse(Mismatch::EmptyStore { recorded_blobs: 5 })
        ));
    }

    #[test]
    fn upgrades_and_restored_backups_are_marked() {
        // A store from before identities, with its own database.
        assert_eq!(judge(&facts(None, None, 5, true)), Verdict::Mint);
        // A database backup older than identities, restored over its marked store.
        assert_eq!(
            judge(&facts(None, Some("a"), 5, true)),
            Verdict::Mark("a".into())
        );
        // A marked database whose store was re-created empty before any image.
        assert_eq!(
            judge(&facts(Some("a"), None, 0, false)),
            Verdict::Mark("a".into())
        );
        assert_eq!(
            judge(&facts(None, Some("a"), 0, false)),
            Verdict::Mark("a".into())
        );
    }
}
