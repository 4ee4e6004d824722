//! What a stack upload must be before it is stored, and the content that identifies a site's
//! result whichever attempt sends it.

use bloodscan_protocol::api::{ImageRef, StackUpload};
use bloodscan_protocol::{StackDiagnostics, StackOutcome};
use serde::Serialize;

use super::error::JobError;
use crate::hash::{is_sha256_hex, sha256_hex};
use crate::validate::Invalid;

/// Checks the images against the stack record: hex names, indices inside the stack, none twice.
pub fn check(upload: &StackUpload) -> Result<(), Invalid> {
    let stack_len = upload.diagnostics.stack.len();
    if upload.images.len() > stack_len {
        return Err(Invalid::new(
            "images",
            format!("{} images for a stack of {stack_len}", upload.images.len()),
        ));
    }
    for (i, image) in upload.images.iter().enumerate() {
        let field = format!("images[{i}]");
        if !is_sha256_hex(&image.sha256) {
            return Err(Invalid::new(
                &format!("{field}.sha256"),
                "is not a hex SHA-256",
            ));
        }
        if image.record_index as usize >= stack_len {
            return Err(Invalid::new(
                &format!("{field}.stack_index"),
                format!("{} is outside the stack of {stack_len}", image.record_index),
            ));
        }
        if upload.images[..i]
            .iter()
            .any(|other| other.record_index == image.record_index)
        {
            return Err(Invalid::new(
                &format!("{field}.stack_index"),
                format!("{} appears twice", image.record_index),
            ));
        }
    }
    Ok(())
}

/// The part of an upload that identifies its content.
#[derive(Serialize)]
struct StackContent<'a> {
    site_index: u32,
    x_steps: i64,
    y_steps: i64,
    diagnostics: &'a StackDiagnostics,
    images: &'a [ImageRef],
}

/// SHA-256 of the upload's content: a retry of the same site hashes the same.
pub fn content_sha256(upload: &StackUpload) -> Result<String, JobError> {
    let content = serde_json::to_vec(&StackContent {
        site_index: upload.site_index,
        x_steps: upload.x_steps,
        y_steps: upload.y_steps,
        diagnostics: &upload.diagnostics,
        images: &upload.images,
    })
    .map_err(|e| JobError::Store(format!("encoding a stack: {e}")))?;
    Ok(sha256_hex(&content))
}

/// The stored name of a stack's outcome.
pub fn outcome_name(outcome: StackOutcome) -> &'static str {
    match outcome {
        StackOutcome::Accepted => "accepted",
        StackOutcome::Unverified => "unverified",
        StackOutcome::FailsafeTripped => "failsafe_tripped",
        StackOutcome::Failed => "failed",
        StackOutcome::NoSample => "no_sample",
    }
}
