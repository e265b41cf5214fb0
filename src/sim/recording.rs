//! A whole synthetic recording with exact truth, written through the real drivers' writers.
//!
//! The scene is the LiDAR simulator's ([`crate::lidar::sim`]: ground, walls, boxes, a person holding
//! the board); the board is held still at N poses (hand tremor) and moved between them at constant
//! velocity. Every LiDAR column sees the board where it is at that column's time; every camera frame
//! is rendered through the lens at its capture time ([`crate::sim::render`]). The LiDAR packets go
//! through `ouster::scan::encode_scan` and the pcap writer (IPv4 fragments at a 1500-byte MTU), the
//! metadata is a real sensor's file with the profile set, frames are 8-bit grey PNGs.
//!
//! Clocks: host time starts at 2026-01-01T00:00:00Z plus a seed-derived jitter; the LiDAR's clock is
//! `sensor = boot_ns + (host − host_start)·(1 + drift_ppm·1e-6)`, which the column timestamps carry;
//! a packet's pcap time is the host time of its last column plus a small network delay.
//!
//! Size: a 64-beam 1024-column RNG19 scan is ~0.8 MB of pcap over the whole rotation, a noisy
//! 1280 × 800 PNG ~0.4 MB. By default the sensor sends only a column window around the board's
//! side ([`Settings::lidar_half_window_deg`]), LiDAR scans are written only inside the central
//! [`Settings::lidar_window_s`] seconds of each hold plus one scan in the middle of each move, and
//! camera frames at [`Settings::fps`] inside the central [`Settings::camera_window_s`] of each
//! hold and at [`Settings::move_fps`] elsewhere; the truth file records the choices.
//!
//! Deterministic: every random choice comes from `seed` (byte-identical output per seed).

use crate::board::Board;
use crate::camera::Projection;
use crate::camera::lens::CameraModel;
use crate::lidar::plane::SplitMix64;
use crate::lidar::sim::{BeamModel, BoardMotion, Scene, SceneSpec, SensorSpec, Surface};
use crate::sim::render;
use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use std::io::Write;
use std::path::{Path, PathBuf};

/// 2026-01-01T00:00:00Z, ns since the unix epoch: where the host clock of every recording starts.
pub const HOST_EPOCH_NS: u64 = 1_767_225_600_000_000_000;
/// Scan period at 10 Hz, ns.
const SCAN_PERIOD_NS: u64 = 100_000_000;
/// Duration of a move between holds, s.
const MOVE_S: f64 = 1.0;
/// Hold durations are drawn in this interval, s (rounded to whole scans): longer than the
/// default camera window, short enough that the slow frames around it stay few.
const HOLD_S: (f64, f64) = (1.2, 2.0);
/// Network delay of a packet after its last column fired: drawn in this interval, ns.
const PACKET_DELAY_NS: (f64, f64) = (150_000.0, 900_000.0);
/// A board pose is accepted when every outline corner projects at least this far inside the image.
const VISIBLE_MARGIN_PX: f64 = 20.0;
/// Tries at drawing a visible board pose before giving up.
const MAX_POSE_TRIES: usize = 2000;
/// Tremor amplitude of the hand-held board, m (the default of [`Settings::tremor_m`]).
pub const TREMOR_M: f64 = 0.001;
/// Tremor frequency, Hz (the LiDAR scene simulator's, so that both sensors see one tremor).
pub const TREMOR_HZ: f64 = crate::lidar::sim::scene::TREMOR_HZ;

/// The LiDAR UDP profile to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    /// RNG19_RFL8_SIG16_NIR16 (single return).
    Rng19,
    /// LEGACY.
    Legacy,
}

impl Profile {
    /// The metadata's `udp_profile_lidar` name.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Rng19 => "RNG19_RFL8_SIG16_NIR16",
            Profile::Legacy => "LEGACY",
        }
    }
}

/// The lens model of the simulated camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LensKind {
    /// ROS `plumb_bob` with mild barrel distortion.
    Pinhole,
    /// ROS `equidistant` (OpenCV fisheye).
    Fisheye,
}

/// What to simulate.
#[derive(Debug, Clone)]
pub struct Settings {
    /// Seed of every random choice.
    pub seed: u64,
    /// Number of holds (still board poses).
    pub holds: usize,
    /// Profile of the LiDAR packets.
    pub profile: Profile,
    /// All boards nearly parallel (a degenerate set: rotation about the normal unobservable).
    pub degenerate: bool,
    /// Camera lens.
    pub lens: LensKind,
    /// Camera frame rate inside each hold's camera window, Hz.
    pub fps: f64,
    /// Camera frame rate elsewhere (moves and the rest of each hold), Hz.
    pub move_fps: f64,
    /// Camera frames are written at [`Settings::fps`] in this central window of each hold, s;
    /// `None`: at `fps` over every whole hold.
    pub camera_window_s: Option<f64>,
    /// Image size, pixels.
    pub size: [u32; 2],
    /// A person holds the board.
    pub person: bool,
    /// Walls and boxes (the ground is always there).
    pub clutter: bool,
    /// A box whose face towards the LiDAR is the board's size stands free in its view beside
    /// where the board is held, the whole recording: one scan cannot tell it from the board.
    pub decoy: bool,
    /// LiDAR scans are written in this central window of each hold, s (plus one per move); `None`
    /// writes every scan.
    pub lidar_window_s: Option<f64>,
    /// The sensor's column window: every beam covers the azimuths within this many degrees of
    /// straight ahead (sensor +x) on either side. The measurement columns within it widened by
    /// the sensor's largest stagger (`pixel_shift_by_row`, which a beam's azimuth offset moves
    /// its returns by) are sent, as a sensor configured with an `azimuth_window` does; `None`
    /// sends the whole rotation.
    pub lidar_half_window_deg: Option<f64>,
    /// Range noise, 1σ, m.
    pub range_sigma_m: f64,
    /// Probability that a return is lost.
    pub dropout: f64,
    /// Image noise, 1σ, grey levels.
    pub image_noise: f64,
    /// Defocus blur, σ in pixels.
    pub defocus_px: f64,
    /// Keep the decoded-equivalent LiDAR truth per written scan in memory (for tests).
    pub keep_scan_truth: bool,
    /// Amplitude of the hand tremor during holds (a translation per axis at [`TREMOR_HZ`]
    /// Hz), m; 0 holds the board perfectly still.
    pub tremor_m: f64,
    /// The tremor's time course (its size is [`Settings::tremor_m`]); the default is one
    /// sinusoid at [`TREMOR_HZ`], the recording every test and the demo use.
    pub tremor_model: TremorModel,
}

/// How the hand tremor moves the board during a hold: a translation per LiDAR axis, drawn
/// independently per hold and axis, added to the hold's pose at every camera frame and every
/// LiDAR column.
#[derive(Debug, Clone, PartialEq)]
pub enum TremorModel {
    /// A sum of sinusoids at these frequencies, Hz, each of amplitude `tremor_m/√n` (the one
    /// sinusoid's variance split equally) with its own random phase per hold and axis. One at
    /// [`TREMOR_HZ`] is the default and renders exactly as before this option existed.
    Sines(Vec<f64>),
    /// A random walk from the hold's start (Brownian, on a 1 ms grid): its 1σ after one second
    /// is `tremor_m`. A drift, not a tremor: the samples of a hold follow one slow path.
    RandomWalk,
}

impl Default for TremorModel {
    fn default() -> Self {
        TremorModel::Sines(vec![TREMOR_HZ])
    }
}

impl TremorModel {
    /// Whether this is the default sinusoid (rendered by the LiDAR scene itself, per column).
    fn is_default(&self) -> bool {
        matches!(self, TremorModel::Sines(hz) if hz.as_slice() == [TREMOR_HZ])
    }
}

fn tremor_is_default(t: &TremorPaths) -> bool {
    matches!(t, TremorPaths::Default { .. })
}

