//! Holds: the stretches of the camera stream where the technician held the board still, and one
//! [`Observation`] per hold from the frames and scans inside it.
//!
//! The camera sees the board 30 times a second with a pose and covariance (planar PnP); a LiDAR
//! scan sweeps it in a few milliseconds once every 100 ms. A hold is a run of frames whose poses
//! stay, relative to the run's mean, within the PnP's own uncertainty plus a tremor allowance
//! (a hand-held board shakes by a millimetre to a few: the allowance lets 5 mm through); it must
//! last [`HoldConfig::min_hold_ns`]. What so wide an allowance would also let in is taken out
//! when the run closes: its ends where a frame is off the run's median centre by more than the
//! run's own measured scatter (the move slowing into the hold, speeding out of it), and a drift
//! of the centre (a slow move): a run whose least-squares line drifts by more than
//! [`HoldConfig::max_drift_translation_m`], significantly against the run's scatter about it,
//! keeps only its longest flat stretch.
//! Only scans whose board columns were measured (sensor clock, mapped to the host clock by the
//! [`ClockOffsetEstimator`]) between two still frames of the hold are used: a board that moved
//! during a scan is thereby skipped, since the frames around that scan disagree and end the hold.
//!
//! The observation is emitted once the hold has ended (motion, a gap in the detections, or
//! [`HoldConfig::max_hold_ns`] reached: then the rest of the hold is ignored, so a hold gives one
//! observation, not a stream of near-duplicates) and the LiDAR stream has passed its end.
//!
//! # The camera side of a hold
//!
//! Corners are averaged per index over the frames around the scans used, and the pose is the
//! mean on SE(3) of the frames' poses. Averaging N frames shrinks only the part of the corner
//! noise that changes from frame to frame: a still board gives nearly the same image every
//! frame, so much of a detector's error (the pattern, the lighting, the lens model) repeats. How
//! much survives is measured, not assumed: the per-index mean of the frames' own PnP residuals is
//! the residual of the averaged corners (each frame's pose follows the tremor, so the tremor does
//! not enter), and its spread over the 2m − 6 degrees of freedom is the averaged corners' noise.
//! The observation's σ_px is its robust (median-based) scale, what the ML adjustment's robust loss
//! and its noise re-estimate work with; the pose covariance is the frames' mean covariance
//! scaled by the sum-of-squares variance over the frames' σ² (it is `σ²(JᵀJ)⁻¹` and `J` barely
//! changes within a hold), since the mean pose is a least-squares one and carries the tails, plus
//! the frames' pose scatter over N (the tremor the mean keeps).
//! Measured on renders through the real detector (`averaged_corner_sigma_is_honest_on_renders`):
//! 3–6 frames at 640×400 keep 0.5–1.0 of a frame's σ (most of it repeats), and the σ reported
//! matches the averaged corners' error against the renderer's exact corners.
//!
//! Without per-corner residuals (another producer of [`FrameBoard`]), the frame-to-frame part is
//! taken from the corners' scatter across the hold, `s²`, and whatever the detector's σ claims
//! beyond it is taken as fixed, never less than [`HoldConfig::systematic_variance_fraction`] of
//! it: `σ_mean² = max(σ² − s², f·σ²) + s²/N`.
//!
//! # The LiDAR side
//!
//! The scans inside a hold must have seen one plate: the largest set of them whose planes agree
//! within the hold's tremor allowance and their fits' noise is kept, the rest (a box face or the
//! wall taken for the board in one scan, likelier on a noisy sensor) left out
//! (`HoldStats::scans_off_the_hold`). The board returns of the scans used are concatenated and
//! the plane refitted ([`fit_lidar_plane`]) with the scans' range σ; its covariance gets the
//! hold's tremor added: thousands of returns pin the plane at each scan's instant to a fraction
//! of a millimetre, finer than the board stays still. The tremor is measured, from the scatter
//! of the scans' own planes beyond their fit noise over their count, with
//! [`HoldConfig::lidar_tremor_sigma_m`] as its floor.
//!
//! # The within-hold scatter
//!
//! Both sides report how much their per-sample measurements scattered within the hold
//! ([`Observation::camera_scatter`], [`Observation::lidar_scatter`]): the frames' PnP poses and
//! the scans' planes, in tilt and offset at the board's centre, with their own noise beside it.
//! What exceeds the noise is the hand's tremor, which the ML adjustment counts in each hold's
//! disagreement between the two sensors ([`super::ml::MeasuredTremor`]).

use crate::board::Board;
use crate::geometry::{left_delta, perturb_left, skew};
use nalgebra::{Isometry3, Matrix3, Matrix6, Point3, SMatrix, Vector2, Vector3, Vector6};
use std::collections::{BTreeMap, VecDeque};

use super::pairing::{
    CameraDetection, ClockConfig, ClockOffsetEstimator, FrameBoard, LidarBoardScan, PacketTime,
};
use super::plane::fit_lidar_plane;
use super::{Corner, LidarPoint, Observation, WithinHoldScatter};

/// χ²₃ at 99.9 %: a pose change (rotation, or the board centre's displacement) whose Mahalanobis
/// distance² exceeds this is motion.
pub const STILL_CHI2_3DOF: f64 = 16.27;

/// Consecutive frames off a run's pose that make motion (see `HoldTracker::add_frame`).
pub const MOTION_CONFIRM_FRAMES: usize = 2;

/// SE(3) mean iterations (the poses of a hold are within millimetres of each other: two suffice,
/// the third is for safety).
const MEAN_ITERATIONS: usize = 3;

/// Scans kept waiting for their hold (10 s at 10 Hz): bounds memory when no hold ends.
const MAX_BUFFERED_SCANS: usize = 100;

/// Fewest corners kept after averaging (a homography's worth); fewer, and the best frame is used.
const MIN_AVERAGED_CORNERS: usize = 4;

/// The averaged corners' σ is never taken below this, pixels: the residual estimate of a hold
/// with few corners can come out implausibly small by chance.
const MIN_MEAN_CORNER_SIGMA_PX: f64 = 0.01;

/// Median absolute value of a standard normal variable.
const MAD_PER_SIGMA: f64 = 0.6745;

/// A gap between detections longer than this many camera frame periods ends a hold: one dropped
/// detection (two periods) plus the capture jitter. With [`HoldConfig::max_frame_gap_ns`] as the
/// floor, the same rule works for a 2 fps recording (gap 1.25 s) and a 30 fps stream (250 ms).
pub const MAX_GAP_FRAME_PERIODS: f64 = 2.5;

/// Frame intervals the frame-period estimate is the median of.
const FRAME_PERIOD_WINDOW: usize = 15;

