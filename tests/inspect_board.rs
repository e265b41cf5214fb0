//! `planecal inspect board` as a user runs it, on the shared real photographs: found wherever
//! OpenCV found the board, not found on the negative, labels agreeing with OpenCV's ordering, and a
//! pose-fit residual (with the published intrinsics) no worse than OpenCV's classic detector +
//! cornerSubPix gives through the same pose fit.

#![allow(clippy::unwrap_used, clippy::indexing_slicing)] // test helpers: a failed unwrap is a failed test

use nalgebra::Vector2;
use planecal::board::Board;
use planecal::board::detect::{DetectedCorner, Detection};
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

fn data() -> PathBuf {
    common::shared_data().join("checkerboards")
}

fn write_board(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn inspect(image: &Path, camera: &Path, board: &Path) -> (bool, serde_json::Value, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_planecal"))
        .args(["inspect", "board"])
        .arg(image)
        .arg("--camera")
        .arg(camera)
        .arg("--board")
        .arg(board)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    if !out.status.success() {
        return (false, serde_json::Value::Null, stderr);
    }
    (true, serde_json::from_slice(&out.stdout).unwrap(), stderr)
}

struct Reference {
    found: bool,
    corners: Vec<[f64; 2]>,
}

fn reference(name: &str) -> Reference {
    let text = std::fs::read_to_string(data().join("opencv_reference_corners.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let d = &v["images"][name]["detectors"]["findChessboardCorners+cornerSubPix"];
    Reference {
        found: d["found"].as_bool().unwrap(),
        corners: d["corners"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|p| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()])
                    .collect()
            })
            .unwrap_or_default(),
    }
}

/// OpenCV's corners as a detection: OpenCV order is row-major over (points_per_row, points_per_col).
fn opencv_detection(r: &Reference, board: &Board) -> Detection {
    let ppr = board.inner_corners[0];
    Detection {
        corners: r
            .corners
            .iter()
            .enumerate()
            .map(|(k, p)| DetectedCorner {
                index: [k % ppr, k / ppr],
                pixel: Vector2::new(p[0], p[1]),
                response: 0.0,
                sigma_px: 0.0,
            })
            .collect(),
        complete: true,
        ambiguous_180: false,
        opposite_colours: false,
        contrast: 0.0,
    }
}

/// Median distance between our corners and OpenCV's at the same index, under the better of the
/// two 180°-related orderings.
fn median_label_distance(json: &serde_json::Value, r: &Reference, board: &Board) -> f64 {
    let [nc, nr] = board.inner_corners;
    let corners = json["corners"].as_array().unwrap();
    let indices = json["indices"].as_array().unwrap();
    let mut best = f64::INFINITY;
    for turned in [false, true] {
        let mut d: Vec<f64> = corners
            .iter()
            .zip(indices)
            .map(|(p, i)| {
                let (mut c, mut rr) = (
                    i[0].as_u64().unwrap() as usize,
                    i[1].as_u64().unwrap() as usize,
                );
                if turned {
                    (c, rr) = (nc - 1 - c, nr - 1 - rr);
                }
                let o = r.corners[rr * nc + c];
                ((p[0].as_f64().unwrap() - o[0]).powi(2) + (p[1].as_f64().unwrap() - o[1]).powi(2))
                    .sqrt()
            })
            .collect();
        d.sort_by(f64::total_cmp);
        best = best.min(d[d.len() / 2]);
    }
    best
}