/// Grid step of a random-walk tremor, s.
const WALK_STEP_S: f64 = 1e-3;

/// The tremor of every hold, drawn once: what `board_at` adds during a hold.
#[derive(Debug, Clone)]
enum TremorPaths {
    /// The default sinusoid (the scene renders it itself from the phases).
    Default { phase: Vec<[f64; 3]>, m: f64 },
    /// Sinusoids: per hold, per frequency, the phases per axis.
    Sines {
        hz: Vec<f64>,
        phase: Vec<Vec<[f64; 3]>>,
        amplitude_m: f64,
    },
    /// Per hold, the walk's positions on the [`WALK_STEP_S`] grid.
    Walk(Vec<Vec<Vector3<f64>>>),
}

impl TremorPaths {
    fn draw(
        settings: &Settings,
        phase: &[[f64; 3]],
        hold_durations_s: &[f64],
    ) -> Result<TremorPaths, RecordingError> {
        if settings.tremor_model.is_default() {
            return Ok(TremorPaths::Default {
                phase: phase.to_vec(),
                m: settings.tremor_m,
            });
        }
        // Its own generator: the default recording's draws stay as they were.
        let mut rng = SplitMix64(settings.seed ^ 0x7e3a_0b5e);
        match &settings.tremor_model {
            TremorModel::Sines(hz) => {
                if hz.is_empty() || hz.iter().any(|f| !(f.is_finite() && *f > 0.0)) {
                    return Err(RecordingError::Setting {
                        field: "tremor_model",
                        expected: "one or more positive, finite frequencies in Hz",
                    });
                }
                let phase = hold_durations_s
                    .iter()
                    .map(|_| {
                        hz.iter()
                            .map(|_| {
                                [
                                    rng.uniform() * std::f64::consts::TAU,
                                    rng.uniform() * std::f64::consts::TAU,
                                    rng.uniform() * std::f64::consts::TAU,
                                ]
                            })
                            .collect()
                    })
                    .collect();
                Ok(TremorPaths::Sines {
                    hz: hz.clone(),
                    phase,
                    amplitude_m: settings.tremor_m / (hz.len() as f64).sqrt(),
                })
            }
            TremorModel::RandomWalk => {
                let step = settings.tremor_m * WALK_STEP_S.sqrt();
                Ok(TremorPaths::Walk(
                    hold_durations_s
                        .iter()
                        .map(|d| {
                            let n = (d / WALK_STEP_S).ceil() as usize + 2;
                            let mut x = Vector3::zeros();
                            let mut path = Vec::with_capacity(n);
                            for _ in 0..n {
                                path.push(x);
                                x += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * step;
                            }
                            path
                        })
                        .collect(),
                ))
            }
        }
    }

    /// The tremor's translation in hold `hold`, `dt` seconds after its start, LiDAR frame.
    fn shift(&self, hold: usize, dt: f64) -> Vector3<f64> {
        match self {
            TremorPaths::Default { phase, m } => {
                let w = std::f64::consts::TAU * TREMOR_HZ * dt;
                let ph = phase.get(hold).copied().unwrap_or([0.0; 3]);
                Vector3::new((w + ph[0]).sin(), (w + ph[1]).sin(), (w + ph[2]).sin()) * *m
            }
            TremorPaths::Sines {
                hz,
                phase,
                amplitude_m,
            } => {
                let mut v = Vector3::zeros();
                for (f, ph) in hz.iter().zip(phase.get(hold).into_iter().flatten()) {
                    let w = std::f64::consts::TAU * f * dt;
                    v += Vector3::new((w + ph[0]).sin(), (w + ph[1]).sin(), (w + ph[2]).sin());
                }
                v * *amplitude_m
            }
            TremorPaths::Walk(paths) => {
                let Some(path) = paths.get(hold) else {
                    return Vector3::zeros();
                };
                let x = (dt / WALK_STEP_S).max(0.0);
                let i = x.floor() as usize;
                let f = x - i as f64;
                match (path.get(i), path.get(i + 1)) {
                    (Some(a), Some(b)) => a * (1.0 - f) + b * f,
                    (Some(a), None) => *a,
                    _ => path.last().copied().unwrap_or_else(Vector3::zeros),
                }
            }
        }
    }

    /// The truth file's description of the model.
    fn describe(&self) -> &'static str {
        match self {
            TremorPaths::Default { .. } => {
                "lidar_from_board(t) = Translation(tremor_m · sin(2π·tremor_hz·(t − start_ns)·1e-9 + tremor_phase_rad[i]), per LiDAR axis i) · lidar_from_board"
            }
            TremorPaths::Sines { .. } => {
                "lidar_from_board(t) = Translation(Σ_f tremor_m/√n · sin(2π·f·(t − start_ns)·1e-9 + φ_f,i), per LiDAR axis i, f in tremor_hz) · lidar_from_board"
            }
            TremorPaths::Walk(_) => {
                "lidar_from_board(t) = Translation(W_i(t − start_ns), a random walk per LiDAR axis i with 1σ tremor_m after 1 s) · lidar_from_board"
            }
        }
    }
}

/// Default number of holds: 10 A3 poses at 1–4 m reach the 0.1° / 3 mm coverage on a 128-beam
/// sensor.
pub const DEFAULT_HOLDS: usize = 10;
/// Default camera rate inside a hold's window, Hz (the hold tracker needs several frames within
/// its least hold duration of 0.5 s).
pub const DEFAULT_FPS: f64 = 5.0;
/// Default camera rate outside the hold windows, Hz (a few frames of each move).
pub const DEFAULT_MOVE_FPS: f64 = 1.0;
/// Default camera window per hold, s: at 5 fps five frames spanning ≈ 0.8 s, more than the hold
/// tracker's least hold of 0.5 s whatever the frame phase.
pub const DEFAULT_CAMERA_WINDOW_S: f64 = 1.0;
/// Default LiDAR window per hold, s: five or six 10 Hz scans (≥ 0.5 s of the board still), inside
/// the camera window so that every scan lies between two still frames.
pub const DEFAULT_LIDAR_WINDOW_S: f64 = 0.5;
/// Default half width of the LiDAR column window, degrees: the board's centre is drawn within
/// ±25.8° (0.45 rad) of straight ahead, and at the nearest range drawn (1 m) a corner of its A3
/// outline (half-diagonal 0.257 m) is at most asin(0.257) = 14.9° further, 40.7° in all; the
/// rest of the rotation only costs bytes. The stagger is added on top (see
/// [`Settings::lidar_half_window_deg`]): ±45.2° of measurement columns at 128 beams, ±48.0° at
/// 64, ±49.4° at 32.
pub const DEFAULT_LIDAR_HALF_WINDOW_DEG: f64 = 41.0;
/// Default image size, pixels.
pub const DEFAULT_SIZE: [u32; 2] = [1280, 800];
/// Default range noise, 1σ, m.
pub const DEFAULT_RANGE_SIGMA_M: f64 = 0.01;
/// Default image noise, 1σ, grey levels.
pub const DEFAULT_IMAGE_NOISE: f64 = 2.0;

