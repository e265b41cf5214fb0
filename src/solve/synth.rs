//! Synthetic scenes with known truth: an A3 board held 1–4 m in front of a camera, a 128-beam
//! Ouster-like LiDAR ray-cast onto the board, range and pixel noise. Seeded (ChaCha8) so a seed
//! gives the same scene on every platform and version.

use crate::board::Board;
use crate::camera::{LensError, Projection};
use nalgebra::{
    Isometry3, Matrix2x3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector2,
    Vector3,
};
use rand_chacha::ChaCha8Rng;
use rand_core::{Rng, SeedableRng};

use super::plane::fit_lidar_plane;
use super::{Corner, LidarPoint, Observation};
use crate::camera::pnp::{PixelNoise, PnpError, estimate_board_pose};

/// An ideal pinhole camera (no distortion).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    /// Focal lengths, pixels.
    pub fx: f64,
    /// Focal length along v, pixels.
    pub fy: f64,
    /// Principal point, pixels.
    pub cx: f64,
    /// Principal point v, pixels.
    pub cy: f64,
    /// [width, height], pixels.
    pub size: [u32; 2],
}

impl PinholeCamera {
    /// A pinhole with the given intrinsics.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, size: [u32; 2]) -> Self {
        PinholeCamera {
            fx,
            fy,
            cx,
            cy,
            size,
        }
    }

    /// A 1280×960 camera with an 77° × 62° field of view.
    pub fn default_automotive() -> Self {
        PinholeCamera::new(800.0, 800.0, 639.5, 479.5, [1280, 960])
    }
}

/// Points closer to the image plane than this are "behind" the pinhole.
const PINHOLE_MIN_DEPTH_M: f64 = 1e-6;

impl Projection for PinholeCamera {
    fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        (p.z > PINHOLE_MIN_DEPTH_M)
            .then(|| Vector2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    fn project_with_jacobian(&self, p: &Vector3<f64>) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        let uv = self.project(p)?;
        let iz = 1.0 / p.z;
        let j = Matrix2x3::new(
            self.fx * iz,
            0.0,
            -self.fx * p.x * iz * iz,
            0.0,
            self.fy * iz,
            -self.fy * p.y * iz * iz,
        );
        Some((uv, j))
    }

    fn unproject(&self, pixel: &Vector2<f64>) -> Result<Vector3<f64>, LensError> {
        Ok(Vector3::new(
            (pixel.x - self.cx) / self.fx,
            (pixel.y - self.cy) / self.fy,
            1.0,
        )
        .normalize())
    }

    fn image_size(&self) -> [u32; 2] {
        self.size
    }
}

/// A spinning multi-beam LiDAR: beams at fixed altitudes, fired at evenly spaced azimuths, each
/// from an origin offset radially from the sensor axis (as Ouster's `lidar_origin_to_beam_origin`).
#[derive(Debug, Clone, PartialEq)]
pub struct BeamModel {
    /// Beam altitude angles, radians (positive up).
    pub altitudes_rad: Vec<f64>,
    /// Columns (azimuth steps) per revolution.
    pub columns: usize,
    /// Radial offset of each beam's origin from the sensor axis, metres.
    pub origin_offset_m: f64,
}

impl BeamModel {
    /// 128 beams evenly over ±22.5°, 1024 columns, 15 mm beam-origin offset (an OS-1-128 like
    /// sensor).
    pub fn ouster_like_128() -> Self {
        let n = 128;
        let half = 22.5_f64.to_radians();
        BeamModel {
            altitudes_rad: (0..n)
                .map(|i| half - 2.0 * half * i as f64 / (n - 1) as f64)
                .collect(),
            columns: 1024,
            origin_offset_m: 0.015,
        }
    }

    /// Azimuth of a column, radians in [−π, π); 0 is the sensor's +x (forward).
    pub fn azimuth(&self, column: usize) -> f64 {
        -std::f64::consts::PI
            + 2.0 * std::f64::consts::PI * (column as f64 + 0.5) / self.columns as f64
    }

