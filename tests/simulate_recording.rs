//! `planecal simulate`: the recording decodes with the project's own readers and agrees with the
//! truth it reports (LiDAR ranges and points exactly, board points on the true plane, corners where
//! the truth puts them, intrinsics and board read back exactly), and is byte-identical per seed.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod common;
use common::a3_board as board;
use nalgebra::{Isometry3, Matrix4, Point3, Vector3};
use ouster::capture::CaptureReader;
use ouster::meta::SensorInfo;
use ouster::scan::{LidarScan, ScanBatcher};
use ouster::xyz::XyzLut;
use planecal::board::Board;
use planecal::camera::Projection;
use planecal::lidar::sim::Surface;
use planecal::sim::recording::{LensKind, Profile, Settings, Simulated, simulate};
use sha2::{Digest, Sha256};
use std::path::Path;

const META_32: &str = include_str!("../config/ouster/os1-32_v2.1.1_1024x10.json");
const META_64: &str = include_str!("../config/ouster/os1-64_v2.1.2_1024x10.json");
const META_128: &str = include_str!("../config/ouster/os1-128_v2.4.0_1024x10.json");

fn small(seed: u64) -> Settings {
    Settings {
        seed,
        holds: 2,
        fps: 2.0,
        size: [480, 300],
        keep_scan_truth: true,
        ..Settings::default()
    }
}

fn run(s: &Settings, meta: &str, dir: &Path) -> Simulated {
    simulate(s, meta, "test metadata", &board(), dir).unwrap()
}

fn decode(dir: &Path) -> (SensorInfo, Vec<(u64, LidarScan)>) {
    let info = SensorInfo::from_path(&dir.join("lidar.json")).unwrap();
    let mut batcher = ScanBatcher::new(&info).unwrap();
    let mut scan = batcher.new_scan();
    let mut reader = CaptureReader::open(dir.join("lidar.pcap")).unwrap();
    let mut out = Vec::new();
    let mut first_host = 0;
    while let Some(d) = reader.next().unwrap() {
        let (host, payload) = (d.host_time_ns, d.payload.to_vec());
        if batcher.push(&payload, host, &mut scan).unwrap() {
            out.push((first_host, scan.clone()));
            first_host = host;
        } else if scan.packets == 1 || out.is_empty() && first_host == 0 {
            first_host = host;
        }
    }
    if batcher.flush(&mut scan) {
        out.push((first_host, scan.clone()));
    }
    assert_eq!(reader.counters().reassembly_dropped, 0);
    (info, out)
}

fn iso(v: &serde_json::Value) -> Isometry3<f64> {
    let mut m = Matrix4::zeros();
    for r in 0..4 {
        for c in 0..4 {
            m[(r, c)] = v[r][c].as_f64().unwrap();
        }
    }
    let rot = nalgebra::Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    Isometry3::from_parts(
        Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]).into(),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
    )
}

#[test]
fn lidar_decodes_to_the_simulated_scans_for_both_profiles() {
    for (profile, meta, seed) in [
        (Profile::Rng19, META_32, 3u64),
        (Profile::Legacy, META_32, 4),
        (Profile::Rng19, META_128, 5),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let s = Settings {
            profile,
            fps: 0.5,
            size: [64, 48],
            ..small(seed)
        };
        let sim = run(&s, meta, tmp.path());
        let (info, scans) = decode(tmp.path());
        assert_eq!(info.udp_profile.name(), profile.name());
        assert_eq!(scans.len(), sim.scans.len(), "{profile:?}");
        assert!(!scans.is_empty());
        let lut = XyzLut::new(&info);
        let clock = &sim.truth["lidar"]["clock"];
        let (host0, boot, ppm) = (
            clock["host_start_ns"].as_u64().unwrap(),
            clock["boot_ns"].as_u64().unwrap(),
            clock["drift_ppm"].as_f64().unwrap(),
        );
        for ((_, got), want) in scans.iter().zip(&sim.scans) {
            assert!(got.complete);
            assert_eq!(got.frame_id, want.frame_id);
            assert_eq!(got.range, want.range_mm, "ranges are written exactly");
            for (i, &r) in got.range.iter().enumerate() {
                if r == 0 {
                    continue;
                }
                // The decoded point is the simulated one up to the 1 mm range quantisation.
                let p = lut.point_f64(i, r);
                let q = want.xyz_m[i];
                let d =
                    (Vector3::from(p) - Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)).norm();
                assert!(
                    d < 0.0005 + 2e-5,
                    "pixel {i}: decoded {p:?} simulated {q:?}"
                );
            }
            // Column timestamps are the sensor clock at the column's host time (the first
            // column of the window: the others are not sent).
            let c0 = info.column_window.0 as usize;
            let t0 = got.timestamps_ns[c0];
            let col_host = want.host_ns + (c0 as f64 * 1e8 / info.columns_per_frame as f64) as u64;
            let expect = boot as f64 + (col_host - host0) as f64 * (1.0 + ppm * 1e-6);
            assert!((t0 as f64 - expect).abs() < 2.0, "{t0} vs {expect}");
        }
    }
}