impl Default for Settings {
    /// The defaults of `planecal simulate` (the CLI takes its defaults from here): a recording of
    /// about 50 MB at 64 beams.
    fn default() -> Self {
        Settings {
            seed: 1,
            holds: DEFAULT_HOLDS,
            profile: Profile::Rng19,
            degenerate: false,
            lens: LensKind::Pinhole,
            fps: DEFAULT_FPS,
            move_fps: DEFAULT_MOVE_FPS,
            camera_window_s: Some(DEFAULT_CAMERA_WINDOW_S),
            size: DEFAULT_SIZE,
            person: true,
            clutter: true,
            decoy: false,
            lidar_window_s: Some(DEFAULT_LIDAR_WINDOW_S),
            lidar_half_window_deg: Some(DEFAULT_LIDAR_HALF_WINDOW_DEG),
            range_sigma_m: DEFAULT_RANGE_SIGMA_M,
            dropout: 0.01,
            image_noise: DEFAULT_IMAGE_NOISE,
            defocus_px: 0.6,
            keep_scan_truth: false,
            tremor_m: TREMOR_M,
            tremor_model: TremorModel::default(),
        }
    }
}

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The LiDAR metadata could not be used.
    #[error("metadata {origin}: {message}")]
    Metadata {
        /// The file.
        origin: String,
        /// What is wrong.
        message: String,
    },
    /// A setting is out of range.
    #[error("setting `{field}`: {expected}")]
    Setting {
        /// The setting.
        field: &'static str,
        /// What was expected.
        expected: &'static str,
    },
    /// No board pose visible in both sensors was found.
    #[error("no board pose visible in the camera after {MAX_POSE_TRIES} tries (hold {hold})")]
    NoVisiblePose {
        /// The hold.
        hold: usize,
    },
    /// Writing a file failed.
    #[error("writing {path}: {message}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS or encoder message.
        message: String,
    },
    /// The packet encoder refused a scan.
    #[error("encoding LiDAR packets: {0}")]
    Encode(String),
    /// The renderer refused a frame.
    #[error("rendering frame at {t_ns} ns: {message}")]
    Render {
        /// Frame time.
        t_ns: u64,
        /// The renderer's message.
        message: String,
    },
}

/// The truth of one written LiDAR scan, staggered layout (pixel = row·W + measurement id), in the
/// frame the decoder gives (sensor frame).
#[derive(Debug, Clone)]
pub struct ScanTruth {
    /// Host time of column 0, ns.
    pub host_ns: u64,
    /// Frame id in the packets.
    pub frame_id: u32,
    /// Range written, mm (0 = no return).
    pub range_mm: Vec<u32>,
    /// The simulated point before range quantisation, m.
    pub xyz_m: Vec<[f32; 3]>,
    /// What each pixel hit.
    pub surface: Vec<Surface>,
    /// The hold this scan lies in, if any.
    pub hold: Option<usize>,
}

/// What [`simulate`] returns: the truth (also written to the truth file) and, if asked, the
/// per-scan truth.
#[derive(Debug, Clone)]
pub struct Simulated {
    /// The truth document (see the module docs of `cli::simulate` for the layout).
    pub truth: serde_json::Value,
    /// Per written scan (empty unless [`Settings::keep_scan_truth`]).
    pub scans: Vec<ScanTruth>,
    /// `camera_from_lidar`.
    pub camera_from_lidar: Isometry3<f64>,
    /// Per hold: `lidar_from_board` (nominal, without tremor).
    pub lidar_from_board: Vec<Isometry3<f64>>,
    /// Camera frames written.
    pub frames: usize,
}

/// One piece of the board's timeline.
#[derive(Debug, Clone, Copy)]
struct Segment {
    start_ns: u64,
    end_ns: u64,
    /// Hold index (still), or the hold the move leaves.
    hold: usize,
    moving: bool,
}

/// The measurement columns `[first, last]` within `half_deg` degrees of sensor +x.
///
/// Measurement column `m` fires at encoder angle `θ_e = 360°·(1 − m/W)` in the LiDAR frame, and
/// the LiDAR frame is the sensor frame turned by 180° about z, so sensor azimuth 0 is column
/// W/2 and azimuth `a` (counter-clockwise) is column `W/2 − a·W/360°`.
pub fn column_window(width: u32, half_deg: f64) -> (u32, u32) {
    let w = f64::from(width);
    let half_cols = (half_deg.clamp(0.0, 180.0) / 360.0 * w).round();
    let first = (w / 2.0 - half_cols).max(0.0) as u32;
    let last = ((w / 2.0 + half_cols) as u32).min(width.saturating_sub(1));
    (first, last)
}

/// Sets the profile (and, if given, the column window) in a real metadata file (both layouts)
/// and returns the text to write.
///
/// The window goes into the data format's `column_window` (what the decoder reads) and, where
/// the file has one, `config_params.azimuth_window` in millidegrees of encoder angle (measurement
/// column `m` at `m·360000/W`), as a sensor configured with that window reports both.
pub fn prepare_metadata(
    text: &str,
    origin: &str,
    profile: Profile,
    window: Option<(u32, u32)>,
) -> Result<String, RecordingError> {
    let err = |message: String| RecordingError::Metadata {
        origin: origin.to_string(),
        message,
    };
    let mut v: serde_json::Value =
        serde_json::from_str(text).map_err(|e| err(format!("not JSON: {e}")))?;
    let obj = v
        .as_object_mut()
        .ok_or_else(|| err("the root is not an object".into()))?;
    let format_key = if obj.contains_key("lidar_data_format") {
        "lidar_data_format"
    } else {
        "data_format"
    };
    let fmt = obj
        .get_mut(format_key)
        .and_then(|f| f.as_object_mut())
        .ok_or_else(|| err(format!("no `{format_key}` object")))?;
    fmt.insert(
        "udp_profile_lidar".into(),
        serde_json::Value::String(profile.name().into()),
    );
    let width = fmt
        .get("columns_per_frame")
        .and_then(serde_json::Value::as_u64)
        .unwrap_or(1024)
        .max(1);
    if let Some((a, b)) = window {
        fmt.insert("column_window".into(), serde_json::json!([a, b]));
    }
    if let Some(cp) = obj.get_mut("config_params").and_then(|c| c.as_object_mut()) {
        cp.insert(
            "udp_profile_lidar".into(),
            serde_json::Value::String(profile.name().into()),
        );
        if let Some((a, b)) = window
            && cp.contains_key("azimuth_window")
        {
            let mdeg = |m: u32| u64::from(m) * 360_000 / width;
            cp.insert(
                "azimuth_window".into(),
                serde_json::json!([mdeg(a), mdeg(b)]),
            );
        }
    }
    serde_json::to_string_pretty(&v).map_err(|e| err(e.to_string()))
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), RecordingError> {
    std::fs::write(path, bytes).map_err(|e| RecordingError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// The camera's lens for `settings`.
pub fn camera_model(settings: &Settings) -> Result<CameraModel, RecordingError> {
    let [w, h] = settings.size;
    let (wf, hf) = (f64::from(w), f64::from(h));
    let bad = |_| RecordingError::Setting {
        field: "size",
        expected: "a renderable image size",
    };
    match settings.lens {
        // ~67° horizontal field of view, mild barrel distortion.
        LensKind::Pinhole => CameraModel::plumb_bob(
            w,
            h,
            0.75 * wf,
            0.75 * wf,
            0.5 * wf - 0.5 + 3.0,
            0.5 * hf - 0.5 - 2.0,
            [-0.12, 0.05, 0.0005, -0.0003, 0.0],
        )
        .map_err(bad),
        // ~130° diagonal field of view.
        LensKind::Fisheye => CameraModel::equidistant(
            w,
            h,
            0.33 * wf,
            0.33 * wf,
            0.5 * wf - 0.5,
            0.5 * hf - 0.5,
            [0.02, -0.005, 0.001, -0.0002],
        )
        .map_err(bad),
    }
}

/// ROS camera_info YAML of `m` (full precision: the reader gets back the same numbers).
pub fn camera_info_yaml(m: &CameraModel, name: &str) -> String {
    let k = m.camera_matrix();
    let d = m.distortion().coefficients();
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let kk: Vec<f64> = k.iter().flatten().copied().collect();
    let p = [
        k[0][0], k[0][1], k[0][2], 0.0, k[1][0], k[1][1], k[1][2], 0.0, 0.0, 0.0, 1.0, 0.0,
    ];
    format!(
        "image_width: {w}\nimage_height: {h}\ncamera_name: {name}\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [{k}]\ndistortion_model: {model}\ndistortion_coefficients:\n  rows: 1\n  cols: {nd}\n  data: [{d}]\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [{p}]\n",
        w = m.width,
        h = m.height,
        k = list(&kk),
        model = m.distortion().ros_name(),
        nd = d.len(),
        d = list(&d),
        p = list(&p),
    )
}

/// board.toml of `b` (the layout of DESIGN.md).
pub fn board_toml(b: &Board) -> String {
    let o = b.outline();
    format!(
        "[board]\npattern = \"checkerboard\"\ninner_corners = [{}, {}]\nsquare_m = {:?}\noutline_m = [{:?}, {:?}, {:?}, {:?}]\n",
        b.inner_corners[0], b.inner_corners[1], b.square_m, o[0], o[1], o[2], o[3]
    )
}

// A 4×4 matrix: (r, c) with r, c < 4 is in range.
#[allow(clippy::indexing_slicing)]
fn rows4(t: &Isometry3<f64>) -> serde_json::Value {
    let m = t.to_homogeneous();
    serde_json::Value::Array(
        (0..4)
            .map(|r| serde_json::json!([m[(r, 0)], m[(r, 1)], m[(r, 2)], m[(r, 3)]]))
            .collect(),
    )
}

/// A realistic mounting: the camera 10–30 cm from the LiDAR, optical z along the LiDAR's +x, a few
/// degrees of misalignment.
fn draw_camera_from_lidar(rng: &mut SplitMix64) -> Isometry3<f64> {
    // Optical frame (x right, y down, z forward) from LiDAR (x forward, y left, z up).
    let nominal = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
        0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0,
    ));
    let mis = Vector3::new(
        rng.uniform() * 6.0 - 3.0,
        rng.uniform() * 6.0 - 3.0,
        rng.uniform() * 6.0 - 3.0,
    ) * std::f64::consts::PI
        / 180.0;
    let rot =
        UnitQuaternion::from_scaled_axis(mis) * UnitQuaternion::from_rotation_matrix(&nominal);
    // Camera position in the LiDAR frame: a little ahead, to one side, below.
    let dir = Vector3::new(
        0.3 + 0.4 * rng.uniform(),
        rng.uniform() * 2.0 - 1.0,
        -0.3 - 0.7 * rng.uniform(),
    )
    .normalize();
    let p = dir * (0.10 + 0.20 * rng.uniform());
    let lidar_from_camera = Isometry3::from_parts(Translation3::from(p), rot.inverse());
    lidar_from_camera.inverse()
}