    /// Origin and unit direction of a beam at an altitude and azimuth, LiDAR frame.
    pub fn beam(&self, altitude: f64, azimuth: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (sa, ca) = azimuth.sin_cos();
        let (se, ce) = altitude.sin_cos();
        (
            Vector3::new(ca, sa, 0.0) * self.origin_offset_m,
            Vector3::new(ce * ca, ce * sa, se),
        )
    }
}

/// How the board may be held.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig {
    /// Number of board holds.
    pub poses: usize,
    /// Range of the board centre's distance from the camera, metres.
    pub distance_m: [f64; 2],
    /// Largest tilt about the board's horizontal (x) axis, radians.
    pub max_tilt_about_board_x_rad: f64,
    /// Largest tilt about the board's vertical (y) axis, radians.
    pub max_tilt_about_board_y_rad: f64,
    /// Largest in-plane rotation, radians.
    pub max_roll_rad: f64,
    /// Half-angles of the cone of board-centre directions in the image, [horizontal, vertical],
    /// radians.
    pub max_offaxis_rad: [f64; 2],
    /// Corner noise, 1σ per pixel coordinate.
    pub sigma_px: f64,
    /// Range noise along the beam, 1σ, metres.
    pub sigma_range_m: f64,
    /// The board as printed in `board.toml`.
    pub board: Board,
    /// Physical print scale of the pattern and sheet relative to `board` (1 = correct).
    pub print_scale: f64,
    /// Constant bias added to every range, metres.
    pub range_bias_m: f64,
    /// Fraction of LiDAR returns replaced by gross outliers (0.2–1 m long).
    pub outlier_fraction: f64,
    /// The LiDAR.
    pub beams: BeamModel,
    /// A hold is rejected (and redrawn) with fewer returns than this.
    pub min_points: usize,
    /// Per-hold disagreement of the sensors: the LiDAR sees each board at its pose moved, in
    /// the board frame about the outline's centre, by a tilt about the board's x and y axes
    /// (1σ `[0]`, radians) and an offset along its normal (1σ `[1]`, metres), drawn per hold
    /// (a hand-held board sampled at other instants by the two sensors). Zero: one pose.
    pub lidar_pose_jitter: [f64; 2],
    /// How much larger than its outline the LiDAR sees the board, on every side, metres (a
    /// beam footprint partly on the sheet still returns from it; 0: infinitely thin beams).
    pub edge_inflation_m: f64,
}

impl SceneConfig {
    /// The target scene: 10 A3 holds at 1–4 m tilted up to ±45°, σ_px = 0.2, σ_r = 1 cm,
    /// 128 beams.
    pub fn a3_default() -> Self {
        SceneConfig {
            poses: 10,
            distance_m: [1.0, 4.0],
            max_tilt_about_board_x_rad: 45_f64.to_radians(),
            max_tilt_about_board_y_rad: 45_f64.to_radians(),
            max_roll_rad: 15_f64.to_radians(),
            max_offaxis_rad: [22_f64.to_radians(), 14_f64.to_radians()],
            sigma_px: 0.2,
            sigma_range_m: 0.01,
            board: a3_board(),
            print_scale: 1.0,
            range_bias_m: 0.0,
            outlier_fraction: 0.0,
            beams: BeamModel::ouster_like_128(),
            min_points: 30,
            lidar_pose_jitter: [0.0, 0.0],
            edge_inflation_m: 0.0,
        }
    }
}

/// The DESIGN.md A3 board: 8 × 5 inner corners of 40 mm, 420 × 297 mm sheet.
pub fn a3_board() -> Board {
    Board {
        inner_corners: [8, 5],
        square_m: 0.040,
        outline_m: Some([-0.070, -0.0685, 0.350, 0.2285]),
    }
}

/// A simulated recording with its truth.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The true extrinsic.
    pub camera_from_lidar: Isometry3<f64>,
    /// The true board poses, one per observation.
    pub camera_from_board: Vec<Isometry3<f64>>,
    /// What the detector would publish.
    pub observations: Vec<Observation>,
}

