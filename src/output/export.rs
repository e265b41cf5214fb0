//! Exports of `extrinsic.json` to the formats other tools read. Every export carries the same
//! transform, `camera_from_lidar` (`T_camera_lidar`), in the form and direction the tool expects:
//!
//! - **ROS** (`ros`): a `geometry_msgs/TransformStamped` as YAML (what `ros2 topic echo /tf_static`
//!   prints and what a static-transform launch parameter file holds). tf's transform from
//!   `header.frame_id` (parent) to `child_frame_id` is the pose of the child in the parent frame, i.e.
//!   `T_parent_child`, which maps child coordinates into the parent frame. With parent = the camera
//!   frame and child = the LiDAR frame that is exactly `T_camera_lidar`, so no inversion is needed.
//!   The same numbers go to `static_transform_publisher x y z qx qy qz qw camera_optical os_sensor`
//!   (written in a comment).
//! - **Autoware** (`autoware`): the `sensor_kit_calibration.yaml` layout, `parent: child: {x, y, z,
//!   roll, pitch, yaw}`, the child's pose in the parent frame (as a URDF joint origin). The angles
//!   are URDF/tf2 `setRPY` fixed-axis angles: `R = Rz(yaw) · Ry(pitch) · Rx(roll)`.
//! - **OpenCV** (`opencv`): FileStorage YAML (`%YAML:1.0`), `T_camera_lidar` as a 4×4
//!   `!!opencv-matrix` (maps LiDAR points into the camera, as `cv::projectPoints` wants its rvec/tvec),
//!   plus `covariance` as a 6×6 `!!opencv-matrix` in the file's order and convention.
//! - **Kalibr** (`kalibr`): a camchain-style entry `cam0: T_cam_lidar: 4×4`. Kalibr's `T_cam_imu` is
//!   "the transformation from IMU to camera coordinates" (`T_c_i`: maps IMU points into the camera),
//!   and the Kalibr-style LiDAR tools name their extrinsic the same way, so `T_cam_lidar` here is
//!   `camera_from_lidar`, not its inverse. Intrinsics are not part of the result and are left out.
//!
//! Numbers are written with Rust's shortest round-trip representation, always with a decimal point
//! and a signed exponent where one is needed (`1.0e-7`), so YAML 1.1 readers (PyYAML, ROS tools)
//! read them as floats too; every export reproduces the transform to the last bit.

use super::extrinsic::Extrinsic;
use std::fmt::Write;

/// The export formats of `planecal export`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportFormat {
    /// ROS `geometry_msgs/TransformStamped` YAML.
    Ros,
    /// Autoware `sensor_kit_calibration.yaml` style.
    Autoware,
    /// OpenCV FileStorage YAML.
    Opencv,
    /// Kalibr camchain style.
    Kalibr,
}

impl ExportFormat {
    /// Every format, in CLI order.
    pub const ALL: [ExportFormat; 4] = [Self::Ros, Self::Autoware, Self::Opencv, Self::Kalibr];

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ros => "ros",
            Self::Autoware => "autoware",
            Self::Opencv => "opencv",
            Self::Kalibr => "kalibr",
        }
    }

    /// Parses a CLI name.
    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == s)
    }
}

/// A float as YAML that YAML 1.1 and 1.2 readers both take as a float, round-trip exact.
pub fn yaml_float(v: f64) -> String {
    // Debug is Rust's shortest round-trip form: "1.0", "0.25", "1e-7", "1.5e20".
    let s = format!("{v:?}");
    match s.split_once('e') {
        Some((mantissa, exp)) => {
            let mantissa = if mantissa.contains('.') {
                mantissa.to_string()
            } else {
                format!("{mantissa}.0")
            };
            let exp = if exp.starts_with('-') {
                exp.to_string()
            } else {
                format!("+{exp}")
            };
            format!("{mantissa}e{exp}")
        }
        None => s,
    }
}