/// The decoy of [`Settings::decoy`]: a box 0.3 m deep whose face towards the sensor is the
/// board's outline, upright at 1.2–1.8 m, 0.55–0.65 rad (32–37°) to one side of straight ahead
/// (beside the board's azimuths of ±0.45 rad, inside the default column window), its centre
/// 1.0–1.4 m above the ground like a held board's, turned by up to ±0.2 rad. Its own generator:
/// the other draws stay as they are without it.
fn decoy_box(
    board: &Board,
    seed: u64,
    sensor_height_m: f64,
) -> crate::lidar::sim::raycast::BoxShape {
    let mut rng = SplitMix64(seed ^ 0xdec0_7b0c);
    let [x0, y0, x1, y1] = board.outline();
    let (w, h) = ((x1 - x0).abs(), (y1 - y0).abs());
    let side = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
    let az = side * (0.55 + 0.1 * rng.uniform());
    let dist = 1.2 + 0.6 * rng.uniform();
    let half_depth = 0.15;
    let height = 1.0 + 0.4 * rng.uniform() - sensor_height_m;
    let c = Vector3::new(az.cos(), az.sin(), 0.0) * (dist + half_depth) + Vector3::z() * height;
    crate::lidar::sim::raycast::BoxShape {
        world_from_box: Isometry3::new(c, Vector3::new(0.0, 0.0, az + 0.4 * rng.uniform() - 0.2)),
        half_m: Vector3::new(half_depth, 0.5 * w.max(h), 0.5 * w.min(h)),
    }
}

/// The truth file's `scene` (the decoy only when there is one: the default truth stays as it
/// was).
fn scene_truth(settings: &Settings, sensor_height: f64) -> serde_json::Value {
    let mut v = serde_json::json!({"person": settings.person, "clutter": settings.clutter, "degenerate": settings.degenerate, "sensor_height_m": sensor_height});
    if settings.decoy
        && let Some(o) = v.as_object_mut()
    {
        o.insert("decoy".into(), serde_json::Value::Bool(true));
    }
    v
}

/// The board pose at host time `t_ns` (with tremor in holds), LiDAR frame.
fn board_at(
    segments: &[Segment],
    holds: &[Isometry3<f64>],
    outline: [f64; 4],
    tremor: &TremorPaths,
    t_ns: u64,
) -> Isometry3<f64> {
    let seg = segments
        .iter()
        .find(|s| t_ns >= s.start_ns && t_ns < s.end_ns)
        .or(segments.last());
    let Some(seg) = seg else {
        return Isometry3::identity();
    };
    let a = holds
        .get(seg.hold)
        .copied()
        .unwrap_or_else(Isometry3::identity);
    let dt = (t_ns.saturating_sub(seg.start_ns)) as f64 * 1e-9;
    if !seg.moving {
        let shift = tremor.shift(seg.hold, dt);
        return Isometry3::from_parts(Translation3::from(shift), UnitQuaternion::identity()) * a;
    }
    let b = holds.get(seg.hold + 1).copied().unwrap_or(a);
    let (v, w) = move_velocity(&a, &b, outline, (seg.end_ns - seg.start_ns) as f64 * 1e-9);
    moved(&a, outline, v, w, dt)
}

/// Constant linear (of the board centre) and angular velocity taking `a` to `b` in `dur_s`.
fn move_velocity(
    a: &Isometry3<f64>,
    b: &Isometry3<f64>,
    outline: [f64; 4],
    dur_s: f64,
) -> (Vector3<f64>, Vector3<f64>) {
    let c = Point3::new(
        0.5 * (outline[0] + outline[2]),
        0.5 * (outline[1] + outline[3]),
        0.0,
    );
    let v = ((b * c) - (a * c)) / dur_s;
    let w = (b.rotation * a.rotation.inverse()).scaled_axis() / dur_s;
    (v, w)
}

/// `a` moved for `dt` s at `v`, `w` about its centre (the LiDAR simulator's `Moving` model).
fn moved(
    a: &Isometry3<f64>,
    outline: [f64; 4],
    v: Vector3<f64>,
    w: Vector3<f64>,
    dt: f64,
) -> Isometry3<f64> {
    let c = a * Point3::new(
        0.5 * (outline[0] + outline[2]),
        0.5 * (outline[1] + outline[3]),
        0.0,
    );
    let rot = UnitQuaternion::from_scaled_axis(w * dt);
    Isometry3::from_parts(Translation3::from(c.coords - rot * c.coords + v * dt), rot) * a
}

/// How many outline corners of `lidar_from_board` project inside the image with the margin.
fn corners_inside(
    lens: &CameraModel,
    camera_from_lidar: &Isometry3<f64>,
    lidar_from_board: &Isometry3<f64>,
    board: &Board,
) -> usize {
    let [w, h] = lens.image_size();
    board
        .outline_polygon()
        .iter()
        .filter(|p| {
            let pc = camera_from_lidar * lidar_from_board * Point3::new(p.x, p.y, 0.0);
            lens.project(&pc.coords).is_some_and(|px| {
                px.x > VISIBLE_MARGIN_PX
                    && px.y > VISIBLE_MARGIN_PX
                    && px.x < f64::from(w) - VISIBLE_MARGIN_PX
                    && px.y < f64::from(h) - VISIBLE_MARGIN_PX
            })
        })
        .count()
}