/// Thresholds of the hold tracker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoldConfig {
    /// Tremor allowed in a still hold: displacement of the board's centre from the hold's pose,
    /// metres, at 99.9 % (3 dof). 10 mm ≈ 2.5 mm RMS per axis: a hand shakes a board by a
    /// millimetre to a few (a tired arm, a large board), and a sinusoidal tremor of amplitude `a`
    /// on each axis puts a frame up to `√3·a` off the mean, so 10 mm lets a 5 mm-amplitude tremor
    /// through. A slow move within this allowance is caught by the drift test
    /// ([`HoldConfig::max_drift_translation_m`]), a fast one by this test.
    pub tremor_translation_m: f64,
    /// Tremor allowed in a still hold: rotation, radians (0.5°: a few mm of tremor at the edge of
    /// an A3 sheet held at one side).
    pub tremor_rotation_rad: f64,
    /// A run of frames whose board centre drifts (least-squares line through the frames' centre
    /// against time, significant at 95 % against the run's own scatter about it) by more than
    /// this over the run is not all hold: its averaged pose would be smeared. The hold is its
    /// longest stretch that does not drift, if long enough. Metres.
    /// (The rotation is not tested: a planar PnP's rotation noise is large and strongly
    /// correlated with its translation, and a rotation that smears the board moves its centre's
    /// plane offset, or its edges, by less than the centre test sees at the board's size.)
    pub max_drift_translation_m: f64,
    /// Shortest hold that gives an observation, ns.
    pub min_hold_ns: u64,
    /// A hold that lasts this long gives its observation and the rest of it is ignored, ns.
    pub max_hold_ns: u64,
    /// Longest gap between frames with the board inside one hold (dropped detections), ns: the
    /// floor of the gap rule; the tracker allows [`MAX_GAP_FRAME_PERIODS`] times the camera's
    /// observed frame period when that is longer (a low frame rate). A gap is not evidence of
    /// motion (the stillness test across it is): detectors drop a tilted or partly occluded
    /// board in runs of a few frames, so the floor is 0.6 s rather than a few frame periods.
    pub max_frame_gap_ns: u64,
    /// Fewest LiDAR returns over the scans of a hold.
    pub min_lidar_points: usize,
    /// The board's tremor within a hold left in the LiDAR plane, 1σ along the normal, metres.
    /// The LiDAR samples the board once per scan for a few ms; a hand's 6–12 Hz tremor is
    /// aliased by 10 Hz scans rather than averaged, so the plane carries it while the camera's
    /// 30 fps mean does not. Added to the refitted plane's `d` variance.
    pub lidar_tremor_sigma_m: f64,
    /// The same for the normal's direction, radians (added to the tangent variance of `n`).
    pub lidar_tremor_sigma_rad: f64,
    /// Smallest fraction of a frame's corner variance taken as systematic (not reduced by
    /// averaging frames), see the module docs.
    pub systematic_variance_fraction: f64,
    /// The LiDAR clock offset estimator's settings.
    pub clock: ClockConfig,
}

impl Default for HoldConfig {
    fn default() -> Self {
        HoldConfig {
            tremor_translation_m: 0.010,
            tremor_rotation_rad: 0.5_f64.to_radians(),
            max_drift_translation_m: 0.003,
            min_hold_ns: 500_000_000,
            max_hold_ns: 4_000_000_000,
            max_frame_gap_ns: 600_000_000,
            min_lidar_points: 30,
            lidar_tremor_sigma_m: 0.0003,
            lidar_tremor_sigma_rad: 0.0003,
            systematic_variance_fraction: 0.1,
            clock: ClockConfig::default(),
        }
    }
}

/// Counts of what the tracker did, for logs and status.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct HoldStats {
    /// Holds that lasted long enough.
    pub holds: usize,
    /// Observations emitted.
    pub observations: usize,
    /// Holds without a scan of the board fully inside them.
    pub holds_without_lidar: usize,
    /// Holds whose scans had too few returns or no plane.
    pub holds_with_too_few_returns: usize,
    /// Scans with the board that straddled a hold's start or end (the board moved during them).
    pub scans_straddling_motion: usize,
    /// Camera frames whose pose was ambiguous (treated as frames without the board).
    pub ambiguous_frames: usize,
    /// Scans inside a hold whose plane disagreed with the hold's other scans beyond the
    /// tremor allowance and their fit noise (another plate taken for the board), left out.
    pub scans_off_the_hold: usize,
    /// Runs of frames within the tremor allowance that drifted (a slow move, or a move creeping
    /// into or out of a hold): trimmed to their flat stretch, or dropped.
    pub drifting_runs: usize,
}

#[derive(Debug, Clone)]
struct TimedFrame {
    t_ns: u64,
    board: FrameBoard,
}

/// The run of still frames being tracked.
#[derive(Debug, Clone)]
struct Run {
    frames: Vec<TimedFrame>,
    anchor: Isometry3<f64>,
    delta_sum: Vector6<f64>,
    count: usize,
    first_ns: u64,
    last_ns: u64,
    /// Already handed over (it reached `max_hold_ns`): the rest of it is ignored.
    emitted: bool,
    /// A frame off the run's pose, not yet confirmed as motion by the next one.
    suspect: Option<TimedFrame>,
    /// The least-squares line of the frames' pose against time.
    trend: Trend,
}

/// Running sums of a least-squares line `x(t) = x₀ + v t` through the frames' board centre
/// (relative to the run's anchor, camera frame) against time: the drift test.
#[derive(Debug, Clone, Default)]
struct Trend {
    n: f64,
    st: f64,
    stt: f64,
    sx: Vector3<f64>,
    stx: Vector3<f64>,
    sxx: Matrix3<f64>,
}

/// Fewest frames the drift test judges: the line and its residual scatter need a few degrees of
/// freedom (n − 2 per axis).
const MIN_TREND_FRAMES: usize = 8;

/// χ²₃ at 95 % (the limit of [`flat_threshold_3dof`] with many frames): a stretch of frames is
/// flat (a hold) when its line's slope is less significant than that, or drifts by less than the
/// allowance. Strict, since a run admitted by the tremor
/// allowance may carry the end of the move into it or the start of the move out of it (a hand
/// slows down into a hold and speeds up out of it); a truly still run fails it 5 % of the time
/// and then loses a few frames at an end, not the hold.
const FLAT_CHI2_3DOF: f64 = 7.81;

/// F(3, k) at 95 % for k = 1..=20 denominator degrees of freedom (standard tables), then at
/// k = 24, 30, 40, 60, 120; beyond, `FLAT_CHI2_3DOF / 3`.
const F3_95: [(f64, f64); 25] = [
    (1.0, 215.7),
    (2.0, 19.16),
    (3.0, 9.28),
    (4.0, 6.59),
    (5.0, 5.41),
    (6.0, 4.76),
    (7.0, 4.35),
    (8.0, 4.07),
    (9.0, 3.86),
    (10.0, 3.71),
    (11.0, 3.59),
    (12.0, 3.49),
    (13.0, 3.41),
    (14.0, 3.34),
    (15.0, 3.29),
    (16.0, 3.24),
    (17.0, 3.20),
    (18.0, 3.16),
    (19.0, 3.13),
    (20.0, 3.10),
    (24.0, 3.01),
    (30.0, 2.92),
    (40.0, 2.84),
    (60.0, 2.76),
    (120.0, 2.68),
];

/// The 95 % point of the drift statistic `S_tt vᵀ R̂⁻¹ v` when `R̂` is estimated from `m`
/// residual degrees of freedom: Hotelling's T²(3, m) = 3m/(m − 2) · F(3, m − 2), not χ²₃. A
/// 3 × 3 covariance from the 8 residuals of a 10-frame run is so uncertain that χ²₃'s 7.81 is
/// exceeded by about a third of truly still runs (T² gives 19.0 there); with many frames it
/// tends to χ²₃. `None`: too few degrees of freedom to judge.
fn flat_threshold_3dof(m: f64) -> Option<f64> {
    let k = m - 2.0;
    if k < 1.0 {
        return None;
    }
    let f = match F3_95.iter().position(|&(kk, _)| kk >= k) {
        Some(0) => F3_95.first().map_or(FLAT_CHI2_3DOF / 3.0, |&(_, f)| f),
        // Linear in 1/k between table rows (how F quantiles are interpolated).
        Some(i) => match (F3_95.get(i - 1), F3_95.get(i)) {
            (Some(&(k0, f0)), Some(&(k1, f1))) => {
                let w = (1.0 / k0 - 1.0 / k) / (1.0 / k0 - 1.0 / k1);
                f0 + w * (f1 - f0)
            }
            _ => FLAT_CHI2_3DOF / 3.0,
        },
        None => match F3_95.last() {
            Some(&(k0, f0)) => {
                let f_inf = FLAT_CHI2_3DOF / 3.0;
                f_inf + (f0 - f_inf) * k0 / k
            }
            None => FLAT_CHI2_3DOF / 3.0,
        },
    };
    Some(3.0 * m / k * f)
}

