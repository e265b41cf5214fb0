//! A LiDAR scene simulator for testing the extractor: an Ouster beam model (real beam angles from a
//! metadata file), analytic ray casting of a calibration scene, range noise along the beam,
//! reflectivity that differs between black and white squares, dropouts, and per-column time so a
//! moving board is seen where it is when each column fires. Seeded and deterministic.

pub mod raycast;
pub mod scene;

use crate::board::Board;
use crate::lidar::plane::SplitMix64;
use crate::lidar::scan::Scan;
use nalgebra::{Isometry3, Vector3};
pub use scene::{BoardMotion, Scene, SceneSpec, Surface};

/// Why a beam model could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BeamModelError {
    /// The metadata is not JSON.
    #[error("metadata {origin}: not JSON: {message}")]
    Json {
        /// The file.
        origin: String,
        /// The parser's message.
        message: String,
    },
    /// A field is missing or has the wrong shape.
    #[error("metadata {origin}: field `{field}`: {expected}")]
    Field {
        /// The file.
        origin: String,
        /// The field.
        field: &'static str,
        /// What was expected.
        expected: String,
    },
}

/// The Ouster beam geometry: where each pixel's beam starts and points.
///
/// This is the simulator's own copy of the SDK's `make_xyz_lut` (ouster-sdk
/// `ouster_client/src/lidar_scan.cpp`); the driver crate has the authoritative one, and the
/// simulator only needs [`BeamModel::lut`] from it.
#[derive(Debug, Clone)]
pub struct BeamModel {
    /// Columns per scan.
    pub width: usize,
    /// Beam altitude angles, degrees, row 0 first.
    pub altitude_deg: Vec<f64>,
    /// Beam azimuth offsets, degrees.
    pub azimuth_deg: Vec<f64>,
    /// Distance from the lidar origin to the beam origin, millimetres.
    pub origin_to_beam_mm: f64,
    /// `lidar_to_sensor_transform`, with translation in millimetres as the metadata gives it.
    pub sensor_from_lidar_mm: Isometry3<f64>,
    /// Destaggering shift per row, columns: measurement column `v` of row `u` lands in destaggered
    /// column `(v + shift[u]) mod W` (the SDK's `destagger`).
    pub pixel_shift_by_row: Vec<i64>,
}

fn find_key<'a>(v: &'a serde_json::Value, key: &str) -> Option<&'a serde_json::Value> {
    match v {
        serde_json::Value::Object(m) => m
            .get(key)
            .or_else(|| m.values().find_map(|x| find_key(x, key))),
        _ => None,
    }
}

