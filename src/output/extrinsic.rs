//! `extrinsic.json` (schema `planecal.extrinsic/1`, see DESIGN.md): the typed record, a reader that
//! validates every redundant field against the others, and an atomic writer that keeps history and
//! never replaces a result by a less certain one unless forced.
//!
//! # Atomic write
//!
//! 1. The new result is written to a temp file in the same directory (`.extrinsic.json.tmp-<pid>-<n>`,
//!    created exclusively) and fsynced.
//! 2. The current `extrinsic.json`, if any, is hard-linked (or, where links are unsupported, copied
//!    and fsynced) into `history/` beside it as `<created_utc>-<nnn>.json` with the first free
//!    counter (`create_new`/`link` never overwrite), and `history/` is fsynced.
//! 3. The temp file is renamed over `extrinsic.json` (atomic on POSIX) and the directory is fsynced.
//!
//! A crash at any point leaves `extrinsic.json` either the old or the new complete file (never
//! absent, never torn); at worst a stale temp file or a history copy of a result that is still
//! current remains.
//!
//! # "Larger uncertainty"
//!
//! A result's uncertainty is the pair (largest eigenvalue of the 3×3 rotation block, largest
//! eigenvalue of the 3×3 translation block) of its covariance: the variance along its worst rotation
//! direction and its worst translation direction, because a calibration is only as good as its
//! weakest direction. A new result is *larger* when either of the two exceeds the existing one's by
//! more than [`UNCERTAINTY_REL_TOLERANCE`]; a result better in one block and worse in the other is
//! therefore kept out too (rotation and translation errors are not interchangeable, so neither can
//! buy the other). An existing file that cannot be read or does not validate never blocks a write
//! (it is moved to history like any other).

use crate::geometry::{isometry_from_rows, isometry_to_rows};
use nalgebra::{Isometry3, Matrix3, Matrix6, Quaternion, UnitQuaternion};
use serde::{Deserialize, Serialize};
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// The schema string of this version of the file.
pub const SCHEMA: &str = "planecal.extrinsic/1";

/// The file name the writer produces inside an output directory.
pub const FILE_NAME: &str = "extrinsic.json";

/// The folder beside `extrinsic.json` that receives replaced results.
pub const HISTORY_DIR: &str = "history";

/// Relative slack when comparing uncertainties, so that the same result written twice (round-off in
/// the eigen-solver) is not "larger".
pub const UNCERTAINTY_REL_TOLERANCE: f64 = 1e-9;

/// Largest |RᵀR − I| entry-norm accepted in the file's rotation block: values are written with full
/// f64 precision, so anything beyond round-off is a damaged or hand-edited file.
const ROTATION_ORTHONORMAL_TOL: f64 = 1e-9;
/// Angle between `quaternion_xyzw` and the rotation of `T_camera_lidar`, radians.
const QUATERNION_MATCH_TOL_RAD: f64 = 1e-9;
/// |‖q‖ − 1| accepted.
const QUATERNION_NORM_TOL: f64 = 1e-9;
/// |translation_m − T column| accepted, metres.
const TRANSLATION_MATCH_TOL_M: f64 = 1e-12;
/// Relative tolerance of symmetry, PSD and sigma checks (relative to the largest covariance entry).
const COVARIANCE_REL_TOL: f64 = 1e-9;

/// How the result was produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Offline, from a recording.
    Replay,
    /// On live sensors.
    Live,
    /// The boot-time check of a stored calibration.
    BootCheck,
}

/// Fit residuals of the solution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Residuals {
    /// RMS corner reprojection residual, pixels.
    pub camera_rms_px: f64,
    /// RMS LiDAR point-to-board residual along the beams, metres.
    pub lidar_rms_m: f64,
}

/// Where the result came from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    /// The LiDAR's serial number (from its metadata).
    pub lidar_serial: String,
    /// The LiDAR's firmware version.
    pub lidar_firmware: String,
    /// The camera's identification (device, model or recording name).
    pub camera: String,
    /// `planecal x.y.z`.
    pub software: String,
    /// SHA-256 (hex) of the inputs the result was computed from.
    pub input: String,
    /// How the result was produced.
    pub mode: Mode,
}

impl Provenance {
    /// The `software` string of this build.
    pub fn this_software() -> String {
        format!("planecal {}", env!("CARGO_PKG_VERSION"))
    }
}