/// Renders `ex` in `format`. `ex` should have been validated (as [`super::read_extrinsic`] does).
pub fn export(ex: &Extrinsic, format: ExportFormat) -> String {
    match format {
        ExportFormat::Ros => ros(ex),
        ExportFormat::Autoware => autoware(ex),
        ExportFormat::Opencv => opencv(ex),
        ExportFormat::Kalibr => kalibr(ex),
    }
}

fn header_comment(ex: &Extrinsic, out: &mut String) {
    let _ = writeln!(
        out,
        "# planecal extrinsic export: {} -> {} (T_{}_{}), created {}, {}",
        ex.lidar_frame,
        ex.camera_frame,
        ex.camera_frame,
        ex.lidar_frame,
        ex.created_utc,
        ex.provenance.software
    );
}

/// Splits seconds since the epoch out of the file's RFC 3339 stamp.
fn stamp_secs(ex: &Extrinsic) -> i64 {
    super::extrinsic::parse_rfc3339_utc(&ex.created_utc).unwrap_or(0)
}

fn ros(ex: &Extrinsic) -> String {
    let f = yaml_float;
    let [tx, ty, tz] = ex.translation_m;
    let [qx, qy, qz, qw] = ex.quaternion_xyzw;
    let mut out = String::new();
    header_comment(ex, &mut out);
    let _ = writeln!(
        out,
        "# tf: parent {} -> child {} is the child's pose in the parent frame (T_parent_child).",
        ex.camera_frame, ex.lidar_frame
    );
    let _ = writeln!(
        out,
        "# ros2 run tf2_ros static_transform_publisher --x {} --y {} --z {} --qx {} --qy {} --qz {} --qw {} --frame-id {} --child-frame-id {}",
        f(tx),
        f(ty),
        f(tz),
        f(qx),
        f(qy),
        f(qz),
        f(qw),
        ex.camera_frame,
        ex.lidar_frame
    );
    let _ = writeln!(out, "header:");
    let _ = writeln!(out, "  stamp:");
    let _ = writeln!(out, "    sec: {}", stamp_secs(ex));
    let _ = writeln!(out, "    nanosec: 0");
    let _ = writeln!(out, "  frame_id: {}", ex.camera_frame);
    let _ = writeln!(out, "child_frame_id: {}", ex.lidar_frame);
    let _ = writeln!(out, "transform:");
    let _ = writeln!(out, "  translation:");
    let _ = writeln!(out, "    x: {}\n    y: {}\n    z: {}", f(tx), f(ty), f(tz));
    let _ = writeln!(out, "  rotation:");
    let _ = writeln!(
        out,
        "    x: {}\n    y: {}\n    z: {}\n    w: {}",
        f(qx),
        f(qy),
        f(qz),
        f(qw)
    );
    out
}

/// Fixed-axis roll, pitch, yaw (`R = Rz(yaw)·Ry(pitch)·Rx(roll)`) of the file's rotation, with
/// pitch in [−π/2, π/2].
///
/// Stable at and near the singularity (pitch → ±90°): pitch and yaw come from `atan2`, and roll
/// from the residual rotation `Ry(pitch)ᵀ·Rz(yaw)ᵀ·R`, which is an x-rotation that absorbs the
/// ill-conditioned part of yaw, so the three angles always rebuild `R` to round-off (a plain
/// `asin`/`atan2` extraction loses ~1e-9 there).
pub fn roll_pitch_yaw(ex: &Extrinsic) -> (f64, f64, f64) {
    let [qx, qy, qz, qw] = ex.quaternion_xyzw;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qw, qx, qy, qz));
    let r = q.to_rotation_matrix().into_inner();
    let (r00, r10, r20) = (r.m11, r.m21, r.m31);
    let pitch = (-r20).atan2(r00.hypot(r10));
    let yaw = r10.atan2(r00);
    let ry = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::y_axis(), pitch);
    let rz = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), yaw);
    let m = (ry.inverse() * rz.inverse()).into_inner() * r;
    let roll = m.m32.atan2(m.m22);
    (roll, pitch, yaw)
}