#[test]
fn hold_board_points_lie_on_the_true_plane() {
    for seed in 10..14u64 {
        let tmp = tempfile::tempdir().unwrap();
        let s = Settings {
            fps: 0.5,
            size: [64, 48],
            ..small(seed)
        };
        let sim = run(&s, META_32, tmp.path());
        let (info, scans) = decode(tmp.path());
        let lut = XyzLut::new(&info);
        let sigma = s.range_sigma_m;
        let mut on_board = 0;
        for ((_, got), want) in scans.iter().zip(&sim.scans) {
            let Some(h) = want.hold else { continue };
            let pose = iso(&sim.truth["holds"][h]["lidar_from_board"]);
            let n = pose.rotation * Vector3::z();
            let c = pose.translation.vector;
            for (i, &r) in got.range.iter().enumerate() {
                if r == 0 || want.surface[i] != Surface::Board {
                    continue;
                }
                let p = Vector3::from(lut.point_f64(i, r));
                // Range noise (5σ), tremor (1 mm), quantisation (0.5 mm).
                let d = (p - c).dot(&n).abs();
                assert!(
                    d < 5.0 * sigma + 0.001 + 0.0005,
                    "seed {seed}: {d} m off the plane"
                );
                let b = pose.inverse() * Point3::from(p);
                let o = board().outline();
                assert!(
                    b.x > o[0] - 0.06
                        && b.x < o[2] + 0.06
                        && b.y > o[1] - 0.06
                        && b.y < o[3] + 0.06
                );
                on_board += 1;
            }
        }
        assert!(
            on_board > 50,
            "seed {seed}: only {on_board} board returns in the holds"
        );
    }
}