/// Writes a recording of `settings` into `out` (created) from the real metadata `meta_text`, and
/// returns its truth. The truth is not written here: the caller puts it outside the recording.
pub fn simulate(
    settings: &Settings,
    meta_text: &str,
    meta_origin: &str,
    board: &Board,
    out: &Path,
) -> Result<Simulated, RecordingError> {
    if settings.holds == 0 {
        return Err(RecordingError::Setting {
            field: "holds",
            expected: "at least 1",
        });
    }
    if !(settings.fps.is_finite() && settings.fps > 0.0 && settings.fps <= 120.0) {
        return Err(RecordingError::Setting {
            field: "fps",
            expected: "a frame rate in (0, 120] Hz",
        });
    }
    let meta_err = |message: String| RecordingError::Metadata {
        origin: meta_origin.to_string(),
        message,
    };
    if settings.move_fps.is_nan() || settings.move_fps < 0.0 || settings.move_fps > 120.0 {
        return Err(RecordingError::Setting {
            field: "move_fps",
            expected: "a frame rate in [0, 120] Hz",
        });
    }
    // The window's columns from the metadata's own width (the beam model reads the same field).
    let model0 = BeamModel::from_metadata_json(meta_text, meta_origin)
        .map_err(|e| meta_err(e.to_string()))?;
    let width0 = model0.width as u32;
    // A row's returns land `pixel_shift_by_row` columns from their measurement column: widen the
    // window by the largest shift so that every row covers the asked azimuths.
    let stagger_deg = model0
        .pixel_shift_by_row
        .iter()
        .map(|s| s.unsigned_abs())
        .max()
        .unwrap_or(0) as f64
        * 360.0
        / f64::from(width0.max(1));
    let window = settings
        .lidar_half_window_deg
        .map(|half| column_window(width0, half + stagger_deg));
    let meta = prepare_metadata(meta_text, meta_origin, settings.profile, window)?;
    let info =
        ouster::meta::SensorInfo::from_json_str(&meta).map_err(|e| meta_err(e.to_string()))?;
    let beams =
        BeamModel::from_metadata_json(&meta, meta_origin).map_err(|e| meta_err(e.to_string()))?;
    let fmt = ouster::packet::PacketFormat::new(&info).map_err(|e| meta_err(e.to_string()))?;
    let lens = camera_model(settings)?;
    let w = beams.width;
    let h = beams.height();
    if w != info.columns_per_frame as usize || h != info.pixels_per_column as usize {
        return Err(meta_err(
            "beam model and sensor info disagree on the scan size".into(),
        ));
    }

    let mut rng = SplitMix64(settings.seed);
    let camera_from_lidar = draw_camera_from_lidar(&mut rng);
    let host_start_ns = HOST_EPOCH_NS + (rng.uniform() * 1e9) as u64;
    let boot_ns = ((60.0 + 3000.0 * rng.uniform()) * 1e9) as u64;
    let drift_ppm = rng.uniform() * 40.0 - 20.0;
    let sensor_ns = |host: u64| -> u64 {
        let dt = host.saturating_sub(host_start_ns) as f64;
        boot_ns + (dt * (1.0 + drift_ppm * 1e-6)) as u64
    };

    // The room: one base scene gives the ground, walls and boxes; each hold's scene gives the
    // board pose and the person holding it.
    let sensor_height = 1.0 + 0.8 * rng.uniform();
    let spec = SceneSpec {
        board: true,
        person: settings.person,
        boxes: if settings.clutter { 5 } else { 0 },
        walls: settings.clutter,
        board_range_m: (1.0, 4.0),
        max_tilt_rad: if settings.degenerate {
            1f64.to_radians()
        } else {
            40f64.to_radians()
        },
        board_azimuth_rad: if settings.degenerate {
            (-0.01, 0.01)
        } else {
            (-0.45, 0.45)
        },
        sensor_height_m: (sensor_height, sensor_height),
        motion: BoardMotion::Hold {
            tremor_m: settings.tremor_m,
        },
    };
    let base = Scene::random(&spec, board, &mut rng);
    // Without clutter the scene has no walls (`walls` above): the ground alone.
    let planes = base.planes.clone();
    // Boxes stay out of the camera's view of the board: none in front within 5 m.
    let boxes: Vec<_> = base
        .boxes
        .iter()
        .filter(|b| {
            let c = b.world_from_box.translation.vector;
            !(c.x > 0.0 && c.y.atan2(c.x).abs() < 0.8 && c.norm() < 5.5)
        })
        .cloned()
        .collect();
    let mut boxes = boxes;
    if settings.decoy {
        boxes.push(decoy_box(board, settings.seed, sensor_height));
    }

    let mut scenes = Vec::with_capacity(settings.holds);
    let mut hold_poses = Vec::with_capacity(settings.holds);
    for k in 0..settings.holds {
        // Every fourth hold has the board partly outside the image (1–3 outline corners out).
        let partial = k % 4 == 3 && !settings.degenerate;
        // A wide lens (the fisheye) sees the whole board wherever the scene puts it: a partial
        // hold that finds no partial view in half the tries takes a whole one instead.
        let mut found = None;
        for attempt in 0..MAX_POSE_TRIES {
            let s = Scene::random(&spec, board, &mut rng);
            let Some(pose) = s.board_in_sensor else {
                continue;
            };
            let inside = corners_inside(&lens, &camera_from_lidar, &pose, board);
            let ok = if partial && attempt < MAX_POSE_TRIES / 2 {
                (2..4).contains(&inside)
            } else {
                inside == 4
            };
            // In the camera's view, in front of it by at least 0.8 m.
            let depth = (camera_from_lidar * pose * Point3::origin()).z;
            if ok && depth > 0.8 {
                found = Some((s, pose));
                break;
            }
        }
        let (mut s, pose) = found.ok_or(RecordingError::NoVisiblePose { hold: k })?;
        s.planes = planes.clone();
        s.boxes = boxes.clone();
        scenes.push(s);
        hold_poses.push(pose);
    }
    let tremor_phase: Vec<[f64; 3]> = (0..settings.holds)
        .map(|_| {
            [
                rng.uniform() * 6.3,
                rng.uniform() * 6.3,
                rng.uniform() * 6.3,
            ]
        })
        .collect();

    // Timeline, in whole scans so that no scan straddles a hold and a move.
    let mut segments = Vec::new();
    let mut t = host_start_ns;
    for k in 0..settings.holds {
        let scans = ((HOLD_S.0 + (HOLD_S.1 - HOLD_S.0) * rng.uniform()) * 10.0).round() as u64;
        segments.push(Segment {
            start_ns: t,
            end_ns: t + scans * SCAN_PERIOD_NS,
            hold: k,
            moving: false,
        });
        t += scans * SCAN_PERIOD_NS;
        if k + 1 < settings.holds {
            let scans = (MOVE_S * 10.0).round() as u64;
            segments.push(Segment {
                start_ns: t,
                end_ns: t + scans * SCAN_PERIOD_NS,
                hold: k,
                moving: true,
            });
            t += scans * SCAN_PERIOD_NS;
        }
    }
    let end_ns = t;
    let hold_durations_s: Vec<f64> = segments
        .iter()
        .filter(|s| !s.moving)
        .map(|s| (s.end_ns - s.start_ns) as f64 * 1e-9)
        .collect();
    let tremor = TremorPaths::draw(settings, &tremor_phase, &hold_durations_s)?;
    // Another tremor than the default is not rendered by the scene (which knows one sinusoid):
    // each scan sees the board moving at the tremor's velocity through its pose at the time
    // the beams sweep the board's centre (a few milliseconds of columns: the linear motion is
    // exact to well under a micrometre at 1 mm of tremor). The sweep's measurement column is
    // the one whose middle beam points nearest the centre's azimuth.
    let sweep_dirs: Vec<Vector3<f64>> = if tremor_is_default(&tremor) {
        Vec::new()
    } else {
        let (dirs, _) = beams.lut();
        let row = beams.height() / 2;
        (0..beams.width)
            .map(|c| {
                dirs.get(row * beams.width + c)
                    .map_or_else(Vector3::zeros, |d| {
                        Vector3::new(f64::from(d[0]), f64::from(d[1]), 0.0)
                    })
            })
            .collect()
    };

    std::fs::create_dir_all(out.join("camera")).map_err(|e| RecordingError::Write {
        path: out.join("camera"),
        message: e.to_string(),
    })?;
    write_file(&out.join("lidar.json"), meta.as_bytes())?;
    write_file(
        &out.join("camera.yaml"),
        camera_info_yaml(&lens, "planecal_sim").as_bytes(),
    )?;
    write_file(&out.join("board.toml"), board_toml(board).as_bytes())?;

    // LiDAR.
    let pcap_path = out.join("lidar.pcap");
    let file = std::fs::File::create(&pcap_path).map_err(|e| RecordingError::Write {
        path: pcap_path.clone(),
        message: e.to_string(),
    })?;
    let write_err = |e: ouster::capture::writer::WriteError| RecordingError::Write {
        path: pcap_path.clone(),
        message: e.to_string(),
    };
    let mut writer = ouster::capture::writer::PcapWriter::new(
        std::io::BufWriter::with_capacity(1 << 20, file),
        ouster::capture::writer::WriterOptions::default(),
    )
    .map_err(write_err)?;
    let src: std::net::SocketAddr = ([192, 168, 1, 50], 7502).into();
    let dst: std::net::SocketAddr = ([192, 168, 1, 1], info.udp_port_lidar.unwrap_or(7502)).into();
    let sensor = SensorSpec {
        range_sigma_m: settings.range_sigma_m,
        dropout: settings.dropout,
        black_dropout: 0.02,
        max_range_m: 100.0,
        min_range_m: 0.3,
        period_s: 0.1,
        start_ns: 0,
        // Columns outside the window are not sent: not cast either.
        columns: window.map(|(a, b)| (a as usize, b as usize + 1)),
        uniform_board: false,
    };
    let status_valid: u32 = if fmt.is_legacy() { 0xffff_ffff } else { 1 };
    let mut lscan = ouster::scan::LidarScan::new(&fmt);
    let mut packets: Vec<Vec<u8>> = Vec::new();
    let mut scan_truths = Vec::new();
    let mut scans_written = 0usize;
    let mut scan_rng = SplitMix64(settings.seed ^ 0x5ca1_ab1e);
    let cpp = fmt.columns_per_packet;
    let col_ns = SCAN_PERIOD_NS as f64 / w as f64;
    for (frame, seg_start) in (0..).zip((host_start_ns..end_ns).step_by(SCAN_PERIOD_NS as usize)) {
        let Some(seg) = segments
            .iter()
            .find(|s| seg_start >= s.start_ns && seg_start < s.end_ns)
        else {
            continue;
        };
        let wanted = match settings.lidar_window_s {
            None => true,
            Some(win) => {
                // Twice the scan's and the segment's middle, in integers: host times near 1.8e18
                // ns are not exact in f64, and a scan ±win/2 from the middle must not drop out.
                let mid2 = i128::from(seg.start_ns) + i128::from(seg.end_ns);
                let scan_mid2 = 2 * i128::from(seg_start) + i128::from(SCAN_PERIOD_NS);
                let off2 = (scan_mid2 - mid2).abs();
                if seg.moving {
                    off2 < i128::from(SCAN_PERIOD_NS)
                } else {
                    off2 <= (win * 1e9).round() as i128
                }
            }
        };
        if !wanted {
            continue;
        }
        let Some(scene0) = scenes.get(seg.hold) else {
            continue;
        };
        let mut scene = scene0.clone();
        let pose0 = board_at(&segments, &hold_poses, board.outline(), &tremor, seg_start);
        let mut sweep_velocity = Vector3::zeros();
        if seg.moving {
            scene.board_in_sensor = Some(pose0);
        } else if !tremor_is_default(&tremor) {
            let [x0, y0, x1, y1] = board.outline();
            let centre = pose0 * Point3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0);
            let towards = Vector3::new(centre.x, centre.y, 0.0);
            let column = sweep_dirs
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.dot(&towards).total_cmp(&b.1.dot(&towards)))
                .map_or(0, |(c, _)| c);
            let dt_s = column as f64 * col_ns * 1e-9;
            let t_sweep = seg_start + (column as f64 * col_ns) as u64;
            let at = |t| board_at(&segments, &hold_poses, board.outline(), &tremor, t);
            let (p, later) = (at(t_sweep), at(t_sweep + 1_000_000));
            sweep_velocity = (later.translation.vector - p.translation.vector) / 1e-3;
            scene.board_in_sensor = Some(
                Isometry3::from_parts(
                    Translation3::from(-sweep_velocity * dt_s),
                    UnitQuaternion::identity(),
                ) * p,
            );
        } else {
            // The scene adds the tremor at each column's own time: give it the hold's nominal pose
            // and the hold's tremor phase advanced to this scan's start, so that column v sees
            // exactly `board_at(seg_start + v·col_ns)`, the pose the camera frames are rendered
            // from. (Starting from `pose0`, which already holds the tremor at the scan's start,
            // the scene added a second tremor that restarted at every scan: the same offset in
            // every scan of a hold, a per-hold LiDAR bias of up to `tremor_m` per axis that the
            // camera never saw.)
            scene.board_in_sensor = hold_poses.get(seg.hold).copied().or(Some(pose0));
            let advance = std::f64::consts::TAU
                * TREMOR_HZ
                * (seg_start.saturating_sub(seg.start_ns)) as f64
                * 1e-9;
            let ph = tremor_phase.get(seg.hold).copied().unwrap_or([0.0; 3]);
            scene.set_tremor_phase(ph.map(|p| p + advance));
        }
        scene.motion = if !seg.moving && !tremor_is_default(&tremor) {
            BoardMotion::Moving {
                velocity_m_s: sweep_velocity,
                omega_rad_s: Vector3::zeros(),
            }
        } else if seg.moving {
            let a = hold_poses.get(seg.hold).copied().unwrap_or(pose0);
            let b = hold_poses.get(seg.hold + 1).copied().unwrap_or(a);
            let (v, w) = move_velocity(
                &a,
                &b,
                board.outline(),
                (seg.end_ns - seg.start_ns) as f64 * 1e-9,
            );
            BoardMotion::Moving {
                velocity_m_s: v,
                omega_rad_s: w,
            }
        } else {
            BoardMotion::Hold {
                tremor_m: settings.tremor_m,
            }
        };
        let sim = crate::lidar::sim::render(&scene, board, &beams, &sensor, &mut scan_rng);
        let frame_id = (frame as u32) & 0xffff;
        fill_lidar_scan(
            &mut lscan,
            &sim,
            &beams,
            frame_id,
            |v| sensor_ns(seg_start + (v as f64 * col_ns) as u64),
            status_valid,
        );
        let header = ouster::packet::PacketHeader {
            frame_id,
            alert_flags: 0,
            thermal_shutdown: 0,
            shot_limiting: 0,
            countdown_thermal_shutdown: 0,
            countdown_shot_limiting: 0,
        };
        ouster::scan::encode_scan(&fmt, &info, &lscan, &header, &mut packets)
            .map_err(|e| RecordingError::Encode(e.to_string()))?;
        for (slot, p) in packets.iter().enumerate() {
            let last_col = (slot + 1) * cpp - 1;
            let delay =
                scan_rng.uniform() * (PACKET_DELAY_NS.1 - PACKET_DELAY_NS.0) + PACKET_DELAY_NS.0;
            let host = seg_start + ((last_col as f64 + 1.0) * col_ns + delay) as u64;
            writer
                .write(&ouster::capture::Datagram {
                    host_time_ns: host,
                    src,
                    dst,
                    payload: p,
                })
                .map_err(write_err)?;
        }
        scans_written += 1;
        if settings.keep_scan_truth {
            let mut xyz = vec![[0f32; 3]; w * h];
            let mut surf = vec![Surface::Nothing; w * h];
            for r in 0..h {
                for v in 0..w {
                    let d = r * w + beams.destaggered_column(r, v);
                    if let (Some(x), Some(s), Some(dx), Some(ds)) = (
                        sim.scan.xyz_m.get(d),
                        sim.surface.get(d),
                        xyz.get_mut(r * w + v),
                        surf.get_mut(r * w + v),
                    ) {
                        *dx = *x;
                        *ds = *s;
                    }
                }
            }
            scan_truths.push(ScanTruth {
                host_ns: seg_start,
                frame_id,
                range_mm: lscan.range.clone(),
                xyz_m: xyz,
                surface: surf,
                hold: (!seg.moving).then_some(seg.hold),
            });
        }
    }
    writer
        .into_inner()
        .map_err(write_err)?
        .flush()
        .map_err(|e| RecordingError::Write {
            path: pcap_path.clone(),
            message: e.to_string(),
        })?;

    // Camera: `fps` inside each hold's window, `move_fps` elsewhere (none if 0).
    let frame_ns = (1e9 / settings.fps).round() as u64;
    let move_frame_ns = if settings.move_fps > 0.0 {
        (1e9 / settings.move_fps).round() as u64
    } else {
        u64::MAX / 4
    };
    let in_camera_window = |t: u64| {
        segments.iter().any(|s| {
            !s.moving
                && t >= s.start_ns
                && t < s.end_ns
                && settings.camera_window_s.is_none_or(|win| {
                    let mid = 0.5 * (s.start_ns + s.end_ns) as f64;
                    (t as f64 - mid).abs() <= 0.5 * win * 1e9
                })
        })
    };
    // The first frame time at or after `t` that lies in a hold's camera window.
    let next_window_start = |t: u64| {
        segments
            .iter()
            .filter(|s| !s.moving)
            .map(|s| match settings.camera_window_s {
                None => s.start_ns,
                Some(win) => {
                    let mid = (s.start_ns + s.end_ns) / 2;
                    mid.saturating_sub((0.5 * win * 1e9) as u64).max(s.start_ns)
                }
            })
            .filter(|&start| start >= t)
            .min()
    };
    let mut frames = 0usize;
    let mut cam_rng = SplitMix64(settings.seed ^ 0xca3e_7a00);
    let mut t_frame = host_start_ns + (cam_rng.uniform() * frame_ns as f64) as u64;
    let camera_from_board_at =
        |t: u64| camera_from_lidar * board_at(&segments, &hold_poses, board.outline(), &tremor, t);
    while t_frame < end_ns {
        // Exposure-centre time; the frame is stamped at capture (a little jitter on the period).
        let pose = camera_from_board_at(t_frame);
        let seg = segments
            .iter()
            .find(|s| t_frame >= s.start_ns && t_frame < s.end_ns);
        let moving = seg.is_some_and(|s| s.moving);
        let mut look = render::Appearance {
            black_level: 25.0 + 15.0 * cam_rng.uniform(),
            white_level: 190.0 + 40.0 * cam_rng.uniform(),
            background_level: 90.0 + 60.0 * cam_rng.uniform(),
            light_gradient: [0.2 * cam_rng.uniform() - 0.1, 0.2 * cam_rng.uniform() - 0.1],
            vignetting: 0.15,
            defocus_sigma_px: settings.defocus_px,
            noise_sigma: settings.image_noise,
            supersampling: 8,
            seed: cam_rng.next_u64(),
            ..render::Appearance::default()
        };
        if settings.clutter {
            look = look.with_random_clutter(settings.size, 12, 10.0, settings.seed ^ 0x00c1_u64);
        }
        if moving {
            // Motion blur: the board's image displacement over a 10 ms exposure.
            let c = Point3::new(
                0.5 * (board.outline()[0] + board.outline()[2]),
                0.5 * (board.outline()[1] + board.outline()[3]),
                0.0,
            );
            let later = camera_from_board_at(t_frame + 10_000_000);
            if let (Some(a), Some(b)) = (
                lens.project(&(pose * c).coords),
                lens.project(&(later * c).coords),
            ) {
                look.motion_blur_px = [b.x - a.x, b.y - a.y];
            }
        }
        if settings.person {
            // The hands grip the outline's left and right edges.
            let o = board.outline();
            let ymid = 0.5 * (o[1] + o[3]);
            for (x, angle) in [(o[0], 0.0), (o[2], std::f64::consts::PI)] {
                let grip = pose * Point3::new(x, ymid, 0.0);
                let inward =
                    pose * Point3::new(x + if angle == 0.0 { 0.05 } else { -0.05 }, ymid, 0.0);
                if let (Some(g), Some(i)) =
                    (lens.project(&grip.coords), lens.project(&inward.coords))
                {
                    let size = ((i - g).norm() * 1.6).max(4.0);
                    let ang = (i.y - g.y).atan2(i.x - g.x);
                    look.occluders.extend(render::hand(
                        [g.x, g.y],
                        size,
                        ang,
                        60.0 + 30.0 * cam_rng.uniform(),
                    ));
                }
            }
        }
        let scene = render::Scene {
            board,
            camera_from_board: pose,
            lens: &lens,
        };
        let img = render::render(&scene, &look).map_err(|e| RecordingError::Render {
            t_ns: t_frame,
            message: e.to_string(),
        })?;
        let path = out.join("camera").join(format!("{t_frame}.png"));
        write_png(&path, &img.image)?;
        frames += 1;
        let jitter = (cam_rng.uniform() * 400_000.0) as u64;
        let period = if in_camera_window(t_frame) {
            frame_ns
        } else {
            move_frame_ns
        };
        let next = t_frame.saturating_add(period - 200_000 + jitter);
        // Outside a window the slow rate must not step over the start of the next one: the
        // window's frames start with it (at a random phase within one fast period).
        t_frame = match next_window_start(t_frame + 1) {
            // The first frame of a window comes in its first half period (5 ms at least), so
            // that with the LiDAR window 0.5 s shorter than the camera's every scan has a frame
            // before and after it.
            Some(ws) if !in_camera_window(t_frame) && next > ws => {
                ws + 5_000_000
                    + (cam_rng.uniform() * (frame_ns / 2).saturating_sub(5_000_000) as f64) as u64
            }
            _ => next,
        };
    }

    let holds_json: Vec<serde_json::Value> = segments
        .iter()
        .filter(|s| !s.moving)
        .map(|s| {
            let pose = hold_poses
                .get(s.hold)
                .copied()
                .unwrap_or_else(Isometry3::identity);
            serde_json::json!({
                "index": s.hold,
                "start_ns": s.start_ns,
                "end_ns": s.end_ns,
                "camera_from_board": rows4(&(camera_from_lidar * pose)),
                "lidar_from_board": rows4(&pose),
                "tremor_m": settings.tremor_m,
                "tremor_hz": TREMOR_HZ,
                "tremor_phase_rad": tremor_phase.get(s.hold).copied().unwrap_or([0.0; 3]),
                "tremor_model": tremor.describe(),
            })
        })
        .collect();
    let moves_json: Vec<serde_json::Value> = segments
        .iter()
        .filter(|s| s.moving)
        .map(|s| {
            serde_json::json!({"from_hold": s.hold, "to_hold": s.hold + 1, "start_ns": s.start_ns, "end_ns": s.end_ns,
                "model": "constant velocity of the board centre and constant angular velocity about it"})
        })
        .collect();
    let k = lens.camera_matrix();
    let truth = serde_json::json!({
        "schema": "planecal.sim_truth/1",
        "seed": settings.seed,
        "T_camera_lidar": rows4(&camera_from_lidar),
        "camera": {
            "width": lens.width, "height": lens.height,
            "camera_matrix": k,
            "distortion_model": lens.distortion().ros_name(),
            "distortion_coefficients": lens.distortion().coefficients(),
        },
        "board": {"inner_corners": board.inner_corners, "square_m": board.square_m, "outline_m": board.outline()},
        "holds": holds_json,
        "moves": moves_json,
        "noise": {
            "image_noise_sigma_grey": settings.image_noise,
            "defocus_sigma_px": settings.defocus_px,
            "range_sigma_m": settings.range_sigma_m,
            "dropout": settings.dropout,
            "black_square_extra_dropout": sensor.black_dropout,
            "range_quantisation_m": 0.001,
        },
        "lidar": {
            "metadata_source": meta_origin,
            "profile": settings.profile.name(),
            "beams": h, "columns": w,
            "clock": {
                "model": "sensor_ns = boot_ns + (host_ns - host_start_ns) * (1 + drift_ppm * 1e-6)",
                "host_start_ns": host_start_ns, "boot_ns": boot_ns, "drift_ppm": drift_ppm,
                "offset_at_start_ns": host_start_ns as i128 - boot_ns as i128,
                "packet_delay_ns": [PACKET_DELAY_NS.0, PACKET_DELAY_NS.1],
            },
            "scans_written": scans_written,
            "column_window": window.map(|(a, b)| [a, b]),
            "scan_selection": match settings.lidar_window_s {
                None => "every scan".to_string(),
                Some(win) => format!("scans within the central {win} s of each hold, and the one in the middle of each move"),
            },
        },
        "camera_frames": {
            "written": frames, "fps": settings.fps, "move_fps": settings.move_fps,
            "selection": match settings.camera_window_s {
                None => "at fps during every hold, at move_fps during moves".to_string(),
                Some(win) => format!("at fps within the central {win} s of each hold, at move_fps elsewhere"),
            },
            "format": "8-bit grey PNG, named by capture time (host clock, ns)",
        },
        "scene": scene_truth(settings, sensor_height),
        "end_ns": end_ns,
    });
    Ok(Simulated {
        truth,
        scans: scan_truths,
        camera_from_lidar,
        lidar_from_board: hold_poses,
        frames,
    })
}