/// Why a scene could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SynthError {
    /// No valid hold was found in many draws (the configuration asks for the impossible).
    #[error(
        "no valid board hold in {attempts} draws (board outside the image or the LiDAR's view)"
    )]
    NoValidPose {
        /// Draws made.
        attempts: usize,
    },
    /// The PnP failed on a simulated hold.
    #[error("PnP on a simulated hold: {0}")]
    Pnp(#[from] PnpError),
}

/// The PnP needs a positive pixel σ for its covariance; noise-free scenes use this.
const MIN_PNP_SIGMA_PX: f64 = 1e-9;

/// Draws before giving up on one hold.
const MAX_POSE_DRAWS: usize = 2000;
/// Corners must project at least this far inside the image, pixels.
const IMAGE_MARGIN_PX: f64 = 10.0;

/// A seeded random number source with the two distributions the scenes need.
#[derive(Debug, Clone)]
pub struct SynthRng(ChaCha8Rng);

impl SynthRng {
    /// Seeded generator.
    pub fn new(seed: u64) -> Self {
        SynthRng(ChaCha8Rng::seed_from_u64(seed))
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// A plausible extrinsic: the LiDAR (x forward, y left, z up) ~12 cm above the camera, with a few
/// degrees of mounting error.
pub fn random_extrinsic(rng: &mut SynthRng) -> Isometry3<f64> {
    let base = Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0,
    ));
    let jitter = 3_f64.to_radians();
    let err = Rotation3::new(Vector3::new(
        rng.range(-jitter, jitter),
        rng.range(-jitter, jitter),
        rng.range(-jitter, jitter),
    ));
    let t = Vector3::new(
        rng.range(-0.05, 0.05),
        rng.range(-0.15, -0.09),
        rng.range(0.0, 0.08),
    );
    Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&(err * base)),
    )
}

/// A board pose drawn from the configuration (not yet checked for visibility).
fn draw_board_pose(cfg: &SceneConfig, rng: &mut SynthRng) -> Isometry3<f64> {
    let dist = rng.range(cfg.distance_m[0], cfg.distance_m[1]);
    let ah = rng.range(-cfg.max_offaxis_rad[0], cfg.max_offaxis_rad[0]);
    let av = rng.range(-cfg.max_offaxis_rad[1], cfg.max_offaxis_rad[1]);
    let centre = Vector3::new(ah.tan(), av.tan(), 1.0).normalize() * dist;
    let tx = rng.range(
        -cfg.max_tilt_about_board_x_rad,
        cfg.max_tilt_about_board_x_rad,
    );
    let ty = rng.range(
        -cfg.max_tilt_about_board_y_rad,
        cfg.max_tilt_about_board_y_rad,
    );
    let roll = rng.range(-cfg.max_roll_rad, cfg.max_roll_rad);
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), ty)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tx);
    let [x0, y0, x1, y1] = cfg.board.outline();
    let centre_in_board = Vector3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0) * cfg.print_scale;
    Isometry3::from_parts(Translation3::from(centre - rot * centre_in_board), rot)
}

/// A beam on the board: origin, direction, noise-free range, and whether it is a border return
/// (a neighbour on the scan grid, the next column or the next beam up or down, misses the board,
/// as the extractor marks its edge pixels).
type CastBeam = (Vector3<f64>, Vector3<f64>, f64, bool);