/// The contents of `extrinsic.json`, field for field as DESIGN.md fixes them.
///
/// The redundant fields (`translation_m`, `quaternion_xyzw`, the sigmas) exist for readers that want
/// them without linear algebra; [`Extrinsic::new`] derives them and [`Extrinsic::validate`] checks
/// them against `T_camera_lidar` and `covariance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Extrinsic {
    /// Always [`SCHEMA`].
    pub schema: String,
    /// Name of the camera frame (`camera_optical`).
    pub camera_frame: String,
    /// Name of the LiDAR frame (`os_sensor`).
    pub lidar_frame: String,
    /// `camera_from_lidar`, row-major 4×4.
    #[serde(rename = "T_camera_lidar")]
    pub t_camera_lidar: [[f64; 4]; 4],
    /// Translation of `T_camera_lidar`, metres.
    pub translation_m: [f64; 3],
    /// Rotation of `T_camera_lidar`, unit quaternion [x, y, z, w].
    pub quaternion_xyzw: [f64; 4],
    /// 6×6 covariance, row-major, order [rotation vector (rad), translation (m)], left perturbation
    /// in the camera frame.
    pub covariance: [[f64; 6]; 6],
    /// √ of the rotation diagonal, degrees.
    pub sigma_rotation_deg: [f64; 3],
    /// √ of the translation diagonal, millimetres.
    pub sigma_translation_mm: [f64; 3],
    /// Number of observations (board holds) used.
    pub observations: u32,
    /// Fit residuals.
    pub residuals: Residuals,
    /// Creation time, RFC 3339 UTC with second precision (`2026-03-02T10:00:31Z`).
    pub created_utc: String,
    /// Where the result came from.
    pub provenance: Provenance,
}

/// Errors of reading, validating and writing `extrinsic.json`.
#[derive(Debug, thiserror::Error)]
pub enum ExtrinsicError {
    /// The file could not be read, written, renamed or synced.
    #[error("{path}: {op}: {error}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error (in the message, not chained, so `{:#}` chains do not print it twice).
        error: std::io::Error,
    },
    /// The file is not JSON of the expected shape (missing or unknown field, wrong type).
    #[error("{path}: not a {SCHEMA} file: {error}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's message (it names the line, column and field); in the message, not chained.
        error: serde_json::Error,
    },
    /// A field has a value that is inconsistent or out of range.
    #[error("{path}: field `{field}`: expected {expected}, found {found}")]
    Invalid {
        /// The file (or `<memory>` when validating a value not read from a file).
        path: PathBuf,
        /// The field.
        field: &'static str,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
    },
}

/// What a write is allowed to do.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WritePolicy {
    /// Replace the existing result even if the new one has a larger uncertainty.
    pub force: bool,
}

/// What [`write_extrinsic`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum WriteOutcome {
    /// The new result is now `extrinsic.json`; the previous one (if any) is at `previous_in_history`.
    Written {
        /// Where the replaced result went.
        previous_in_history: Option<PathBuf>,
    },
    /// The existing result was kept; nothing was written.
    KeptExisting {
        /// Why, for the log and the technician.
        reason: String,
    },
}

/// The two figures compared by the "larger uncertainty" rule (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Uncertainty {
    /// Largest eigenvalue of the rotation block, rad².
    pub rotation_rad2: f64,
    /// Largest eigenvalue of the translation block, m².
    pub translation_m2: f64,
}

