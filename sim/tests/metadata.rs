//! Our EXIF UserComment, read back by an independent EXIF parser (kamadak-exif).

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_focus::GreyImage;
use bloodscan_microscope::hardware::Steps3;
use bloodscan_microscope::metadata::{MetadataError, file_name, image_metadata, with_user_comment};

/// The UserComment's raw bytes, as kamadak-exif reads them.
fn user_comment(jpeg: &[u8]) -> Vec<u8> {
    let exif = exif::Reader::new()
        .read_from_container(&mut std::io::Cursor::new(jpeg))
        .unwrap();
    let field = exif
        .get_field(exif::Tag::UserComment, exif::In::PRIMARY)
        .unwrap();
    let exif::Value::Undefined(bytes, _) = &field.value else {
        panic!("{:?}", field.value)
    };
    bytes.clone()
}

#[test]
fn an_independent_exif_reader_finds_the_stage_position() {
    let rgb = vec![128u8; 64 * 48 * 3];
    let jpeg = bloodscan_sim::render::encode_jpeg(&rgb, 64, 48, 90, false).unwrap();
    let p = Steps3::new(-1432, 716, 251);
    let meta = image_metadata(
        p,
        [[0.0, 1.91], [1.91, 0.0]],
        (64, 48),
        serde_json::json!({ "site": 3 }),
    );
    let tagged = with_user_comment(&jpeg, &meta).unwrap();

    let bytes = user_comment(&tagged);
    // Raw JSON, no EXIF character-code prefix: what openflexure_metadata parses.
    assert_eq!(bytes.first(), Some(&b'{'));
    let back: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    assert_eq!(back["instrument"]["state"]["stage"]["position"]["x"], -1432);
    assert_eq!(back["stage"]["position"]["z"], 251);
    assert_eq!(
        back["camera_stage_mapping"]["image_to_stage_displacement_matrix"][0][1],
        1.91
    );
    // [height, width], as OpenFlexure writes it: the stitcher takes index 1 as the width.
    assert_eq!(
        back["camera_stage_mapping"]["image_resolution"],
        serde_json::json!([48, 64])
    );
    assert_eq!(back["bloodscan"]["site"], 3);

    // Still a valid JPEG with the same pixels.
    let (a, b) = (
        GreyImage::from_jpeg(&jpeg).unwrap(),
        GreyImage::from_jpeg(&tagged).unwrap(),
    );
    assert_eq!(a, b);
    assert_eq!(file_name(p), "-1432_716_251.jpeg");
}

#[test]
fn a_still_that_already_carries_the_servers_exif_ends_with_ours_alone() {
    let rgb = vec![100u8; 32 * 24 * 3];
    let jpeg = bloodscan_sim::render::encode_jpeg(&rgb, 32, 24, 90, false).unwrap();
    let from_server = with_user_comment(&jpeg, &serde_json::json!({"server": true})).unwrap();
    let ours = with_user_comment(&from_server, &serde_json::json!({"bloodscan": 1})).unwrap();
    let bytes = user_comment(&ours);
    let back: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    assert_eq!(back, serde_json::json!({"bloodscan": 1}));
    assert_eq!(
        GreyImage::from_jpeg(&jpeg).unwrap(),
        GreyImage::from_jpeg(&ours).unwrap()
    );
}

#[test]
fn bad_inputs_are_typed_errors() {
    assert_eq!(
        with_user_comment(b"not a jpeg", &serde_json::json!({})),
        Err(MetadataError::NotJpeg)
    );
    let rgb = vec![0u8; 16 * 16 * 3];
    let jpeg = bloodscan_sim::render::encode_jpeg(&rgb, 16, 16, 90, false).unwrap();
    let huge = serde_json::json!({ "x": "a".repeat(70_000) });
    assert!(matches!(
        with_user_comment(&jpeg, &huge),
        Err(MetadataError::TooLarge(_))
    ));
}