/// Ray-casts the beams onto the physical board (outline scaled by `print_scale`, grown by
/// `edge_inflation_m`), noise-free ranges.
fn cast_beams(
    cfg: &SceneConfig,
    camera_from_lidar: &Isometry3<f64>,
    camera_from_board: &Isometry3<f64>,
) -> Vec<CastBeam> {
    let lidar_from_board = camera_from_lidar.inverse() * camera_from_board;
    let n = lidar_from_board.rotation * Vector3::z();
    let d = n.dot(&lidar_from_board.translation.vector);
    let outline = cfg.board.outline().map(|v| v * cfg.print_scale);
    let grown = {
        let g = cfg.edge_inflation_m;
        [
            outline[0] - g,
            outline[1] - g,
            outline[2] + g,
            outline[3] + g,
        ]
    };
    let corners_in_lidar = [
        (outline[0], outline[1]),
        (outline[2], outline[1]),
        (outline[2], outline[3]),
        (outline[0], outline[3]),
    ]
    .map(|(x, y)| lidar_from_board * Point3::new(x, y, 0.0));
    // Angular bounding box of the sheet, so only nearby beams are cast.
    let az: Vec<f64> = corners_in_lidar.iter().map(|p| p.y.atan2(p.x)).collect();
    let el: Vec<f64> = corners_in_lidar
        .iter()
        .map(|p| p.z.atan2(p.x.hypot(p.y)))
        .collect();
    let pad = 2_f64.to_radians();
    let (az0, az1) = (
        az.iter().copied().fold(f64::INFINITY, f64::min) - pad,
        az.iter().copied().fold(f64::NEG_INFINITY, f64::max) + pad,
    );
    let (el0, el1) = (
        el.iter().copied().fold(f64::INFINITY, f64::min) - pad,
        el.iter().copied().fold(f64::NEG_INFINITY, f64::max) + pad,
    );
    let board_from_lidar = lidar_from_board.inverse();
    let cast = |col: usize, alt: f64| -> Option<(Vector3<f64>, Vector3<f64>, f64)> {
        let a = cfg.beams.azimuth(col);
        if a < az0 || a > az1 || alt < el0 || alt > el1 {
            return None;
        }
        let (o, b) = cfg.beams.beam(alt, a);
        let c = n.dot(&b);
        if c.abs() < super::model::MIN_BEAM_INCIDENCE_COS {
            return None;
        }
        let rho = (d - n.dot(&o)) / c;
        if rho <= 0.0 {
            return None;
        }
        let hit = board_from_lidar * Point3::from(o + b * rho);
        super::model::inside_outline(&hit, &grown, 0.0).then_some((o, b, rho))
    };
    let columns = cfg.beams.columns;
    let alts = &cfg.beams.altitudes_rad;
    let mut out = Vec::new();
    for col in 0..columns {
        let a = cfg.beams.azimuth(col);
        if a < az0 || a > az1 {
            continue;
        }
        for (k, &alt) in alts.iter().enumerate() {
            let Some((o, b, rho)) = cast(col, alt) else {
                continue;
            };
            // Scan-line neighbours wrap around the revolution; beyond the first and last beam
            // there is no neighbour (the field of view cuts the board: no border seen).
            let misses = |c: usize, kk: Option<usize>| {
                kk.and_then(|kk| alts.get(kk))
                    .is_some_and(|&a2| cast(c, a2).is_none())
            };
            let edge = misses((col + 1) % columns, Some(k))
                || misses((col + columns - 1) % columns, Some(k))
                || misses(col, k.checked_sub(1))
                || misses(col, Some(k + 1));
            out.push((o, b, rho, edge));
        }
    }
    out
}

/// The pose the LiDAR sees a board at (see [`SceneConfig::lidar_pose_jitter`]); draws nothing
/// without jitter, so that scenes without it stay the same per seed.
fn jittered(cfg: &SceneConfig, pose: &Isometry3<f64>, rng: &mut SynthRng) -> Isometry3<f64> {
    let [tilt, offset] = cfg.lidar_pose_jitter;
    if tilt == 0.0 && offset == 0.0 {
        return *pose;
    }
    let [x0, y0, x1, y1] = cfg.board.outline();
    let centre = Vector3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0);
    let rotation = nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(
        rng.normal() * tilt,
        rng.normal() * tilt,
        0.0,
    ));
    // About the centre, then along the board normal (board z).
    let motion = Isometry3::from_parts(
        nalgebra::Translation3::from(
            centre - rotation * centre + Vector3::z() * (rng.normal() * offset),
        ),
        rotation,
    );
    pose * motion
}