/// Median of χ²₃.
const MEDIAN_CHI2_3DOF: f64 = 2.366;

/// Bisections of the end trim's tremor variance (to 2⁻³⁰ of the allowance²).
const TREMOR_BISECTIONS: usize = 30;

/// Shortest run the drift test judges, s: over a fraction of a tremor period (a hand's tremor is
/// 4–12 Hz) a sinusoid looks like a line.
const MIN_TREND_SPAN_S: f64 = 0.3;

impl Trend {
    /// The sums of the frames in `self` but not in `earlier` (a prefix of them).
    fn minus(&self, earlier: &Trend) -> Trend {
        Trend {
            n: self.n - earlier.n,
            st: self.st - earlier.st,
            stt: self.stt - earlier.stt,
            sx: self.sx - earlier.sx,
            stx: self.stx - earlier.stx,
            sxx: self.sxx - earlier.sxx,
        }
    }

    fn push(&mut self, t_s: f64, x: &Vector3<f64>) {
        self.n += 1.0;
        self.st += t_s;
        self.stt += t_s * t_s;
        self.sx += x;
        self.stx += x * t_s;
        self.sxx += x * x.transpose();
    }

    /// Whether the line's drift over `span_s` exceeds `allowance_m` significantly: `|v|·span`
    /// above the allowance and `S_tt vᵀ R⁻¹ v` above its 95 % point ([`flat_threshold_3dof`]:
    /// `R` is estimated), `R` the 3×3 covariance of the residuals about the line (the tremor and
    /// the PnP noise, measured: anisotropic and correlated across axes, a far board's depth is
    /// noisier than its position across the image).
    fn drifts(&self, span_s: f64, allowance_m: f64) -> bool {
        let n = self.n;
        if n < MIN_TREND_FRAMES as f64 || span_s < MIN_TREND_SPAN_S {
            return false;
        }
        let Some(chi2_threshold) = flat_threshold_3dof(n - 2.0) else {
            return false;
        };
        let s_tt = self.stt - self.st * self.st / n;
        if s_tt <= 0.0 {
            return false;
        }
        let v = (self.stx - self.sx * (self.st / n)) / s_tt;
        let s_xx = self.sxx - self.sx * self.sx.transpose() / n;
        let residual = (s_xx - v * v.transpose() * s_tt) / (n - 2.0);
        let chi2 = mahalanobis2(&v, &residual).map_or(0.0, |m| m * s_tt);
        v.norm() * span_s > allowance_m && chi2 > chi2_threshold
    }
}

impl Run {
    fn start(frame: TimedFrame) -> Run {
        Run {
            anchor: frame.board.pose.camera_from_board,
            delta_sum: Vector6::zeros(),
            count: 1,
            first_ns: frame.t_ns,
            last_ns: frame.t_ns,
            frames: vec![frame],
            emitted: false,
            suspect: None,
            trend: Trend::default(),
        }
    }

    /// Feeds the drift test with a frame (`centre_in_board` is the point whose drift counts).
    fn push_trend(&mut self, frame: &TimedFrame, centre_in_board: &Point3<f64>) {
        let pose = &frame.board.pose.camera_from_board;
        let centre = (pose * centre_in_board) - (self.anchor * centre_in_board);
        let t_s = frame.t_ns.saturating_sub(self.first_ns) as f64 * 1e-9;
        self.trend.push(t_s, &centre);
    }

    fn mean(&self) -> Isometry3<f64> {
        perturb_left(&self.anchor, &(self.delta_sum / self.count.max(1) as f64))
    }

    fn add(&mut self, frame: TimedFrame) {
        self.delta_sum += left_delta(&self.anchor, &frame.board.pose.camera_from_board);
        self.count += 1;
        self.last_ns = frame.t_ns;
        if !self.emitted {
            self.frames.push(frame);
        }
    }
}

/// A hold that ended, waiting for the LiDAR stream to pass its end.
#[derive(Debug, Clone)]
struct ClosedHold {
    frames: Vec<TimedFrame>,
    start_ns: u64,
    end_ns: u64,
}

/// Segments the camera stream into holds and makes one [`Observation`] per hold from the frames
/// and the LiDAR scans inside it. Feed both streams in arrival order; observations come out of
/// the push calls and [`HoldTracker::finish`].
#[derive(Debug, Clone)]
pub struct HoldTracker {
    config: HoldConfig,
    centre_in_board: Point3<f64>,
    clock: ClockOffsetEstimator,
    run: Option<Run>,
    pending: Vec<ClosedHold>,
    scans: VecDeque<LidarBoardScan>,
    /// Host time (mapped from the sensor clock) of the first column of the newest scan: the
    /// LiDAR stream has delivered everything before it.
    lidar_progress_host_ns: Option<u64>,
    frame_period: FramePeriod,
    stats: HoldStats,
}

/// The camera's frame period, as the median of the latest intervals between frames (with or
/// without the board): robust to a dropped frame or a stall, and it follows a rate change.
#[derive(Debug, Clone, Default)]
struct FramePeriod {
    last_ns: Option<u64>,
    intervals: VecDeque<u64>,
}

impl FramePeriod {
    fn push(&mut self, t_ns: u64) {
        if let Some(last) = self.last_ns
            && t_ns > last
        {
            self.intervals.push_back(t_ns - last);
            while self.intervals.len() > FRAME_PERIOD_WINDOW {
                self.intervals.pop_front();
            }
        }
        self.last_ns = Some(self.last_ns.map_or(t_ns, |l| l.max(t_ns)));
    }

    fn median_ns(&self) -> Option<u64> {
        let mut v: Vec<u64> = self.intervals.iter().copied().collect();
        v.sort_unstable();
        v.get(v.len() / 2).copied()
    }
}