impl BeamModel {
    /// Reads the beam geometry from an Ouster metadata JSON (flat or nested layout); `origin` names
    /// the file in errors. `lidar_origin_to_beam_origin_mm` absent (firmware 1.x) is taken as 0.
    pub fn from_metadata_json(text: &str, origin: &str) -> Result<Self, BeamModelError> {
        let v: serde_json::Value =
            serde_json::from_str(text).map_err(|e| BeamModelError::Json {
                origin: origin.to_string(),
                message: e.to_string(),
            })?;
        let field = |field: &'static str, expected: &str| BeamModelError::Field {
            origin: origin.to_string(),
            field,
            expected: expected.to_string(),
        };
        let numbers = |key: &'static str| -> Result<Vec<f64>, BeamModelError> {
            find_key(&v, key)
                .and_then(|a| a.as_array())
                .and_then(|a| a.iter().map(|x| x.as_f64()).collect::<Option<Vec<f64>>>())
                .ok_or_else(|| field(key, "an array of numbers"))
        };
        let altitude_deg = numbers("beam_altitude_angles")?;
        let azimuth_deg = numbers("beam_azimuth_angles")?;
        if altitude_deg.is_empty() || altitude_deg.len() != azimuth_deg.len() {
            return Err(field(
                "beam_azimuth_angles",
                "as many entries as beam_altitude_angles (at least one)",
            ));
        }
        let origin_to_beam_mm = match find_key(&v, "lidar_origin_to_beam_origin_mm") {
            None => 0.0,
            Some(x) => x
                .as_f64()
                .ok_or_else(|| field("lidar_origin_to_beam_origin_mm", "a number"))?,
        };
        let width = match find_key(&v, "lidar_mode").and_then(|m| m.as_str()) {
            None => 1024,
            Some(mode) => mode
                .split('x')
                .next()
                .and_then(|w| w.parse::<usize>().ok())
                .filter(|w| *w > 0)
                .ok_or_else(|| field("lidar_mode", "\"<columns>x<rate>\", e.g. \"1024x10\""))?,
        };
        let sensor_from_lidar_mm = match find_key(&v, "lidar_to_sensor_transform") {
            None => Isometry3::identity(),
            Some(t) => {
                let m: Vec<f64> = t
                    .as_array()
                    .and_then(|a| a.iter().map(|x| x.as_f64()).collect::<Option<Vec<f64>>>())
                    .filter(|m| m.len() == 16)
                    .ok_or_else(|| {
                        field("lidar_to_sensor_transform", "16 numbers, row-major 4×4")
                    })?;
                let rows: Vec<[f64; 4]> = m
                    .chunks_exact(4)
                    .filter_map(|c| <[f64; 4]>::try_from(c).ok())
                    .collect();
                crate::geometry::isometry_from_rows(&rows).ok_or_else(|| {
                    field(
                        "lidar_to_sensor_transform",
                        "a rigid transform (rotation block)",
                    )
                })?
            }
        };
        let pixel_shift_by_row = match find_key(&v, "pixel_shift_by_row") {
            Some(ps) => ps
                .as_array()
                .and_then(|a| a.iter().map(|x| x.as_i64()).collect::<Option<Vec<i64>>>())
                .filter(|a| a.len() == altitude_deg.len())
                .ok_or_else(|| field("pixel_shift_by_row", "one integer per beam"))?,
            None => shifts_from_azimuths(&azimuth_deg, width),
        };
        Ok(BeamModel {
            width,
            altitude_deg,
            azimuth_deg,
            origin_to_beam_mm,
            sensor_from_lidar_mm,
            pixel_shift_by_row,
        })
    }

    /// A uniform model (for benchmarks without a metadata file): `height` beams spread over
    /// `fov_deg` symmetric about the horizon, no azimuth offsets, no beam origin offset.
    pub fn uniform(height: usize, width: usize, fov_deg: f64) -> Self {
        let step = if height > 1 {
            fov_deg / (height - 1) as f64
        } else {
            0.0
        };
        BeamModel {
            width,
            altitude_deg: (0..height)
                .map(|i| fov_deg / 2.0 - step * i as f64)
                .collect(),
            azimuth_deg: vec![0.0; height],
            origin_to_beam_mm: 0.0,
            sensor_from_lidar_mm: Isometry3::identity(),
            pixel_shift_by_row: vec![0; height],
        }
    }

    /// Destaggered column of measurement column `v` in row `row`.
    pub fn destaggered_column(&self, row: usize, v: usize) -> usize {
        let w = self.width as i64;
        let shift = self.pixel_shift_by_row.get(row).copied().unwrap_or(0);
        (v as i64 + shift).rem_euclid(w) as usize
    }

    /// [`BeamModel::lut`] rearranged into the destaggered layout (the layout of
    /// [`crate::lidar::ScanView`]).
    pub fn destaggered_lut(&self) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let (d, o) = self.lut();
        let w = self.width;
        let mut dd = vec![[0f32; 3]; d.len()];
        let mut oo = vec![[0f32; 3]; o.len()];
        for row in 0..self.height() {
            for v in 0..w {
                let c = self.destaggered_column(row, v);
                if let (Some(src_d), Some(src_o), Some(dst_d), Some(dst_o)) = (
                    d.get(row * w + v),
                    o.get(row * w + v),
                    dd.get_mut(row * w + c),
                    oo.get_mut(row * w + c),
                ) {
                    *dst_d = *src_d;
                    *dst_o = *src_o;
                }
            }
        }
        (dd, oo)
    }

    /// Beams (rows).
    pub fn height(&self) -> usize {
        self.altitude_deg.len()
    }

    /// Per-pixel unit direction and beam origin (metres) in the sensor frame, row-major, in the
    /// staggered (measurement) layout the LUT is defined in: the SDK's `make_xyz_lut` with `range_unit` = 1 mm folded into metres.
    ///
    /// θ_e = 2π·(1 − c/W), θ_a = −azimuth, φ = altitude;
    /// dir = (cos(θ_e+θ_a)·cos φ, sin(θ_e+θ_a)·cos φ, sin φ);
    /// offset = n·(cos θ_e − dir_x, sin θ_e − dir_y, −dir_z) (mm); then both through
    /// `lidar_to_sensor_transform` (rotation for dir; rotation and mm translation for offset);
    /// offset · 0.001 m.
    pub fn lut(&self) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let w = self.width;
        let h = self.height();
        let mut dirs = Vec::with_capacity(w * h);
        let mut offsets = Vec::with_capacity(w * h);
        let rot = self.sensor_from_lidar_mm.rotation;
        let t_mm = self.sensor_from_lidar_mm.translation.vector;
        for (alt, az) in self.altitude_deg.iter().zip(&self.azimuth_deg) {
            let phi = alt.to_radians();
            let theta_a = -az.to_radians();
            for c in 0..w {
                let theta_e = std::f64::consts::TAU * (1.0 - c as f64 / w as f64);
                let d = Vector3::new(
                    (theta_e + theta_a).cos() * phi.cos(),
                    (theta_e + theta_a).sin() * phi.cos(),
                    phi.sin(),
                );
                let off = Vector3::new(theta_e.cos() - d.x, theta_e.sin() - d.y, -d.z)
                    * self.origin_to_beam_mm;
                let d = rot * d;
                let off = (rot * off + t_mm) * 0.001;
                dirs.push([d.x as f32, d.y as f32, d.z as f32]);
                offsets.push([off.x as f32, off.y as f32, off.z as f32]);
            }
        }
        (dirs, offsets)
    }
}

