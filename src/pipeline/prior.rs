//! The board predicted in a LiDAR scan from a known extrinsic and the camera's board pose: the
//! [`BoardPrior`] the LiDAR stage's tracker prefers a candidate inside of
//! ([`crate::lidar::Tracker::update_with_prior`]).
//!
//! The camera's pose of the board, mapped through the stored `camera_from_lidar`, puts the board
//! in the LiDAR frame. How far the board in the scan may be from there:
//!
//! - the extrinsic's own uncertainty (its covariance, [`PRIOR_SIGMAS`]σ) and the camera pose's,
//!   each moving the board's centre by `|ω|·|p| + |t|` (left perturbation, `p` the centre in the
//!   camera frame);
//! - drift: the boot check exists to find a calibration moved by 2 cm / 1° and more, so the
//!   prediction must not hide a drifted board — [`DRIFT_TRANSLATION_M`] and
//!   [`DRIFT_ROTATION_RAD`] on top of the covariance;
//! - the hand: the board moves between the camera's frame and the scan's columns on it, at most
//!   [`HAND_SPEED_M_S`] and [`HAND_TURN_RAD_S`] over the time between them (the frame's
//!   distance to the scan's arrival, or the scan's sweep if longer);
//! - the extractor's centroid is of the returns it kept, not of the whole board: a side seen in
//!   part moves it by up to half of what is missing ([`ExtractConfig::min_visible_fraction`]).
//!
//! A board farther from the prediction than that (a calibration off by much more, a prediction
//! from a pose too old) is not lost: with no candidate inside, the tracker ranks the whole scan
//! as it does with no prior. Only a pose from within [`MAX_POSE_AGE_NS`] before the scan
//! predicts; an ambiguous pose (the mirror pose fits about as well) never does.
//!
//! Pure and deterministic: the prediction for a scan depends on the camera detections handed to
//! [`Predictor::observe`] before it, which `calibrate` and the detector give in the same (merged)
//! order.

use crate::board::Board;
use crate::lidar::{BoardPrior, ExtractConfig, Plane};
use crate::output::extrinsic::{Extrinsic, ExtrinsicError, read_extrinsic};
use crate::solve::pairing::CameraDetection;
use nalgebra::{Isometry3, Matrix6, Point3, Vector3};
use std::path::Path;

/// Standard deviations of the extrinsic's and the camera pose's uncertainty in the region.
pub const PRIOR_SIGMAS: f64 = 3.0;
/// Drift allowed for on top of the stored covariance: translation, metres.
pub const DRIFT_TRANSLATION_M: f64 = 0.05;
/// Drift allowed for on top of the stored covariance: rotation, radians (3°).
pub const DRIFT_ROTATION_RAD: f64 = 3.0 * std::f64::consts::PI / 180.0;
/// Fastest a hand carries the board between the camera's frame and the scan, m/s (a board is
/// moved between poses at about this; held, it is still).
pub const HAND_SPEED_M_S: f64 = 0.5;
/// Fastest a hand turns the board, rad/s (~30°/s).
pub const HAND_TURN_RAD_S: f64 = 0.5;
/// The LiDAR plane's own normal error allowed for, radians (2°: a small board's fit at range).
pub const LIDAR_NORMAL_ALLOWANCE_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;
/// The latest camera pose predicts a scan only when taken at most this long before it, ns
/// (longer, the hand allowance makes the region too large to tell the board from a box beside
/// it).
pub const MAX_POSE_AGE_NS: u64 = 300_000_000;

/// Why a stored extrinsic cannot predict the board.
#[derive(Debug, thiserror::Error)]
pub enum PriorError {
    /// The file could not be read or is not an extrinsic.
    #[error(transparent)]
    Read(#[from] ExtrinsicError),
    /// The transform or the covariance is not usable (not a rotation, not finite, negative
    /// variances).
    #[error("{path}: field `{field}`: expected {expected} to predict the board")]
    Unusable {
        /// The file.
        path: String,
        /// The field that is not usable.
        field: &'static str,
        /// What it must be.
        expected: &'static str,
    },
}

/// A known extrinsic with its covariance (left perturbation `[ω, t]`, camera frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExtrinsicPrior {
    /// The extrinsic.
    pub camera_from_lidar: Isometry3<f64>,
    /// Its 6×6 covariance, rad² and m².
    pub covariance: Matrix6<f64>,
}

impl ExtrinsicPrior {
    /// The prior of a stored result, read from `path` (named in the error).
    pub fn from_extrinsic(e: &Extrinsic, path: &Path) -> Result<Self, PriorError> {
        let unusable = |field, expected| PriorError::Unusable {
            path: path.display().to_string(),
            field,
            expected,
        };
        let camera_from_lidar = e
            .camera_from_lidar()
            .ok_or_else(|| unusable("T_camera_lidar", "a rigid transform"))?;
        let p = ExtrinsicPrior {
            camera_from_lidar,
            covariance: e.covariance_matrix(),
        };
        if !finite_iso(&p.camera_from_lidar) {
            return Err(unusable("T_camera_lidar", "finite values"));
        }
        if !p.covariance.iter().all(|v| v.is_finite())
            || p.covariance.diagonal().iter().any(|v| *v < 0.0)
        {
            return Err(unusable(
                "covariance",
                "finite values with no negative variance",
            ));
        }
        Ok(p)
    }