impl Extrinsic {
    /// Builds the record from a solution, deriving every redundant field.
    pub fn new(
        camera_from_lidar: &Isometry3<f64>,
        covariance: &Matrix6<f64>,
        observations: u32,
        residuals: Residuals,
        created: SystemTime,
        provenance: Provenance,
    ) -> Self {
        let q = camera_from_lidar.rotation;
        let t = camera_from_lidar.translation.vector;
        let mut cov = [[0.0; 6]; 6];
        for (r, row) in cov.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                // Symmetrised so that the file passes its own symmetry check exactly.
                *v = 0.5 * (covariance[(r, c)] + covariance[(c, r)]);
            }
        }
        let sigma = |i: usize| {
            cov.get(i)
                .and_then(|r| r.get(i))
                .map_or(0.0, |v| v.max(0.0).sqrt())
        };
        Self {
            schema: SCHEMA.to_string(),
            camera_frame: "camera_optical".to_string(),
            lidar_frame: "os_sensor".to_string(),
            t_camera_lidar: isometry_to_rows(camera_from_lidar),
            translation_m: [t.x, t.y, t.z],
            quaternion_xyzw: [q.i, q.j, q.k, q.w],
            covariance: cov,
            sigma_rotation_deg: [
                sigma(0).to_degrees(),
                sigma(1).to_degrees(),
                sigma(2).to_degrees(),
            ],
            sigma_translation_mm: [sigma(3) * 1e3, sigma(4) * 1e3, sigma(5) * 1e3],
            observations,
            residuals,
            created_utc: rfc3339_utc(created),
            provenance,
        }
    }

    /// Builds the record from the solver's ML solution (`observations` = board holds used).
    pub fn from_ml(
        solution: &crate::solve::ml::MlSolution,
        observations: u32,
        created: SystemTime,
        provenance: Provenance,
    ) -> Self {
        Self::new(
            &solution.camera_from_lidar,
            &solution.covariance,
            observations,
            Residuals {
                camera_rms_px: solution.camera_rms_px,
                lidar_rms_m: solution.lidar_rms_m,
            },
            created,
            provenance,
        )
    }

    /// `camera_from_lidar` as an isometry (from `T_camera_lidar`, re-orthonormalised). Call
    /// [`Extrinsic::validate`] first on untrusted values.
    pub fn camera_from_lidar(&self) -> Option<Isometry3<f64>> {
        isometry_from_rows(&self.t_camera_lidar)
    }

    /// The covariance as a matrix.
    pub fn covariance_matrix(&self) -> Matrix6<f64> {
        Matrix6::from_fn(|r, c| {
            self.covariance
                .get(r)
                .and_then(|row| row.get(c))
                .copied()
                .unwrap_or(f64::NAN)
        })
    }

    /// The figures of the "larger uncertainty" rule (module docs).
    pub fn uncertainty(&self) -> Uncertainty {
        let c = self.covariance_matrix();
        let rot: Matrix3<f64> = c.fixed_view::<3, 3>(0, 0).into_owned();
        let tr: Matrix3<f64> = c.fixed_view::<3, 3>(3, 3).into_owned();
        let max_eig = |m: Matrix3<f64>| m.symmetric_eigenvalues().max();
        Uncertainty {
            rotation_rad2: max_eig(rot),
            translation_m2: max_eig(tr),
        }
    }

    /// Checks every field: the schema, that `T_camera_lidar` is a proper rigid transform, that
    /// translation and quaternion match it, that the covariance is finite, symmetric and positive
    /// semi-definite, that the sigmas are its diagonal, the residuals and the time stamp. `path`
    /// names the file in errors.
    // Indices are fixed-size matrix positions below 6.
    #[allow(clippy::indexing_slicing)]
    pub fn validate(&self, path: &Path) -> Result<Isometry3<f64>, ExtrinsicError> {
        let invalid =
            |field: &'static str, expected: &str, found: String| ExtrinsicError::Invalid {
                path: path.to_path_buf(),
                field,
                expected: expected.to_string(),
                found,
            };
        if self.schema != SCHEMA {
            return Err(invalid(
                "schema",
                &format!("{SCHEMA:?}"),
                format!("{:?}", self.schema),
            ));
        }
        for (field, name) in [
            ("camera_frame", &self.camera_frame),
            ("lidar_frame", &self.lidar_frame),
        ] {
            if name.is_empty() {
                return Err(invalid(field, "a frame name", "an empty string".into()));
            }
        }
        let t = &self.t_camera_lidar;
        if t.iter().flatten().any(|v| !v.is_finite()) {
            return Err(invalid(
                "T_camera_lidar",
                "finite numbers",
                format!("{t:?}"),
            ));
        }
        if t.get(3) != Some(&[0.0, 0.0, 0.0, 1.0]) {
            return Err(invalid(
                "T_camera_lidar",
                "last row [0, 0, 0, 1]",
                format!("{:?}", t.get(3)),
            ));
        }
        let m =
            Matrix3::from_fn(|r, c| t.get(r).and_then(|row| row.get(c)).copied().unwrap_or(0.0));
        let ortho = (m.transpose() * m - Matrix3::identity()).norm();
        let det = m.determinant();
        let camera_from_lidar = isometry_from_rows(t)
            .filter(|_| ortho <= ROTATION_ORTHONORMAL_TOL && det > 0.0)
            .ok_or_else(|| {
                invalid(
                    "T_camera_lidar",
                    "a proper rotation in the 3×3 block (RᵀR = I, det = +1)",
                    format!("‖RᵀR − I‖ = {ortho:.3e}, det = {det}"),
                )
            })?;
        let tv = camera_from_lidar.translation.vector;
        let dt = (0..3)
            .map(|i| (self.translation_m.get(i).copied().unwrap_or(f64::NAN) - tv[i]).abs())
            .fold(0.0, f64::max);
        if !within(dt, TRANSLATION_MATCH_TOL_M) {
            return Err(invalid(
                "translation_m",
                "the last column of T_camera_lidar",
                format!("{:?} (off by {dt:.3e} m)", self.translation_m),
            ));
        }
        let [qx, qy, qz, qw] = self.quaternion_xyzw;
        let qn = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
        if !within((qn - 1.0).abs(), QUATERNION_NORM_TOL) {
            return Err(invalid(
                "quaternion_xyzw",
                "a unit quaternion",
                format!("norm {qn}"),
            ));
        }
        let q = UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz));
        let angle = q.angle_to(&camera_from_lidar.rotation);
        if !within(angle, QUATERNION_MATCH_TOL_RAD) {
            return Err(invalid(
                "quaternion_xyzw",
                "the rotation of T_camera_lidar",
                format!("{:?}, {angle:.3e} rad away", self.quaternion_xyzw),
            ));
        }
        let c = self.covariance_matrix();
        if c.iter().any(|v| !v.is_finite()) {
            return Err(invalid(
                "covariance",
                "finite numbers",
                "a non-finite entry".into(),
            ));
        }
        let scale = c.abs().max().max(f64::MIN_POSITIVE);
        let asym = (c - c.transpose()).abs().max();
        if asym > COVARIANCE_REL_TOL * scale {
            return Err(invalid(
                "covariance",
                "a symmetric matrix",
                format!("max |C − Cᵀ| = {asym:.3e} with max |C| = {scale:.3e}"),
            ));
        }
        let min_eig = c.symmetric_eigenvalues().min();
        if min_eig < -COVARIANCE_REL_TOL * scale {
            return Err(invalid(
                "covariance",
                "a positive semi-definite matrix",
                format!("smallest eigenvalue {min_eig:.3e}"),
            ));
        }
        let sig_tol = |expected: f64| COVARIANCE_REL_TOL.sqrt() * expected.abs() + 1e-15;
        for i in 0..3 {
            let expected = c[(i, i)].max(0.0).sqrt().to_degrees();
            let found = self.sigma_rotation_deg.get(i).copied().unwrap_or(f64::NAN);
            if !within((found - expected).abs(), sig_tol(expected)) {
                return Err(invalid(
                    "sigma_rotation_deg",
                    &format!("√covariance[{i}][{i}] in degrees = {expected}"),
                    format!("{found}"),
                ));
            }
            let expected = c[(i + 3, i + 3)].max(0.0).sqrt() * 1e3;
            let found = self
                .sigma_translation_mm
                .get(i)
                .copied()
                .unwrap_or(f64::NAN);
            if !within((found - expected).abs(), sig_tol(expected)) {
                return Err(invalid(
                    "sigma_translation_mm",
                    &format!("√covariance[{}][{}] in mm = {expected}", i + 3, i + 3),
                    format!("{found}"),
                ));
            }
        }
        for (field, v) in [
            ("residuals.camera_rms_px", self.residuals.camera_rms_px),
            ("residuals.lidar_rms_m", self.residuals.lidar_rms_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, "a finite number ≥ 0", format!("{v}")));
            }
        }
        if parse_rfc3339_utc(&self.created_utc).is_none() {
            return Err(invalid(
                "created_utc",
                "RFC 3339 UTC with second precision, e.g. 2026-03-02T10:00:31Z",
                format!("{:?}", self.created_utc),
            ));
        }
        Ok(camera_from_lidar)
    }

    /// The record as pretty JSON (what the writer puts in the file).
    pub fn to_json(&self) -> String {
        // Serialising plain numbers, strings and arrays cannot fail; fall back to the compact form
        // rather than panic if serde_json ever says otherwise.
        serde_json::to_string_pretty(self).unwrap_or_default() + "\n"
    }
}

