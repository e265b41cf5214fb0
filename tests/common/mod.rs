//! Helpers shared by the integration tests of this crate (`mod common;` in each test file).

use std::path::{Path, PathBuf};

/// The real third-party test data (`shared/data`, see its README). It sits beside the workspace
/// root (`<root>/../shared/data`) in the canonical checkout (`/work/main`) and in CI's clone; a
/// worktree elsewhere falls back to the canonical `/work/shared/data`. Panics naming both places
/// when neither exists, so a missing data folder fails loudly rather than skipping tests.
#[allow(clippy::panic)] // test helper: a missing data folder is a failed test
pub fn shared_data() -> PathBuf {
    let beside = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    let canonical = PathBuf::from("/work/shared/data");
    if beside.is_dir() {
        beside
    } else if canonical.is_dir() {
        canonical
    } else {
        panic!(
            "shared test data not found: tried {} and {}",
            beside.display(),
            canonical.display()
        )
    }
}
