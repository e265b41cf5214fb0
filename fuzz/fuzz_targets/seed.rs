//! Writes the seed corpora `corpus/<target>/` from real files: the repository's `config/`, the
//! shared data's intrinsics YAMLs and Ouster metadata, the files of recordings and the
//! `extrinsic.json` files given as arguments (e.g. from `planecal simulate` / `planecal
//! calibrate`), and generated observation logs and IPC payloads (synthetic observations of
//! `planecal::solve::synth`, a status like the daemon's).
//!
//!   cargo run --release --bin seed -- [<recording dir> | <extrinsic.json>]...

use planecal::ipc::{CameraFrameHeader, LidarScanHeader};
use planecal::output::extrinsic::{Extrinsic, Mode, Provenance, Residuals};
use planecal::output::obslog::{ObsLog, Record};
use planecal::solve::synth::{PinholeCamera, SceneConfig, SynthRng, random_extrinsic, simulate};
use planecal::status::{AxisProgress, Phase, RejectCount, ResultSummary, Status};
use std::path::{Path, PathBuf};

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// The shared data folder.
fn shared_dir() -> PathBuf {
    let local = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data"));
    if local.is_dir() {
        local
    } else {
        PathBuf::from("/work/shared/data")
    }
}

/// Copies `src` into `dir` under a name made of its parent folder and file name.
fn copy_in(dir: &Path, src: &Path) -> Res<()> {
    let parent = src
        .parent()
        .and_then(Path::file_name)
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = src
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    std::fs::copy(src, dir.join(format!("{parent}_{name}")))?;
    Ok(())
}

/// The files of `dir` whose names end with one of `exts`.
fn files(dir: &Path, exts: &[&str]) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && exts.iter().any(|x| p.to_string_lossy().ends_with(x)))
        .collect();
    v.sort();
    v
}

fn status() -> Status {
    let axes = ["rx", "ry", "rz", "tx", "ty", "tz"]
        .iter()
        .zip([Some(0.05), Some(0.1), None, Some(6.0), Some(4.0), Some(2.0)])
        .enumerate()
        .map(|(i, (a, sigma))| AxisProgress {
            axis: (*a).to_owned(),
            sigma,
            target: if i < 3 { 0.1 } else { 3.0 },
            unit: if i < 3 { "deg" } else { "mm" }.to_owned(),
        })
        .collect();
    Status {
        instance: "veh-7".into(),
        phase: Phase::Collecting,
        time_ns: 1_772_445_631_000_000_000,
        observations_seen: 14,
        accepted: 9,
        rejected: vec![RejectCount {
            reason: "near duplicate".into(),
            count: 3,
        }],
        axes,
        separated_normals: [2, 3],
        weak: vec!["tz".into()],
        next_pose: "tilt the board top towards the camera, about 30°".into(),
        message: String::new(),
        result: Some(ResultSummary {
            path: "/var/lib/planecal/extrinsic.json".into(),
            sigma_rotation_deg: [0.05, 0.06, 0.04],
            sigma_translation_mm: [2.0, 2.5, 1.5],
            observations: 9,
            drift_mm_deg: Some([1.0, 0.1]),
        }),
    }
}