    /// The prior of the extrinsic.json at `path`.
    pub fn read(path: &Path) -> Result<Self, PriorError> {
        Self::from_extrinsic(&read_extrinsic(path)?, path)
    }
}

fn finite_iso(t: &Isometry3<f64>) -> bool {
    t.translation.vector.iter().all(|v| v.is_finite())
        && t.rotation.coords.iter().all(|v| v.is_finite())
}

/// `√(trace)` of the rotation and translation blocks of a `[ω, t]` covariance: the RMS length of
/// each perturbation.
fn sigmas(c: &Matrix6<f64>) -> (f64, f64) {
    let tr = |k: usize| {
        (c[(k, k)] + c[(k + 1, k + 1)] + c[(k + 2, k + 2)])
            .max(0.0)
            .sqrt()
    };
    (tr(0), tr(3))
}

/// The latest camera pose of the board, turned into a region for each scan.
#[derive(Debug, Clone)]
pub struct Predictor {
    prior: ExtrinsicPrior,
    lidar_from_camera: Isometry3<f64>,
    /// The board's centre, board frame.
    centre_in_board: Point3<f64>,
    /// What a part-seen side moves the extractor's centroid by, metres.
    centroid_slack_m: f64,
    /// The newest usable camera pose: capture time, pose, its covariance.
    latest: Option<(u64, Isometry3<f64>, Matrix6<f64>)>,
}