fn autoware(ex: &Extrinsic) -> String {
    let f = yaml_float;
    let [x, y, z] = ex.translation_m;
    let (roll, pitch, yaw) = roll_pitch_yaw(ex);
    let mut out = String::new();
    header_comment(ex, &mut out);
    let _ = writeln!(
        out,
        "# Pose of {} in {} (URDF joint origin; rpy: R = Rz(yaw)·Ry(pitch)·Rx(roll)). Metres, radians.",
        ex.lidar_frame, ex.camera_frame
    );
    let _ = writeln!(out, "{}:", ex.camera_frame);
    let _ = writeln!(out, "  {}:", ex.lidar_frame);
    let _ = writeln!(out, "    x: {}\n    y: {}\n    z: {}", f(x), f(y), f(z));
    let _ = writeln!(
        out,
        "    roll: {}\n    pitch: {}\n    yaw: {}",
        f(roll),
        f(pitch),
        f(yaw)
    );
    out
}

fn opencv_matrix(out: &mut String, name: &str, rows: usize, cols: usize, data: &[f64]) {
    let _ = writeln!(out, "{name}: !!opencv-matrix");
    let _ = writeln!(out, "   rows: {rows}");
    let _ = writeln!(out, "   cols: {cols}");
    let _ = writeln!(out, "   dt: d");
    let items: Vec<String> = data.iter().map(|&v| yaml_float(v)).collect();
    let _ = writeln!(out, "   data: [ {} ]", items.join(", "));
}

fn opencv(ex: &Extrinsic) -> String {
    let mut out = String::from("%YAML:1.0\n---\n");
    header_comment(ex, &mut out);
    let _ = writeln!(
        out,
        "# T_camera_lidar maps LiDAR points into the camera. covariance: [rotation vector (rad), translation (m)], left perturbation in the camera frame."
    );
    let t: Vec<f64> = ex.t_camera_lidar.iter().flatten().copied().collect();
    opencv_matrix(&mut out, "T_camera_lidar", 4, 4, &t);
    let c: Vec<f64> = ex.covariance.iter().flatten().copied().collect();
    opencv_matrix(&mut out, "covariance", 6, 6, &c);
    let _ = writeln!(out, "camera_frame: \"{}\"", ex.camera_frame);
    let _ = writeln!(out, "lidar_frame: \"{}\"", ex.lidar_frame);
    let _ = writeln!(out, "created_utc: \"{}\"", ex.created_utc);
    out
}

fn kalibr(ex: &Extrinsic) -> String {
    let mut out = String::new();
    header_comment(ex, &mut out);
    let _ = writeln!(
        out,
        "# T_cam_lidar: transformation from LiDAR to camera coordinates (as Kalibr's T_cam_imu)."
    );
    let _ = writeln!(out, "cam0:");
    let _ = writeln!(out, "  T_cam_lidar:");
    for row in &ex.t_camera_lidar {
        let items: Vec<String> = row.iter().map(|&v| yaml_float(v)).collect();
        let _ = writeln!(out, "  - [{}]", items.join(", "));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_keep_a_point_and_a_signed_exponent() {
        assert_eq!(yaml_float(1.0), "1.0");
        assert_eq!(yaml_float(-0.25), "-0.25");
        assert_eq!(yaml_float(1e-7), "1.0e-7");
        assert_eq!(yaml_float(1.5e20), "1.5e+20");
        for v in [1e-300, 0.1 + 0.2, -123.456e-12, f64::MIN_POSITIVE, 7e22] {
            let s = yaml_float(v);
            assert_eq!(s.parse::<f64>().unwrap(), v, "{s}");
            assert!(s.contains('.'), "{s}");
        }
    }
}
