//! The overlay against the truth of simulated recordings (`planecal::sim`), over several seeds:
//! with the true extrinsic every LiDAR return of the board lands inside the board's region in the
//! image as the camera detector finds it; with a wrong extrinsic most do not. And the PNG on disk
//! decodes back to exactly the pixels drawn.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod common;
use common::a3_board as board;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector2, Vector3};
use planecal::board::detect::{GreyView, detect};
use planecal::camera::{PixelNoise, estimate_board_pose};
use planecal::lidar::sim::Surface;
use planecal::output::overlay::{
    CoveragePlot, OverlayStyle, board_outline_px, render_coverage, render_overlay,
    render_overlay_with_coverage, side_by_side, write_png,
};
use planecal::sim::recording::{LensKind, Settings, simulate};

const META_32: &str = include_str!("../config/ouster/os1-32_v2.1.1_1024x10.json");
/// Slack around the detected board region, pixels: the detector's corner error and the 1 mm
/// tremor of the hand-held board (≤ 0.4 px at these distances), plus rounding to whole pixels.
const REGION_SLACK_PX: f64 = 1.5;
/// Simulated recordings checked.
const SEEDS_CHECKED: usize = 4;

/// Distance from `p` to the polygon's boundary; negative inside (even–odd rule).
fn signed_distance(poly: &[[f64; 2]], p: Vector2<f64>) -> f64 {
    let mut inside = false;
    let mut best = f64::INFINITY;
    for i in 0..poly.len() {
        let a = Vector2::from(poly[i]);
        let b = Vector2::from(poly[(i + 1) % poly.len()]);
        if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) / (b.y - a.y) * (b.x - a.x) {
            inside = !inside;
        }
        let ab = b - a;
        let t = ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
        best = best.min((a + ab * t - p).norm());
    }
    if inside { -best } else { best }
}

#[test]
fn board_points_land_on_the_detected_board_only_with_the_true_extrinsic() {
    let b = board();
    // Seeds whose simulated hold the camera detector finds the board in (the detector's own
    // recall is tested elsewhere; here it only supplies the board region to compare against).
    let mut checked = 0;
    for seed in 31u64..41 {
        if checked == SEEDS_CHECKED {
            break;
        }
        let tmp = tempfile::tempdir().unwrap();
        let s = Settings {
            seed,
            holds: 1,
            fps: 1.0,
            size: [640, 400],
            person: false,
            lens: LensKind::Pinhole,
            keep_scan_truth: true,
            ..Settings::default()
        };
        let sim = simulate(&s, META_32, "os1-32 metadata", &b, tmp.path()).unwrap();
        let model = planecal::sim::recording::camera_model(&s).unwrap();
        let hold = &sim.truth["holds"][0];
        let mid = (hold["start_ns"].as_u64().unwrap() + hold["end_ns"].as_u64().unwrap()) / 2;

        // The frame nearest the hold centre in which the camera detector finds the board.
        let listing = camera::replay::list_frames(&tmp.path().join("camera")).unwrap();
        let mut frames: Vec<_> = listing.frames.iter().collect();
        frames.sort_by_key(|f| f.t_ns.abs_diff(mid));
        let Some((frame, img, det)) = frames.iter().find_map(|f| {
            let img =
                camera::still::decode_still(f.format, &std::fs::read(&f.path).unwrap(), false)
                    .unwrap();
            let view = GreyView::new(640, 400, 640, &img.grey).unwrap();
            let det = detect(&view, &b, &Default::default()).unwrap()?;
            Some((*f, img, det))
        }) else {
            eprintln!(
                "seed {seed}: the detector finds the board in no frame of the hold; next seed"
            );
            continue;
        };
        let view = GreyView::new(640, 400, 640, &img.grey).unwrap();
        let (points, pixels): (Vec<Point3<f64>>, Vec<Vector2<f64>>) = det
            .corners
            .iter()
            .map(|c| (b.corner(c.index[0], c.index[1]), c.pixel))
            .unzip();
        let pose =
            estimate_board_pose(&model, &points, &pixels, PixelNoise::FromResiduals).unwrap();
        let region = board_outline_px(b.outline(), &pose.camera_from_board, &model, 16);
        assert_eq!(region.len(), 64);

        // The LiDAR returns of the board in the hold scan nearest the frame.
        let scan = sim
            .scans
            .iter()
            .filter(|t| t.hold == Some(0))
            .min_by_key(|t| t.host_ns.abs_diff(frame.t_ns))
            .unwrap();
        let board_points: Vec<[f32; 3]> = scan
            .xyz_m
            .iter()
            .zip(&scan.surface)
            .zip(&scan.range_mm)
            .filter(|((_, s), r)| **s == Surface::Board && **r > 0)
            .map(|((p, _), _)| *p)
            .collect();
        assert!(
            board_points.len() > 30,
            "seed {seed}: {} board returns",
            board_points.len()
        );

        let style = OverlayStyle {
            point_radius_px: 0,
            ..OverlayStyle::default()
        };
        let fraction_inside = |camera_from_lidar: &Isometry3<f64>, slack: f64| {
            let (overlay, stats) =
                render_overlay(&view, &board_points, camera_from_lidar, &model, &style).unwrap();
            assert_eq!(stats.invalid, 0);
            // Every changed pixel is a drawn point: compare the overlay with the frame.
            let mut inside = 0usize;
            let mut changed = 0usize;
            for y in 0..400u32 {
                for x in 0..640u32 {
                    let g = img.grey[(y * 640 + x) as usize];
                    if overlay.get(x, y) != Some([g, g, g]) {
                        changed += 1;
                        let d = signed_distance(&region, Vector2::new(f64::from(x), f64::from(y)));
                        if d <= slack {
                            inside += 1;
                        }
                    }
                }
            }
            assert!(changed <= stats.drawn);
            (
                inside,
                changed,
                stats.drawn + stats.hidden,
                board_points.len(),
            )
        };

        let truth = sim.camera_from_lidar;
        let (inside, changed, in_image, total) = fraction_inside(&truth, REGION_SLACK_PX);
        assert_eq!(
            in_image, total,
            "seed {seed}: every board return is in view"
        );
        assert!(changed > 20, "seed {seed}: {changed} pixels drawn");
        assert_eq!(
            inside, changed,
            "seed {seed}: board returns off the detected board"
        );

        // A rotation error about the camera's y axis by the angle the board subtends: it moves
        // the board's points by about the board's own width in the image, so they must leave
        // the detected region (while the true extrinsic kept every one inside).
        let distance_m = (truth * sim.lidar_from_board[0]).translation.vector.norm();
        let [x0, _, x1, _] = b.outline();
        let angle = ((x1 - x0) / distance_m).atan();
        let wrong = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), angle),
        ) * truth;
        let (inside, changed, _, _) = fraction_inside(&wrong, 0.0);
        assert!(
            (inside as f64) < 0.2 * changed as f64,
            "seed {seed}: {inside} of {changed} still inside with a wrong extrinsic"
        );
        checked += 1;
    }
    assert_eq!(
        checked, SEEDS_CHECKED,
        "too few seeds with a detected board"
    );
}

