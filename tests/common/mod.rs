//! Helpers shared by the integration tests.

use std::path::PathBuf;

/// A file kept in the repository, in `tests/data/` (see its README: sources and licences).
#[allow(dead_code)]
pub fn data(rel: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel);
    assert!(p.exists(), "test data missing: {}", p.display());
    p
}

/// The shared real-data folder: `$MOCAPFIX_SHARED_DATA`, else `../shared/data` beside the
/// project (where CI puts it). Tests that read it are ignored by default (with the reason
/// `needs ../shared/data`) and run by `.ci/run`; a missing file fails such a test: nothing
/// is skipped silently.
pub fn shared_data(rel: &str) -> PathBuf {
    let root = std::env::var_os("MOCAPFIX_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let p = root.join(rel);
    assert!(
        p.exists(),
        "test data missing: {} (the shared data folder must sit beside the project, or set MOCAPFIX_SHARED_DATA)",
        p.display()
    );
    p
}

/// A file of `../shared/data/mocap`.
#[allow(dead_code)]
pub fn mocap(name: &str) -> PathBuf {
    shared_data(&format!("mocap/{name}"))
}

/// Asserts that a finished command succeeded, showing what it wrote to stderr if not.
#[allow(dead_code)]
pub fn assert_success(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `mocapfix info PATH --json EXTRA...`, which must succeed, parsed.
#[allow(dead_code)]
pub fn info_json(path: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_mocapfix"))
        .arg("info")
        .arg(path)
        .arg("--json")
        .args(extra)
        .output()
        .unwrap();
    assert_success(&out);
    serde_json::from_slice(&out.stdout).unwrap()
}