impl HoldTracker {
    /// A tracker for `board` (its outline's centre is the point whose motion is measured).
    pub fn new(board: &Board, config: HoldConfig) -> Self {
        let [x0, y0, x1, y1] = board.outline();
        HoldTracker {
            config,
            centre_in_board: Point3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0),
            clock: ClockOffsetEstimator::new(config.clock),
            run: None,
            pending: Vec::new(),
            scans: VecDeque::new(),
            lidar_progress_host_ns: None,
            frame_period: FramePeriod::default(),
            stats: HoldStats::default(),
        }
    }

    /// The LiDAR clock offset estimator (fed with every packet time seen).
    pub fn clock(&self) -> &ClockOffsetEstimator {
        &self.clock
    }

    /// What the tracker did so far.
    pub fn stats(&self) -> HoldStats {
        self.stats
    }

    /// A packet's times, for the clock offset (the driver may feed every packet; the scans'
    /// first and last packets are fed by [`HoldTracker::push_scan`] anyway).
    pub fn observe_packet(&mut self, packet: PacketTime) {
        self.clock.push(packet.sensor_ns, packet.host_ns);
    }

    /// The camera's frame period as observed so far (median of the latest intervals), ns.
    pub fn frame_period_ns(&self) -> Option<u64> {
        self.frame_period.median_ns()
    }

    /// The longest gap between detections inside one hold: the configured floor or
    /// [`MAX_GAP_FRAME_PERIODS`] frame periods, whichever is longer.
    pub fn max_frame_gap_ns(&self) -> u64 {
        let from_rate = self
            .frame_period
            .median_ns()
            .map_or(0, |p| (p as f64 * MAX_GAP_FRAME_PERIODS) as u64);
        self.config.max_frame_gap_ns.max(from_rate)
    }

    /// A camera frame, with or without the board. Returns the observations that became complete.
    pub fn push_camera(&mut self, detection: CameraDetection) -> Vec<Observation> {
        let t = detection.host_time_ns;
        self.frame_period.push(t);
        let max_gap = self.max_frame_gap_ns();
        let board = match detection.board {
            Some(b) if b.pose.is_ambiguous() => {
                // The pose may be the mirror one: not a measurement, and not evidence of motion.
                self.stats.ambiguous_frames += 1;
                None
            }
            other => other,
        };
        let gap_exceeded = self
            .run
            .as_ref()
            .is_some_and(|r| t.saturating_sub(r.last_ns) > max_gap);
        if gap_exceeded {
            tracing::debug!(
                t_ns = t,
                max_gap_ns = max_gap,
                "hold ended by a gap in the detections"
            );
            self.close_run();
        }
        if let Some(board) = board {
            self.add_frame(TimedFrame { t_ns: t, board });
            self.check_max_hold();
        }
        self.emit_ready()
    }

    /// Motion is a pose change confirmed by [`MOTION_CONFIRM_FRAMES`] consecutive frames: the
    /// PnP's covariance is a linearisation with heavier tails than it says, so a single frame
    /// off the run is dropped rather than allowed to split a hold.
    fn add_frame(&mut self, frame: TimedFrame) {
        let Some(run) = &self.run else {
            self.run = Some(self.start_run(frame));
            return;
        };
        if self.is_still(run, &frame) {
            let centre = self.centre_in_board;
            if let Some(run) = &mut self.run {
                run.suspect = None;
                run.push_trend(&frame, &centre);
                run.add(frame);
            }
            return;
        }
        let confirmed = run.suspect.is_some() || MOTION_CONFIRM_FRAMES <= 1;
        if !confirmed {
            if let Some(run) = &mut self.run {
                run.suspect = Some(frame);
            }
            return;
        }
        let suspect = self.run.as_mut().and_then(|r| r.suspect.take());
        tracing::debug!(t_ns = frame.t_ns, "motion confirmed");
        self.close_run();
        match suspect {
            Some(first_moving) => {
                let mut new = self.start_run(first_moving);
                if self.is_still(&new, &frame) {
                    new.push_trend(&frame, &self.centre_in_board);
                    new.add(frame);
                    self.run = Some(new);
                } else {
                    self.run = Some(self.start_run(frame));
                }
            }
            None => self.run = Some(self.start_run(frame)),
        }
    }

    fn start_run(&self, frame: TimedFrame) -> Run {
        let mut run = Run::start(frame.clone());
        run.push_trend(&frame, &self.centre_in_board);
        run
    }

    /// Drops the frames at either end of a run whose board centre is off the run's (median)
    /// centre by more than the run's own scatter allows: the tremor allowance that admits a
    /// shaking hand's frames also admits the last ones of the move into the hold and the first of
    /// the move out of it. The scatter is measured: each frame's PnP covariance plus the tremor,
    /// an isotropic variance that puts the frames' median Mahalanobis distance² at χ²₃'s median
    /// (robust to the ends being judged), and an end frame is off beyond [`STILL_CHI2_3DOF`].
    fn trim_ends(&self, mut frames: Vec<TimedFrame>) -> Vec<TimedFrame> {
        if frames.len() < MIN_TREND_FRAMES {
            return frames;
        }
        let c = self.centre_in_board;
        let centres: Vec<(Vector3<f64>, Matrix3<f64>)> = frames
            .iter()
            .map(|f| {
                let pose = &f.board.pose.camera_from_board;
                let p = (pose * c).coords;
                let mut j = SMatrix::<f64, 3, 6>::zeros();
                j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&p)));
                j.fixed_view_mut::<3, 3>(0, 3)
                    .copy_from(&Matrix3::identity());
                (p, j * f.board.pose.covariance * j.transpose())
            })
            .collect();
        let median = |mut v: Vec<f64>| {
            v.sort_unstable_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0)
        };
        let m = Vector3::from_fn(|k, _| median(centres.iter().map(|(p, _)| p[k]).collect()));
        // The tremor variance that puts the frames' median Mahalanobis distance² at χ²₃'s median
        // (bisection: the median falls as the variance grows).
        let median_d2 = |tremor: f64| {
            median(
                centres
                    .iter()
                    .map(|(p, cov)| {
                        mahalanobis2(&(p - m), &(cov + Matrix3::identity() * tremor))
                            .unwrap_or(f64::INFINITY)
                    })
                    .collect(),
            )
        };
        let (mut lo_var, mut hi_var) = (0.0, self.config.tremor_translation_m.powi(2));
        let tremor = if median_d2(0.0) <= MEDIAN_CHI2_3DOF {
            0.0
        } else {
            for _ in 0..TREMOR_BISECTIONS {
                let mid = 0.5 * (lo_var + hi_var);
                if median_d2(mid) > MEDIAN_CHI2_3DOF {
                    lo_var = mid;
                } else {
                    hi_var = mid;
                }
            }
            hi_var
        };
        let off = |k: usize| {
            centres.get(k).is_some_and(|(p, cov)| {
                mahalanobis2(&(p - m), &(cov + Matrix3::identity() * tremor))
                    .is_none_or(|d| d > STILL_CHI2_3DOF)
            })
        };
        let mut lo = 0;
        let mut hi = frames.len();
        while lo < hi && off(lo) {
            lo += 1;
        }
        while hi > lo && off(hi - 1) {
            hi -= 1;
        }
        if lo > 0 || hi < frames.len() {
            tracing::debug!(
                dropped_first = lo,
                dropped_last = frames.len() - hi,
                "run's ends off its centre"
            );
        }
        frames.truncate(hi);
        frames.drain(..lo);
        frames
    }

    /// The frames of a closed run that make a hold, by the drift test: a run that drifts is a
    /// slow move, or a hold with the end of the move into it or the start of the move out of it
    /// creeping in. Its longest stretch that is flat ([`flat_threshold_3dof`]) is the hold, if it
    /// lasts [`HoldConfig::min_hold_ns`].
    fn still_part(&mut self, frames: Vec<TimedFrame>) -> Option<Vec<TimedFrame>> {
        let allowance = self.config.max_drift_translation_m;
        let span_ns = |f: &[TimedFrame]| match (f.first(), f.last()) {
            (Some(a), Some(b)) => b.t_ns.saturating_sub(a.t_ns),
            _ => 0,
        };
        // Cumulative sums, so that any stretch's line is a difference of two (a max hold has a
        // few hundred frames at most: the n²/2 stretches are cheap).
        let first = frames.first()?;
        let mut probe = Run::start(first.clone());
        let mut cumulative = vec![Trend::default()];
        for f in &frames {
            probe.push_trend(f, &self.centre_in_board);
            cumulative.push(probe.trend.clone());
        }
        if !probe
            .trend
            .drifts(span_ns(&frames) as f64 * 1e-9, allowance)
        {
            return (span_ns(&frames) >= self.config.min_hold_ns).then_some(frames);
        }
        self.stats.drifting_runs += 1;
        let n = frames.len();
        for len in (MIN_TREND_FRAMES..=n).rev() {
            for start in 0..=(n - len) {
                let (Some(window), Some(lo), Some(hi)) = (
                    frames.get(start..start + len),
                    cumulative.get(start),
                    cumulative.get(start + len),
                ) else {
                    continue;
                };
                let span = span_ns(window);
                if span < self.config.min_hold_ns {
                    continue;
                }
                if !hi.minus(lo).drifts(span as f64 * 1e-9, allowance) {
                    tracing::debug!(
                        frames = n,
                        kept_from = start,
                        kept = len,
                        "run of frames drifts: its flat stretch is the hold"
                    );
                    return Some(window.to_vec());
                }
            }
        }
        tracing::debug!(frames = n, "run of frames drifts: a slow move");
        None
    }

    /// A LiDAR scan, with or without the board. Returns the observations that became complete.
    pub fn push_scan(&mut self, scan: LidarBoardScan) -> Vec<Observation> {
        self.observe_packet(scan.first_packet);
        self.observe_packet(scan.last_packet);
        if let Some(first) = self.clock.to_host_ns(scan.first_packet.sensor_ns) {
            self.lidar_progress_host_ns =
                Some(self.lidar_progress_host_ns.map_or(first, |p| p.max(first)));
        }
        if scan.board.is_some() {
            self.scans.push_back(scan);
            while self.scans.len() > MAX_BUFFERED_SCANS {
                self.scans.pop_front();
            }
        }
        self.emit_ready()
    }

    /// The end of both streams: closes the current hold and emits every pending observation.
    pub fn finish(&mut self) -> Vec<Observation> {
        self.close_run();
        let pending = std::mem::take(&mut self.pending);
        let out = pending
            .into_iter()
            .filter_map(|h| self.observe_hold(&h))
            .collect();
        self.scans.clear();
        out
    }

    /// Whether a frame is within the noise and the tremor allowance of the run's mean pose.
    fn is_still(&self, run: &Run, frame: &TimedFrame) -> bool {
        let (rot, centre) = self.stillness(run, frame);
        let still = rot.is_some_and(|m| m <= STILL_CHI2_3DOF)
            && centre.is_some_and(|m| m <= STILL_CHI2_3DOF);
        if !still {
            tracing::debug!(
                t_ns = frame.t_ns,
                rotation_chi2 = rot,
                centre_chi2 = centre,
                run_frames = run.count,
                "frame off the run's pose"
            );
        }
        still
    }

    /// Mahalanobis distances² (3 dof each) of a frame's rotation and board-centre displacement
    /// from the run's mean pose.
    fn stillness(&self, run: &Run, frame: &TimedFrame) -> (Option<f64>, Option<f64>) {
        let mean = run.mean();
        let pose = &frame.board.pose.camera_from_board;
        // The mean of n frames has about 1/n of a frame's covariance, and of its tremor: a frame
        // is compared with the mean, so both spreads count (1 + 1/n) times.
        let spread = 1.0 + 1.0 / run.count.max(1) as f64;
        let cov = frame.board.pose.covariance * spread;
        let delta = left_delta(&mean, pose);
        let omega = delta.fixed_rows::<3>(0).into_owned();
        // Tremor as a covariance whose 99.9 % bound is the allowance.
        let tremor_rot = spread * self.config.tremor_rotation_rad.powi(2) / STILL_CHI2_3DOF;
        let tremor_t = spread * self.config.tremor_translation_m.powi(2) / STILL_CHI2_3DOF;
        let rot_cov = cov.fixed_view::<3, 3>(0, 0).into_owned() + Matrix3::identity() * tremor_rot;
        // The board centre's displacement, δp = −[p]× ω + t to first order.
        let p = (pose * self.centre_in_board).coords;
        let displacement = (pose * self.centre_in_board) - (mean * self.centre_in_board);
        let mut j = SMatrix::<f64, 3, 6>::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&p)));
        j.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&Matrix3::identity());
        let centre_cov = j * cov * j.transpose() + Matrix3::identity() * tremor_t;
        (
            mahalanobis2(&omega, &rot_cov),
            mahalanobis2(&displacement, &centre_cov),
        )
    }

    fn check_max_hold(&mut self) {
        let reached = self.run.as_ref().is_some_and(|r| {
            !r.emitted && r.last_ns.saturating_sub(r.first_ns) >= self.config.max_hold_ns
        });
        if !reached {
            return;
        }
        let Some(frames) = self.run.as_mut().map(|run| {
            run.emitted = true;
            std::mem::take(&mut run.frames)
        }) else {
            return;
        };
        self.push_hold(frames);
    }

    /// Queues the still part of a run's frames as a hold.
    fn push_hold(&mut self, frames: Vec<TimedFrame>) {
        let frames = self.trim_ends(frames);
        let Some(frames) = self.still_part(frames) else {
            return;
        };
        if let (Some(first), Some(last)) = (frames.first(), frames.last()) {
            let (start_ns, end_ns) = (first.t_ns, last.t_ns);
            self.stats.holds += 1;
            self.pending.push(ClosedHold {
                frames,
                start_ns,
                end_ns,
            });
        }
    }

    fn close_run(&mut self) {
        let Some(run) = self.run.take() else {
            return;
        };
        let long_enough = run.last_ns.saturating_sub(run.first_ns) >= self.config.min_hold_ns;
        tracing::debug!(
            start_ns = run.first_ns,
            end_ns = run.last_ns,
            frames = run.count,
            long_enough,
            already_emitted = run.emitted,
            "still run closed"
        );
        if !run.emitted && long_enough {
            self.push_hold(run.frames);
        }
    }

    /// Observations of the closed holds the LiDAR stream has passed; prunes scans no hold needs.
    fn emit_ready(&mut self) -> Vec<Observation> {
        let progress = self.lidar_progress_host_ns;
        let (ready, waiting): (Vec<ClosedHold>, Vec<ClosedHold>) =
            std::mem::take(&mut self.pending)
                .into_iter()
                .partition(|h| progress.is_some_and(|p| p > h.end_ns));
        self.pending = waiting;
        let out: Vec<Observation> = ready.iter().filter_map(|h| self.observe_hold(h)).collect();
        // Scans before the oldest hold still open (or waiting) are of no further use.
        let oldest = self
            .pending
            .iter()
            .map(|h| h.start_ns)
            .chain(self.run.as_ref().map(|r| r.first_ns))
            .min();
        if let Some(oldest) = oldest {
            while self.scans.front().is_some_and(|s| {
                self.clock
                    .to_host_ns(s.last_packet.sensor_ns)
                    .is_some_and(|end| end < oldest)
            }) {
                self.scans.pop_front();
            }
        }
        out
    }

    /// The host-time span of a scan's board columns.
    fn board_span_host(&self, scan: &LidarBoardScan) -> Option<(u64, u64)> {
        let board = scan.board.as_ref()?;
        let lo = board.column_sensor_ns.iter().min()?;
        let hi = board.column_sensor_ns.iter().max()?;
        Some((self.clock.to_host_ns(*lo)?, self.clock.to_host_ns(*hi)?))
    }

    fn observe_hold(&mut self, hold: &ClosedHold) -> Option<Observation> {
        let mut points: Vec<LidarPoint> = Vec::new();
        let mut edge_points: Vec<LidarPoint> = Vec::new();
        let mut variance_sum = 0.0;
        let mut used = 0usize;
        let (mut first_hit, mut last_hit) = (u64::MAX, 0u64);
        let mut inside = Vec::new();
        let mut straddling = 0usize;
        for (k, scan) in self.scans.iter().enumerate() {
            let Some((lo, hi)) = self.board_span_host(scan) else {
                continue;
            };
            if lo >= hold.start_ns && hi <= hold.end_ns {
                inside.push(k);
            } else if lo <= hold.end_ns && hi >= hold.start_ns {
                straddling += 1;
            }
        }
        self.stats.scans_straddling_motion += straddling;
        let kept = self.consistent_scans(&inside);
        self.stats.scans_off_the_hold += inside.len() - kept.len();
        for scan in kept.iter().filter_map(|&k| self.scans.get(k)) {
            let (Some((lo, hi)), Some(board)) = (self.board_span_host(scan), scan.board.as_ref())
            else {
                continue;
            };
            points.extend_from_slice(&board.points);
            edge_points.extend_from_slice(&board.edge_points);
            variance_sum += board.sigma_range_m * board.sigma_range_m;
            used += 1;
            first_hit = first_hit.min(lo);
            last_hit = last_hit.max(hi);
        }
        if used == 0 {
            self.stats.holds_without_lidar += 1;
            tracing::debug!(
                start_ns = hold.start_ns,
                end_ns = hold.end_ns,
                "hold without a whole scan of the board"
            );
            return None;
        }
        let sigma_range_m = (variance_sum / used as f64).sqrt();
        let plane = (points.len() >= self.config.min_lidar_points)
            .then(|| fit_lidar_plane(&points, sigma_range_m))
            .flatten();
        let Some(mut lidar_plane) = plane else {
            self.stats.holds_with_too_few_returns += 1;
            tracing::debug!(points = points.len(), "hold with too few board returns");
            return None;
        };
        let lidar_scatter = self.lidar_scatter(&kept, &lidar_plane, &points);
        // The tremor the plane of the scans keeps: what their planes scatter by beyond their own
        // fit noise, over their count; never less than the configured allowance.
        let (tilt_var, offset_var) = if lidar_scatter.is_measured() {
            let k = f64::from(lidar_scatter.samples);
            (
                (lidar_scatter.tilt_variance_rad2 - lidar_scatter.noise_tilt_variance_rad2)
                    .max(0.0)
                    / k,
                (lidar_scatter.offset_variance_m2 - lidar_scatter.noise_offset_variance_m2)
                    .max(0.0)
                    / k,
            )
        } else {
            (0.0, 0.0)
        };
        let n = lidar_plane.normal;
        let tangent = Matrix3::identity() - n * n.transpose();
        let mut tremor = nalgebra::Matrix4::zeros();
        tremor
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(tangent * self.config.lidar_tremor_sigma_rad.powi(2).max(tilt_var)));
        tremor.m44 = self.config.lidar_tremor_sigma_m.powi(2).max(offset_var);
        lidar_plane.covariance += tremor;
        // The frames around the scans: the last at or before the first hit to the first at or
        // after the last hit, so the camera averages over the same stretch the LiDAR saw.
        let t_lo = hold
            .frames
            .iter()
            .map(|f| f.t_ns)
            .filter(|&t| t <= first_hit)
            .max()
            .unwrap_or(hold.start_ns);
        let t_hi = hold
            .frames
            .iter()
            .map(|f| f.t_ns)
            .filter(|&t| t >= last_hit)
            .min()
            .unwrap_or(hold.end_ns);
        let frames: Vec<&TimedFrame> = hold
            .frames
            .iter()
            .filter(|f| f.t_ns >= t_lo && f.t_ns <= t_hi)
            .collect();
        let camera = average_frames(
            &frames,
            self.config.systematic_variance_fraction,
            &self.centre_in_board,
        )?;
        self.stats.observations += 1;
        tracing::debug!(
            start_ns = hold.start_ns,
            end_ns = hold.end_ns,
            scans = used,
            lidar_points = points.len(),
            frames = frames.len(),
            corners = camera.corners.len(),
            frame_sigma_px = frames.first().map(|f| f.board.pose.sigma_px),
            mean_sigma_px = camera.sigma_px,
            "hold observation"
        );
        Some(Observation {
            host_time_ns: t_lo + (t_hi - t_lo) / 2,
            corners: camera.corners,
            sigma_px: camera.sigma_px,
            camera_from_board: camera.camera_from_board,
            camera_from_board_covariance: camera.covariance,
            lidar_points: points,
            lidar_edge_points: edge_points,
            lidar_plane,
            sigma_range_m,
            camera_scatter: camera.scatter,
            lidar_scatter,
        })
    }

    /// The scans among `inside` (indices into `self.scans`, all with the board, all within one
    /// hold) that saw the same plate: the largest set that agrees with one of them. Within a hold
    /// the board stays within the tremor allowance the camera's stillness test granted
    /// ([`HoldConfig::tremor_translation_m`], [`HoldConfig::tremor_rotation_rad`]), so two
    /// scans of it give planes that differ by no more than that and their fits' noise; a scan
    /// whose plane is off by more took another plate (a box face, the wall behind the holder, a
    /// board grown into the person holding it), which a noisier sensor makes likelier. Its
    /// returns would make the hold's plane a blend and its plane's offset would enter the
    /// measured tremor: on `planecal bench accuracy --recordings 20 --range-sigma-m 0.03` half
    /// the recordings measured 5–10 cm of LiDAR "tremor" per scan. With fewer than three scans
    /// no majority can be told: all are kept (the solver's plane-RMS gate judges the blend).
    fn consistent_scans(&self, inside: &[usize]) -> Vec<usize> {
        let planes: Vec<(usize, ScanPlane)> = inside
            .iter()
            .filter_map(|&k| Some((k, ScanPlane::of(self.scans.get(k)?.board.as_ref()?)?)))
            .collect();
        if planes.len() < 3 {
            return inside.to_vec();
        }
        let agrees = |a: &ScanPlane, b: &ScanPlane| {
            a.agrees_with(
                b,
                self.config.tremor_translation_m,
                self.config.tremor_rotation_rad,
            )
        };
        let Some((best, _)) = planes
            .iter()
            .map(|(_, a)| planes.iter().filter(|(_, b)| agrees(a, b)).count())
            .enumerate()
            .max_by_key(|&(i, n)| (n, std::cmp::Reverse(i)))
        else {
            return inside.to_vec();
        };
        let Some((_, anchor)) = planes.get(best) else {
            return inside.to_vec();
        };
        planes
            .iter()
            .filter(|(_, b)| agrees(anchor, b))
            .map(|&(k, _)| k)
            .collect()
    }

    /// The scatter of the per-scan planes of the scans a hold used (each refitted alone with its
    /// scan's σ) about the plane of all of them: tilt in the plane's tangent basis, offset along
    /// the normal at the returns' centroid (where the board's centre is, near enough).
    fn lidar_scatter(
        &self,
        kept: &[usize],
        joint: &super::PlaneFit,
        points: &[LidarPoint],
    ) -> WithinHoldScatter {
        let count = points.len().max(1) as f64;
        let centroid = points.iter().map(|p| p.p_in_lidar).sum::<Vector3<f64>>() / count;
        let (e1, e2) = super::plane::tangent_basis(&joint.normal);
        let mut samples: Vec<Vector3<f64>> = Vec::new();
        let mut times_ns: Vec<u64> = Vec::new();
        let mut noise = Vector3::zeros();
        for scan in kept.iter().filter_map(|&k| self.scans.get(k)) {
            let (Some((lo, hi)), Some(board)) = (self.board_span_host(scan), scan.board.as_ref())
            else {
                continue;
            };
            if board.points.len() < MIN_SCAN_PLANE_POINTS {
                continue;
            }
            let Some(plane) = fit_lidar_plane(&board.points, board.sigma_range_m) else {
                continue;
            };
            let n = if plane.normal.dot(&joint.normal) < 0.0 {
                -plane.normal
            } else {
                plane.normal
            };
            let d = if plane.normal.dot(&joint.normal) < 0.0 {
                -plane.d_m
            } else {
                plane.d_m
            };
            samples.push(Vector3::new(e1.dot(&n), e2.dot(&n), n.dot(&centroid) - d));
            times_ns.push(lo / 2 + hi / 2);
            let cn = plane.covariance.fixed_view::<3, 3>(0, 0).into_owned();
            let g = nalgebra::Vector4::new(centroid.x, centroid.y, centroid.z, -1.0);
            noise += Vector3::new(
                e1.dot(&(cn * e1)),
                e2.dot(&(cn * e2)),
                g.dot(&(plane.covariance * g)),
            );
        }
        scatter_of(&samples, &times_ns, &noise)
    }
}

