//! Helpers shared by the integration tests of this crate (`mod common;` in each test file).

// Each test file uses some of these helpers, not all.
#![allow(dead_code)]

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

/// The pid of `parent`'s child whose first argument is `role` (a planecal subcommand: the
/// supervisor's children are `planecal camera|lidar|detector|solver ...`).
pub fn child_pid(parent: u32, role: &str) -> Option<i32> {
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // Fields after the parenthesised command: state, ppid, …
        let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
            continue;
        };
        let ppid: u32 = rest
            .split_whitespace()
            .nth(1)
            .and_then(|p| p.parse().ok())
            .unwrap_or(0);
        if ppid != parent {
            continue;
        }
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        if cmdline.split(|b| *b == 0).nth(1) == Some(role.as_bytes()) {
            return Some(pid);
        }
    }
    None
}