/// The `provenance.input` digest of a set of input files: SHA-256 (hex) over, for each file in the
/// order given, `u64 LE length of its file name, the file name (no directory), u64 LE length of
/// its contents, the contents`. Names without directories make the digest the same wherever the
/// recording is copied; the lengths make the concatenation unambiguous.
pub fn input_digest(files: &[PathBuf]) -> Result<String, ExtrinsicError> {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for f in files {
        let name = f
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let io = |error| ExtrinsicError::Io {
            path: f.clone(),
            op: "hashing an input",
            error,
        };
        let mut file = File::open(f).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        h.update((name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        h.update(len.to_le_bytes());
        // Streamed: recordings are large.
        let mut buf = vec![0u8; 1 << 16];
        let mut seen = 0u64;
        loop {
            let n = std::io::Read::read(&mut file, &mut buf).map_err(io)?;
            if n == 0 {
                break;
            }
            h.update(buf.get(..n).unwrap_or(&[]));
            seen += n as u64;
        }
        if seen != len {
            return Err(io(std::io::Error::other(format!(
                "file changed while hashing ({len} bytes announced, {seen} read)"
            ))));
        }
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Reads and validates an `extrinsic.json`.
pub fn read_extrinsic(path: &Path) -> Result<Extrinsic, ExtrinsicError> {
    let text = fs::read_to_string(path).map_err(|error| ExtrinsicError::Io {
        path: path.to_path_buf(),
        op: "reading",
        error,
    })?;
    let ex: Extrinsic = serde_json::from_str(&text).map_err(|error| ExtrinsicError::Json {
        path: path.to_path_buf(),
        error,
    })?;
    ex.validate(path)?;
    Ok(ex)
}

/// Where a fault is injected in tests of the write sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FailPoint {
    None,
    /// The temp file is written and synced, then the write stops (a crash before the rename).
    BeforeRename,
}

/// Writes `ex` as `path` (normally `<dir>/extrinsic.json`) atomically, moving the previous result to
/// `history/` beside it, unless the previous result has a smaller uncertainty and `policy.force` is
/// not set (module docs). `ex` is validated first; an invalid record is never written.
pub fn write_extrinsic(
    path: &Path,
    ex: &Extrinsic,
    policy: WritePolicy,
) -> Result<WriteOutcome, ExtrinsicError> {
    write_with_fault(path, ex, policy, FailPoint::None)
}

fn write_with_fault(
    path: &Path,
    ex: &Extrinsic,
    policy: WritePolicy,
    fail: FailPoint,
) -> Result<WriteOutcome, ExtrinsicError> {
    ex.validate(Path::new("<new result>"))?;
    let io = |p: &Path, op: &'static str| {
        let p = p.to_path_buf();
        move |error| ExtrinsicError::Io { path: p, op, error }
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    fs::create_dir_all(&dir).map_err(io(&dir, "creating the output directory"))?;

    let existing = if path.exists() {
        match read_extrinsic(path) {
            Ok(old) => Some(old),
            Err(e) => {
                tracing::warn!(error = %e, "existing result does not validate; it will be replaced and kept in history");
                None
            }
        }
    } else {
        None
    };
    if let (Some(old), false) = (&existing, policy.force)
        && let Some(reason) = larger_uncertainty(&ex.uncertainty(), &old.uncertainty())
    {
        tracing::info!(%reason, "keeping the existing result");
        return Ok(WriteOutcome::KeptExisting { reason });
    }

    let file_name = path
        .file_name()
        .map_or_else(|| FILE_NAME.into(), |n| n.to_string_lossy().into_owned());
    let (tmp_path, mut tmp) = create_temp(&dir, &file_name)?;
    let written = tmp
        .write_all(ex.to_json().as_bytes())
        .and_then(|()| tmp.sync_all());
    drop(tmp);
    if let Err(error) = written {
        let _ = fs::remove_file(&tmp_path);
        return Err(ExtrinsicError::Io {
            path: tmp_path,
            op: "writing the temp file",
            error,
        });
    }
    if fail == FailPoint::BeforeRename {
        return Err(ExtrinsicError::Io {
            path: tmp_path,
            op: "injected failure before rename",
            error: std::io::Error::other("fault injection"),
        });
    }

    let previous_in_history = if path.exists() {
        let created = existing.as_ref().map_or_else(
            || "unreadable".to_string(),
            |o| o.created_utc.replace(':', "-"),
        );
        Some(keep_in_history(path, &dir.join(HISTORY_DIR), &created)?)
    } else {
        None
    };
    if let Err(error) = fs::rename(&tmp_path, path) {
        let _ = fs::remove_file(&tmp_path);
        return Err(ExtrinsicError::Io {
            path: path.to_path_buf(),
            op: "renaming the temp file over the result",
            error,
        });
    }
    sync_dir(&dir)?;
    tracing::info!(path = %path.display(), "result written");
    Ok(WriteOutcome::Written {
        previous_in_history,
    })
}

/// `x ≤ tol`, false for NaN (so a NaN never passes a check).
fn within(x: f64, tol: f64) -> bool {
    x <= tol
}

/// `Some(reason)` when `new` is larger than `old` (module docs).
fn larger_uncertainty(new: &Uncertainty, old: &Uncertainty) -> Option<String> {
    let worse = |n: f64, o: f64| n > o * (1.0 + UNCERTAINTY_REL_TOLERANCE);
    let mut reasons = Vec::new();
    if worse(new.rotation_rad2, old.rotation_rad2) {
        reasons.push(format!(
            "worst-direction rotation σ {:.4}° > existing {:.4}°",
            new.rotation_rad2.max(0.0).sqrt().to_degrees(),
            old.rotation_rad2.max(0.0).sqrt().to_degrees()
        ));
    }
    if worse(new.translation_m2, old.translation_m2) {
        reasons.push(format!(
            "worst-direction translation σ {:.3} mm > existing {:.3} mm",
            new.translation_m2.max(0.0).sqrt() * 1e3,
            old.translation_m2.max(0.0).sqrt() * 1e3
        ));
    }
    (!reasons.is_empty()).then(|| {
        format!(
            "the new result has a larger uncertainty ({}); pass force to replace it",
            reasons.join(", ")
        )
    })
}

/// Creates a fresh temp file beside the result, never reusing a name.
fn create_temp(dir: &Path, file_name: &str) -> Result<(PathBuf, File), ExtrinsicError> {
    let pid = std::process::id();
    let mut n = 0u32;
    loop {
        let p = dir.join(format!(".{file_name}.tmp-{pid}-{n}"));
        match OpenOptions::new().write(true).create_new(true).open(&p) {
            Ok(f) => return Ok((p, f)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 10_000 => n += 1,
            Err(error) => {
                return Err(ExtrinsicError::Io {
                    path: p,
                    op: "creating the temp file",
                    error,
                });
            }
        }
    }
}

/// Puts a copy of `path` into `history` under `<stamp>-<nnn>.json` with the first free counter and
/// syncs it; returns the history path.
fn keep_in_history(path: &Path, history: &Path, stamp: &str) -> Result<PathBuf, ExtrinsicError> {
    let io = |p: &Path, op: &'static str| {
        let p = p.to_path_buf();
        move |error| ExtrinsicError::Io { path: p, op, error }
    };
    fs::create_dir_all(history).map_err(io(history, "creating the history directory"))?;
    for n in 0..100_000u32 {
        let dest = history.join(format!("{stamp}-{n:03}.json"));
        match fs::hard_link(path, &dest) {
            Ok(()) => {
                sync_dir(history)?;
                return Ok(dest);
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
            Err(_) => {
                // No hard links here (some network or FAT file systems): copy instead, without
                // ever overwriting.
                let bytes = fs::read(path).map_err(io(path, "reading the previous result"))?;
                let mut f = match OpenOptions::new().write(true).create_new(true).open(&dest) {
                    Ok(f) => f,
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                    Err(error) => {
                        return Err(ExtrinsicError::Io {
                            path: dest,
                            op: "creating the history copy",
                            error,
                        });
                    }
                };
                f.write_all(&bytes)
                    .and_then(|()| f.sync_all())
                    .map_err(io(&dest, "writing the history copy"))?;
                sync_dir(history)?;
                return Ok(dest);
            }
        }
    }
    Err(ExtrinsicError::Io {
        path: history.to_path_buf(),
        op: "finding a free history name",
        error: std::io::Error::other("100000 history entries with the same time stamp"),
    })
}

/// fsync of a directory, so that a rename or a new entry in it is durable.
fn sync_dir(dir: &Path) -> Result<(), ExtrinsicError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|error| ExtrinsicError::Io {
            path: dir.to_path_buf(),
            op: "syncing the directory",
            error,
        })
}

/// RFC 3339 UTC at second precision (`2026-03-02T10:00:31Z`). Times before the epoch clamp to it.
pub fn rfc3339_utc(t: SystemTime) -> String {
    let secs = t
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64);
    let days = secs.div_euclid(86_400);
    let sod = secs.rem_euclid(86_400);
    let (y, m, d) = civil_from_days(days);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        sod / 3600,
        (sod / 60) % 60,
        sod % 60
    )
}

