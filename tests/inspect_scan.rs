//! The driver → extractor adapter and `planecal inspect scan`:
//! - the adapter's geometry on every shared capture against the driver's own xyz (bit-exact: the
//!   same f32 operations) and against the vendor SDK's sampled xyz (1e-4 m), with every destaggered
//!   pixel's direction and origin the ones of the pixel whose range lands there;
//! - `inspect scan` on the shared captures, which show no board: exactly the documented keys, and
//!   no board on any frame;
//! - a simulated board rendered through the same metadata's beams, encoded into packets, batched,
//!   adapted and extracted: the plane agrees with the truth within its reported covariance.

// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use ouster::capture::CaptureReader;
use ouster::meta::SensorInfo;
use ouster::scan::{DatagramKind, LidarScan, ScanBatcher, classify};
use ouster::xyz::XyzLut;
use planecal::lidar::adapter::Adapter;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::shared_data as data_dir;

fn pcaps() -> PathBuf {
    data_dir().join("ouster/pcaps")
}

/// Every (pcap, metadata) of the reference files: the shared captures with lidar data.
fn captures() -> Vec<(String, String, Value)> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(data_dir().join("ouster/reference")).unwrap() {
        let r: Value =
            serde_json::from_str(&std::fs::read_to_string(e.unwrap().path()).unwrap()).unwrap();
        v.push((
            r["pcap"].as_str().unwrap().to_string(),
            r["metadata"].as_str().unwrap().to_string(),
            r,
        ));
    }
    v.sort_by(|a, b| a.0.cmp(&b.0));
    assert_eq!(v.len(), 8);
    v
}

/// Every scan of a capture, as `inspect lidar` decodes them.
fn decode(pcap: &Path, info: &SensorInfo) -> Vec<LidarScan> {
    let mut b = ScanBatcher::new(info).unwrap();
    let mut scan = b.new_scan();
    let mut out = Vec::new();
    let mut reader = CaptureReader::open(pcap).unwrap();
    while let Some(d) = reader.next().unwrap() {
        if classify(info, Some(b.format()), d.dst.port(), d.payload.len()) == DatagramKind::Lidar
            && let Ok(true) = b.push(d.payload, d.host_time_ns, &mut scan)
        {
            out.push(scan.clone());
        }
    }
    while b.flush(&mut scan) {
        out.push(scan.clone());
    }
    out
}