/// Checks one image; returns the number of corners found (0 where OpenCV found no board).
fn check_image(name: &str, camera: &Path, board_path: &Path, board: &Board) -> usize {
    let image = data().join(name);
    let (ok, json, stderr) = inspect(&image, camera, board_path);
    assert!(ok, "{name}: inspect failed: {stderr}");
    let r = reference(name);
    if !r.found {
        assert!(
            !json["found"].as_bool().unwrap(),
            "{name}: found a board where there is none"
        );
        return 0;
    }
    assert!(
        json["found"].as_bool().unwrap(),
        "{name}: OpenCV found the board, we did not"
    );
    let n = json["corners"].as_array().unwrap().len();
    assert!(
        n * 10 >= board.corner_count() * 9,
        "{name}: only {n} corners"
    );
    let ours = json["reprojection_rms_px"].as_f64().unwrap();
    let lens = planecal::camera::load_intrinsics(camera).unwrap().model;
    let theirs =
        planecal::cli::inspect_board::fit_detection(&lens, board, &opencv_detection(&r, board))
            .unwrap()
            .reprojection_rms_px;
    let label = median_label_distance(&json, &r, board);
    eprintln!(
        "{name}: {n} corners, residual ours {ours:.3} px, OpenCV {theirs:.3} px, label distance {label:.3} px"
    );
    assert!(
        label < 0.5,
        "{name}: labels disagree with OpenCV's (median {label:.2} px)"
    );
    assert!(
        ours <= theirs + 0.005,
        "{name}: residual {ours:.3} px, OpenCV's {theirs:.3} px"
    );
    let pose = json["camera_from_board"].as_array().unwrap();
    assert_eq!(pose.len(), 4);
    n
}

#[test]
fn opencv_samples_found_and_fit_no_worse_than_opencv() {
    let dir = tempfile::tempdir().unwrap();
    let board_path = write_board(
        dir.path(),
        "board.toml",
        "[board]\npattern = \"checkerboard\"\ninner_corners = [9, 6]\nsquare_m = 0.025\n",
    );
    let board = Board::from_file(&board_path).unwrap();
    let camera = data().join("opencv/left_intrinsics.yml");
    for k in [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14] {
        let name = format!("opencv/left{k:02}.jpg");
        let n = check_image(&name, &camera, &board_path, &board);
        // OpenCV finds all 54 on every one of these; so must we (left06/08/11/12 lost the corner
        // whose window holds the unequally lit outer square, before the refinement's second look).
        assert_eq!(n, board.corner_count(), "{name}: {n} of 54 corners");
    }
    check_image("opencv/board.jpg", &camera, &board_path, &board);
}

/// left05 sees the board strongly foreshortened: at its far corner the ChESS peaks sit 1.5–2 px off
/// the junctions. Every one of the 54 corners must be found, each at OpenCV's position for its
/// index to the tolerance of the label check above.
#[test]
fn left05_foreshortened_corner_all_54_found() {
    let dir = tempfile::tempdir().unwrap();
    let board_path = write_board(
        dir.path(),
        "board.toml",
        "[board]\npattern = \"checkerboard\"\ninner_corners = [9, 6]\nsquare_m = 0.025\n",
    );
    let board = Board::from_file(&board_path).unwrap();
    let camera = data().join("opencv/left_intrinsics.yml");
    let name = "opencv/left05.jpg";
    let (ok, json, stderr) = inspect(&data().join(name), &camera, &board_path);
    assert!(ok, "{name}: inspect failed: {stderr}");
    let r = reference(name);
    let corners = json["corners"].as_array().unwrap();
    let indices = json["indices"].as_array().unwrap();
    assert_eq!(corners.len(), 54, "{name}: {} corners", corners.len());
    let [nc, nr] = board.inner_corners;
    let worst = [false, true]
        .iter()
        .map(|&turned| {
            corners
                .iter()
                .zip(indices)
                .map(|(p, i)| {
                    let (mut c, mut rr) = (
                        i[0].as_u64().unwrap() as usize,
                        i[1].as_u64().unwrap() as usize,
                    );
                    if turned {
                        (c, rr) = (nc - 1 - c, nr - 1 - rr);
                    }
                    let o = r.corners[rr * nc + c];
                    (p[0].as_f64().unwrap() - o[0]).hypot(p[1].as_f64().unwrap() - o[1])
                })
                .fold(0.0f64, f64::max)
        })
        .fold(f64::INFINITY, f64::min);
    eprintln!("{name}: 54 corners, worst distance to OpenCV's {worst:.3} px");
    assert!(worst < 0.5, "{name}: a corner {worst:.2} px from OpenCV's");
}

