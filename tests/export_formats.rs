//! Exports: each format parsed back with a YAML parser (saphyr; OpenCV through the project's
//! FileStorage reader) must give the very transform of `extrinsic.json` (1e-12), the Euler angles
//! must rebuild its rotation, and `planecal export` must write what the library renders.

// Test helpers outside `#[test]` functions are test code too (clippy.toml allows these in tests).
#![allow(clippy::unwrap_used, clippy::panic, clippy::indexing_slicing)]

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use planecal::camera::intrinsics::load_opencv_matrix;
use planecal::geometry::left_delta;
use planecal::output::export::{ExportFormat, export};
use planecal::output::extrinsic::FILE_NAME;
use planecal::output::{
    Extrinsic, Mode, Provenance, Residuals, WritePolicy, read_extrinsic, write_extrinsic,
};
use planecal::solve::synth::{SynthRng, random_extrinsic};
use saphyr::{LoadableYamlNode, YamlOwned as Yaml};
use std::path::Path;
use std::time::{Duration, UNIX_EPOCH};

const TOL: f64 = 1e-12;

fn result(pose: &Isometry3<f64>, rng: &mut SynthRng) -> Extrinsic {
    let a = Matrix6::from_fn(|_, _| rng.normal());
    Extrinsic::new(
        pose,
        &(a * a.transpose() * 1e-6),
        10,
        Residuals {
            camera_rms_px: 0.2,
            lidar_rms_m: 0.01,
        },
        UNIX_EPOCH + Duration::from_secs(1_772_445_631),
        Provenance {
            lidar_serial: "1".into(),
            lidar_firmware: "v2.3.0".into(),
            camera: "cam".into(),
            software: Provenance::this_software(),
            input: "ab".repeat(32),
            mode: Mode::Live,
        },
    )
}

/// Poses: random ones plus rotations at and near the Euler singularity (pitch ±90°) and the
/// identity.
fn poses() -> Vec<Isometry3<f64>> {
    let mut rng = SynthRng::new(11);
    let mut v: Vec<_> = (0..60).map(|_| random_extrinsic(&mut rng)).collect();
    let t = Translation3::new(0.05, -0.2, 0.1);
    for (r, p, y) in [
        (0.0, 0.0, 0.0),
        (0.3, std::f64::consts::FRAC_PI_2, -0.4),
        (0.3, -std::f64::consts::FRAC_PI_2, 1.4),
        (-2.0, std::f64::consts::FRAC_PI_2 - 1e-7, 3.0),
        (3.1, 0.2, -3.1),
        (
            -std::f64::consts::FRAC_PI_2,
            0.0,
            -std::f64::consts::FRAC_PI_2,
        ),
    ] {
        v.push(Isometry3::from_parts(
            t,
            UnitQuaternion::from_euler_angles(r, p, y),
        ));
    }
    v
}

/// The result as a reader of the file sees it: its JSON text parsed back and validated (the file
/// I/O itself is covered by the extrinsic tests and the CLI test below; fsyncs here would only
/// slow the sweep down).
fn through_file(_dir: &Path, ex: &Extrinsic) -> Extrinsic {
    let back: Extrinsic = serde_json::from_str(&ex.to_json()).unwrap();
    back.validate(Path::new("memory")).unwrap();
    assert_eq!(&back, ex);
    back
}

fn load(text: &str) -> Yaml {
    Yaml::load_from_str(text)
        .unwrap()
        .into_iter()
        .next()
        .unwrap()
}

fn num(y: &Yaml, key: &str) -> f64 {
    let v = y.as_mapping_get(key).unwrap_or_else(|| panic!("no {key}"));
    v.as_floating_point()
        .or_else(|| v.as_integer().map(|i| i as f64))
        .unwrap_or_else(|| panic!("{key} is not a number: {v:?}"))
}

fn assert_same(a: &Isometry3<f64>, b: &Isometry3<f64>, what: &str) {
    let d = left_delta(a, b);
    assert!(d.norm() < TOL, "{what}: {d}");
    let ma = a.to_homogeneous();
    let mb = b.to_homogeneous();
    assert!((ma - mb).abs().max() < TOL, "{what}: {ma} vs {mb}");
}