/// Parses what [`rfc3339_utc`] writes; seconds since the epoch.
pub fn parse_rfc3339_utc(s: &str) -> Option<i64> {
    let b = s.as_bytes();
    if b.len() != 20
        || b.get(4) != Some(&b'-')
        || b.get(7) != Some(&b'-')
        || b.get(10) != Some(&b'T')
        || b.get(13) != Some(&b':')
        || b.get(16) != Some(&b':')
        || b.get(19) != Some(&b'Z')
    {
        return None;
    }
    let num = |r: std::ops::Range<usize>| -> Option<i64> {
        let part = s.get(r)?;
        part.bytes().all(|c| c.is_ascii_digit()).then_some(())?;
        part.parse().ok()
    };
    let (y, mo, d) = (num(0..4)?, num(5..7)?, num(8..10)?);
    let (h, mi, se) = (num(11..13)?, num(14..16)?, num(17..19)?);
    if !(1..=12).contains(&mo) || d < 1 || h > 23 || mi > 59 || se > 60 {
        return None;
    }
    let days = days_from_civil(y, mo, d);
    // Reject dates like Feb 30 by round-tripping.
    (civil_from_days(days) == (y, mo, d)).then_some(days * 86_400 + h * 3600 + mi * 60 + se)
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, i64, i64) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (if m <= 2 { y + 1 } else { y }, m, d)
}