#[test]
fn adapter_geometry_is_the_drivers_and_the_sdks_on_every_capture() {
    for (pcap, meta, reference) in captures() {
        let info = SensorInfo::from_path(&pcaps().join(&meta)).unwrap();
        let lut = XyzLut::new(&info);
        let mut adapter = Adapter::new(&info, &lut).unwrap();
        let scans = decode(&pcaps().join(&pcap), &info);
        let frames = reference["frames"].as_array().unwrap();
        assert_eq!(scans.len(), frames.len(), "{pcap}");
        let (w, h) = (lut.width, lut.height);
        let mut planes = [Vec::new(), Vec::new(), Vec::new()];
        let mut destag = Vec::new();
        let mut sdk_checked = 0;
        for (scan, frame) in scans.iter().zip(frames) {
            adapter.adapt(scan).unwrap();
            let a = adapter.scan();
            assert_eq!((a.height, a.width), (h, w));
            assert_eq!(a.view().validate().ok(), Some(()));
            // The driver's xyz (staggered), destaggered plane by plane: identical bits.
            lut.cartesian_f32(&scan.range, &mut planes);
            for k in 0..3 {
                LidarScan::destagger(&planes[k], w, &info.pixel_shift_by_row, &mut destag);
                for (i, p) in a.xyz_m.iter().enumerate() {
                    assert_eq!(
                        p[k].to_bits(),
                        destag[i].to_bits(),
                        "{pcap} frame {} pixel {i} axis {k}",
                        scan.frame_id
                    );
                }
            }
            let mut range_destag = Vec::new();
            LidarScan::destagger(&scan.range, w, &info.pixel_shift_by_row, &mut range_destag);
            let mut refl_destag = Vec::new();
            LidarScan::destagger(
                &scan.reflectivity,
                w,
                &info.pixel_shift_by_row,
                &mut refl_destag,
            );
            for i in 0..w * h {
                // Range in metres, reflectivity, and xyz = range · dir + origin per pixel.
                assert_eq!(a.range_m[i], range_destag[i] as f32 * 0.001, "{pcap} {i}");
                assert_eq!(
                    a.reflectivity.as_ref().unwrap()[i],
                    u16::from(refl_destag[i])
                );
                if range_destag[i] != 0 {
                    for k in 0..3 {
                        let p = a.range_m[i] * a.beam_dir[i][k] + a.beam_origin_m[i][k];
                        assert_eq!(p.to_bits(), a.xyz_m[i][k].to_bits(), "{pcap} {i}");
                    }
                } else {
                    assert_eq!(a.xyz_m[i], [0.0; 3]);
                }
            }
            // Each destaggered pixel's beam is the LUT's at its staggered pixel.
            let dirs = lut.directions_f32();
            let offs = lut.offsets_f32();
            for row in 0..h {
                for col in 0..w {
                    let m = adapter.measurement_id(row, col).unwrap();
                    let s = row * w + m;
                    let d = row * w + col;
                    for k in 0..3 {
                        assert_eq!(a.beam_dir[d][k], dirs[k][s]);
                        assert_eq!(a.beam_origin_m[d][k], offs[k][s]);
                    }
                    // A valid column's pixels carry its own timestamp.
                    if scan.status[m] & 1 != 0 {
                        assert_eq!(adapter.pixel_time_ns(row, col), Some(scan.timestamps_ns[m]));
                    }
                }
            }
            // Missing columns get times between their neighbours: the row is non-decreasing
            // (the sensor's clock runs forward within a frame) and never 0 when any column arrived.
            if scan.valid_columns() > 0 {
                assert!(a.column_time_ns.iter().all(|&t| t > 0), "{pcap}");
                assert!(
                    a.column_time_ns.windows(2).all(|p| p[0] <= p[1]),
                    "{pcap} frame {}",
                    scan.frame_id
                );
            }
            // The vendor SDK's xyz at its sampled (row, measurement id), found where the
            // destaggered view has that pixel.
            for smp in frame["samples"].as_array().unwrap() {
                let row = smp["row"].as_u64().unwrap() as usize;
                let m = smp["col"].as_u64().unwrap() as usize;
                let shift = adapter.row_shift()[row];
                let i = row * w + (m + shift) % w;
                assert_eq!(
                    a.range_m[i],
                    smp["range_mm"].as_u64().unwrap() as f32 * 0.001
                );
                if smp["range_mm"].as_u64().unwrap() == 0 {
                    continue;
                }
                for k in 0..3 {
                    let want = smp["xyz_m"][k].as_f64().unwrap();
                    let got = a.xyz_m[i][k] as f64;
                    assert!((got - want).abs() < 1e-4, "{pcap}: {got} vs {want}");
                }
                sdk_checked += 1;
            }
        }
        eprintln!(
            "{pcap}: {} frames, {sdk_checked} SDK pixels checked",
            scans.len()
        );
        assert!(sdk_checked > 100, "{pcap}: {sdk_checked}");
    }
}

fn inspect_scan(pcap: &Path, meta: &Path, board: &Path) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_planecal"))
        .args(["inspect", "scan"])
        .arg(pcap)
        .arg("--meta")
        .arg(meta)
        .arg("--board")
        .arg(board)
        .env("PLANECAL_LOG", "error")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

fn a3_board() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/boards/a3_9x6_40mm.toml"
    ))
}

const KEYS: [&str; 6] = [
    "board_found",
    "frame_id",
    "plane",
    "plane_sigma",
    "points",
    "time_ms",
];