#[test]
fn overlay_png_decodes_back_to_the_same_pixels() {
    let b = board();
    let tmp = tempfile::tempdir().unwrap();
    let s = Settings {
        seed: 41,
        holds: 1,
        fps: 1.0,
        size: [320, 200],
        keep_scan_truth: true,
        // The whole rotation: the test is about points behind the camera.
        lidar_half_window_deg: None,
        ..Settings::default()
    };
    let sim = simulate(&s, META_32, "os1-32 metadata", &b, tmp.path()).unwrap();
    let model = planecal::sim::recording::camera_model(&s).unwrap();
    let grey: Vec<u8> = (0..320 * 200).map(|i| (i * 7 % 256) as u8).collect();
    let view = GreyView::new(320, 200, 320, &grey).unwrap();
    let points = &sim.scans[0].xyz_m;
    let (overlay, stats) = render_overlay(
        &view,
        points,
        &sim.camera_from_lidar,
        &model,
        &OverlayStyle::default(),
    )
    .unwrap();
    assert!(stats.drawn > 100, "{stats:?}");
    assert!(stats.behind > 100, "an Ouster sees all around: {stats:?}");
    let outline = vec![board_outline_px(
        b.outline(),
        &(sim.camera_from_lidar * sim.lidar_from_board[0]),
        &model,
        8,
    )];
    let plot = CoveragePlot {
        board_outlines_px: &outline,
        axes: &[],
    };
    let coverage = render_coverage(overlay.size(), &plot).unwrap();
    let both = side_by_side(&overlay, &coverage).unwrap();
    // The one-call form gives the same picture.
    let (one_call, stats_one) = render_overlay_with_coverage(
        &view,
        points,
        &sim.camera_from_lidar,
        &model,
        &OverlayStyle::default(),
        &plot,
    )
    .unwrap();
    assert_eq!(one_call, both);
    assert_eq!(stats_one, stats);
    let path = tmp.path().join("overlay.png");
    write_png(&path, &both).unwrap();
    let back = camera::still::decode_still(
        camera::still::StillFormat::Png,
        &std::fs::read(&path).unwrap(),
        true,
    )
    .unwrap();
    assert_eq!([back.width, back.height], [640, 200]);
    assert_eq!(back.rgb.as_deref(), Some(both.as_bytes()));
}