/// Inverse of [`civil_from_days`].
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y.rem_euclid(400);
    let mp = if m > 2 { m - 3 } else { m + 9 };
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Vector3, Vector6};
    use std::time::Duration;

    pub(crate) fn sample(seed: u64, sigma_scale: f64) -> Extrinsic {
        let s = seed as f64;
        let pose = Isometry3::new(
            Vector3::new(0.1 * s.sin(), -0.05 + 0.01 * s, 0.2),
            Vector3::new(-1.2 + 0.1 * s.cos(), 0.3 * s.sin(), 1.5),
        );
        let a =
            nalgebra::Matrix6::from_fn(|r, c| ((r * 7 + c * 3 + seed as usize) % 11) as f64 - 5.0);
        let cov = (a * a.transpose() + Matrix6::identity()) * 1e-7 * sigma_scale;
        Extrinsic::new(
            &pose,
            &cov,
            12,
            Residuals {
                camera_rms_px: 0.21,
                lidar_rms_m: 0.009,
            },
            UNIX_EPOCH + Duration::from_secs(1_772_445_631 + seed),
            Provenance {
                lidar_serial: "992109000123".into(),
                lidar_firmware: "v2.3.0".into(),
                camera: "test".into(),
                software: Provenance::this_software(),
                input: "0".repeat(64),
                mode: Mode::Replay,
            },
        )
    }

    #[test]
    fn time_stamps_match_known_dates() {
        // 2026-03-02T10:00:31Z is 1772445631 s after the epoch (date -u -d ... +%s).
        let t = UNIX_EPOCH + Duration::from_secs(1_772_445_631);
        assert_eq!(rfc3339_utc(t), "2026-03-02T10:00:31Z");
        assert_eq!(rfc3339_utc(UNIX_EPOCH), "1970-01-01T00:00:00Z");
        // Leap day.
        assert_eq!(
            parse_rfc3339_utc("2024-02-29T23:59:59Z"),
            Some(1_709_251_199)
        );
        assert_eq!(parse_rfc3339_utc("2023-02-29T00:00:00Z"), None);
        assert_eq!(parse_rfc3339_utc("2026-03-02T10:00:31+01:00"), None);
        for secs in (0..4_000_000_000i64).step_by(7_777_777) {
            let s = rfc3339_utc(UNIX_EPOCH + Duration::from_secs(secs as u64));
            assert_eq!(parse_rfc3339_utc(&s), Some(secs), "{s}");
        }
    }

    #[test]
    fn input_digest_matches_an_independent_implementation() {
        // Reference from Python's hashlib over the documented byte layout.
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("lidar.json");
        let b = dir.path().join("camera.yaml");
        std::fs::write(&a, b"{\"a\": 1}\n").unwrap();
        std::fs::write(&b, b"x: 2\n").unwrap();
        let d = input_digest(&[a.clone(), b.clone()]).unwrap();
        assert_eq!(
            d,
            "d65ef5e4d931167dd5c28664d66705116183d0b82ac93313ff1f06d7215182cf"
        );
        // Order matters; a missing file names itself.
        assert_ne!(input_digest(&[b, a]).unwrap(), d);
        let missing = dir.path().join("nope.pcap");
        let e = input_digest(&[missing]).unwrap_err().to_string();
        assert!(e.contains("nope.pcap"), "{e}");
    }

    #[test]
    fn a_crash_before_rename_leaves_the_old_result() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(FILE_NAME);
        let old = sample(1, 1.0);
        write_extrinsic(&path, &old, WritePolicy::default()).unwrap();
        let new = sample(2, 0.5);
        let r = write_with_fault(&path, &new, WritePolicy::default(), FailPoint::BeforeRename);
        assert!(r.is_err());
        assert_eq!(read_extrinsic(&path).unwrap(), old);
        // Nothing went to history: the old result is still current.
        assert!(!dir.path().join(HISTORY_DIR).exists());
        // The next write succeeds despite the stale temp file.
        let out = write_extrinsic(&path, &new, WritePolicy::default()).unwrap();
        assert!(matches!(
            out,
            WriteOutcome::Written {
                previous_in_history: Some(_)
            }
        ));
        assert_eq!(read_extrinsic(&path).unwrap(), new);
    }

    #[test]
    fn validation_names_the_field() {
        let p = Path::new("x/extrinsic.json");
        let good = sample(3, 1.0);
        good.validate(p).unwrap();
        type Mutation = Box<dyn Fn(&mut Extrinsic)>;
        let cases: Vec<(&str, Mutation)> = vec![
            (
                "schema",
                Box::new(|e| e.schema = "planecal.extrinsic/2".into()),
            ),
            (
                "T_camera_lidar",
                Box::new(|e| e.t_camera_lidar[0][0] += 1e-3),
            ),
            ("T_camera_lidar", Box::new(|e| e.t_camera_lidar[3][0] = 0.1)),
            (
                "T_camera_lidar",
                Box::new(|e| {
                    // A reflection: orthonormal with det −1.
                    for c in 0..3 {
                        e.t_camera_lidar[0][c] = -e.t_camera_lidar[0][c];
                    }
                }),
            ),
            ("translation_m", Box::new(|e| e.translation_m[1] += 1e-6)),
            (
                "quaternion_xyzw",
                Box::new(|e| e.quaternion_xyzw[3] = -e.quaternion_xyzw[3]),
            ),
            (
                "quaternion_xyzw",
                Box::new(|e| e.quaternion_xyzw[0] *= 1.01),
            ),
            ("covariance", Box::new(|e| e.covariance[0][1] += 1e-6)),
            ("covariance", Box::new(|e| e.covariance[4][4] = f64::NAN)),
            (
                "sigma_rotation_deg",
                Box::new(|e| e.sigma_rotation_deg[2] *= 1.001),
            ),
            (
                "sigma_translation_mm",
                Box::new(|e| e.sigma_translation_mm[0] *= 1.001),
            ),
            (
                "created_utc",
                Box::new(|e| e.created_utc = "yesterday".into()),
            ),
            (
                "residuals.lidar_rms_m",
                Box::new(|e| e.residuals.lidar_rms_m = -1.0),
            ),
        ];
        for (field, mutate) in cases {
            let mut e = good.clone();
            mutate(&mut e);
            match e.validate(p) {
                Err(ExtrinsicError::Invalid { field: f, path, .. }) => {
                    assert_eq!(f, field);
                    assert_eq!(path, p);
                }
                other => panic!("{field}: {other:?}"),
            }
        }
        // A negative-definite direction is not PSD.
        let mut e = good.clone();
        let mut c = e.covariance_matrix();
        let v = Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        c -= v * v.transpose() * (c[(0, 0)] * 2.0);
        e.covariance = std::array::from_fn(|r| std::array::from_fn(|k| c[(r, k)]));
        assert!(matches!(
            e.validate(p),
            Err(ExtrinsicError::Invalid {
                field: "covariance",
                ..
            })
        ));
    }
}