fn main() -> Res<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let repo = root.join("..");
    let shared = shared_dir();
    let corpus = root.join("corpus");
    let dir = |t: &str| -> Res<PathBuf> {
        let d = corpus.join(t);
        std::fs::create_dir_all(&d)?;
        Ok(d)
    };
    let (config, intrinsics, meta, extrinsic, obslog, ipc) = (
        dir("config")?,
        dir("intrinsics")?,
        dir("meta")?,
        dir("extrinsic")?,
        dir("obslog")?,
        dir("ipc")?,
    );
    for f in files(&repo.join("config"), &[".toml"])
        .into_iter()
        .chain(files(&repo.join("config/boards"), &[".toml"]))
    {
        copy_in(&config, &f)?;
    }
    let boards = shared.join("checkerboards");
    for f in files(&boards.join("opencv"), &[".yml", ".yaml"])
        .into_iter()
        .chain(files(&boards.join("acfr_fisheye"), &[".yml", ".yaml"]))
        .chain(files(&repo.join("config"), &[".yaml", ".yml"]))
    {
        copy_in(&intrinsics, &f)?;
    }
    let ouster = shared.join("ouster");
    for f in files(&ouster.join("metadata"), &[".json"])
        .into_iter()
        .chain(files(&ouster.join("metadata/malformed"), &[".json"]))
        .chain(files(&ouster.join("pcaps"), &[".json"]))
        .chain(files(&repo.join("config/ouster"), &[".json"]))
    {
        copy_in(&meta, &f)?;
    }
    for arg in std::env::args_os().skip(1).map(PathBuf::from) {
        if arg.is_dir() {
            for (name, to) in [
                ("board.toml", &config),
                ("camera.yaml", &intrinsics),
                ("lidar.json", &meta),
            ] {
                if arg.join(name).is_file() {
                    copy_in(to, &arg.join(name))?;
                }
            }
        } else {
            copy_in(&extrinsic, &arg)?;
        }
    }

    // An extrinsic.json as `write_extrinsic` writes it (the solver's pose and covariance shape).
    let pose = nalgebra::Isometry3::new(
        nalgebra::Vector3::new(0.1, -0.05, 0.2),
        nalgebra::Vector3::new(-1.2, 0.3, 1.5),
    );
    let a = nalgebra::Matrix6::from_fn(|r, c| ((r * 7 + c * 3) % 11) as f64 - 5.0);
    let cov = (a * a.transpose() + nalgebra::Matrix6::identity()) * 1e-7;
    let ex = Extrinsic::new(
        &pose,
        &cov,
        12,
        Residuals {
            camera_rms_px: 0.21,
            lidar_rms_m: 0.009,
        },
        std::time::UNIX_EPOCH + std::time::Duration::from_secs(1_772_445_631),
        Provenance {
            lidar_serial: "992109000123".into(),
            lidar_firmware: "v2.3.0".into(),
            camera: "seed".into(),
            software: Provenance::this_software(),
            input: "0".repeat(64),
            mode: Mode::Replay,
        },
    );
    std::fs::write(extrinsic.join("generated_extrinsic.json"), ex.to_json())?;

    // Observation logs of synthetic holds (few LiDAR points each, to keep inputs small).
    let cam = PinholeCamera::default_automotive();
    let mut rng = SynthRng::new(7);
    let truth = random_extrinsic(&mut rng);
    let scene = simulate(
        &SceneConfig {
            poses: 3,
            ..SceneConfig::a3_default()
        },
        &cam,
        &truth,
        &mut rng,
    )?;
    let observations: Vec<_> = scene
        .observations
        .iter()
        .map(|o| {
            let mut o = o.clone();
            o.corners.truncate(6);
            o.lidar_points.truncate(4);
            o.lidar_edge_points.truncate(2);
            o
        })
        .collect();
    let log_path = obslog.join("three_records.log");
    let _ = std::fs::remove_file(&log_path);
    {
        let (mut log, _) = ObsLog::open(&log_path)?;
        for (i, o) in observations.iter().enumerate() {
            let record = if i == 1 {
                Record::Quarantined {
                    observation: o.clone(),
                    reason: "bent plane".into(),
                }
            } else {
                Record::Accepted(o.clone())
            };
            log.append(&record)?;
        }
    }
    let empty = obslog.join("empty.log");
    let _ = std::fs::remove_file(&empty);
    drop(ObsLog::open(&empty)?);

    // The same records in the `obslog` target's framed mode (selector 1: the target adds header
    // and checksums): `[kind][len u16 le][JSON]`.
    let mut spec = vec![1u8];
    for (i, o) in observations.iter().enumerate() {
        let (kind, json) = if i == 1 {
            (
                2u8,
                serde_json::json!({"observation": o, "reason": "bent plane"}).to_string(),
            )
        } else {
            (1u8, serde_json::to_string(o)?)
        };
        let len = u16::try_from(json.len())?;
        spec.push(kind);
        spec.extend_from_slice(&len.to_le_bytes());
        spec.extend_from_slice(json.as_bytes());
    }
    std::fs::write(obslog.join("framed_three_records"), spec)?;

    // IPC payloads, prefixed with the `ipc` target's selector byte.
    let write = |name: &str, sel: u8, body: &[u8]| -> Res<()> {
        let mut v = vec![sel];
        v.extend_from_slice(body);
        std::fs::write(ipc.join(name), v)?;
        Ok(())
    };
    if let Some(o) = observations.first() {
        write("observation", 0, &postcard::to_allocvec(o)?)?;
    }
    write("status", 1, &postcard::to_allocvec(&status())?)?;
    let cam_header = CameraFrameHeader {
        capture_time_ns: 1,
        sequence: 2,
        native_len: 64 * 48 * 2,
        width: 64,
        height: 48,
        grey_stride: 64,
        native_format: u32::from_le_bytes(*b"YUYV"),
        native_stride: 128,
        reserved: 0,
    };
    let lidar_header = LidarScanHeader {
        host_receive_time_ns: 1,
        sensor_serial: 992_146_000_760,
        init_id: 5,
        frame_id: 9,
        height: 16,
        width: 32,
        valid_columns: 32,
        reserved: 0,
    };
    let cam_fields: Vec<u8> = [
        cam_header.capture_time_ns.to_le_bytes().as_slice(),
        &cam_header.sequence.to_le_bytes(),
        &cam_header.native_len.to_le_bytes(),
        &cam_header.width.to_le_bytes(),
        &cam_header.height.to_le_bytes(),
        &cam_header.grey_stride.to_le_bytes(),
        &cam_header.native_format.to_le_bytes(),
        &cam_header.native_stride.to_le_bytes(),
        &cam_header.reserved.to_le_bytes(),
    ]
    .concat();
    let lidar_fields: Vec<u8> = [
        lidar_header.host_receive_time_ns.to_le_bytes().as_slice(),
        &lidar_header.sensor_serial.to_le_bytes(),
        &lidar_header.init_id.to_le_bytes(),
        &lidar_header.frame_id.to_le_bytes(),
        &lidar_header.height.to_le_bytes(),
        &lidar_header.width.to_le_bytes(),
        &lidar_header.valid_columns.to_le_bytes(),
        &lidar_header.reserved.to_le_bytes(),
    ]
    .concat();
    write("camera_header_matched", 0x82, &cam_fields)?;
    write("camera_header_short", 0x02, &cam_fields)?;
    write("lidar_header_matched", 0x83, &lidar_fields)?;
    write("lidar_header_misaligned", 0x93, &lidar_fields)?;
    println!("wrote seeds under {}", corpus.display());
    Ok(())
}