/// Two scans' planes agree when they differ by at most the hold's tremor allowance and this many
/// standard deviations of their fits (the fits' covariances are a little optimistic about the
/// tilt on hand-held boards, `src/lidar/plane.rs`; a different plate is off by centimetres or
/// degrees, far beyond).
const SCAN_AGREEMENT_SIGMAS: f64 = 5.0;

/// One scan's board plane for the consistency test: the extractor's fit and its returns'
/// centroid.
#[derive(Debug, Clone, Copy)]
struct ScanPlane {
    fit: super::PlaneFit,
    centroid: Vector3<f64>,
}

impl ScanPlane {
    fn of(board: &super::pairing::ScanBoard) -> Option<ScanPlane> {
        if board.points.is_empty() || !board.plane.normal.iter().all(|v| v.is_finite()) {
            return None;
        }
        let centroid = board
            .points
            .iter()
            .map(|p| p.p_in_lidar)
            .sum::<Vector3<f64>>()
            / board.points.len() as f64;
        Some(ScanPlane {
            fit: board.plane,
            centroid,
        })
    }

    /// Offset along the normal at `p` (the plane's `n·p − d`) and its variance.
    fn offset_at(&self, p: &Vector3<f64>) -> (f64, f64) {
        let g = nalgebra::Vector4::new(p.x, p.y, p.z, -1.0);
        (
            self.fit.normal.dot(p) - self.fit.d_m,
            g.dot(&(self.fit.covariance * g)).max(0.0),
        )
    }

