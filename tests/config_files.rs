//! The files shipped in `config/`: the board definitions match the paper they are printed on, the
//! example intrinsics are read by the project's own reader, and the informative iceoryx2.toml
//! names the same root and prefix as planecal.toml.

// Test helpers outside #[test] functions: a failed step there is a failed test.
#![allow(clippy::unwrap_used, clippy::panic)]

use planecal::board::Board;
use planecal::camera::intrinsics::{IntrinsicsLayout, load_intrinsics};
use planecal::config::Config;
use std::path::{Path, PathBuf};

fn config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config")
}

/// ISO 216 sheet sizes, landscape (long side along board x), metres.
const A3_M: [f64; 2] = [0.420, 0.297];
const A4_M: [f64; 2] = [0.297, 0.210];

/// Smallest white margin around the squares: wider than a printer's unprintable border (≈ 5 mm)
/// and enough quiet zone for the corner detector to find the outer corners.
const MIN_MARGIN_M: f64 = 0.015;

/// The board's geometry checked against its sheet: the outline is the sheet, the squares are
/// centred on it with at least [`MIN_MARGIN_M`] of white, and the square count is odd × even.
fn check_board(file: &str, sheet_m: [f64; 2], corners: [usize; 2], square_m: f64) {
    let path = config_dir().join("boards").join(file);
    let b = Board::from_file(&path).unwrap();
    assert_eq!(b.inner_corners, corners, "{file}");
    assert_eq!(b.square_m, square_m, "{file}");
    let [x0, y0, x1, y1] = b
        .outline_m
        .unwrap_or_else(|| panic!("{file}: no outline_m"));
    let tol = 1e-9;
    assert!(
        ((x1 - x0) - sheet_m[0]).abs() < tol,
        "{file}: width {}",
        x1 - x0
    );
    assert!(
        ((y1 - y0) - sheet_m[1]).abs() < tol,
        "{file}: height {}",
        y1 - y0
    );
    // The squares span −s ..= corners·s along each axis: one square beyond each outer inner
    // corner (inner corners sit at 0 ..= (corners − 1)·s).
    let s = b.square_m;
    let (sx0, sy0) = (-s, -s);
    let (sx1, sy1) = (corners[0] as f64 * s, corners[1] as f64 * s);
    let margins = [sx0 - x0, x1 - sx1, sy0 - y0, y1 - sy1];
    for m in margins {
        assert!(m >= MIN_MARGIN_M, "{file}: margin {m} m: {margins:?}");
    }
    // Centred.
    assert!((margins[0] - margins[1]).abs() < tol, "{file}: {margins:?}");
    assert!((margins[2] - margins[3]).abs() < tol, "{file}: {margins:?}");
    // Odd × even squares (squares = inner corners + 1): no 180° symmetry.
    let squares = [corners[0] + 1, corners[1] + 1];
    assert_eq!(
        (squares[0] + squares[1]) % 2,
        1,
        "{file}: {squares:?} squares"
    );
    // The colour rule of DESIGN.md makes the four corner squares differ under a 180° turn: the
    // top-left square (0, 0) and the bottom-right one (squares − 1) have different colours.
    assert_ne!(
        Board::square_is_black(0, 0),
        Board::square_is_black(squares[0] as i64 - 1, squares[1] as i64 - 1),
        "{file}"
    );
}

#[test]
fn a3_board_is_the_design_example_on_an_a3_sheet() {
    check_board("a3_9x6_40mm.toml", A3_M, [8, 5], 0.040);
}

#[test]
fn a4_board_fits_an_a4_sheet() {
    check_board("a4_9x6_28mm.toml", A4_M, [8, 5], 0.028);
}

#[test]
fn every_shipped_board_file_parses() {
    let mut n = 0;
    for entry in std::fs::read_dir(config_dir().join("boards")).unwrap() {
        let path = entry.unwrap().path();
        Board::from_file(&path).unwrap_or_else(|e| panic!("{e}"));
        n += 1;
    }
    assert_eq!(n, 3, "the A3, A4 and OpenCV-sample boards");
}

#[test]
fn example_intrinsics_are_read_as_ros_camera_info() {
    let c = load_intrinsics(&config_dir().join("camera.example.yaml")).unwrap();
    assert_eq!(c.layout, IntrinsicsLayout::RosCameraInfo);
    assert_eq!((c.model.width, c.model.height), (1920, 1200));
    assert_eq!(c.model.distortion().ros_name(), "plumb_bob");
    assert_eq!(
        c.model.distortion().coefficients(),
        [-0.3121, 0.1093, 0.00041, -0.00027, -0.0176]
    );
    assert_eq!((c.model.fx, c.model.fy), (1387.52, 1386.94));
    assert_eq!((c.model.cx, c.model.cy), (962.31, 598.77));
    assert_eq!(c.camera_name.as_deref(), Some("front_camera"));
}

#[test]
fn iceoryx2_toml_names_the_configs_root_and_prefix() {
    let shipped = Config::from_file(&config_dir().join("planecal.toml")).unwrap();
    let text = std::fs::read_to_string(config_dir().join("iceoryx2.toml")).unwrap();
    let v: toml::Table = toml::from_str(&text).unwrap();
    let global = v["global"].as_table().unwrap();
    assert_eq!(
        global["root-path"].as_str().unwrap().trim_end_matches('/'),
        shipped.ipc.root_dir.to_str().unwrap()
    );
    assert_eq!(global["prefix"].as_str().unwrap(), shipped.ipc.prefix());
}
