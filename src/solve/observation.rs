//! The [`Observation`]: what the detector publishes for one board hold and what the solver keeps
//! (and persists). Plain data, serde-serialisable.

use nalgebra::{Isometry3, Matrix4, Matrix6, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// One detected inner corner.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Corner {
    /// Board index [c, r]: the corner at (c·s, r·s, 0) in the board frame.
    pub index: [u32; 2],
    /// Pixel ((0, 0) = centre of the top-left pixel).
    pub pixel: Vector2<f64>,
}

/// One LiDAR return on the board, with its beam, so noise can be modelled along the beam.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LidarPoint {
    /// The point, LiDAR sensor frame: `origin + range · direction`.
    pub p_in_lidar: Vector3<f64>,
    /// Where the beam starts (the Ouster beam origin is offset from the sensor origin), LiDAR frame.
    pub beam_origin_in_lidar: Vector3<f64>,
    /// Unit beam direction, LiDAR frame.
    pub beam_direction_in_lidar: Vector3<f64>,
    /// Measured range along the beam from its origin, metres.
    pub range_m: f64,
}

/// A plane `n · p = d` with unit `n`, and the covariance of `[n; d]` (4×4, rank 3: no variance of `n`
/// along itself).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlaneFit {
    /// Unit normal, oriented away from the sensor (so `d > 0`).
    pub normal: Vector3<f64>,
    /// Distance of the plane from the frame origin along `normal`, metres.
    pub d_m: f64,
    /// Covariance of `[n_x, n_y, n_z, d]`.
    pub covariance: Matrix4<f64>,
    /// RMS of the fit's residuals along the beams, metres.
    pub rms_m: f64,
}

/// One board hold seen by both sensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Host time of the camera frame, ns since the unix epoch.
    pub host_time_ns: u64,
    /// Detected inner corners.
    pub corners: Vec<Corner>,
    /// The detector's estimate of the corner noise (1σ per pixel coordinate).
    pub sigma_px: f64,
    /// The board's pose from the corners (planar PnP).
    pub camera_from_board: Isometry3<f64>,
    /// Covariance of `camera_from_board` (left perturbation, [ω, t]).
    pub camera_from_board_covariance: Matrix6<f64>,
    /// The board's LiDAR returns (its face, edges excluded).
    pub lidar_points: Vec<LidarPoint>,
    /// Returns on the board's edges (the last on the board before a neighbour on the scan grid
    /// misses it), if the extractor found them: the ML adjustment's optional outline evidence
    /// (`MlConfig::board_edges`, [`crate::solve::model`]).
    pub lidar_edge_points: Vec<LidarPoint>,
    /// The plane fitted to `lidar_points`, LiDAR frame.
    pub lidar_plane: PlaneFit,
    /// The extractor's estimate of the range noise (1σ along the beam), metres.
    pub sigma_range_m: f64,
    /// The scatter of the camera frames' board poses within the hold (what the averaged pose keeps
    /// of the hand's tremor is this over the frame count). Empty (zero samples) when the
    /// observation is not an average over frames.
    pub camera_scatter: WithinHoldScatter,
    /// The scatter of the LiDAR scans' board planes within the hold. Empty when not measured.
    pub lidar_scatter: WithinHoldScatter,
}

/// How much one sensor's per-sample board measurements (a camera frame's PnP pose, a LiDAR scan's
/// plane) scatter within a hold, in the three directions a plane can show: the tilt of the board
/// about its in-plane axes and its offset along its normal at the board's centre. The scatter is
/// the hand's tremor plus the per-sample measurement noise; the latter is given separately (the
/// mean of the samples' own covariances) so that the tremor is `scatter − noise`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct WithinHoldScatter {
    /// Samples the hold's measurement averages (frames or scans); below 2 nothing was measured.
    pub samples: u32,
    /// Sample variance (n − 1 denominator) of the tilt, mean over the two in-plane axes, rad².
    pub tilt_variance_rad2: f64,
    /// Sample variance of the offset along the normal at the board's centre, m².
    pub offset_variance_m2: f64,
    /// The per-sample measurement noise's share of `tilt_variance_rad2`, rad².
    pub noise_tilt_variance_rad2: f64,
    /// The per-sample measurement noise's share of `offset_variance_m2`, m².
    pub noise_offset_variance_m2: f64,
    /// How consecutive samples of the hold co-vary: what tells how much of the tremor a mean of
    /// the samples keeps (see [`crate::solve::ml::MeasuredTremor`]). `None` in observations
    /// written before it was measured (schema version 2), and when fewer than three samples
    /// were taken in time order.
    #[serde(default)]
    pub lag_one: Option<LagOneCovariance>,
}

/// The lag-one autocovariance of one sensor's samples within a hold, in time order, about their
/// mean: `Σ_{i<K} (y_i − ȳ)(y_{i+1} − ȳ)` over the `K − 1` neighbouring pairs (a sum, not a
/// mean, so that holds pool by adding), with the samples' spacing. A hand's tremor moves the
/// board between samples by less than its full swing when the samples follow one another
/// closely (or alias to a slow swing), and then neighbours agree beyond the noise; independent
/// samples give `−S/K` of their sum of squares `S` (the mean's subtraction).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LagOneCovariance {
    /// Sum of the neighbouring products of the tilt (mean over the two in-plane axes), rad².
    pub tilt_sum_rad2: f64,
    /// Sum of the neighbouring products of the offset along the normal, m².
    pub offset_sum_m2: f64,
    /// Mean time between consecutive samples, s (the hold's span over `K − 1`).
    pub sample_period_s: f64,
}

impl WithinHoldScatter {
    /// Whether the scatter was measured (two samples or more, finite values).
    pub fn is_measured(&self) -> bool {
        self.samples >= 2
            && [
                self.tilt_variance_rad2,
                self.offset_variance_m2,
                self.noise_tilt_variance_rad2,
                self.noise_offset_variance_m2,
            ]
            .iter()
            .all(|v| v.is_finite() && *v >= 0.0)
    }
}

impl Observation {
    /// The board plane in the camera frame from `camera_from_board` (board z = 0, normal = board z,
    /// which points away from the camera), with its covariance propagated from the pose's.
    pub fn camera_plane(&self) -> PlaneFit {
        crate::solve::plane::plane_from_pose(
            &self.camera_from_board,
            &self.camera_from_board_covariance,
        )
    }
}

impl crate::ipc::WireMessage for Observation {
    // Bump when a field is added, removed or changes type: the solver refuses other versions.
    // 2: `camera_scatter` and `lidar_scatter` added.
    // 3: `WithinHoldScatter::lag_one` added.
    const SCHEMA_VERSION: u32 = 3;
}
