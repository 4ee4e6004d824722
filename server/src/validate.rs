//! Checks on what people and agents send, each failure naming the field.

use bloodscan_protocol::MAX_GRID_SIDE;
use bloodscan_protocol::MAX_SITES;
use bloodscan_protocol::api::{JobSpec, SubmitJob, Target};

/// A value that fails its check: the field (a JSON path such as `spec.grid.overlap`) and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct Invalid {
    /// The field at fault, as a path into the request body.
    pub field: String,
    /// What is wrong with it, for people.
    pub message: String,
}

impl Invalid {
    /// A failure of `field`.
    pub fn new(field: &str, why: impl std::fmt::Display) -> Invalid {
        Invalid {
            field: field.to_owned(),
            message: why.to_string(),
        }
    }
}

/// A name safe in paths, URLs and logs: 1–64 of `A-Z a-z 0-9 . _ -`, not starting with a dot.
pub fn name(field: &str, value: &str) -> Result<(), Invalid> {
    let ok = (1..=64).contains(&value.len())
        && !value.starts_with('.')
        && value
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(())
    } else {
        Err(Invalid::new(
            field,
            format!("`{value}` must be 1–64 of A-Z a-z 0-9 . _ - and not start with a dot"),
        ))
    }
}

/// Characters that change how the text around them is shown without showing themselves: bidi
/// marks, embeddings, overrides and isolates (the "Trojan Source" trick), and line and paragraph
/// separators that split one log line or table cell into two.
fn is_deceptive(c: char) -> bool {
    matches!(
        c,
        '\u{061C}' | '\u{200E}' | '\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2066}'..='\u{2069}'
            | '\u{2028}' | '\u{2029}'
    )
}

/// Free text people type: 1..=`max` characters, no control, bidi-control or separator
/// characters, no space at either end (see [`normalised`]).
pub fn text(field: &str, value: &str, max: usize) -> Result<(), Invalid> {
    let chars = value.chars().count();
    if chars == 0 || chars > max {
        return Err(Invalid::new(
            field,
            format!("must be 1–{max} characters, got {chars}"),
        ));
    }
    if value.chars().any(char::is_control) {
        return Err(Invalid::new(field, "must not contain control characters"));
    }
    if let Some(c) = value.chars().find(|&c| is_deceptive(c)) {
        return Err(Invalid::new(
            field,
            format!(
                "must not contain U+{:04X}, which reorders or splits the text around it",
                u32::from(c)
            ),
        ));
    }
    if value.trim() != value {
        return Err(Invalid::new(field, "must not start or end with spaces"));
    }
    Ok(())
}

/// What people typed, in one canonical form: Unicode NFC, so one name has one spelling
/// whichever keyboard typed it.
pub fn normalised(value: &str) -> String {
    use unicode_normalization::UnicodeNormalization;
    value.nfc().collect()
}

/// Free text a machine sends for people (a progress message): kept, but NFC, at most
/// `max_chars` characters, each control, bidi-control or separator character replaced by
/// U+FFFD, so a heartbeat never fails over its message and a page never shows it reordered.
pub fn cleaned(value: &str, max_chars: usize) -> String {
    use unicode_normalization::UnicodeNormalization;
    value
        .nfc()
        .take(max_chars)
        .map(|c| {
            if c.is_control() || is_deceptive(c) {
                char::REPLACEMENT_CHARACTER
            } else {
                c
            }
        })
        .collect()
}

/// An optional piece of text people typed, checked as [`text`] and stored in Unicode NFC.
pub fn optional_text(
    field: &str,
    value: Option<&str>,
    max: usize,
) -> Result<Option<String>, Invalid> {
    value
        .map(|v| text(field, v, max).map(|()| normalised(v)))
        .transpose()
}

/// Everything about a submission that can be checked without the database.
pub fn submission(submit: &SubmitJob) -> Result<(), Invalid> {
    if let Some(key) = &submit.idempotency_key {
        text("idempotency_key", key, 128)?;
    }
    spec(&submit.spec)
}

/// A job spec: its first failure.
pub fn spec(spec: &JobSpec) -> Result<(), Invalid> {
    match spec_problems(spec).into_iter().next() {
        Some(first) => Err(first),
        None => Ok(()),
    }
}

/// Every check a job spec fails, in field order (a form shows them all at once).
pub fn spec_problems(spec: &JobSpec) -> Vec<Invalid> {
    let mut problems = Vec::new();
    let mut check = |result: Result<(), Invalid>| {
        if let Err(e) = result {
            problems.push(e);
        }
    };
    check(text("spec.sample_id", &spec.sample_id, 64));
    check(match &spec.target {
        Target::Microscope(m) => name("spec.target.microscope", m),
        Target::Objective(o) => name("spec.target.objective", o),
    });
    let grid = spec.grid;
    // 100 × 100 is the largest scan (MAX_SITES): per-axis bounds the API document can state.
    check(
        if grid.columns == 0
            || grid.rows == 0
            || grid.columns > MAX_GRID_SIDE
            || grid.rows > MAX_GRID_SIDE
        {
            Err(Invalid::new("spec.grid", "columns and rows must be 1–100"))
        } else if grid.sites() > MAX_SITES {
            Err(Invalid::new(
                "spec.grid",
                format!(
                    "{} × {} = {} sites; a scan may have at most {MAX_SITES}",
                    grid.columns,
                    grid.rows,
                    grid.sites()
                ),
            ))
        } else {
            Ok(())
        },
    );
    if !(0.0..0.95).contains(&grid.overlap) {
        check(Err(Invalid::new(
            "spec.grid.overlap",
            "must lie in [0, 0.95)",
        )));
    }
    let stack = spec.stack;
    if !(3..=31).contains(&stack.images) || stack.images.is_multiple_of(2) {
        check(Err(Invalid::new("spec.stack.images", "must be odd, 3–31")));
    }
    if !(1..=200).contains(&stack.dz_steps) {
        check(Err(Invalid::new(
            "spec.stack.dz_steps",
            "must be 1–200 steps",
        )));
    }
    if !(1..=1000).contains(&spec.max_failed_sites_in_a_row) {
        check(Err(Invalid::new(
            "spec.max_failed_sites_in_a_row",
            "must be 1–1000",
        )));
    }
    if !(-100..=100).contains(&spec.priority) {
        check(Err(Invalid::new("spec.priority", "must be -100–100")));
    }
    if let Some(sites) = &spec.sites {
        check(site_list(sites, grid.sites()));
    }
    problems
}

/// A scan's site list: 1 to all of the grid's sites, each inside it, none twice.
fn site_list(sites: &[u32], grid_sites: u32) -> Result<(), Invalid> {
    let field = "spec.sites";
    if sites.is_empty() {
        return Err(Invalid::new(
            field,
            "lists no site: leave it out to scan the grid",
        ));
    }
    if let Some(outside) = sites.iter().find(|&&s| s >= grid_sites) {
        return Err(Invalid::new(
            field,
            format!(
                "site {outside} is outside the grid's {grid_sites} sites (0–{})",
                grid_sites.saturating_sub(1)
            ),
        ));
    }
    let mut seen = std::collections::BTreeSet::new();
    if let Some(twice) = sites.iter().find(|&&s| !seen.insert(s)) {
        return Err(Invalid::new(field, format!("site {twice} is listed twice")));
    }
    Ok(())
}