/// Simulates one recording.
pub fn simulate(
    cfg: &SceneConfig,
    camera: &dyn Projection,
    camera_from_lidar: &Isometry3<f64>,
    rng: &mut SynthRng,
) -> Result<Scene, SynthError> {
    let mut truths = Vec::new();
    let mut observations = Vec::new();
    let [w, h] = camera.image_size();
    let [nc, nr] = cfg.board.inner_corners;
    for hold in 0..cfg.poses {
        let mut made = None;
        for _ in 0..MAX_POSE_DRAWS {
            let pose = draw_board_pose(cfg, rng);
            // Physical corners sit at print_scale × the nominal positions.
            let mut pixels = Vec::with_capacity(nc * nr);
            let mut visible = true;
            for r in 0..nr {
                for c in 0..nc {
                    let p = pose * (cfg.board.corner(c, r) * cfg.print_scale);
                    match camera.project(&p.coords) {
                        Some(uv)
                            if uv.x >= IMAGE_MARGIN_PX
                                && uv.y >= IMAGE_MARGIN_PX
                                && uv.x <= f64::from(w) - 1.0 - IMAGE_MARGIN_PX
                                && uv.y <= f64::from(h) - 1.0 - IMAGE_MARGIN_PX =>
                        {
                            pixels.push(([c as u32, r as u32], uv));
                        }
                        _ => visible = false,
                    }
                }
            }
            if !visible {
                continue;
            }
            let lidar_pose = jittered(cfg, &pose, rng);
            let beams = cast_beams(cfg, camera_from_lidar, &lidar_pose);
            if beams.len() < cfg.min_points {
                continue;
            }
            made = Some((pose, pixels, beams));
            break;
        }
        let (pose, pixels, beams) = made.ok_or(SynthError::NoValidPose {
            attempts: MAX_POSE_DRAWS,
        })?;
        let corners: Vec<Corner> = pixels
            .into_iter()
            .map(|(index, uv)| Corner {
                index,
                pixel: uv + Vector2::new(rng.normal(), rng.normal()) * cfg.sigma_px,
            })
            .collect();
        let mut lidar_points = Vec::with_capacity(beams.len());
        let mut lidar_edge_points = Vec::new();
        let mut inliers = Vec::with_capacity(beams.len());
        for (o, b, rho, edge) in beams {
            let mut range = rho + cfg.range_bias_m + rng.normal() * cfg.sigma_range_m;
            let outlier = rng.uniform() < cfg.outlier_fraction;
            if outlier {
                range = rho + rng.range(0.2, 1.0);
            }
            let p = LidarPoint {
                p_in_lidar: o + b * range,
                beam_origin_in_lidar: o,
                beam_direction_in_lidar: b,
                range_m: range,
            };
            lidar_points.push(p);
            if !outlier {
                inliers.push(p);
                if edge {
                    lidar_edge_points.push(p);
                }
            }
        }
        // The detector's PnP (homography, IPPE, LM through the lens model) on the nominal board:
        // it cannot know the print scale.
        let board_points: Vec<Point3<f64>> = corners
            .iter()
            .map(|c| cfg.board.corner(c.index[0] as usize, c.index[1] as usize))
            .collect();
        let pixels: Vec<Vector2<f64>> = corners.iter().map(|c| c.pixel).collect();
        let fit = estimate_board_pose(
            camera,
            &board_points,
            &pixels,
            PixelNoise::SigmaPx(cfg.sigma_px.max(MIN_PNP_SIGMA_PX)),
        )?;
        let (camera_from_board, camera_from_board_covariance) =
            (fit.camera_from_board, fit.covariance);
        let lidar_plane =
            // The extractor's plane is robust (RANSAC, then refinement on its inliers); the
            // solver still gets every return, outliers included.
            fit_lidar_plane(&inliers, cfg.sigma_range_m).ok_or(SynthError::NoValidPose {
                attempts: MAX_POSE_DRAWS,
            })?;
        observations.push(Observation {
            host_time_ns: 1_700_000_000_000_000_000 + hold as u64 * 2_000_000_000,
            corners,
            sigma_px: cfg.sigma_px,
            camera_from_board,
            camera_from_board_covariance,
            lidar_points,
            lidar_edge_points,
            lidar_plane,
            sigma_range_m: cfg.sigma_range_m,
            // One frame and one scan per hold, the board exactly still: nothing to scatter.
            camera_scatter: Default::default(),
            lidar_scatter: Default::default(),
        });
        truths.push(pose);
    }
    Ok(Scene {
        camera_from_lidar: *camera_from_lidar,
        camera_from_board: truths,
        observations,
    })
}