#[test]
fn ros_transform_is_t_camera_lidar_parent_camera_child_lidar() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = SynthRng::new(1);
    for pose in poses() {
        let ex = through_file(dir.path(), &result(&pose, &mut rng));
        let y = load(&export(&ex, ExportFormat::Ros));
        let header = y.as_mapping_get("header").unwrap();
        assert_eq!(
            header.as_mapping_get("frame_id").unwrap().as_str(),
            Some("camera_optical")
        );
        assert_eq!(
            y.as_mapping_get("child_frame_id").unwrap().as_str(),
            Some("os_sensor")
        );
        let tr = y.as_mapping_get("transform").unwrap();
        let t = tr.as_mapping_get("translation").unwrap();
        let q = tr.as_mapping_get("rotation").unwrap();
        let got = Isometry3::from_parts(
            Translation3::new(num(t, "x"), num(t, "y"), num(t, "z")),
            UnitQuaternion::from_quaternion(Quaternion::new(
                num(q, "w"),
                num(q, "x"),
                num(q, "y"),
                num(q, "z"),
            )),
        );
        // tf semantics: the transform maps child (LiDAR) coordinates into the parent (camera)
        // frame — the LiDAR origin lands at the translation, in the camera frame.
        assert_same(&got, &pose, "ros");
        let lidar_origin_in_camera = got * nalgebra::Point3::origin();
        assert!((lidar_origin_in_camera.coords - pose.translation.vector).norm() < TOL);
        assert_eq!(
            num(header.as_mapping_get("stamp").unwrap(), "sec"),
            1_772_445_631.0
        );
    }
}

#[test]
fn autoware_rpy_rebuilds_the_rotation() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = SynthRng::new(2);
    for (k, pose) in poses().into_iter().enumerate() {
        let ex = through_file(dir.path(), &result(&pose, &mut rng));
        let y = load(&export(&ex, ExportFormat::Autoware));
        let child = y
            .as_mapping_get("camera_optical")
            .unwrap()
            .as_mapping_get("os_sensor")
            .unwrap();
        let (roll, pitch, yaw) = (num(child, "roll"), num(child, "pitch"), num(child, "yaw"));
        // URDF / tf2 setRPY: fixed axes x, then y, then z: R = Rz(yaw)·Ry(pitch)·Rx(roll),
        // rebuilt here from elementary rotations, independently of the exporter's code.
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), roll);
        let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), pitch);
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
        let r: Matrix3<f64> = (rz * ry * rx).into_inner();
        let want = pose.rotation.to_rotation_matrix().into_inner();
        assert!((r - want).abs().max() < TOL, "pose {k}: {r} vs {want}");
        let t = Vector3::new(num(child, "x"), num(child, "y"), num(child, "z"));
        assert!((t - pose.translation.vector).abs().max() < TOL, "pose {k}");
        assert!(roll.abs() <= std::f64::consts::PI && yaw.abs() <= std::f64::consts::PI);
        assert!(pitch.abs() <= std::f64::consts::FRAC_PI_2 + 1e-15);
    }
}

#[test]
fn opencv_filestorage_holds_the_matrix_and_covariance_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = SynthRng::new(3);
    let out = dir.path().join("extrinsic.opencv.yaml");
    for pose in poses() {
        let ex = through_file(dir.path(), &result(&pose, &mut rng));
        let text = export(&ex, ExportFormat::Opencv);
        assert!(text.starts_with("%YAML:1.0\n"));
        std::fs::write(&out, &text).unwrap();
        let t = load_opencv_matrix(&out, "T_camera_lidar").unwrap();
        assert_eq!((t.rows, t.cols), (4, 4));
        let flat: Vec<f64> = ex.t_camera_lidar.iter().flatten().copied().collect();
        assert_eq!(t.data, flat, "bit-exact");
        let rows: Vec<[f64; 4]> = t
            .data
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect();
        let got = planecal::geometry::isometry_from_rows(&rows).unwrap();
        assert_same(&got, &pose, "opencv");
        let c = load_opencv_matrix(&out, "covariance").unwrap();
        assert_eq!((c.rows, c.cols), (6, 6));
        let flat: Vec<f64> = ex.covariance.iter().flatten().copied().collect();
        assert_eq!(c.data, flat);
    }
}