fn write_png(path: &Path, img: &crate::board::detect::GreyImage) -> Result<(), RecordingError> {
    let err = |message: String| RecordingError::Write {
        path: path.to_path_buf(),
        message,
    };
    let (w, h) = (
        u32::try_from(img.width).map_err(|e| err(e.to_string()))?,
        u32::try_from(img.height).map_err(|e| err(e.to_string()))?,
    );
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, w, h);
        encoder.set_color(png::ColorType::Grayscale);
        encoder.set_depth(png::BitDepth::Eight);
        // The frames are most of a recording's bytes: the best DEFLATE effort and per-row
        // filter choice (the image noise itself cannot be compressed away).
        encoder.set_compression(png::Compression::High);
        let mut writer = encoder.write_header().map_err(|e| err(e.to_string()))?;
        writer
            .write_image_data(&img.data)
            .map_err(|e| err(e.to_string()))?;
        writer.finish().map_err(|e| err(e.to_string()))?;
    }
    write_file(path, &bytes)
}

/// Fills the driver's staggered scan from a simulated (destaggered) one: ranges rounded to mm,
/// reflectivity from the simulator, signal and near-IR made up from it.
fn fill_lidar_scan(
    out: &mut ouster::scan::LidarScan,
    sim: &crate::lidar::sim::SimScan,
    beams: &BeamModel,
    frame_id: u32,
    column_sensor_ns: impl Fn(usize) -> u64,
    status_valid: u32,
) {
    let (w, h) = (beams.width, beams.height());
    out.frame_id = frame_id;
    for r in 0..h {
        for v in 0..w {
            let d = r * w + beams.destaggered_column(r, v);
            let s = r * w + v;
            let range_m = sim.scan.range_m.get(d).copied().unwrap_or(0.0);
            let refl = sim
                .scan
                .reflectivity
                .as_ref()
                .and_then(|f| f.get(d))
                .copied()
                .unwrap_or(0);
            let mm = if range_m > 0.0 {
                (f64::from(range_m) * 1000.0).round() as u32
            } else {
                0
            };
            if let Some(x) = out.range.get_mut(s) {
                *x = mm;
            }
            if let Some(x) = out.reflectivity.get_mut(s) {
                *x = refl.min(255) as u8;
            }
            if let Some(x) = out.signal.get_mut(s) {
                *x = if mm > 0 { refl.saturating_mul(3) } else { 0 };
            }
            if let Some(x) = out.near_ir.get_mut(s) {
                *x = 300 + (refl / 4);
            }
        }
    }
    for v in 0..w {
        if let Some(t) = out.timestamps_ns.get_mut(v) {
            *t = column_sensor_ns(v);
        }
        if let Some(m) = out.measurement_ids.get_mut(v) {
            *m = v as u16;
        }
        if let Some(st) = out.status.get_mut(v) {
            *st = status_valid;
        }
    }
}