    /// Variance of the normal's direction (both tangent directions summed), rad².
    fn tilt_variance(&self) -> f64 {
        self.fit
            .covariance
            .fixed_view::<3, 3>(0, 0)
            .trace()
            .max(0.0)
    }

    /// Whether `other` sees the same plate within the allowances and the fits' noise: the
    /// angle between the normals, and each plane's offset at the midpoint of the centroids.
    fn agrees_with(&self, other: &ScanPlane, allowance_m: f64, allowance_rad: f64) -> bool {
        let k2 = SCAN_AGREEMENT_SIGMAS * SCAN_AGREEMENT_SIGMAS;
        let cos = self.fit.normal.dot(&other.fit.normal).clamp(-1.0, 1.0);
        let tilt2 = cos.acos().powi(2);
        let tilt_gate2 =
            allowance_rad * allowance_rad + k2 * (self.tilt_variance() + other.tilt_variance());
        let mid = 0.5 * (self.centroid + other.centroid);
        let (a, va) = self.offset_at(&mid);
        let (b, vb) = other.offset_at(&mid);
        let offset_gate2 = allowance_m * allowance_m + k2 * (va + vb);
        tilt2 <= tilt_gate2 && (a - b).powi(2) <= offset_gate2
    }
}

/// Fewest returns of one scan whose plane enters the within-hold scatter: a plane of a handful of
/// returns says little about the tilt.
const MIN_SCAN_PLANE_POINTS: usize = 20;

