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

/// Writes `camera_from_lidar` to `path` as an `extrinsic.json` (the calibration a boot check finds
/// stored, or a `--prior`): a covariance of 0.02° per rotation axis and 0.5 mm per translation
/// axis, written at `written_at`. Panics if it cannot be written (a failed test).
#[allow(clippy::unwrap_used)] // test helper
pub fn write_small_covariance_extrinsic(
    path: &Path,
    camera_from_lidar: &nalgebra::Isometry3<f64>,
    written_at: std::time::SystemTime,
) {
    use planecal::output::extrinsic::{Extrinsic, Mode, Provenance, Residuals, write_extrinsic};
    let (r, t) = (0.02_f64.to_radians().powi(2), 0.0005_f64.powi(2));
    let cov = nalgebra::Matrix6::from_diagonal(&nalgebra::Vector6::new(r, r, r, t, t, t));
    let ex = Extrinsic::new(
        camera_from_lidar,
        &cov,
        20,
        Residuals {
            camera_rms_px: 0.2,
            lidar_rms_m: 0.01,
        },
        written_at,
        Provenance {
            lidar_serial: "0".into(),
            lidar_firmware: "test".into(),
            camera: "test".into(),
            software: Provenance::this_software(),
            input: "0".repeat(64),
            mode: Mode::Replay,
        },
    );
    write_extrinsic(path, &ex, Default::default()).unwrap();
}

/// The shipped A3 board, parsed from `config/boards/a3_9x6_40mm.toml` (so a test using it also
/// checks the file a user gets).
#[allow(clippy::unwrap_used)] // test helper: the shipped file must parse
pub fn a3_board() -> planecal::board::Board {
    planecal::board::Board::from_toml_str(
        include_str!("../../config/boards/a3_9x6_40mm.toml"),
        "a3_9x6_40mm.toml",
    )
    .unwrap()
}