/// The SDK's shifts for firmware that does not store them: the azimuth offset in columns, made
/// non-negative.
fn shifts_from_azimuths(azimuth_deg: &[f64], width: usize) -> Vec<i64> {
    let raw: Vec<i64> = azimuth_deg
        .iter()
        .map(|a| (a * width as f64 / 360.0).round() as i64)
        .collect();
    let min = raw.iter().copied().min().unwrap_or(0);
    raw.iter().map(|r| r - min).collect()
}

/// Sensor effects of a simulated scan.
#[derive(Debug, Clone)]
pub struct SensorSpec {
    /// Range noise along the beam, 1σ, metres.
    pub range_sigma_m: f64,
    /// Probability that any return is lost.
    pub dropout: f64,
    /// Extra loss probability on black squares (weak returns).
    pub black_dropout: f64,
    /// Returns beyond this are lost, metres.
    pub max_range_m: f64,
    /// Returns closer than this are lost (the sensor's blind zone), metres.
    pub min_range_m: f64,
    /// Scan period, seconds (0.1 at 10 Hz).
    pub period_s: f64,
    /// Time of column 0, ns.
    pub start_ns: u64,
    /// Only columns in `[start, end)` are cast (an azimuth window; others have no return). `None`
    /// casts all.
    pub columns: Option<(usize, usize)>,
    /// The board's squares look alike to the LiDAR (a print whose black ink is transparent in the
    /// near infrared, as dye inks are): every square returns like a white one.
    pub uniform_board: bool,
}

impl Default for SensorSpec {
    fn default() -> Self {
        SensorSpec {
            range_sigma_m: 0.01,
            dropout: 0.01,
            black_dropout: 0.02,
            max_range_m: 100.0,
            min_range_m: 0.3,
            period_s: 0.1,
            start_ns: 1_700_000_000_000_000_000,
            columns: None,
            uniform_board: false,
        }
    }
}

/// A simulated scan and what is true about it.
#[derive(Debug, Clone)]
pub struct SimScan {
    /// The scan.
    pub scan: Scan,
    /// What each pixel hit (`Surface as u8`).
    pub surface: Vec<Surface>,
    /// The board's pose at the middle of the columns that hit it (`None` without a board or when
    /// no column hit it).
    pub board_in_sensor: Option<Isometry3<f64>>,
    /// Number of pixels (returns) on the board.
    pub board_returns: usize,
    /// Number of distinct beams (rows) with at least one return on the board.
    pub board_beams: usize,
    /// Range noise used, metres.
    pub range_sigma_m: f64,
}

/// Reflectivity of the board's white squares, black squares and everything else (0–255 scale).
const WHITE_REFLECTIVITY: f64 = 180.0;
const BLACK_REFLECTIVITY: f64 = 12.0;

