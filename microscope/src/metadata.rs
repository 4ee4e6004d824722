//! OpenFlexure-compatible image metadata: a JSON document in the JPEG's EXIF UserComment, so
//! the existing `openflexure-stitch` tool can place and stitch bloodscan's images.
//!
//! The EXIF written is minimal: one APP1 segment holding IFD0 with a pointer to an Exif IFD,
//! which holds one UserComment. The comment is the JSON's bytes alone, as the OpenFlexure server
//! writes it through piexif and as `openflexure_metadata` reads it (`json.loads` of the whole
//! field): EXIF's 8-byte character-code prefix would make it unreadable there.

use serde_json::{Value, json};
use thiserror::Error;

use crate::hardware::Steps3;

/// Largest APP1 payload a JPEG segment can carry.
const MAX_APP1: usize = 65_533;

/// Why metadata could not be attached.
#[derive(Debug, Error, PartialEq)]
pub enum MetadataError {
    /// The bytes are not a JPEG.
    #[error("not a JPEG (no start-of-image marker)")]
    NotJpeg,
    /// The JSON does not fit in one EXIF segment.
    #[error("metadata of {0} bytes exceeds one EXIF segment")]
    TooLarge(usize),
}

/// The metadata of one image as OpenFlexure writes it, plus bloodscan's own block;
/// `resolution` is (width, height) in pixels.
pub fn image_metadata(
    position: Steps3,
    image_to_stage: [[f64; 2]; 2],
    resolution: (u32, u32),
    extra: Value,
) -> Value {
    let pos = json!({ "x": position.x_steps, "y": position.y_steps, "z": position.z_steps });
    json!({
        // The stitcher looks in any of these places for the stage position.
        "stage": { "position": pos },
        "instrument": { "state": { "stage": { "position": pos } } },
        "camera_stage_mapping": {
            "image_to_stage_displacement_matrix": image_to_stage,
            // OpenFlexure's order is an array shape's: [height, width].
            "image_resolution": [resolution.1, resolution.0],
        },
        "bloodscan": extra,
    })
}

/// Inserts an EXIF APP1 segment carrying `metadata` in the UserComment (after any JFIF APP0),
/// replacing any EXIF the camera wrote (OpenFlexure servers write their own): a JPEG carries
/// one EXIF segment, and readers take the first.
pub fn with_user_comment(jpeg: &[u8], metadata: &Value) -> Result<Vec<u8>, MetadataError> {
    if !jpeg.starts_with(&[0xFF, 0xD8]) {
        return Err(MetadataError::NotJpeg);
    }
    let stripped = without_exif(jpeg)?;
    let jpeg = stripped.as_slice();
    let text = metadata.to_string();
    let comment_len = text.len();
    // TIFF header (8) + IFD0 (2 + 12 + 4) + Exif IFD (2 + 12 + 4) = 44 bytes before the comment.
    let exif_ifd = 8 + 18;
    let comment_at = exif_ifd + 18;
    let payload_len = 6 + comment_at + comment_len;
    if payload_len + 2 > MAX_APP1 {
        return Err(MetadataError::TooLarge(text.len()));
    }
    let mut app1 = Vec::with_capacity(payload_len + 4);
    app1.extend_from_slice(&[0xFF, 0xE1]);
    app1.extend_from_slice(&((payload_len + 2) as u16).to_be_bytes());
    app1.extend_from_slice(b"Exif\0\0");
    // Little-endian TIFF header, IFD0 at offset 8.
    app1.extend_from_slice(b"II*\0");
    app1.extend_from_slice(&8u32.to_le_bytes());
    let entry = |out: &mut Vec<u8>, tag: u16, kind: u16, count: u32, value: u32| {
        out.extend_from_slice(&tag.to_le_bytes());
        out.extend_from_slice(&kind.to_le_bytes());
        out.extend_from_slice(&count.to_le_bytes());
        out.extend_from_slice(&value.to_le_bytes());
    };
    // IFD0: ExifIFDPointer (0x8769, LONG).
    app1.extend_from_slice(&1u16.to_le_bytes());
    entry(&mut app1, 0x8769, 4, 1, exif_ifd as u32);
    app1.extend_from_slice(&0u32.to_le_bytes());
    // Exif IFD: UserComment (0x9286, UNDEFINED).
    app1.extend_from_slice(&1u16.to_le_bytes());
    entry(&mut app1, 0x9286, 7, comment_len as u32, comment_at as u32);
    app1.extend_from_slice(&0u32.to_le_bytes());
    app1.extend_from_slice(text.as_bytes());

    // Keep a JFIF APP0 first, as decoders expect.
    let mut at = 2;
    if jpeg.len() >= 6 && jpeg[2..4] == [0xFF, 0xE0] {
        at = 4 + u16::from_be_bytes([jpeg[4], jpeg[5]]) as usize;
        if at > jpeg.len() {
            return Err(MetadataError::NotJpeg);
        }
    }
    let mut out = Vec::with_capacity(jpeg.len() + app1.len());
    out.extend_from_slice(&jpeg[..at]);
    out.extend_from_slice(&app1);
    out.extend_from_slice(&jpeg[at..]);
    Ok(out)
}

