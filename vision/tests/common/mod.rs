//! Shared by the vision integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;

/// The repository root.
pub fn root() -> PathBuf {
    // At run time first (a shared target dir may hold a binary compiled in another checkout).
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// OpenCV's sample images (`left01.jpg` … of Debian's `opencv-doc`, which `scripts/setup.sh`
/// installs; `KGRL_OPENCV_SAMPLES` from `scripts/env.sh` points at them).
pub fn opencv_samples() -> PathBuf {
    let dir = PathBuf::from(
        std::env::var_os("KGRL_OPENCV_SAMPLES")
            .unwrap_or_else(|| "/usr/share/doc/opencv-doc/examples/data".into()),
    );
    assert!(
        dir.join("left01.jpg").is_file(),
        "{}: no left01.jpg (scripts/setup.sh installs opencv-doc)",
        dir.display()
    );
    dir
}

/// Writes the test ONNX models (`scripts/make_onnx_models.py`) into a fresh temporary folder.
pub fn models() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let python = root().join(".venv/bin/python");
    let status = Command::new(&python)
        .arg(root().join("scripts/make_onnx_models.py"))
        .arg(dir.path())
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap_or_else(|e| panic!("running {} (did scripts/setup.sh run?): {e}", python.display()));
    assert!(status.success());
    dir
}