/// Renders one scan of `scene` with the beams of `beams` and the sensor effects of `sensor`.
pub fn render(
    scene: &Scene,
    board: &Board,
    beams: &BeamModel,
    sensor: &SensorSpec,
    rng: &mut SplitMix64,
) -> SimScan {
    let (w, h) = (beams.width, beams.height());
    let (dirs, offsets) = beams.lut();
    let n = w * h;
    let mut range_m = vec![0f32; n];
    let mut xyz_m = vec![[0f32; 3]; n];
    let mut refl = vec![0u16; n];
    let mut surface = vec![Surface::Nothing; n];
    let dt_col = sensor.period_s / w as f64;
    let column_time_ns: Vec<u64> = (0..w)
        .map(|c| sensor.start_ns + (c as f64 * dt_col * 1e9) as u64)
        .collect();
    let (c0, c1) = sensor.columns.unwrap_or((0, w));
    let mut rows_hit = vec![false; h];
    let mut board_returns = 0usize;
    let mut hit_cols: (usize, usize) = (usize::MAX, 0);
    let s = board.square_m;
    // Measurement column v fires all beams at once at its time; each pixel is stored where the
    // destaggered image has it.
    for v in c0.min(w)..c1.min(w) {
        let board_now = scene.board_at(v as f64 * dt_col);
        for (r, row_hit) in rows_hit.iter_mut().enumerate() {
            let (Some(d), Some(o)) = (dirs.get(r * w + v), offsets.get(r * w + v)) else {
                continue;
            };
            let i = r * w + beams.destaggered_column(r, v);
            let u = Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64);
            let o = Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64);
            let Some((t, surf, uv)) = scene.cast(&o, &u, board_now.as_ref()) else {
                continue;
            };
            let (base, extra_loss) = match (surf, uv) {
                (Surface::Board, Some((x, y))) => {
                    let i = ((x + s) / s).floor() as i64;
                    let j = ((y + s) / s).floor() as i64;
                    if Board::square_is_black(i, j) && !sensor.uniform_board {
                        (BLACK_REFLECTIVITY, sensor.black_dropout)
                    } else {
                        (WHITE_REFLECTIVITY, 0.0)
                    }
                }
                (Surface::Person, _) => (40.0, 0.0),
                (Surface::Ground, _) => (25.0, 0.0),
                (Surface::Wall, _) => (70.0, 0.0),
                (Surface::Clutter, _) => (100.0, 0.0),
                _ => (50.0, 0.0),
            };
            let lost = rng.uniform() < sensor.dropout + extra_loss;
            let noisy = t + sensor.range_sigma_m * rng.normal();
            if lost || t > sensor.max_range_m || noisy < sensor.min_range_m {
                continue;
            }
            let p = o + u * noisy;
            if let (Some(rr), Some(xx), Some(ff), Some(ss)) = (
                range_m.get_mut(i),
                xyz_m.get_mut(i),
                refl.get_mut(i),
                surface.get_mut(i),
            ) {
                *rr = noisy as f32;
                *xx = [p.x as f32, p.y as f32, p.z as f32];
                *ff = (base * (1.0 + 0.1 * rng.normal())).clamp(1.0, 255.0) as u16;
                *ss = surf;
            }
            if surf == Surface::Board {
                *row_hit = true;
                board_returns += 1;
                hit_cols = (hit_cols.0.min(v), hit_cols.1.max(v));
            }
        }
    }
    let (dirs, offsets) = beams.destaggered_lut();
    let board_in_sensor = (board_returns > 0)
        .then(|| scene.board_at(0.5 * (hit_cols.0 + hit_cols.1) as f64 * dt_col))
        .flatten();
    SimScan {
        scan: Scan {
            height: h,
            width: w,
            range_m,
            xyz_m,
            beam_dir: dirs,
            beam_origin_m: offsets,
            reflectivity: Some(refl),
            column_time_ns,
        },
        surface,
        board_in_sensor,
        board_returns,
        board_beams: rows_hit.iter().filter(|&&b| b).count(),
        range_sigma_m: sensor.range_sigma_m,
    }
}

/// The A3 board of DESIGN.md (420 × 297 mm, 9 × 6 squares of 40 mm).
pub fn a3_board() -> Board {
    Board {
        inner_corners: [8, 5],
        square_m: 0.040,
        outline_m: Some([-0.070, -0.0685, 0.350, 0.2285]),
    }
}

/// An A4 board (297 × 210 mm, 7 × 5 squares of 30 mm, centred margins).
pub fn a4_board() -> Board {
    Board {
        inner_corners: [6, 4],
        square_m: 0.030,
        outline_m: Some([-0.0435, -0.03, 0.2535, 0.18]),
    }
}