#[test]
fn acfr_fisheye_found_and_fit_no_worse_than_opencv() {
    let dir = tempfile::tempdir().unwrap();
    let s = 0.095;
    let (mx, my) = ((0.610 - 6.0 * s) / 2.0, (0.850 - 8.0 * s) / 2.0);
    let text = format!(
        "[board]\npattern = \"checkerboard\"\ninner_corners = [5, 7]\nsquare_m = {s}\noutline_m = [{}, {}, {}, {}]\n",
        -s - mx,
        -s - my,
        5.0 * s + mx,
        7.0 * s + my
    );
    let board_path = write_board(dir.path(), "board.toml", &text);
    let board = Board::from_file(&board_path).unwrap();
    let camera = data().join("acfr_fisheye/camera_info.yaml");
    for name in ["acfr_fisheye/pose1.png", "acfr_fisheye/pose10.png"] {
        check_image(name, &camera, &board_path, &board);
    }
}

#[test]
fn bad_input_gives_one_line_and_nonzero_exit() {
    let dir = tempfile::tempdir().unwrap();
    let good_board = write_board(
        dir.path(),
        "board.toml",
        "[board]\npattern = \"checkerboard\"\ninner_corners = [9, 6]\nsquare_m = 0.025\n",
    );
    let bad_board = write_board(
        dir.path(),
        "bad.toml",
        "[board]\npattern = \"checkerboard\"\ninner_corners = [9, 0]\nsquare_m = 0.025\n",
    );
    let not_an_image = write_board(dir.path(), "x.png", "this is not a png");
    let camera = data().join("opencv/left_intrinsics.yml");
    let image = data().join("opencv/left01.jpg");
    let cases: [(&Path, &Path, &Path, &str); 4] = [
        (&not_an_image, &camera, &good_board, "x.png"),
        (
            &dir.path().join("missing.jpg"),
            &camera,
            &good_board,
            "missing.jpg",
        ),
        (&image, &camera, &bad_board, "inner_corners"),
        (&image, &good_board, &good_board, "board.toml"),
    ];
    for (img, cam, board, needle) in cases {
        let (ok, _, stderr) = inspect(img, cam, board);
        assert!(!ok, "accepted bad input ({needle})");
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
        assert!(stderr.contains(needle), "{needle} not in: {stderr}");
    }
}

/// A board that is not found says why: the OpenCV sample's 9 × 6 corners with their white margin
/// seen on all four sides cannot be placed on a 10 × 7 board, and the JSON's `refusals` names the
/// labelling stage; the same image with the right board is found with no refusals.
#[test]
fn not_found_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let wrong = write_board(
        dir.path(),
        "wrong.toml",
        "[board]\npattern = \"checkerboard\"\ninner_corners = [10, 7]\nsquare_m = 0.025\n",
    );
    let right = write_board(
        dir.path(),
        "right.toml",
        "[board]\npattern = \"checkerboard\"\ninner_corners = [9, 6]\nsquare_m = 0.025\n",
    );
    let camera = data().join("opencv/left_intrinsics.yml");
    let image = data().join("opencv/left01.jpg");
    let (ok, json, stderr) = inspect(&image, &camera, &wrong);
    assert!(ok, "{stderr}");
    assert_eq!(json["found"], false);
    let refusals: Vec<&str> = json["refusals"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_str().unwrap())
        .collect();
    assert!(
        refusals
            .iter()
            .any(|r| r.contains("grid of 54 corners") && r.contains("placement")),
        "{refusals:?}"
    );
    let (ok, json, stderr) = inspect(&image, &camera, &right);
    assert!(ok, "{stderr}");
    assert_eq!(json["found"], true);
    assert_eq!(json["refusals"].as_array().map(Vec::len), Some(0));
}