/// The within-hold scatter of samples `[tilt_1, tilt_2, offset]` taken at `times_ns` (same
/// order; the lag-one statistic needs them in time order, and is left out when they are not or
/// fewer than three), and the sum of their noise variances (same order).
fn scatter_of(
    samples: &[Vector3<f64>],
    times_ns: &[u64],
    noise_sum: &Vector3<f64>,
) -> WithinHoldScatter {
    let k = samples.len();
    if k < 2 {
        return WithinHoldScatter::default();
    }
    let mean = samples.iter().sum::<Vector3<f64>>() / k as f64;
    let var = samples
        .iter()
        .map(|v| (v - mean).component_mul(&(v - mean)))
        .sum::<Vector3<f64>>()
        / (k - 1) as f64;
    let noise = noise_sum / k as f64;
    let ordered = times_ns.len() == k && times_ns.windows(2).all(|w| w.first() < w.get(1));
    let lag_one = match (ordered, times_ns.first(), times_ns.last()) {
        (true, Some(first), Some(last)) if k >= 3 => {
            let lag = samples
                .windows(2)
                .filter_map(|w| Some((w.first()? - mean).component_mul(&(w.get(1)? - mean))))
                .sum::<Vector3<f64>>();
            Some(super::LagOneCovariance {
                tilt_sum_rad2: 0.5 * (lag.x + lag.y),
                offset_sum_m2: lag.z,
                sample_period_s: (last - first) as f64 * 1e-9 / (k - 1) as f64,
            })
        }
        _ => None,
    };
    WithinHoldScatter {
        samples: u32::try_from(k).unwrap_or(u32::MAX),
        tilt_variance_rad2: 0.5 * (var.x + var.y),
        offset_variance_m2: var.z,
        noise_tilt_variance_rad2: 0.5 * (noise.x + noise.y),
        noise_offset_variance_m2: noise.z,
        lag_one,
    }
}

/// The scatter of the frames' board poses about their mean `mean`: tilt about the board's x and
/// y, offset along its normal at `centre_in_board`, from each frame's left perturbation
/// `[ω, t]` off the mean (`tilt = Rᵀω`, offset `= ω·(p_c × n) + n·t`), with the frames' own PnP
/// covariances mapped the same way as the noise.
fn camera_scatter(
    frames: &[&TimedFrame],
    mean: &Isometry3<f64>,
    centre_in_board: &Point3<f64>,
) -> WithinHoldScatter {
    let r = mean.rotation.to_rotation_matrix().into_inner();
    let n = r * Vector3::z();
    let pc = (mean * centre_in_board).coords;
    let mut j = SMatrix::<f64, 3, 6>::zeros();
    j.fixed_view_mut::<1, 3>(0, 0)
        .copy_from(&(r * Vector3::x()).transpose());
    j.fixed_view_mut::<1, 3>(1, 0)
        .copy_from(&(r * Vector3::y()).transpose());
    j.fixed_view_mut::<1, 3>(2, 0)
        .copy_from(&pc.cross(&n).transpose());
    j.fixed_view_mut::<1, 3>(2, 3).copy_from(&n.transpose());
    let mut noise = Vector3::zeros();
    let samples: Vec<Vector3<f64>> = frames
        .iter()
        .map(|f| {
            noise += (j * f.board.pose.covariance * j.transpose()).diagonal();
            j * left_delta(mean, &f.board.pose.camera_from_board)
        })
        .collect();
    let times_ns: Vec<u64> = frames.iter().map(|f| f.t_ns).collect();
    scatter_of(&samples, &times_ns, &noise)
}