/// `inspect scan` on every shared capture: the lines of the searched frames, with their keys and
/// the consistency of their values checked; returns (capture, line) of every reported board.
fn scan_all_captures() -> Vec<(String, Value)> {
    let mut searched = 0;
    let mut boards = Vec::new();
    for (pcap, meta, reference) in captures() {
        let (ok, stdout, stderr) =
            inspect_scan(&pcaps().join(&pcap), &pcaps().join(&meta), &a3_board());
        assert!(ok, "{pcap}: {stderr}");
        let lines: Vec<Value> = stdout
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let frames = reference["frames"].as_array().unwrap();
        // Every complete frame is searched (partial ones may be skipped, and are counted).
        let complete = frames.iter().filter(|f| f["complete"] == true).count();
        assert!(
            lines.len() >= complete,
            "{pcap}: {} of {complete}",
            lines.len()
        );
        assert!(lines.len() <= frames.len());
        assert!(stderr.contains("searched"), "{stderr}");
        for l in &lines {
            let mut keys: Vec<&str> = l.as_object().unwrap().keys().map(String::as_str).collect();
            keys.sort_unstable();
            assert_eq!(keys, KEYS, "{pcap}");
            assert!(frames.iter().any(|f| f["frame_id"] == l["frame_id"]));
            assert!(l["time_ms"].as_f64().unwrap() >= 0.0);
            if l["board_found"] == true {
                let p: Vec<f64> = l["plane"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                let norm = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                assert!((norm - 1.0).abs() < 1e-9 && p[3] >= 0.0, "{l}");
                let sg = l["plane_sigma"].as_array().unwrap();
                assert!(sg.iter().all(|v| v.as_f64().unwrap() > 0.0), "{l}");
                assert!(l["points"].as_u64().unwrap() >= 20, "{l}");
                boards.push((pcap.clone(), l.clone()));
            } else {
                assert_eq!(l["points"], 0);
                assert!(l["plane"].is_null() && l["plane_sigma"].is_null());
            }
        }
        searched += lines.len();
        eprintln!("{pcap}: {}", stderr.trim());
    }
    // 11 frames in all; skipped: the one-packet frame of shot_limiting_test, the 8-packet partial
    // FUSA frame and the short second frame of crc_test (less than half their window arrived).
    assert_eq!(searched, 8);
    boards
}

#[test]
fn every_frame_line_has_the_documented_keys() {
    let boards = scan_all_captures();
    eprintln!("boards reported on the board-free captures: {boards:?}");
}

/// The shared captures are street and lab scenes without a checkerboard: no frame may report one.
/// A reported board is one at or above the extractor's confidence threshold, and the output has no
/// confidence key, so "no board or a clearly low-confidence one" is the rule `board_found` false
/// on every searched frame.
///
/// What the extractor used to report there (found with `dump_candidates_on_the_real_captures`):
/// plates of about the board's size at 4.8–9.5 m sampled 6–14 times across (a sign, a panel), a
/// patch 0.5 m long of a surface going on along one side, and close clutter at 0.4–0.5 m smaller
/// than the board in both directions. They now score ≤ 0.45 on outline resolution, standing
/// free, both sides matching, fill and planarity.
#[test]
fn the_real_captures_show_no_board() {
    let boards = scan_all_captures();
    assert!(boards.is_empty(), "{boards:?}");
}

#[test]
fn bad_inputs_fail_with_one_line_naming_the_file() {
    let d = pcaps();
    let meta = d.join("OS-1-32-G_v2.1.1_1024x10.json");
    // Not an Ouster capture.
    let (ok, stdout, stderr) = inspect_scan(&d.join("VLI-16-one-packet.pcap"), &meta, &a3_board());
    assert!(!ok && stdout.is_empty());
    let last = stderr.lines().last().unwrap();
    assert!(last.contains("VLI-16-one-packet.pcap"), "{stderr}");
    // A missing board file.
    let (ok, _, stderr) = inspect_scan(
        &d.join("OS-1-32-G_v2.1.1_1024x10.pcap"),
        &meta,
        Path::new("/nonexistent/board.toml"),
    );
    assert!(!ok);
    assert!(
        stderr
            .lines()
            .last()
            .unwrap()
            .contains("/nonexistent/board.toml"),
        "{stderr}"
    );
    // No lidar in the capture: zero frames, success.
    let (ok, stdout, stderr) = inspect_scan(
        &d.join("imu_zm_no_lidar.pcap"),
        &d.join("imu_zm_no_lidar_0.json"),
        &a3_board(),
    );
    assert!(ok, "{stderr}");
    assert!(stdout.is_empty());
}

/// A simulated held board rendered through the beams of a real metadata file, converted to the
/// driver's staggered scan (ranges rounded to the profile's mm), encoded into lidar packets,
/// batched, adapted and extracted: the adapter's scan is the simulator's (its own destaggering,
/// independent of the adapter's) and the plane agrees with the truth within its reported covariance.
#[test]
fn simulated_board_survives_packets_and_the_adapter() {
    use ouster::packet::PacketHeader;
    use ouster::scan::encode_scan;
    use planecal::lidar::plane::{Plane, SplitMix64};
    use planecal::lidar::sim::{self, BeamModel, BoardMotion, Scene, SceneSpec, SensorSpec};
    use planecal::lidar::{ExtractConfig, Extractor};

    let meta = pcaps().join("OS-1-32-G_v2.1.1_1024x10.json");
    let info = SensorInfo::from_path(&meta).unwrap();
    let beams =
        BeamModel::from_metadata_json(&std::fs::read_to_string(&meta).unwrap(), "meta").unwrap();
    let lut = XyzLut::new(&info);
    let mut adapter = Adapter::new(&info, &lut).unwrap();
    let board = sim::a3_board();
    let mut ex = Extractor::new(&board, ExtractConfig::default());
    let (w, h) = (lut.width, lut.height);
    let spec = SceneSpec {
        board: true,
        person: true,
        board_range_m: (1.0, 2.5),
        motion: BoardMotion::Hold { tremor_m: 0.0 },
        ..SceneSpec::default()
    };
    let (mut found, mut eligible, mut chi2) = (0, 0, Vec::new());
    for seed in 0..12u64 {
        let mut rng = SplitMix64(seed * 7919 + 5);
        let scene = Scene::random(&spec, &board, &mut rng);
        let sensor = SensorSpec {
            columns: Some((w / 2 - w / 6, w / 2 + w / 6)),
            ..SensorSpec::default()
        };
        let s = sim::render(&scene, &board, &beams, &sensor, &mut rng);
        let mut b = ScanBatcher::new(&info).unwrap();
        let mut ls = b.new_scan();
        for v in 0..w {
            ls.timestamps_ns[v] = s.scan.column_time_ns[v];
            ls.measurement_ids[v] = v as u16;
            ls.status[v] = 0xffff_ffff;
            for r in 0..h {
                let c = beams.destaggered_column(r, v);
                ls.range[r * w + v] = (s.scan.range_m[r * w + c] as f64 * 1000.0).round() as u32;
                ls.reflectivity[r * w + v] =
                    s.scan.reflectivity.as_ref().unwrap()[r * w + c].min(255) as u8;
            }
        }
        let header = PacketHeader {
            frame_id: 9,
            shot_limiting: 0,
            thermal_shutdown: 0,
            countdown_shot_limiting: 0,
            countdown_thermal_shutdown: 0,
            alert_flags: 0,
        };
        let mut packets = Vec::new();
        encode_scan(b.format(), &info, &ls, &header, &mut packets).unwrap();
        let mut got = b.new_scan();
        let mut n = 0;
        for (k, p) in packets.iter().enumerate() {
            n += b.push(p, k as u64, &mut got).unwrap() as usize;
        }
        n += b.flush(&mut got) as usize;
        assert_eq!(n, 1);
        let view = adapter.adapt(&got).unwrap();
        for i in 0..w * h {
            assert!(
                (view.range_m[i] - s.scan.range_m[i]).abs() <= 0.0005 + 1e-6,
                "{i}"
            );
            for k in 0..3 {
                assert!((view.beam_dir[i][k] - s.scan.beam_dir[i][k]).abs() < 1e-6);
                assert!((view.beam_origin_m[i][k] - s.scan.beam_origin_m[i][k]).abs() < 1e-6);
            }
        }
        assert_eq!(view.column_time_ns, &s.scan.column_time_ns[..]);
        if s.board_returns < 30 {
            continue;
        }
        eligible += 1;
        let Some(d) = ex.extract(&view, None).unwrap() else {
            continue;
        };
        found += 1;
        let pose = s.board_in_sensor.unwrap();
        let nz = pose.rotation * nalgebra::Vector3::z();
        let truth = Plane::oriented(nz, nz.dot(&pose.translation.vector));
        let (b1, b2) = d.fit.plane.tangent_basis();
        let e = nalgebra::Vector3::new(
            truth.normal.dot(&b1),
            truth.normal.dot(&b2),
            truth.d - d.fit.plane.d,
        );
        let x = (e.transpose() * d.fit.tangent_covariance.try_inverse().unwrap() * e)[0];
        chi2.push(x);
    }
    eprintln!("found {found} of {eligible}; chi2 {chi2:?}");
    assert!(eligible >= 8, "{eligible}");
    assert!(found * 4 >= eligible * 3, "found {found} of {eligible}");
    // χ²(3): mean 3; 16.3 is its 99.9 % quantile.
    let mean = chi2.iter().sum::<f64>() / chi2.len() as f64;
    assert!(mean < 6.0, "mean χ² {mean}");
    assert!(chi2.iter().all(|&x| x < 16.3), "{chi2:?}");
}

/// Every candidate the extractor keeps on the shared captures, with its quality (tuning aid: run
/// with `--ignored --nocapture`).
#[test]
#[ignore]
fn dump_candidates_on_the_real_captures() {
    use planecal::lidar::{ExtractConfig, Extractor, Tracker};
    let board = planecal::board::Board::from_file(&a3_board()).unwrap();
    for (pcap, meta, _) in captures() {
        let info = SensorInfo::from_path(&pcaps().join(&meta)).unwrap();
        let lut = XyzLut::new(&info);
        let mut adapter = Adapter::new(&info, &lut).unwrap();
        let mut ex = Extractor::new(&board, ExtractConfig::default());
        let mut tracker = Tracker::new(Extractor::new(&board, ExtractConfig::default()));
        for scan in decode(&pcaps().join(&pcap), &info) {
            let view = adapter.adapt(&scan).unwrap();
            let w = view.width;
            for d in ex.candidates(&view, None).unwrap() {
                if d.quality.confidence < 0.3 {
                    continue;
                }
                let rows: std::collections::BTreeSet<u32> =
                    d.inliers.iter().map(|&p| p / w as u32).collect();
                let cols: std::collections::BTreeSet<u32> =
                    d.inliers.iter().map(|&p| p % w as u32).collect();
                eprintln!(
                    "{pcap} frame {}: range {:.2} extent {:?} rows {:?}..{:?} cols {:?}..{:?} edges {} {:?}",
                    scan.frame_id,
                    d.centroid_m.norm(),
                    d.extent_m,
                    rows.first(),
                    rows.last(),
                    cols.first(),
                    cols.last(),
                    d.edge_pixels.len(),
                    d.quality
                );
            }
            if let Some(tb) = tracker.update(&view).unwrap() {
                eprintln!(
                    "{pcap} frame {}: TRACKER board conf {:.2} moved {:.2} still {:.1} s arrived {}",
                    scan.frame_id,
                    tb.detection.quality.confidence,
                    tb.moved_fraction,
                    tb.still_s,
                    tb.arrived
                );
            }
        }
    }
}