/// `jpeg` without its EXIF APP1 segments (those before the image data).
fn without_exif(jpeg: &[u8]) -> Result<Vec<u8>, MetadataError> {
    let mut out = Vec::with_capacity(jpeg.len());
    out.extend_from_slice(&jpeg[..2]);
    let mut at = 2;
    // Segments up to start-of-scan have a two-byte length after the marker.
    while at + 4 <= jpeg.len() && jpeg[at] == 0xFF && jpeg[at + 1] != 0xDA {
        let len = usize::from(u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]));
        let end = at + 2 + len;
        if len < 2 || end > jpeg.len() {
            return Err(MetadataError::NotJpeg);
        }
        let is_exif = jpeg[at + 1] == 0xE1 && jpeg[at + 4..end].starts_with(b"Exif\0\0");
        if !is_exif {
            out.extend_from_slice(&jpeg[at..end]);
        }
        at = end;
    }
    out.extend_from_slice(&jpeg[at..]);
    Ok(out)
}

/// OpenFlexure's file name for an image at `p`: `x_y_z.jpeg`.
pub fn file_name(p: Steps3) -> String {
    format!("{}_{}_{}.jpeg", p.x_steps, p.y_steps, p.z_steps)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SOI, a JFIF APP0, then a stand-in for the image data.
    fn jpeg() -> Vec<u8> {
        let mut j = vec![0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x07];
        j.extend_from_slice(b"JFIF\0");
        j.extend_from_slice(&[0xFF, 0xDA, 0x00, 0x02, 1, 2, 3, 0xFF, 0xD9]);
        j
    }

    fn exif_segments(j: &[u8]) -> usize {
        j.windows(8)
            .filter(|w| w[0] == 0xFF && w[1] == 0xE1 && &w[4..8] == b"Exif")
            .count()
    }

    #[test]
    fn a_camera_exif_segment_is_replaced_not_doubled() {
        let from_camera = with_user_comment(&jpeg(), &json!({"camera": 1})).unwrap();
        assert_eq!(exif_segments(&from_camera), 1);
        let ours = with_user_comment(&from_camera, &json!({"bloodscan": 2})).unwrap();
        assert_eq!(exif_segments(&ours), 1);
        let text = String::from_utf8_lossy(&ours);
        assert!(
            text.contains("bloodscan") && !text.contains("camera"),
            "{text}"
        );
        // The JFIF header stays first and the image data is untouched.
        assert_eq!(&ours[2..4], &[0xFF, 0xE0]);
        assert!(ours.ends_with(&[0xFF, 0xDA, 0x00, 0x02, 1, 2, 3, 0xFF, 0xD9]));
    }

    #[test]
    fn a_truncated_segment_is_not_a_jpeg() {
        let mut j = jpeg();
        j.truncate(8);
        assert_eq!(
            with_user_comment(&j, &json!({})),
            Err(MetadataError::NotJpeg)
        );
    }
}