/// The corner noise of a hold's averaged corners, from the frames' own PnP residuals.
#[derive(Debug, Clone, Copy, PartialEq)]
struct MeanResidualNoise {
    /// Variance per coordinate from the sum of squares, px²: what a least-squares pose of the
    /// averaged corners is as uncertain as (tails included).
    rms_variance: f64,
    /// Variance per coordinate from the median absolute residual, px²: the scale of the bulk of
    /// the corners, which is what the ML adjustment's robust loss weights by and what its noise
    /// re-estimate (from the residuals within 3σ) measures. A corner next to a finger is off by
    /// tenths of a pixel where the rest are off by hundredths; the sum of squares is dominated by
    /// the few, the median is not.
    robust_variance: f64,
}

/// Each frame's residual is its corner error minus the part its pose absorbed, so the per-index
/// mean of the residuals over the frames is the residual of the averaged corners, carrying
/// exactly the error that survives averaging (what repeats from frame to frame in full, what
/// changes at 1/N) and none of the hand's tremor (each frame's own pose follows it). Over the
/// 2m − 6 degrees of freedom of a pose fit to m corners it gives the variance. `None` when a
/// frame's residuals do not line up with its corners or too few corners remain.
fn mean_residual_noise(
    frames: &[&TimedFrame],
    means: &BTreeMap<[u32; 2], Vector2<f64>>,
) -> Option<MeanResidualNoise> {
    let mut sums: BTreeMap<[u32; 2], Vector2<f64>> = BTreeMap::new();
    for f in frames {
        let residuals = &f.board.pose.residuals_px;
        if residuals.len() != f.board.corners.len() {
            return None;
        }
        for (c, r) in f.board.corners.iter().zip(residuals) {
            if means.contains_key(&c.index) {
                *sums.entry(c.index).or_insert_with(Vector2::zeros) += r;
            }
        }
    }
    let m = sums.len();
    if m < MIN_AVERAGED_CORNERS || m != means.len() {
        return None;
    }
    let n = frames.len() as f64;
    let components: Vec<f64> = sums.values().flat_map(|s| [s.x / n, s.y / n]).collect();
    let dof = (2 * m - 6) as f64;
    let rms_variance = components.iter().map(|c| c * c).sum::<f64>() / dof;
    let mut abs: Vec<f64> = components.iter().map(|c| c.abs()).collect();
    abs.sort_unstable_by(f64::total_cmp);
    let median = abs.get(abs.len() / 2).copied()?;
    // MAD of a normal sample is 0.6745 σ; the pose fit took 6 of the 2m dof.
    let robust_variance = (median / MAD_PER_SIGMA).powi(2) * (2 * m) as f64 / dof;
    (rms_variance.is_finite() && robust_variance.is_finite()).then_some(MeanResidualNoise {
        rms_variance,
        robust_variance,
    })
}

/// `vᵀ Σ⁻¹ v`, `None` when Σ is not positive definite.
fn mahalanobis2(v: &Vector3<f64>, cov: &Matrix3<f64>) -> Option<f64> {
    let chol = cov.cholesky()?;
    Some(v.dot(&chol.solve(v)))
}

/// The camera side of a hold.
#[derive(Debug, Clone, PartialEq)]
struct AveragedCamera {
    corners: Vec<Corner>,
    sigma_px: f64,
    camera_from_board: Isometry3<f64>,
    covariance: Matrix6<f64>,
    scatter: WithinHoldScatter,
}

/// Mean pose on SE(3), per-index mean corners and the honest σ of the mean (module docs).
fn average_frames(
    frames: &[&TimedFrame],
    systematic_fraction: f64,
    centre_in_board: &Point3<f64>,
) -> Option<AveragedCamera> {
    let middle = frames.get(frames.len() / 2)?;
    let n = frames.len();
    let best_frame = || AveragedCamera {
        corners: middle.board.corners.clone(),
        sigma_px: middle.board.pose.sigma_px,
        camera_from_board: middle.board.pose.camera_from_board,
        covariance: middle.board.pose.covariance,
        scatter: WithinHoldScatter::default(),
    };
    let mut mean = middle.board.pose.camera_from_board;
    for _ in 0..MEAN_ITERATIONS {
        let d = frames
            .iter()
            .map(|f| left_delta(&mean, &f.board.pose.camera_from_board))
            .sum::<Vector6<f64>>()
            / n as f64;
        mean = perturb_left(&mean, &d);
    }
    // Corners seen in every frame, averaged per index.
    let mut sums: BTreeMap<[u32; 2], (Vector2<f64>, usize)> = BTreeMap::new();
    for f in frames {
        for c in &f.board.corners {
            let e = sums.entry(c.index).or_insert((Vector2::zeros(), 0));
            e.0 += c.pixel;
            e.1 += 1;
        }
    }
    let means: BTreeMap<[u32; 2], Vector2<f64>> = sums
        .into_iter()
        .filter(|(_, (_, k))| *k == n)
        .map(|(i, (s, k))| (i, s / k as f64))
        .collect();
    if n < 2 || means.len() < MIN_AVERAGED_CORNERS {
        return Some(best_frame());
    }
    let mut scatter = 0.0;
    for f in frames {
        for c in &f.board.corners {
            if let Some(m) = means.get(&c.index) {
                scatter += (c.pixel - m).norm_squared();
            }
        }
    }
    let s2 = scatter / (2 * means.len() * (n - 1)) as f64;
    let sigma2 = frames
        .iter()
        .map(|f| f.board.pose.sigma_px * f.board.pose.sigma_px)
        .sum::<f64>()
        / n as f64;
    if sigma2 <= 0.0 || !sigma2.is_finite() {
        return Some(best_frame());
    }
    let floor2 = MIN_MEAN_CORNER_SIGMA_PX * MIN_MEAN_CORNER_SIGMA_PX;
    // (σ² of the corners for the robust adjustment, σ² the least-squares pose's covariance uses)
    let (sigma_mean2, pose_sigma2) = match mean_residual_noise(frames, &means) {
        Some(v) => (v.robust_variance.max(floor2), v.rms_variance.max(floor2)),
        // No per-corner residuals: the scatter split (module docs).
        None => {
            let v = (sigma2 - s2).max(systematic_fraction * sigma2) + s2 / n as f64;
            (v, v)
        }
    };
    // The mean pose is as uncertain as its corners say, plus what the hand's tremor leaves in a
    // mean of N frames: the frames' own pose scatter over N (it carries their noise too, which
    // this counts twice; the sum stays an upper bound).
    let scatter_cov = frames
        .iter()
        .map(|f| {
            let d = left_delta(&mean, &f.board.pose.camera_from_board);
            d * d.transpose()
        })
        .sum::<Matrix6<f64>>()
        / ((n - 1) * n) as f64;
    let covariance = frames
        .iter()
        .map(|f| f.board.pose.covariance)
        .sum::<Matrix6<f64>>()
        / n as f64
        * (pose_sigma2 / sigma2)
        + scatter_cov;
    Some(AveragedCamera {
        corners: means
            .into_iter()
            .map(|(index, pixel)| Corner { index, pixel })
            .collect(),
        sigma_px: sigma_mean2.sqrt(),
        camera_from_board: mean,
        covariance,
        scatter: camera_scatter(frames, &mean, centre_in_board),
    })
}

#[cfg(test)]
mod tests;
