//! `bloodscan-demo --dir`: a folder someone else filled is refused, never wiped.

#[test]
fn a_folder_the_demo_did_not_make_is_refused_and_left_alone() {
    let dir = std::env::temp_dir().join(format!("bloodscan-demo-dir-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("thesis.tex"), "years of work").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_bloodscan-demo"))
        .arg("--dir")
        .arg(&dir)
        .args(["--listen", "127.0.0.1:0", "--exit"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("is not empty"), "{stderr}");
    assert_eq!(
        std::fs::read_to_string(dir.join("thesis.tex")).unwrap(),
        "years of work"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