/// Each LiDAR column sees the board where it is at that column's own time, tremor included: with
/// no range noise, every simulated board return lies on the plane of the truth's pose at its
/// column's time (nominal hold pose plus the truth's tremor model), to well under the tremor.
/// The camera is rendered from the same function of time, so a LiDAR that saw another tremor (as
/// it once did: a second tremor restarting at every scan, the same offset in every scan of a hold)
/// would give each hold a LiDAR-only bias.
#[test]
fn hold_board_returns_follow_the_truths_tremor_at_their_column_time() {
    for seed in 20..23u64 {
        let tmp = tempfile::tempdir().unwrap();
        let s = Settings {
            fps: 0.5,
            size: [64, 48],
            range_sigma_m: 0.0,
            tremor_m: 0.003,
            ..small(seed)
        };
        let sim = run(&s, META_32, tmp.path());
        let mut checked = 0;
        let mut worst = 0.0f64;
        for scan in &sim.scans {
            let Some(h) = scan.hold else { continue };
            let hold = &sim.truth["holds"][h];
            let nominal = iso(&hold["lidar_from_board"]);
            let start_ns = hold["start_ns"].as_u64().unwrap();
            let amp = hold["tremor_m"].as_f64().unwrap();
            let hz = hold["tremor_hz"].as_f64().unwrap();
            let phase: Vec<f64> = hold["tremor_phase_rad"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let columns = scan.xyz_m.len() / 32;
            for (i, (xyz, surface)) in scan.xyz_m.iter().zip(&scan.surface).enumerate() {
                if *surface != Surface::Board {
                    continue;
                }
                let v = i % columns;
                let t_ns = scan.host_ns as f64 + v as f64 * 1e8 / columns as f64;
                let w = std::f64::consts::TAU * hz * (t_ns - start_ns as f64) * 1e-9;
                let shift = Vector3::new(
                    (w + phase[0]).sin(),
                    (w + phase[1]).sin(),
                    (w + phase[2]).sin(),
                ) * amp;
                let n = nominal.rotation * Vector3::z();
                let c = nominal.translation.vector + shift;
                let p = Vector3::new(f64::from(xyz[0]), f64::from(xyz[1]), f64::from(xyz[2]));
                worst = worst.max((p - c).dot(&n).abs());
                checked += 1;
            }
        }
        assert!(checked > 50, "seed {seed}: only {checked} board returns");
        // f32 points at a few metres: ~1e-6 m; the tremor is 3 mm.
        assert!(
            worst < 2e-5,
            "seed {seed}: a board return {:.3} mm off the plane of the truth's pose at its time",
            worst * 1e3
        );
    }
}

#[test]
fn camera_files_read_back_and_corners_are_where_the_truth_says() {
    let tmp = tempfile::tempdir().unwrap();
    let s = Settings {
        holds: 1,
        fps: 1.0,
        size: [640, 400],
        person: false,
        lens: LensKind::Pinhole,
        keep_scan_truth: false,
        ..small(21)
    };
    let sim = run(&s, META_32, tmp.path());
    let model = planecal::sim::recording::camera_model(&s).unwrap();
    let read =
        planecal::camera::intrinsics::load_intrinsics(&tmp.path().join("camera.yaml")).unwrap();
    assert_eq!(read.model, model, "camera.yaml reads back exactly");
    assert_eq!(
        Board::from_file(&tmp.path().join("board.toml")).unwrap(),
        board()
    );

    let hold = &sim.truth["holds"][0];
    let mid = (hold["start_ns"].as_u64().unwrap() + hold["end_ns"].as_u64().unwrap()) / 2;
    let camera_from_board = iso(&hold["camera_from_board"]);
    // The frame nearest the hold centre.
    let mut frames: Vec<(u64, std::path::PathBuf)> = std::fs::read_dir(tmp.path().join("camera"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| {
            (
                p.file_stem()
                    .unwrap()
                    .to_str()
                    .unwrap()
                    .parse::<u64>()
                    .unwrap(),
                p,
            )
        })
        .collect();
    assert_eq!(frames.len(), sim.frames);
    frames.sort_by_key(|(t, _)| t.abs_diff(mid));
    let bytes = std::fs::read(&frames[0].1).unwrap();
    let img = camera::still::decode_still(camera::still::StillFormat::Png, &bytes, false).unwrap();
    assert_eq!([img.width, img.height], s.size);
    let view = planecal::board::detect::GreyView::new(640, 400, 640, &img.grey).unwrap();
    let det = planecal::board::detect::detect(&view, &board(), &Default::default())
        .unwrap()
        .expect("the detector finds the simulated board");
    assert!(det.corners.len() >= 20);
    let b = board();
    for c in &det.corners {
        let p = camera_from_board * b.corner(c.index[0], c.index[1]);
        let px = model.project(&p.coords).unwrap();
        // Tremor of 1 mm at ≥1 m is ≤ 0.4 px at this focal length, plus detector error.
        assert!(
            (px - c.pixel).norm() < 0.8,
            "corner {:?}: {} vs {}",
            c.index,
            px,
            c.pixel
        );
    }
}

fn digests(dir: &Path) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let h = Sha256::digest(std::fs::read(&p).unwrap());
                out.push((
                    p.strip_prefix(dir).unwrap().display().to_string(),
                    format!("{h:x}"),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let s = Settings {
        fps: 1.0,
        size: [96, 64],
        keep_scan_truth: false,
        ..small(7)
    };
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let ta = run(&s, META_32, a.path()).truth;
    let tb = run(&s, META_32, b.path()).truth;
    run(
        &Settings {
            seed: 8,
            ..s.clone()
        },
        META_32,
        c.path(),
    );
    assert_eq!(ta, tb);
    let (da, db, dc) = (digests(a.path()), digests(b.path()), digests(c.path()));
    assert!(da.len() >= 5);
    assert_eq!(da, db);
    assert_ne!(da, dc);
}

fn frame_times(dir: &Path) -> Vec<u64> {
    let mut t: Vec<u64> = std::fs::read_dir(dir.join("camera"))
        .unwrap()
        .map(|e| {
            e.unwrap()
                .path()
                .file_stem()
                .unwrap()
                .to_str()
                .unwrap()
                .parse()
                .unwrap()
        })
        .collect();
    t.sort_unstable();
    t
}

/// The default cadence (tiny images, the default everything else) gives the hold tracker what it
/// needs in every hold: camera frames at ≥ 5 fps spanning more than its least hold (0.5 s) with no
/// gap over 0.25 s, ≥ 0.5 s of LiDAR scans between the first and last of those frames, a few
/// frames in every move, and the sensor's column window in the metadata the decoder reads.
#[test]
fn default_cadence_gives_every_hold_its_frames_and_scans() {
    let tmp = tempfile::tempdir().unwrap();
    let s = Settings {
        size: [160, 100],
        keep_scan_truth: true,
        ..Settings::default()
    };
    let sim = run(&s, META_128, tmp.path());
    let frames = frame_times(tmp.path());
    let holds = sim.truth["holds"].as_array().unwrap();
    assert_eq!(holds.len(), Settings::default().holds);
    for (k, h) in holds.iter().enumerate() {
        let (a, b) = (
            h["start_ns"].as_u64().unwrap(),
            h["end_ns"].as_u64().unwrap(),
        );
        let inside: Vec<u64> = frames
            .iter()
            .copied()
            .filter(|&t| t >= a && t < b)
            .collect();
        let span = inside.last().unwrap() - inside.first().unwrap();
        assert!(inside.len() >= 5, "hold {k}: {} frames", inside.len());
        assert!(span >= 600_000_000, "hold {k}: frames span {span} ns");
        // The frames of the window come at ≥ 5 fps.
        let dense: Vec<u64> = inside.windows(2).map(|p| p[1] - p[0]).collect();
        assert!(
            dense.iter().filter(|&&g| g <= 200_200_000).count() >= 4,
            "hold {k}: gaps {dense:?}"
        );
        let scans: Vec<u64> = sim
            .scans
            .iter()
            .filter(|sc| sc.hold == Some(k))
            .map(|sc| sc.host_ns)
            .collect();
        assert!(scans.len() >= 5, "hold {k}: {} scans", scans.len());
        // Every scan lies between two frames of the hold's dense run.
        let (f0, f1) = (inside[0], *inside.last().unwrap());
        assert!(
            scans.iter().all(|&t| t > f0 && t + 100_000_000 < f1),
            "hold {k}: scans {scans:?} frames {f0}..{f1}"
        );
    }
    for m in sim.truth["moves"].as_array().unwrap() {
        let (a, b) = (
            m["start_ns"].as_u64().unwrap(),
            m["end_ns"].as_u64().unwrap(),
        );
        assert!(
            frames.iter().any(|&t| t >= a && t < b),
            "no frame in move {m}"
        );
    }
    // The column window: written in the metadata, honoured by the packets.
    let (info, scans) = decode(tmp.path());
    let (c0, c1) = info.column_window;
    assert!(c1 > c0 && c1 - c0 + 1 < info.columns_per_frame);
    assert_eq!(sim.truth["lidar"]["column_window"][0], c0);
    assert_eq!(scans.len(), sim.scans.len());
    let w = info.columns_per_frame as usize;
    for (_, sc) in &scans {
        for (i, &r) in sc.range.iter().enumerate() {
            if r != 0 {
                assert!(info.in_window((i % w) as u32), "return outside the window");
            }
        }
    }
    assert!(
        sim.frames == frames.len() && sim.frames < 100,
        "{}",
        sim.frames
    );
    assert_window_holds_the_board(&sim, c0 as usize, c1 as usize, w, "OS1-128");
}

/// The window never cuts the board: in no written scan does a board return lie in a window's
/// edge column (where a board reaching past the window would be cut off).
fn assert_window_holds_the_board(sim: &Simulated, c0: usize, c1: usize, w: usize, name: &str) {
    let mut board_returns = 0;
    for sc in &sim.scans {
        for (i, s) in sc.surface.iter().enumerate() {
            if *s == Surface::Board && sc.range_mm[i] != 0 {
                board_returns += 1;
                let c = i % w;
                assert!(
                    c != c0 && c != c1,
                    "{name}: board at the window's edge column {c} (window {c0}..={c1})"
                );
            }
        }
    }
    assert!(board_returns > 1000, "{name}: {board_returns}");
}

/// The default column window holds the board for the 64- and 32-beam sensors too (their stagger
/// is one-sided and larger than the 128's), over several seeds' holds.
#[test]
fn default_window_holds_the_board_on_every_sensor() {
    for (meta, name, seed) in [(META_64, "OS1-64", 7u64), (META_32, "OS1-32", 8)] {
        let tmp = tempfile::tempdir().unwrap();
        let s = Settings {
            seed,
            size: [64, 48],
            fps: 1.0,
            move_fps: 0.0,
            keep_scan_truth: true,
            ..Settings::default()
        };
        let sim = run(&s, meta, tmp.path());
        let (info, _) = decode(tmp.path());
        let (c0, c1) = info.column_window;
        let w = info.columns_per_frame as usize;
        assert_window_holds_the_board(&sim, c0 as usize, c1 as usize, w, name);
    }
}

/// `--degenerate`, the fisheye lens and `--no-person`: each recording decodes, its board returns
/// lie on the truth's planes, its camera.yaml reads back the lens of the settings, and the option
/// shows in the truth (boards nearly parallel; no person in any return).
#[test]
fn degenerate_fisheye_and_no_person_recordings_decode_with_consistent_truth() {
    for (name, settings) in [
        (
            "degenerate",
            Settings {
                degenerate: true,
                ..small(31)
            },
        ),
        (
            "fisheye",
            Settings {
                lens: LensKind::Fisheye,
                // Seed 5's fourth hold finds no partial view: it failed before the fallback.
                ..small(5)
            },
        ),
        (
            "no person",
            Settings {
                person: false,
                ..small(33)
            },
        ),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let s = Settings {
            // Four holds for the fisheye: the fourth asks for a board partly outside the image,
            // which its ~130° view rarely gives (the recording must still be written).
            holds: if name == "fisheye" { 4 } else { 3 },
            fps: 1.0,
            move_fps: 0.0,
            size: [160, 100],
            ..settings
        };
        let sim = run(&s, META_32, tmp.path());
        let (info, scans) = decode(tmp.path());
        assert_eq!(scans.len(), sim.scans.len(), "{name}");
        let read =
            planecal::camera::intrinsics::load_intrinsics(&tmp.path().join("camera.yaml")).unwrap();
        assert_eq!(
            read.model,
            planecal::sim::recording::camera_model(&s).unwrap(),
            "{name}"
        );
        assert_eq!(frame_times(tmp.path()).len(), sim.frames);
        let lut = XyzLut::new(&info);
        let mut on_board = 0;
        let mut person = 0;
        for ((_, got), want) in scans.iter().zip(&sim.scans) {
            assert_eq!(got.range, want.range_mm, "{name}");
            person += want
                .surface
                .iter()
                .filter(|&&x| x == Surface::Person)
                .count();
            let Some(h) = want.hold else { continue };
            let pose = iso(&sim.truth["holds"][h]["lidar_from_board"]);
            let n = pose.rotation * Vector3::z();
            for (i, &r) in got.range.iter().enumerate() {
                if r != 0 && want.surface[i] == Surface::Board {
                    let p = Vector3::from(lut.point_f64(i, r));
                    let d = (p - pose.translation.vector).dot(&n).abs();
                    // 5.5σ over some 10⁴ returns, tremor and quantisation.
                    assert!(d < 5.5 * s.range_sigma_m + 0.0015, "{name}: {d} m off");
                    on_board += 1;
                }
            }
        }
        assert!(on_board > 50, "{name}: {on_board} board returns");
        assert_eq!(sim.truth["scene"]["person"], s.person, "{name}");
        assert_eq!(sim.truth["scene"]["degenerate"], s.degenerate, "{name}");
        if s.person {
            assert!(person > 0, "{name}: the person is in no return");
        } else {
            assert_eq!(person, 0, "{name}");
        }
        let normals: Vec<Vector3<f64>> = sim
            .lidar_from_board
            .iter()
            .map(|p| p.rotation * Vector3::z())
            .collect();
        let widest = normals
            .iter()
            .flat_map(|a| normals.iter().map(move |b| a.angle(b)))
            .fold(0.0f64, f64::max)
            .to_degrees();
        eprintln!("{name}: board normals up to {widest:.1}° apart");
        // Degenerate: tilt ≤ 1° from facing the sensor and azimuths within ±0.6°; the boards'
        // heights still turn the line of sight by a few degrees.
        if s.degenerate {
            assert!(widest < 8.0, "{name}: normals {widest}° apart");
        } else {
            assert!(widest > 10.0, "{name}: normals only {widest}° apart");
        }
    }
}