impl Predictor {
    /// A predictor for `board` (its outline) with the extractor's `config`.
    pub fn new(prior: ExtrinsicPrior, board: &Board, config: &ExtractConfig) -> Self {
        let [x0, y0, x1, y1] = board.outline();
        let long = (x1 - x0).abs().max((y1 - y0).abs());
        Predictor {
            prior,
            lidar_from_camera: prior.camera_from_lidar.inverse(),
            centre_in_board: Point3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0),
            centroid_slack_m: 0.5 * (1.0 - config.min_visible_fraction).clamp(0.0, 1.0) * long,
            latest: None,
        }
    }

    /// The extrinsic it predicts from.
    pub fn prior(&self) -> &ExtrinsicPrior {
        &self.prior
    }

    /// Takes the next camera detection (in the merged order): its pose, if it has one that is
    /// not ambiguous, predicts the scans after it.
    pub fn observe(&mut self, d: &CameraDetection) {
        let Some(b) = &d.board else { return };
        if !b.pose.is_ambiguous() {
            self.observe_pose(
                d.host_time_ns,
                &b.pose.camera_from_board,
                &b.pose.covariance,
            );
        }
    }

    /// Takes the camera's pose of the board at `t_ns` with its covariance (left perturbation
    /// `[ω, t]`, camera frame); a pose that is not finite is ignored.
    pub fn observe_pose(
        &mut self,
        t_ns: u64,
        camera_from_board: &Isometry3<f64>,
        covariance: &Matrix6<f64>,
    ) {
        if finite_iso(camera_from_board) && covariance.iter().all(|v| v.is_finite()) {
            self.latest = Some((t_ns, *camera_from_board, *covariance));
        }
    }

    /// The region of the board in the scan whose packets arrived from `first_host_ns` to
    /// `arrival_host_ns`; `None` without a camera pose from within [`MAX_POSE_AGE_NS`] before
    /// its arrival.
    pub fn predict(&self, first_host_ns: u64, arrival_host_ns: u64) -> Option<BoardPrior> {
        let (t_ns, camera_from_board, pose_cov) = self.latest?;
        let age_ns = arrival_host_ns.checked_sub(t_ns)?;
        if age_ns > MAX_POSE_AGE_NS {
            return None;
        }
        let sweep_ns = arrival_host_ns.saturating_sub(first_host_ns);
        let dt_s = age_ns.max(sweep_ns) as f64 * 1e-9;
        let centre_in_camera = camera_from_board * self.centre_in_board;
        let lever_m = centre_in_camera.coords.norm();
        let (ext_rot, ext_tr) = sigmas(&self.prior.covariance);
        let (cam_rot, cam_tr) = sigmas(&pose_cov);
        let radius_m = PRIOR_SIGMAS * (ext_tr + cam_tr + (ext_rot + cam_rot) * lever_m)
            + DRIFT_TRANSLATION_M
            + DRIFT_ROTATION_RAD * lever_m
            + HAND_SPEED_M_S * dt_s
            + self.centroid_slack_m;
        let max_angle_rad = PRIOR_SIGMAS * (ext_rot + cam_rot)
            + DRIFT_ROTATION_RAD
            + HAND_TURN_RAD_S * dt_s
            + LIDAR_NORMAL_ALLOWANCE_RAD;
        let lidar_from_board = self.lidar_from_camera * camera_from_board;
        let centre_m = (lidar_from_board * self.centre_in_board).coords;
        let z = lidar_from_board.rotation * Vector3::z();
        // Oriented away from the sensor, as the extractor's planes are.
        let normal = if z.dot(&centre_m) < 0.0 { -z } else { z };
        let prior = BoardPrior {
            plane: Plane {
                normal,
                d: normal.dot(&centre_m),
            },
            centre_m,
            radius_m,
            max_angle_rad,
        };
        let finite = prior
            .centre_m
            .iter()
            .chain(normal.iter())
            .all(|v| v.is_finite())
            && radius_m.is_finite()
            && max_angle_rad.is_finite();
        finite.then_some(prior)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::indexing_slicing)]
    use super::*;
    use crate::lidar::sim::a3_board;
    use nalgebra::{Translation3, UnitQuaternion};

    fn camera_from_lidar() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.05, -0.1, 0.02),
            UnitQuaternion::from_euler_angles(-1.5, 0.1, -1.6),
        )
    }

    fn predictor() -> Predictor {
        let (r, t) = (0.02_f64.to_radians().powi(2), 0.0005_f64.powi(2));
        Predictor::new(
            ExtrinsicPrior {
                camera_from_lidar: camera_from_lidar(),
                covariance: Matrix6::from_diagonal(&nalgebra::Vector6::new(r, r, r, t, t, t)),
            },
            &a3_board(),
            &ExtractConfig::default(),
        )
    }

    /// The board 2 m in front of the LiDAR, facing it, seen by the camera through the true
    /// extrinsic: the prediction's centre is the board's centre in the LiDAR frame, its normal
    /// the board's, and the region holds the drift allowance and the part-seen centroid.
    #[test]
    fn predicts_the_board_where_it_is_in_the_lidar_frame() {
        let board = a3_board();
        let [x0, y0, x1, y1] = board.outline();
        let centre_b = Point3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0);
        let lidar_from_board = Isometry3::from_parts(
            Translation3::new(2.0, 0.3, -0.2),
            UnitQuaternion::from_euler_angles(0.1, 1.4, 0.2),
        );
        let mut p = predictor();
        let t0 = 1_000_000_000_000u64;
        assert!(p.predict(t0, t0 + 100_000_000).is_none(), "no pose yet");
        p.observe_pose(
            t0,
            &(camera_from_lidar() * lidar_from_board),
            &Matrix6::zeros(),
        );
        let pr = p.predict(t0, t0 + 100_000_000).unwrap();
        let centre = lidar_from_board * centre_b;
        assert!((pr.centre_m - centre.coords).norm() < 1e-9);
        let n = lidar_from_board.rotation * Vector3::z();
        assert!(pr.plane.normal.dot(&n).abs() > 1.0 - 1e-12);
        assert!(pr.plane.d >= 0.0);
        // 5 cm + 3° at ~2 m + 0.5 m/s · 0.1 s + half the unseen 45 % of the long side, and a
        // little for the covariance.
        let lever = (camera_from_lidar() * centre).coords.norm();
        let floor = DRIFT_TRANSLATION_M + DRIFT_ROTATION_RAD * lever + 0.05 + 0.5 * 0.45 * 0.42;
        assert!(
            pr.radius_m >= floor && pr.radius_m < floor + 0.02,
            "{}",
            pr.radius_m
        );
        assert!(pr.max_angle_rad > DRIFT_ROTATION_RAD + 0.05);
        assert!(
            pr.max_angle_rad < 20_f64.to_radians(),
            "{}",
            pr.max_angle_rad
        );
        // An older pose predicts nothing; nor does one from after the scan.
        assert!(p.predict(t0, t0 + MAX_POSE_AGE_NS + 1).is_none());
        assert!(p.predict(t0 - 200, t0 - 100).is_none());
    }

    /// A stored file with a non-finite or negative variance is refused, not used.
    #[test]
    fn an_unusable_covariance_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = Matrix6::identity() * 1e-6;
        c[(2, 2)] = -1e-6;
        let ex = crate::output::extrinsic::Extrinsic::new(
            &camera_from_lidar(),
            &c,
            5,
            crate::output::extrinsic::Residuals {
                camera_rms_px: 0.2,
                lidar_rms_m: 0.01,
            },
            std::time::SystemTime::now(),
            crate::output::extrinsic::Provenance {
                lidar_serial: "0".into(),
                lidar_firmware: "t".into(),
                camera: "t".into(),
                software: crate::output::extrinsic::Provenance::this_software(),
                input: "0".repeat(64),
                mode: crate::output::extrinsic::Mode::Replay,
            },
        );
        let e = ExtrinsicPrior::from_extrinsic(&ex, Path::new("stored.json")).unwrap_err();
        assert!(e.to_string().starts_with("stored.json: field `"), "{e}");
        let path = dir.path().join("extrinsic.json");
        std::fs::write(&path, b"{ not json").unwrap();
        assert!(ExtrinsicPrior::read(&path).is_err());
        assert!(ExtrinsicPrior::read(&dir.path().join("missing.json")).is_err());
    }
}