#[cfg(test)]
mod tremor_tests {
    use super::*;

    fn settings(model: TremorModel) -> Settings {
        Settings {
            tremor_model: model,
            ..Settings::default()
        }
    }

    /// The default model is the one sinusoid the scene renders, formula for formula.
    #[test]
    fn the_default_is_the_scenes_sinusoid() {
        let phase = [[0.3, 1.7, 4.0], [2.0, 0.1, 5.5]];
        let paths =
            TremorPaths::draw(&settings(TremorModel::default()), &phase, &[1.5, 1.5]).unwrap();
        assert!(tremor_is_default(&paths));
        for (hold, ph) in phase.iter().enumerate() {
            for i in 0..50 {
                let dt = i as f64 * 0.0317;
                let w = std::f64::consts::TAU * TREMOR_HZ * dt;
                let want = Vector3::new((w + ph[0]).sin(), (w + ph[1]).sin(), (w + ph[2]).sin())
                    * TREMOR_M;
                assert_eq!(paths.shift(hold, dt), want);
            }
        }
    }

    /// Several sinusoids keep one sinusoid's variance (`tremor_m²/2` per axis); a random walk's
    /// variance grows as `tremor_m²` per second; both over many holds.
    #[test]
    fn other_tremors_have_the_stated_size() {
        let holds = 400;
        let phase = vec![[0.0; 3]; holds];
        let durations = vec![1.2; holds];
        let sines = TremorPaths::draw(
            &settings(TremorModel::Sines(vec![3.7, 6.1, 11.3])),
            &phase,
            &durations,
        )
        .unwrap();
        let walk =
            TremorPaths::draw(&settings(TremorModel::RandomWalk), &phase, &durations).unwrap();
        let (mut sine_sq, mut walk_sq, mut walk_start) = (0.0, 0.0, 0.0);
        for hold in 0..holds {
            sine_sq += sines.shift(hold, 0.77).norm_squared() / 3.0;
            walk_sq += walk.shift(hold, 1.0).norm_squared() / 3.0;
            walk_start += walk.shift(hold, 0.0).norm_squared();
        }
        let m2 = TREMOR_M * TREMOR_M;
        let sine_var = sine_sq / holds as f64;
        let walk_var = walk_sq / holds as f64;
        // 1200 draws of a variance: good to ±10 % at 2.6 standard errors.
        assert!((sine_var / (0.5 * m2) - 1.0).abs() < 0.1, "{sine_var}");
        assert!((walk_var / m2 - 1.0).abs() < 0.12, "{walk_var}");
        assert_eq!(walk_start, 0.0);
    }

    #[test]
    fn bad_frequencies_are_refused() {
        for hz in [vec![], vec![0.0], vec![f64::NAN, 9.0]] {
            let r = TremorPaths::draw(&settings(TremorModel::Sines(hz)), &[[0.0; 3]], &[1.0]);
            assert!(matches!(
                r,
                Err(RecordingError::Setting {
                    field: "tremor_model",
                    ..
                })
            ));
        }
    }
}