#[test]
fn kalibr_t_cam_lidar_maps_lidar_into_camera() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = SynthRng::new(4);
    for pose in poses() {
        let ex = through_file(dir.path(), &result(&pose, &mut rng));
        let y = load(&export(&ex, ExportFormat::Kalibr));
        let m = y
            .as_mapping_get("cam0")
            .unwrap()
            .as_mapping_get("T_cam_lidar")
            .unwrap()
            .as_vec()
            .unwrap();
        assert_eq!(m.len(), 4);
        let rows: Vec<[f64; 4]> = m
            .iter()
            .map(|r| {
                let r = r.as_vec().unwrap();
                assert_eq!(r.len(), 4);
                let v: Vec<f64> = r
                    .iter()
                    .map(|x| {
                        x.as_floating_point()
                            .or_else(|| x.as_integer().map(|i| i as f64))
                            .unwrap()
                    })
                    .collect();
                [v[0], v[1], v[2], v[3]]
            })
            .collect();
        assert_eq!(rows[3], [0.0, 0.0, 0.0, 1.0]);
        let got = planecal::geometry::isometry_from_rows(&rows).unwrap();
        assert_same(&got, &pose, "kalibr");
    }
}

#[test]
fn numbers_are_floats_to_yaml_1_1_readers_too() {
    // PyYAML (YAML 1.1, used by ROS tools) reads `1e-07` as a string: every number must carry a
    // decimal point, and an exponent must be signed.
    let mut rng = SynthRng::new(5);
    let ex = result(&Isometry3::identity(), &mut rng);
    let mut exponents = 0;
    for f in ExportFormat::ALL {
        let text = export(&ex, f);
        for line in text.lines().filter(|l| !l.trim_start().starts_with('#')) {
            for tok in line.split([' ', ',', '[', ']']) {
                if tok.contains('e')
                    && tok
                        .chars()
                        .next()
                        .is_some_and(|c| c.is_ascii_digit() || c == '-')
                {
                    let (m, e) = tok.split_once('e').unwrap();
                    if m.parse::<f64>().is_ok() {
                        exponents += 1;
                        assert!(m.contains('.'), "{f:?}: {tok}");
                        assert!(e.starts_with('+') || e.starts_with('-'), "{f:?}: {tok}");
                    }
                }
            }
        }
    }
    // The covariance (~1e-6) is printed with exponents: the check above did run.
    assert!(exponents >= 36, "{exponents}");
}

#[test]
fn cli_export_writes_what_the_library_renders() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = SynthRng::new(6);
    let pose = random_extrinsic(&mut rng);
    let ex = result(&pose, &mut rng);
    let input = dir.path().join(FILE_NAME);
    write_extrinsic(&input, &ex, WritePolicy::default()).unwrap();
    assert_eq!(read_extrinsic(&input).unwrap(), ex);
    let bin = env!("CARGO_BIN_EXE_planecal");
    for f in ExportFormat::ALL {
        let out = dir.path().join(format!("out.{}.yaml", f.name()));
        let status = std::process::Command::new(bin)
            .args(["export"])
            .arg(&input)
            .args(["--format", f.name(), "--out"])
            .arg(&out)
            .status()
            .unwrap();
        assert!(status.success(), "{f:?}");
        assert_eq!(std::fs::read_to_string(&out).unwrap(), export(&ex, f));
        // Without --out: standard output.
        let o = std::process::Command::new(bin)
            .args(["export"])
            .arg(&input)
            .args(["--format", f.name()])
            .output()
            .unwrap();
        assert!(o.status.success());
        assert_eq!(String::from_utf8(o.stdout).unwrap(), export(&ex, f));
    }
    // A damaged result: non-zero exit, the message names the file and the field.
    let bad = dir.path().join("bad.json");
    let text = std::fs::read_to_string(&input).unwrap();
    std::fs::write(
        &bad,
        text.replace("planecal.extrinsic/1", "planecal.extrinsic/9"),
    )
    .unwrap();
    let o = std::process::Command::new(bin)
        .args(["export"])
        .arg(&bad)
        .args(["--format", "ros"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("bad.json") && err.contains("schema"), "{err}");
}
