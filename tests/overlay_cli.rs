//! `planecal overlay` as a user runs it on a simulated recording and a result written with
//! the truth: the PNG is the frame (unchanged wherever no point is drawn, coloured points
//! elsewhere) beside the coverage panel (the result's σ bars, the board found in the frame), and
//! bad arguments give one clear line naming what is wrong. Where the points land is checked
//! against the truth in `overlay_sim.rs`.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod common;
use common::a3_board as board;
use nalgebra::{Isometry3, Matrix6};
use planecal::output::{
    Extrinsic, Mode, Provenance, Residuals, WritePolicy, input_digest, write_extrinsic,
};
use planecal::sim::recording::{Settings, simulate};
use std::path::Path;
use std::process::{Command, Output};

const META_32: &str = include_str!("../config/ouster/os1-32_v2.1.1_1024x10.json");

fn write_result(path: &Path, camera_from_lidar: &Isometry3<f64>) {
    let ex = Extrinsic::new(
        camera_from_lidar,
        &(Matrix6::identity() * 1e-6),
        10,
        Residuals {
            camera_rms_px: 0.2,
            lidar_rms_m: 0.01,
        },
        std::time::SystemTime::now(),
        Provenance {
            lidar_serial: "1".into(),
            lidar_firmware: "test".into(),
            camera: "sim".into(),
            software: Provenance::this_software(),
            input: input_digest(&[]).unwrap(),
            mode: Mode::Replay,
        },
    );
    write_extrinsic(path, &ex, WritePolicy { force: true }).unwrap();
}

fn overlay(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_planecal"))
        .arg("overlay")
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn overlay_is_the_frame_with_points_beside_the_coverage_panel() {
    let b = board();
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    let s = Settings {
        seed: 32,
        holds: 1,
        fps: 2.0,
        size: [640, 400],
        person: false,
        ..Settings::default()
    };
    let sim = simulate(&s, META_32, "os1-32 metadata", &b, &rec).unwrap();
    let result = tmp.path().join("extrinsic.json");
    write_result(&result, &sim.camera_from_lidar);

    // The frame nearest the hold centre in which the detector finds the board, by its time.
    let hold = &sim.truth["holds"][0];
    let mid = (hold["start_ns"].as_u64().unwrap() + hold["end_ns"].as_u64().unwrap()) / 2;
    let listing = camera::replay::list_frames(&rec.join("camera")).unwrap();
    let mut frames: Vec<_> = listing.frames.iter().collect();
    frames.sort_by_key(|f| f.t_ns.abs_diff(mid));
    let frame = *frames
        .iter()
        .find(|f| {
            let img =
                camera::still::decode_still(f.format, &std::fs::read(&f.path).unwrap(), false)
                    .unwrap();
            let view = planecal::board::detect::GreyView::new(640, 400, 640, &img.grey).unwrap();
            planecal::board::detect::detect(&view, &b, &Default::default())
                .unwrap()
                .is_some()
        })
        .unwrap();
    let png = tmp.path().join("o.png");
    let t = frame.t_ns.to_string();
    let o = overlay(&[
        rec.as_os_str(),
        "--extrinsic".as_ref(),
        result.as_os_str(),
        "--frame".as_ref(),
        t.as_ref(),
        "--out".as_ref(),
        png.as_os_str(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8(o.stdout).unwrap();
    assert!(stdout.contains(&format!("t_ns {t}")), "{stdout}");

    let img = camera::still::decode_still(
        camera::still::StillFormat::Png,
        &std::fs::read(&png).unwrap(),
        true,
    )
    .unwrap();
    assert_eq!([img.width, img.height], [1280, 400]);
    let rgb = img.rgb.unwrap();
    let grey =
        camera::still::decode_still(frame.format, &std::fs::read(&frame.path).unwrap(), false)
            .unwrap()
            .grey;
    let mut drawn = 0;
    for y in 0..400usize {
        for x in 0..640usize {
            let p = &rgb[(y * 1280 + x) * 3..][..3];
            let g = grey[y * 640 + x];
            if p != [g, g, g] {
                // A drawn point is a colour, never a grey.
                assert!(p[0] != p[1] || p[1] != p[2]);
                drawn += 1;
            }
        }
    }
    // The scene (ground, walls, board) fills much of the view.
    assert!(drawn > 200, "{drawn} pixels drawn");
    // The panel: the result's σ (0.057° and 1 mm from the 1e-6 covariance) against the targets
    // (0.1°, 3 mm): every bar full and green; the board of the frame outlined.
    let panel_px = |x: usize, y: usize| &rgb[(y * 1280 + 640 + x) * 3..][..3];
    let green = [60u8, 200, 90];
    let green_px = (0..400)
        .flat_map(|y| (0..640).map(move |x| (x, y)))
        .filter(|&(x, y)| panel_px(x, y) == green)
        .count();
    // Six bars of 10 px × 608 px (640/40 = 16 px margins, 400/40 = 10 px rows).
    assert_eq!(green_px, 6 * 10 * 608);
    let yellow = [253u8, 231, 37];
    assert!(
        (0..400).any(|y| (0..640).any(|x| panel_px(x, y) == yellow)),
        "the board of the frame is outlined"
    );
}

#[test]
fn a_frame_or_index_that_is_not_there_is_one_clear_line() {
    let b = board();
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    let s = Settings {
        seed: 8,
        holds: 1,
        fps: 1.0,
        size: [160, 100],
        person: false,
        clutter: false,
        ..Settings::default()
    };
    let sim = simulate(&s, META_32, "os1-32 metadata", &b, &rec).unwrap();
    let result = tmp.path().join("extrinsic.json");
    write_result(&result, &sim.camera_from_lidar);
    let png = tmp.path().join("o.png");
    let base = [
        rec.as_os_str(),
        "--extrinsic".as_ref(),
        result.as_os_str(),
        "--out".as_ref(),
        png.as_os_str(),
    ];
    let frames = sim.frames.to_string();
    let o = overlay(&[&base[..], &["--index".as_ref(), frames.as_ref()]].concat());
    let e = String::from_utf8(o.stderr).unwrap();
    assert!(!o.status.success());
    assert_eq!(e.lines().count(), 1, "{e}");
    assert!(
        e.contains(&format!(
            "frame index {frames} out of range (the recording has {frames} frames)"
        )),
        "{e}"
    );
    let o = overlay(&[&base[..], &["--frame".as_ref(), "12345".as_ref()]].concat());
    let e = String::from_utf8(o.stderr).unwrap();
    assert!(!o.status.success());
    assert!(e.contains("no frame at t_ns 12345 (nearest: "), "{e}");
    assert!(!png.exists(), "nothing written on an error");
    // The default (middle frame) works.
    let o = overlay(&base);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(png.exists());
}
