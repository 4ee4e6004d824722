//! Opening a bloodscan OME-TIFF with tifffile and OpenSlide (`tests/slide/check_ome_tiff.py`,
//! in the venv `.ci/run` makes from `tests/slide/requirements.txt`): included by path by the
//! tests that need it.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The venv's interpreter: `BLOODSCAN_SLIDE_VENV`, or `~/.cache/bloodscan-venv-slide`.
pub fn python() -> PathBuf {
    let venv = std::env::var_os("BLOODSCAN_SLIDE_VENV").map_or_else(
        || {
            Path::new(&std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/bloodscan-venv-slide")
        },
        PathBuf::from,
    );
    venv.join("bin/python")
}

/// What tifffile and OpenSlide made of `file` (the script's JSON).
pub fn run(file: &Path) -> serde_json::Value {
    let py = python();
    assert!(
        py.exists(),
        "{} is missing: python3 -m venv it and pip install -r tests/slide/requirements.txt (.ci/run does)",
        py.display()
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("slide/check_ome_tiff.py");
    let out = Command::new(&py).arg(&script).arg(file).output().unwrap();
    assert!(
        out.status.success(),
        "check_ome_tiff.py failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}
