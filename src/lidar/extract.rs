//! Finding the board in one organised scan, with no hand-drawn region.
//!
//! 1. **Plane-aware region growing** on the organised grid (breadth-first from each unlabelled
//!    pixel over 4-neighbours). A neighbour joins when the range step to it is within what a surface
//!    inclined up to [`MAX_INCIDENCE_DEG`] can make, and — once the region has enough points — when
//!    it lies within 3σ of the region's running least-squares plane, σ including the plane's own
//!    uncertainty at that distance from the centroid. The board's rim is where the range jumps (a
//!    held board is in front of the person and the background); its hands and arms leave its plane.
//!    One pass, no per-pixel allocation, each pixel enters at most one region.
//! 2. **Shape gates** against the board outline: principal in-plane extents must measure the board
//!    (at least [`ExtractConfig::min_visible_fraction`] of each side, minus one sample spacing, and
//!    no more than the side plus the hands' margin), the region must fill its rectangle, and most of
//!    its boundary must be a step *away* from the sensor (the board is in front of what is behind it;
//!    a patch of wall seen between occluders is bounded by steps towards the sensor). Walls, ground
//!    and box faces fail on size, limbs and heads on width, the torso on shape.
//! 3. **Robust fit** of each surviving candidate: RANSAC, then Gauss–Newton on the range residual
//!    along each beam ([`crate::lidar::plane`]), with the plane covariance.
//! 4. **Confidence** from size fit, front-edge fraction, fill, fit RMS against the noise and, where
//!    the scan has reflectivity, the contrast of black and white squares (a term, never a gate: a
//!    board printed with NIR-transparent ink has none).

use super::LidarError;
use super::plane::{
    BeamSample, Moments, Plane, PlaneFit, SplitMix64, ransac_plane, refine_plane_on_beams,
};
use super::scan::ScanView;
use crate::board::Board;
use nalgebra::Vector3;

/// Steepest incidence (beam to board normal) at which the board must still hold together, degrees.
pub const MAX_INCIDENCE_DEG: f64 = 75.0;
/// Steepest incidence at which a candidate is taken for the board, degrees. Lower than the growth
/// limit: near grazing, ground rings split into board-sized bands that the growth cannot join.
pub const MAX_BOARD_INCIDENCE_DEG: f64 = 70.0;
/// How far ahead in the growth's queue the points above and below a pixel are prefetched.
const PREFETCH_AHEAD_PX: usize = 16;
/// Seed lattice: every `SEED_ROW_STEP`-th row and `SEED_COL_STEP`-th column (a board covers many).
const SEED_ROW_STEP: usize = 2;
const SEED_COL_STEP: usize = 3;
/// Seed patch half sizes (rows, columns): a 3 × 7 patch.
const SEED_HALF_ROWS: usize = 1;
const SEED_HALF_COLS: usize = 3;
/// A region whose in-plane extents differ by more than this ratio (and is longer than
/// `STRIP_MIN_LENGTH_M`) is a strip and stops growing.
const STRIP_ASPECT: f64 = 4.0;
const STRIP_MIN_LENGTH_M: f64 = 0.12;
/// The plane's own variance may widen the admission gate to at most this multiple of the range
/// variance (beyond that the plane is too poorly known to say anything).
const MAX_PLANE_VARIANCE_RATIO: f64 = 3.0;
/// In the first seeding pass a patch must be complete and this flat.
const SEED_STRICT_RMS_SIGMAS: f64 = 1.0;
/// A seed patch must be this flat: RMS distance to its plane in units of the range noise.
const SEED_MAX_RMS_SIGMAS: f64 = 1.5;
/// Candidate planes are refitted by RANSAC on at most this many points.
const RANSAC_MAX_POINTS: usize = 160;
/// RANSAC iterations: with ≥ 70 % inliers, 48 draws miss an all-inlier triple with p < 1e-7.
const RANSAC_ITERATIONS: usize = 48;
/// Residual gate of the final fit, in units of the range noise.
const OUTLIER_SIGMAS: f64 = 3.5;
/// Something is in front of the board (a hand) when its range is shorter than the plane's by this
/// many σ; board returns within `OCCLUDER_MARGIN_PX` pixels of it are left out of the fit.
const OCCLUDER_SIGMAS: f64 = 4.0;
const OCCLUDER_MARGIN_PX: usize = 2;
/// Blob test on the first fit's residuals: the mean over the (2·LOCAL_HALF+1)² neighbourhood of
/// a return (its members of the candidate, at least LOCAL_MIN_COUNT) may be off the plane by at
/// most LOCAL_MEAN_SIGMAS standard errors (false exclusions of board returns: ~1e-4 each).
const LOCAL_HALF: usize = 1;
const LOCAL_MIN_COUNT: usize = 5;
const LOCAL_MEAN_SIGMAS: f64 = 4.0;
/// Blob tests, each against the plane refitted without the previous one's blobs. Two passes
/// (the first plane is pulled by what of the hands lies in its gate) cut the normal error
/// (RMS/bound 1.54 -> 1.13 at OS1-128 1-2 m) but lifted a patch in the real OS1-128 capture
/// (frame 1797, 6 m, 62 returns) from confidence 0.35 to 0.73: one pass for the figures the
/// confidence is made of ...
const BLOB_PASSES: usize = 1;
/// ... and this many more for the plane reported of a candidate that reached the confidence
/// (which they leave as it was): the hands' fringe that the first plane, pulled by it, kept.
const PLANE_BLOB_PASSES: usize = 1;
/// Least fraction of a side seen when the board reaches the edge of the vertical field of view.
const FOV_EDGE_MIN_VISIBLE_FRACTION: f64 = 0.3;
/// Size fit credited to the cut side of a board at the edge of the field of view (or of the
/// azimuth window) when its squares do not show.
const FOV_EDGE_SIZE_CREDIT: f64 = 0.7;
/// Hands at the rim: this many returns in front of the plane touching it are full evidence that
/// the plate is held.
const HAND_RETURNS_FULL: usize = 10;
/// A hand gripping the rim lies within this distance in front of the board's face, metres
/// (fingers and palm over the edge; another box standing in front of a box face is farther).
const HAND_DEPTH_M: f64 = 0.1;
/// A candidate within this many columns of a column with no return at all is cut by the azimuth
/// window.
const WINDOW_EDGE_PX: usize = 2;
/// Margin on the incidence pre-check from a region's own plane, degrees.
const QUICK_GRAZING_MARGIN_DEG: f64 = 5.0;
/// Regions whose moments give a side this many times the board's are rejected before any fit.
const QUICK_REJECT_SIDES: f64 = 1.5;
/// The regrowth of a candidate stops at this multiple of the most returns a board can give (a wall
/// would otherwise be regrown whole).
const REGROW_MAX_FACTOR: usize = 2;
/// Regions with more than this multiple of the most returns a board can give are not fitted.
const QUICK_REJECT_PIXELS: usize = 3;
/// Where the scan has reflectivity, a checkerboard's returns split into a bright and a dark level
/// (ratio of the means): printed black and white squares give ≫ 2, a painted box face or a wall
/// ≈ 1.2 from the reflectivity noise alone. It is evidence, not a requirement: a board printed
/// with dye ink (transparent in the near infrared) or a simulator with one reflectivity shows no
/// pattern and is still a board. Contrasts up to `UNIFORM_CONTRAST` score
/// `UNIFORM_REFLECTIVITY_SCORE`, from `CHECKER_CONTRAST` on 1, linearly between.
const UNIFORM_CONTRAST: f64 = 1.3;
const CHECKER_CONTRAST: f64 = 4.0;
const UNIFORM_REFLECTIVITY_SCORE: f64 = 0.85;
/// Identity from resolution: fewer than `MIN_SAMPLES_ACROSS` samples across a side cannot tell
/// the board's rectangle from any plate of about its size; from `FULL_SAMPLES_ACROSS` on the
/// outline is resolved.
const MIN_SAMPLES_ACROSS: f64 = 4.0;
const FULL_SAMPLES_ACROSS: f64 = 8.0;
/// Fill (returns over the measured rectangle's area in footprints) scores 0 at `FILL_NONE` and 1
/// from `FILL_FULL` (a board, with its holes where hands cover it and black squares drop out,
/// fills ≥ 0.6 of its rectangle).
const FILL_NONE: f64 = 0.35;
const FILL_FULL: f64 = 0.65;
/// Fit RMS over the range noise: 1 up to `RMS_RATIO_FULL`, 0 from `RMS_RATIO_FULL +
/// RMS_RATIO_SPAN`.
const RMS_RATIO_FULL: f64 = 1.25;
const RMS_RATIO_SPAN: f64 = 1.0;
/// A side longer than the board's by this fraction (beyond one sample spacing) scores 0.
const OVERSIZE_TOLERANCE: f64 = 0.2;
/// A range step at the boundary (the board's rim), in units of the range noise.
const EDGE_STEP_SIGMAS: f64 = 6.0;
/// Least stepped side: scores 0 at `FREE_SIDE_NONE`, 1 from `FREE_SIDE_FULL`.
const FREE_SIDE_NONE: f64 = 0.05;
const FREE_SIDE_FULL: f64 = 0.2;
/// A side of the outline is judged from at least this many boundary neighbours.
const MIN_SIDE_EVIDENCE: usize = 3;
/// How far beyond the rim a surface in the board's plane must go on to be a continuation and not
/// the hand and wrist gripping the rim (a forearm is ~9 cm across, its wrist a few cm out),
/// metres; probed at most this many pixels out.
const GRIP_WIDTH_M: f64 = 0.12;
const MAX_PROBE_PX: isize = 48;
/// A board spans at least this many beams (three rows pin a plane's tilt).
const MIN_BEAMS: usize = 3;
/// The board's rectangle inside a region that outgrew it (a forearm in its plane): a limb
/// crosses the rectangle's outline over at most this length per side, metres (a forearm is
/// ~9 cm across, a hand over the rim a little more, both seen obliquely); a larger surface
/// crosses it along whole sides and is not cut.
const MAX_LIMB_CROSSING_M: f64 = 0.2;
/// ... and over at most this fraction of the side as far as it is seen (a box face a little
/// larger than the board crosses all of it).
const MAX_LIMB_CROSSING_FRACTION: f64 = 0.6;
/// ... or, whatever length of outline it touches, every connected piece beyond the rectangle is
/// another surface than the board's: at most this wide (its lesser in-plane extent), metres (an
/// arm held near the board's plane runs alongside a side from the grip to the shoulder; a
/// forearm is ~9 cm across), or rougher against the plane than the board itself (a body or a
/// limb crossing the plane fills the residual gate; a larger plate going on is as flat as the
/// board). A larger plate goes on beyond the side by more than a limb's width, as flat.
const MAX_LIMB_WIDTH_M: f64 = 0.12;
/// Returns beyond the rectangle this many pixels apart (rows or columns) are one piece.
const PIECE_REACH_PX: usize = 2;
/// Rougher: the piece's median absolute residual exceeds the board's by this many standard
/// errors of such a median of n residuals (`MEDIAN_ABS_REL_SE`/√n relative, for Gaussian
/// noise: 1/(2·f(m)·m) with m = 0.674σ the median and f(m) = 2φ(0.674)/σ the density there).
const ROUGH_PIECE_SES: f64 = 4.0;
const MEDIAN_ABS_REL_SE: f64 = 1.17;
/// Cutting fewer returns than this (or than `1/MIN_CUT_SHARE` of those kept) is not worth the
/// evidence it removes from the outline: a few stray returns do not make a limb.
const MIN_CUT_RETURNS: usize = 10;
const MIN_CUT_SHARE: usize = 20;
/// The rectangle is searched at this many orientations over 180° (10° apart), then refined in
/// `RECT_FINE_STEPS` steps of 1° either side of the best.
const RECT_COARSE_ANGLES: usize = 18;
const RECT_FINE_STEPS: i32 = 5;
/// The coarse search counts at most this many of the region's points (a subsample).
const RECT_SEARCH_POINTS: usize = 1000;
/// Grid cell of the coarse search: at least the sample spacing and the board's long side over
/// `RECT_CELLS_ALONG`, within these bounds, metres (the exact placement follows on all points).
const RECT_CELLS_ALONG: f64 = 24.0;
/// The cut needs this many samples across the board's short side (a forearm then spans ≥ 4).
const RECT_MIN_SAMPLES_ACROSS: f64 = 16.0;
const RECT_CELL_MIN_M: f64 = 0.01;
const RECT_CELL_MAX_M: f64 = 0.05;

/// A scan whose own range noise (estimated from it) exceeds the configured one by this factor is
/// searched with its own.
const NOISIER_THAN_CONFIGURED: f64 = 1.25;

/// Tunables of the extractor.
#[derive(Debug, Clone)]
pub struct ExtractConfig {
    /// Range noise of the sensor along the beam, 1σ, metres.
    pub range_sigma_m: f64,
    /// Returns nearer than this are ignored, metres.
    pub min_range_m: f64,
    /// Returns farther than this are ignored (the board is held within it), metres.
    pub max_range_m: f64,
    /// A board needs at least this many returns.
    pub min_board_returns: usize,
    /// Each measured side must be at least this fraction of the board's side (occlusion by hands
    /// and sampling remove a little).
    pub min_visible_fraction: f64,
    /// What hands and mixed pixels may add to a measured side, metres.
    pub size_margin_m: f64,
    /// Fraction of the boundary that must step away from the sensor.
    pub min_front_edge_fraction: f64,
    /// Confidence below which no board is reported.
    pub min_confidence: f64,
}

impl Default for ExtractConfig {
    fn default() -> Self {
        ExtractConfig {
            range_sigma_m: 0.01,
            min_range_m: 0.3,
            max_range_m: 10.0,
            min_board_returns: 20,
            min_visible_fraction: 0.55,
            size_margin_m: 0.08,
            min_front_edge_fraction: 0.45,
            min_confidence: 0.6,
        }
    }
}

/// A predicted board region from an earlier extrinsic and the camera's board pose (or the previous
/// scan): only candidates near it are considered.
#[derive(Debug, Clone, Copy)]
pub struct BoardPrior {
    /// Predicted board plane, sensor frame.
    pub plane: Plane,
    /// Predicted board centre, sensor frame, metres.
    pub centre_m: Vector3<f64>,
    /// How far the true centre may be from the prediction, metres.
    pub radius_m: f64,
    /// How far the true normal may be from the prediction, radians.
    pub max_angle_rad: f64,
}

/// Quality figures of one found board.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quality {
    /// Returns used in the final plane fit.
    pub inliers: usize,
    /// Distinct beams (rows) among the inliers.
    pub beams_hit: usize,
    /// RMS range residual, metres.
    pub rms_range_m: f64,
    /// Measured long and short side over the board's, each clipped to 1 (1 = the whole side seen).
    pub size_fit: [f64; 2],
    /// Fraction of the region's boundary that steps away from the sensor.
    pub front_edge_fraction: f64,
    /// Returns over the area of the measured rectangle, in sample footprints (≈ 1 for a rectangle).
    pub fill: f64,
    /// Of the outline's four sides, the least fraction of boundary neighbours that are a range
    /// step (nearer or farther) rather than the surface going on: 1 for a board standing free.
    pub free_side: f64,
    /// Samples across the measured extent along each axis (long, short): how finely the outline
    /// is resolved.
    pub samples_across: [f64; 2],
    /// Ratio of the bright to the dark reflectivity cluster (black and white squares), if the scan
    /// has reflectivity.
    pub reflectivity_contrast: Option<f64>,
    /// Returns of something just in front of the plane (within a hand's depth) touching the
    /// candidate's rim: the hands holding a board (nothing stands at a box face's rim).
    pub hand_returns: usize,
    /// Whether the outline is cut by the first or last beam or the azimuth window (its size
    /// along that side is a lower bound).
    pub cut: bool,
    /// Overall confidence, 0–1.
    pub confidence: f64,
}

/// The board found in one scan.
#[derive(Debug, Clone)]
pub struct BoardDetection {
    /// The refined plane with its covariance.
    pub fit: PlaneFit,
    /// Inlier pixels (`row · width + col`).
    pub inliers: Vec<u32>,
    /// Boundary pixels of the board region whose outside neighbour is farther away or missing: the
    /// board's rim.
    pub edge_pixels: Vec<u32>,
    /// Centroid of the inliers, sensor frame, metres.
    pub centroid_m: Vector3<f64>,
    /// In-plane principal axes (long side first).
    pub axes: [Vector3<f64>; 2],
    /// Measured extent along `axes`, metres.
    pub extent_m: [f64; 2],
    /// Mean column time of the inliers, ns.
    pub time_ns: u64,
    /// Quality figures.
    pub quality: Quality,
}

/// The running plane of a growing region, anchor-relative, with what it needs to predict its own
/// uncertainty at a point.
#[derive(Debug, Clone, Copy)]
struct GrowPlane {
    normal: Vector3<f64>,
    centroid: Vector3<f64>,
    axes: [Vector3<f64>; 2],
    inv_var: [f64; 2],
    inv_n: f64,
    n: usize,
}

impl GrowPlane {
    fn from_moments(m: &Moments) -> Option<(GrowPlane, [f64; 3])> {
        let (axes, ev) = m.principal_axes()?;
        let c = m.mean();
        Some((
            GrowPlane {
                normal: axes[2],
                centroid: c,
                axes: [axes[0], axes[1]],
                inv_var: [1.0 / ev[0].max(1e-8), 1.0 / ev[1].max(1e-8)],
                inv_n: 1.0 / m.n.max(1) as f64,
                n: m.n,
            },
            ev,
        ))
    }

    /// Whether `x` is within 3σ of the plane, σ² = σ_r² + the plane's own variance at `x`
    /// (`σ_r²/n · (1 + a1²/λ1 + a2²/λ2)` for offsets `a_k` along the in-plane principal axes),
    /// capped at `cap2`.
    fn admits(&self, x: &Vector3<f64>, tol_sigma2: f64, cap2: f64) -> bool {
        let v = x - self.centroid;
        let dist2 = self.normal.dot(&v).powi(2);
        // The plane's own variance only widens the gate: most points pass without it.
        if dist2 <= tol_sigma2.min(cap2) {
            return true;
        }
        let a1 = v.dot(&self.axes[0]);
        let a2 = v.dot(&self.axes[1]);
        let grow = (1.0 + a1 * a1 * self.inv_var[0] + a2 * a2 * self.inv_var[1]) * self.inv_n;
        dist2 <= (tol_sigma2 * (1.0 + grow.min(MAX_PLANE_VARIANCE_RATIO))).min(cap2)
    }
}

/// A region's pixels and what became of it.
pub type Explained = (Vec<u32>, Result<Quality, Reject>);

/// Why a region was not taken for the board (diagnostics).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reject {
    /// Its points do not span a plane.
    Degenerate,
    /// Larger than the board in some direction.
    TooLarge,
    /// Smaller than the visible part of a board can be.
    TooSmall,
    /// Not where the prior predicts.
    OutsidePrior,
    /// Its boundary does not step away from the sensor.
    NotInFront,
    /// The robust fit failed.
    FitFailed,
    /// Too few returns (or beams) agree with the plane.
    TooFewInliers,
    /// Seen too close to grazing for a board.
    Grazing,
}

#[derive(Debug, Clone, Copy)]
struct Region {
    start: usize,
    end: usize,
    moments: Moments,
    anchor: Vector3<f64>,
}

/// The extractor, holding its scratch buffers so that repeated scans do not allocate.
#[derive(Debug)]
pub struct Extractor {
    /// The configuration, its range noise that of the scan being searched (see
    /// [`Extractor::config`]).
    config: ExtractConfig,
    /// The range noise configured: the least that is assumed, metres.
    configured_sigma_m: f64,
    /// Second differences of range along rows (the noise estimate's scratch).
    d2: Vec<f32>,
    /// Board sides, long then short, metres.
    sides_m: [f64; 2],
    label: Vec<u32>,
    tested: Vec<u32>,
    order: Vec<u32>,
    regions: Vec<Region>,
    samples: Vec<BeamSample>,
    points: Vec<Vector3<f64>>,
    keep: Vec<bool>,
    row_gap_rad: Vec<f64>,
    edges: Vec<u32>,
    kept_px: Vec<u32>,
    kept_samples: Vec<BeamSample>,
    col_has_return: Vec<bool>,
    seeds: Vec<u32>,
    visit: Vec<u32>,
    visit_stamp: u32,
    excl: Vec<u32>,
    front: Vec<u32>,
    first_px: Vec<u32>,
    /// Per pixel: its range where [`Extractor::valid`] holds, else 0 (one load and compare in the
    /// growth loops instead of the range window and the prior's ball).
    eff_range: Vec<f32>,
    rows_seen: Vec<bool>,
    refl: Vec<u16>,
    /// Per pixel: its range residual against the candidate's first plane (valid for members).
    resid: Vec<f32>,
    /// Returns of the candidate whose neighbourhood lies off its plane (hands, forearms).
    blob: Vec<u32>,
    /// In-plane coordinates of the candidate's returns (the rectangle fit).
    rect_uv: Vec<[f64; 2]>,
    /// Summed-area table of the rectangle fit's grid.
    rect_sat: Vec<u32>,
    /// The rectangle search's subsample, rotated to the angle being tried.
    rect_rot: Vec<[f64; 2]>,
    /// Sorted coordinates for the rectangle fit's one-dimensional windows.
    rect_sorted: Vec<f64>,
    /// Queue of the flood over the returns beyond the rectangle.
    piece_queue: Vec<u32>,
    /// The returns cut off at the board's rectangle.
    cut_px: Vec<u32>,
}

impl Extractor {
    /// An extractor for `board` (its outline is the physical extent looked for).
    pub fn new(board: &Board, config: ExtractConfig) -> Self {
        let [x0, y0, x1, y1] = board.outline();
        let (a, b) = ((x1 - x0).abs(), (y1 - y0).abs());
        Extractor {
            configured_sigma_m: config.range_sigma_m,
            config,
            d2: Vec::new(),
            sides_m: [a.max(b), a.min(b)],
            label: Vec::new(),
            tested: Vec::new(),
            order: Vec::new(),
            regions: Vec::new(),
            samples: Vec::new(),
            points: Vec::new(),
            keep: Vec::new(),
            row_gap_rad: Vec::new(),
            edges: Vec::new(),
            kept_px: Vec::new(),
            kept_samples: Vec::new(),
            col_has_return: Vec::new(),
            seeds: Vec::new(),
            visit: Vec::new(),
            visit_stamp: 0,
            excl: Vec::new(),
            front: Vec::new(),
            first_px: Vec::new(),
            eff_range: Vec::new(),
            rows_seen: Vec::new(),
            refl: Vec::new(),
            resid: Vec::new(),
            blob: Vec::new(),
            rect_uv: Vec::new(),
            rect_sat: Vec::new(),
            rect_rot: Vec::new(),
            rect_sorted: Vec::new(),
            piece_queue: Vec::new(),
            cut_px: Vec::new(),
        }
    }

    /// The configuration; its range noise is the one assumed for the last scan searched (the
    /// configured one, or more where the scan's own returns show more).
    pub fn config(&self) -> &ExtractConfig {
        &self.config
    }

    /// Finds the board in `scan`; `prior` restricts the search to a predicted region. `Ok(None)`:
    /// no candidate reached [`ExtractConfig::min_confidence`].
    pub fn extract(
        &mut self,
        scan: &ScanView,
        prior: Option<&BoardPrior>,
    ) -> Result<Option<BoardDetection>, LidarError> {
        let mut all = self.candidates(scan, prior)?;
        all.retain(|d| d.quality.confidence >= self.config.min_confidence);
        Ok(all
            .into_iter()
            .max_by(|a, b| a.quality.confidence.total_cmp(&b.quality.confidence)))
    }

    /// Every candidate that passed the shape gates, with its confidence (for diagnostics and for
    /// the [`Tracker`](super::tracker::Tracker)).
    pub fn candidates(
        &mut self,
        scan: &ScanView,
        prior: Option<&BoardPrior>,
    ) -> Result<Vec<BoardDetection>, LidarError> {
        scan.validate()?;
        self.segment(scan, prior);
        let mut out = Vec::new();
        for k in 0..self.regions.len() {
            if let Some(region) = self.regions.get(k).copied()
                && let Ok(d) = self.evaluate(scan, &region, prior)
            {
                out.push(d);
            }
        }
        Ok(out)
    }

    /// Every region of at least [`ExtractConfig::min_board_returns`] pixels with its pixels and
    /// what became of it (for tests and tuning).
    pub fn explain(&mut self, scan: &ScanView) -> Result<Vec<Explained>, LidarError> {
        scan.validate()?;
        self.segment(scan, None);
        let mut out = Vec::new();
        for k in 0..self.regions.len() {
            if let Some(region) = self.regions.get(k).copied() {
                let px = self
                    .order
                    .get(region.start..region.end)
                    .unwrap_or_default()
                    .to_vec();
                out.push((px, self.evaluate(scan, &region, None).map(|d| d.quality)));
            }
        }
        Ok(out)
    }

    fn valid(&self, scan: &ScanView, i: usize, prior: Option<&BoardPrior>) -> bool {
        let Some(&r) = scan.range_m.get(i) else {
            return false;
        };
        let r = r as f64;
        if !(r >= self.config.min_range_m && r <= self.config.max_range_m) {
            return false;
        }
        match (prior, scan.xyz_m.get(i)) {
            (Some(p), Some(x)) => {
                let v = Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64);
                (v - p.centre_m).norm_squared() <= p.radius_m * p.radius_m
            }
            (None, Some(_)) => true,
            (_, None) => false,
        }
    }

    /// Region growing; fills `self.regions` with the regions large enough to be a board.
    // Indices: every index is `row·w + col` with row < h and col < w; the buffers have h·w entries
    // (validated at entry and resized here).
    #[allow(clippy::indexing_slicing)]
    fn segment(&mut self, scan: &ScanView, prior: Option<&BoardPrior>) {
        let (w, h) = (scan.width, scan.height);
        let n = w * h;
        // Every gate below is in units of the range noise: a sensor noisier than configured
        // (another model, a darker or farther scene) would split the board at its own noise.
        let estimate = estimate_range_sigma(
            scan.range_m,
            w,
            (self.config.min_range_m, self.config.max_range_m),
            &mut self.d2,
        );
        // Only a scan clearly noisier than configured (beyond the estimate's own error, within
        // 10 % on simulated scans) changes it: near the configured noise the gates stay put.
        self.config.range_sigma_m = match estimate {
            Some(e) if e > NOISIER_THAN_CONFIGURED * self.configured_sigma_m => e,
            _ => self.configured_sigma_m,
        };
        tracing::debug!(?estimate, sigma = self.config.range_sigma_m, "range noise");
        self.label.clear();
        self.label.resize(n, 0);
        self.tested.clear();
        self.tested.resize(n, 0);
        self.order.clear();
        self.regions.clear();
        self.row_gap_rad.clear();
        self.col_has_return.clear();
        self.col_has_return.resize(w, false);
        for row in scan.range_m.chunks_exact(w) {
            for (c, &r) in self.col_has_return.iter_mut().zip(row) {
                *c |= r > 0.0;
            }
        }
        // Validity once per pixel: the growth tests each pixel up to four times.
        let mut eff = std::mem::take(&mut self.eff_range);
        eff.clear();
        let (lo, hi) = (self.config.min_range_m, self.config.max_range_m);
        match prior {
            None => eff.extend(scan.range_m.iter().map(|&r| {
                let rf = r as f64;
                if rf >= lo && rf <= hi { r } else { 0.0 }
            })),
            Some(_) => eff.extend((0..n).map(|i| {
                if self.valid(scan, i, prior) {
                    scan.range_m[i]
                } else {
                    0.0
                }
            })),
        }
        self.eff_range = eff;
        // Angular gap to the next row, measured on the LUT at column 0 (beam spacing is not uniform
        // on every sensor).
        for r in 0..h {
            let a = scan.beam_dir[r * w];
            let b = scan.beam_dir[(r + 1).min(h - 1) * w];
            let b = if r + 1 < h {
                b
            } else {
                scan.beam_dir[(h - 2) * w]
            };
            let dot = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).clamp(-1.0, 1.0) as f64;
            self.row_gap_rad.push(dot.acos());
        }
        let col_gap = std::f64::consts::TAU / w as f64;
        let tan_inc = MAX_INCIDENCE_DEG.to_radians().tan();
        let sigma = self.config.range_sigma_m;
        let base_jump = 4.0 * sigma;
        let tol_sigma2 = 9.0 * sigma * sigma;
        let max_scatter = (SEED_MAX_RMS_SIGMAS * sigma).powi(2);
        let huge_var = (QUICK_REJECT_SIDES * (self.sides_m[0] + self.config.size_margin_m)).powi(2);
        let w32 = w as u32;
        let mut id = 0u32;
        let xyz = |i: usize| {
            let p = scan.xyz_m[i];
            Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
        };
        // Seeds on a sparse lattice, each needing a planar patch around it: a plane is known from
        // the first pixel on, so thin or curved things (arms, edges, noise) never start a region
        // and cannot chain a board to the person through range continuity alone.
        // Seeds in two passes: first only seeds whose whole patch is flat, so that plane interiors
        // grow before patches straddling an edge (board and forearm) can claim them. (Nearest
        // first was tried: the hands, in front of the board, then claim it.)
        self.seeds.clear();
        for r in (SEED_HALF_ROWS..h.saturating_sub(SEED_HALF_ROWS)).step_by(SEED_ROW_STEP) {
            for c in (SEED_HALF_COLS..w.saturating_sub(SEED_HALF_COLS)).step_by(SEED_COL_STEP) {
                let i = r * w + c;
                if self.eff_range[i] > 0.0 {
                    self.seeds.push(i as u32);
                }
            }
        }
        let seeds = std::mem::take(&mut self.seeds);
        let order = [true, false]
            .into_iter()
            .flat_map(|strict| seeds.iter().map(move |&i| (i as usize, strict)));
        for (seed, strict) in order {
            if self.label[seed] != 0 || self.eff_range[seed] <= 0.0 {
                continue;
            }
            let anchor = xyz(seed);
            let Some(patch) = self.seed_patch(scan, seed, anchor, strict) else {
                continue;
            };
            id += 1;
            let start = self.order.len();
            self.label[seed] = id;
            self.order.push(seed as u32);
            let mut m = Moments::default();
            m.add(&Vector3::zeros());
            // Running plane in anchor-relative coordinates: normal, offset, centroid, the smaller
            // in-plane variance and the count it was fitted on; first from the seed's patch.
            let mut plane = patch;
            let mut next_fit = plane.n.max(8);
            let mut head = start;
            let mut frozen = false;
            while head < self.order.len() {
                let p = self.order[head] as usize;
                // The growth is bound by the loads of its neighbours' points (a region's
                // frontier spans many rows of a range image larger than the cache): start them a
                // few pixels of the queue ahead.
                if let Some(&f) = self.order.get(head + PREFETCH_AHEAD_PX) {
                    prefetch_vertical_neighbours(scan.xyz_m, f as usize, w);
                }
                head += 1;
                // A member's range is valid: its effective range is its range.
                let rp = self.eff_range[p] as f64;
                // 32-bit division: several times faster than 64-bit, and h·w < 2³² (validated).
                let (row, col) = ((p as u32 / w32) as usize, (p as u32 % w32) as usize);
                let jump_h = base_jump + rp * col_gap * tan_inc;
                let jump_v = base_jump + rp * self.row_gap_rad[row] * tan_inc;
                let left = if col > 0 { p - 1 } else { p + w - 1 };
                let right = if col + 1 < w { p + 1 } else { p + 1 - w };
                // Neighbours without `Option`s: a missing row neighbour repeats `left`, which
                // the `tested` stamp then skips.
                let up = if row > 0 { p - w } else { left };
                let down = if row + 1 < h { p + w } else { left };
                let nbrs = [
                    (left, jump_h),
                    (right, jump_h),
                    (up, jump_v),
                    (down, jump_v),
                ];
                for (q, jump) in nbrs {
                    if self.label[q] != 0 || self.tested[q] == id {
                        continue;
                    }
                    self.tested[q] = id;
                    let rq = self.eff_range[q];
                    if rq <= 0.0 || (rq as f64 - rp).abs() > jump {
                        continue;
                    }
                    let x = xyz(q) - anchor;
                    if !plane.admits(&x, tol_sigma2, jump * jump) {
                        continue;
                    }
                    self.label[q] = id;
                    self.order.push(q as u32);
                    if frozen {
                        continue;
                    }
                    m.add(&x);
                    if m.n >= next_fit {
                        if let Some((gp, ev)) = GrowPlane::from_moments(&m) {
                            plane = gp;
                            // A curved surface (head, torso) drifts off its own plane as it
                            // grows, and a strip (an arm, a pole) has a plane free to turn about
                            // its axis: stop either before it reaches whatever it touches.
                            let strip = ev[0] > STRIP_ASPECT * STRIP_ASPECT * ev[1]
                                && 12.0 * ev[0] > STRIP_MIN_LENGTH_M * STRIP_MIN_LENGTH_M;
                            if ev[2] > max_scatter || strip {
                                head = self.order.len();
                                break;
                            }
                            // Far larger than the board (a wall, the ground): `evaluate` rejects
                            // it from these moments, so stop updating them and the plane (now
                            // known from thousands of points) and only claim what lies on it.
                            frozen = 12.0 * ev[0] > huge_var;
                        }
                        next_fit = (m.n * 5 / 4).max(m.n + 4);
                    }
                }
            }
            let end = self.order.len();
            if end - start >= self.config.min_board_returns {
                self.regions.push(Region {
                    start,
                    end,
                    moments: m,
                    anchor,
                });
            }
        }
        self.seeds = seeds;
    }

    /// Cuts a candidate that outgrew the board down to the board's rectangle (see the call).
    /// `first_px` holds the candidate's returns on `plane` (marked `member` in `visit`); returns
    /// cut are taken out of it and marked `cut` in `visit`.
    // Indices: pixels from `first_px` (< h·w); grid indices are bounded by the grid's own
    // dimensions, computed from the same coordinates.
    #[allow(clippy::indexing_slicing)]
    fn cut_to_board_rectangle(&mut self, scan: &ScanView, plane: &Plane, member: u32, cut: u32) {
        self.cut_px.clear();
        let n = self.first_px.len();
        if n < self.config.min_board_returns {
            return;
        }
        let [long, short] = self.sides_m;
        let (b1, b2) = plane.tangent_basis();
        let xyz = |p: u32| {
            let x = scan.xyz_m[p as usize];
            Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64)
        };
        let mut mean = Vector3::zeros();
        for &p in &self.first_px {
            mean += xyz(p);
        }
        mean /= n as f64;
        let mut uv = std::mem::take(&mut self.rect_uv);
        uv.clear();
        let (mut saa, mut sab, mut sbb) = (0.0, 0.0, 0.0);
        for &p in &self.first_px {
            let v = xyz(p) - mean;
            let (a, b) = (v.dot(&b1), v.dot(&b2));
            saa += a * a;
            sab += a * b;
            sbb += b * b;
            uv.push([a, b]);
        }
        // Principal direction of the in-plane scatter: the angles are searched from it.
        let theta0 = 0.5 * (2.0 * sab).atan2(saa - sbb);
        let range = mean.norm().max(self.config.min_range_m);
        let cos_inc = (plane.normal.dot(&mean) / range).abs().max(0.2);
        // In-plane smear of the range noise, and the sample spacing along a row.
        let smear = 3.0 * self.config.range_sigma_m * (1.0 - cos_inc * cos_inc).sqrt() / cos_inc;
        // Sample spacing on the plane (the coarser of row and column, at the region's first row):
        // the grid is no finer, so a crossing limb marks every cell it spans.
        let row0 = (self.first_px[0] as usize / scan.width).min(self.row_gap_rad.len() - 1);
        let spacing = range
            * (std::f64::consts::TAU / scan.width as f64).max(self.row_gap_rad[row0])
            / cos_inc;
        let cell = spacing
            .max(long / RECT_CELLS_ALONG)
            .clamp(RECT_CELL_MIN_M, RECT_CELL_MAX_M);
        // The cut compares a limb's width with the side it crosses: where the short side has
        // fewer than RECT_MIN_SAMPLES_ACROSS samples a forearm is a sample or two wide and a
        // limb cannot be told from the edge of a larger plate, and nothing is cut.
        if short / spacing < RECT_MIN_SAMPLES_ACROSS {
            self.rect_uv = uv;
            return;
        }
        let slack = smear + RECT_CELL_MIN_M;
        let (len_u, len_v) = (long + slack, short + slack);
        let extent_at = |uv: &[[f64; 2]], th: f64| {
            let (c, s) = (th.cos(), th.sin());
            let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
            for q in uv {
                let (u, v) = (q[0] * c + q[1] * s, -q[0] * s + q[1] * c);
                lo = [lo[0].min(u), lo[1].min(v)];
                hi = [hi[0].max(u), hi[1].max(v)];
            }
            [hi[0] - lo[0], hi[1] - lo[1]]
        };
        // Fits as it is (along its principal axes, the usual case): nothing to cut.
        let ext = extent_at(&uv, theta0);
        let fits = |e: [f64; 2]| {
            (e[0] <= len_u + 2.0 * cell && e[1] <= len_v + 2.0 * cell)
                || (e[1] <= len_u + 2.0 * cell && e[0] <= len_v + 2.0 * cell)
        };
        if fits(ext) {
            self.rect_uv = uv;
            return;
        }
        // Coarse: the most (subsampled) returns in an L × S window, over orientations and
        // positions, from a summed-area table of counts per cell.
        let stride = n.div_ceil(RECT_SEARCH_POINTS).max(1);
        let mut sat = std::mem::take(&mut self.rect_sat);
        let mut best = (0u32, theta0);
        let mut rot = std::mem::take(&mut self.rect_rot);
        let search = |th: f64, sat: &mut Vec<u32>, rot: &mut Vec<[f64; 2]>| {
            let (c, s) = (th.cos(), th.sin());
            let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
            // Rotated once: the bounds and the binning read the same coordinates.
            rot.clear();
            for q in uv.iter().step_by(stride) {
                let (u, v) = (q[0] * c + q[1] * s, -q[0] * s + q[1] * c);
                lo = [lo[0].min(u), lo[1].min(v)];
                hi = [hi[0].max(u), hi[1].max(v)];
                rot.push([u, v]);
            }
            let nu = ((hi[0] - lo[0]) / cell) as usize + 1;
            let nv = ((hi[1] - lo[1]) / cell) as usize + 1;
            sat.clear();
            sat.resize((nu + 1) * (nv + 1), 0);
            for &[u, v] in rot.iter() {
                let iu = (((u - lo[0]) / cell) as usize).min(nu - 1);
                let iv = (((v - lo[1]) / cell) as usize).min(nv - 1);
                sat[(iv + 1) * (nu + 1) + iu + 1] += 1;
            }
            // Each row's running count plus the table's row above (the same integers as the
            // four-term recurrence, without its chain through the cell just written).
            for iv in 1..=nv {
                let mut run = 0u32;
                for iu in 1..=nu {
                    let k = iv * (nu + 1) + iu;
                    run += sat[k];
                    sat[k] = run + sat[k - nu - 1];
                }
            }
            let wu = ((len_u / cell).round() as usize).clamp(1, nu);
            let wv = ((len_v / cell).round() as usize).clamp(1, nv);
            let mut top = 0u32;
            for iv in wv..=nv {
                for iu in wu..=nu {
                    let at = |r: usize, c: usize| sat[r * (nu + 1) + c];
                    let cnt = at(iv, iu) + at(iv - wv, iu - wu) - at(iv - wv, iu) - at(iv, iu - wu);
                    top = top.max(cnt);
                }
            }
            top
        };
        for k in 0..RECT_COARSE_ANGLES {
            let th = theta0 + std::f64::consts::PI * k as f64 / RECT_COARSE_ANGLES as f64;
            let c = search(th, &mut sat, &mut rot);
            if c > best.0 {
                best = (c, th);
            }
        }
        let coarse = best.1;
        for k in -RECT_FINE_STEPS..=RECT_FINE_STEPS {
            let th = coarse + (k as f64).to_radians();
            let c = search(th, &mut sat, &mut rot);
            if c > best.0 {
                best = (c, th);
            }
        }
        self.rect_sat = sat;
        self.rect_rot = rot;
        // Exact placement at the best orientation: alternate one-dimensional windows (the most
        // returns within L along u among those within the v window, and back).
        let th = best.1;
        let (c, s) = (th.cos(), th.sin());
        let to_uv = |q: &[f64; 2]| (q[0] * c + q[1] * s, -q[0] * s + q[1] * c);
        let mut sorted = std::mem::take(&mut self.rect_sorted);
        let best_window = |vals: &mut Vec<f64>, len: f64| -> Option<f64> {
            vals.sort_by(f64::total_cmp);
            let (mut j, mut top, mut at) = (0usize, 0usize, None);
            for i in 0..vals.len() {
                while vals[i] - vals[j] > len {
                    j += 1;
                }
                if i + 1 - j > top {
                    top = i + 1 - j;
                    // Centre the window on what it holds (a partly seen board sits anywhere).
                    at = Some(0.5 * (vals[i] + vals[j]) - 0.5 * len);
                }
            }
            at
        };
        let (mut u0, mut v0) = (f64::MIN, f64::MIN);
        let (mut vlo, mut vhi) = (f64::MIN, f64::MAX);
        for _ in 0..2 {
            sorted.clear();
            sorted.extend(
                uv.iter()
                    .map(to_uv)
                    .filter(|(_, v)| *v >= vlo && *v <= vhi)
                    .map(|(u, _)| u),
            );
            let Some(a) = best_window(&mut sorted, len_u) else {
                break;
            };
            u0 = a;
            sorted.clear();
            sorted.extend(
                uv.iter()
                    .map(to_uv)
                    .filter(|(u, _)| *u >= u0 && *u <= u0 + len_u)
                    .map(|(_, v)| v),
            );
            let Some(b) = best_window(&mut sorted, len_v) else {
                break;
            };
            v0 = b;
            (vlo, vhi) = (v0, v0 + len_v);
        }
        self.rect_sorted = sorted;
        if u0 == f64::MIN || v0 == f64::MIN {
            self.rect_uv = uv;
            return;
        }
        let (u1, v1) = (u0 + len_u, v0 + len_v);
        // What lies outside, and where it crosses the outline: per side, the length of outline
        // with outside returns within a band beyond it.
        let band = 2.0 * cell + slack;
        let bins_u = (len_u / cell).ceil() as usize + 1;
        let bins_v = (len_v / cell).ceil() as usize + 1;
        // Sides: u < u0, u > u1 (bins along v), v < v0, v > v1 (bins along u).
        let mut touched = [
            vec![false; bins_v],
            vec![false; bins_v],
            vec![false; bins_u],
            vec![false; bins_u],
        ];
        // And where each side shows the board (inside returns within the band of it): a limb
        // crosses part of a side, a larger surface all of what is seen of it.
        let mut shown = touched.clone();
        let (mut inside, mut outside) = (0usize, 0usize);
        for q in &uv {
            let (u, v) = to_uv(q);
            let du = (u0 - u).max(u - u1).max(0.0);
            let dv = (v0 - v).max(v - v1).max(0.0);
            if du == 0.0 && dv == 0.0 {
                inside += 1;
                let bu = (((u - u0) / cell).max(0.0) as usize).min(bins_u - 1);
                let bv = (((v - v0) / cell).max(0.0) as usize).min(bins_v - 1);
                if u - u0 <= band {
                    shown[0][bv] = true;
                }
                if u1 - u <= band {
                    shown[1][bv] = true;
                }
                if v - v0 <= band {
                    shown[2][bu] = true;
                }
                if v1 - v <= band {
                    shown[3][bu] = true;
                }
                continue;
            }
            outside += 1;
            if du > band || dv > band {
                continue;
            }
            let (side, along, bins) = if du >= dv {
                (usize::from(u > u1), v - v0, bins_v)
            } else {
                (2 + usize::from(v > v1), u - u0, bins_u)
            };
            let b = ((along / cell).max(0.0) as usize).min(bins - 1);
            touched[side][b] = true;
        }
        let (mut crossing, mut crossing_fraction) = (0.0f64, 0.0f64);
        for (t, sh) in touched.iter().zip(&shown) {
            let hit = t.iter().filter(|&&x| x).count();
            let seen = t.iter().zip(sh).filter(|(a, b)| **a || **b).count();
            crossing = crossing.max(hit as f64 * cell);
            crossing_fraction = crossing_fraction.max(hit as f64 / seen.max(1) as f64);
        }
        tracing::debug!(
            inside,
            outside,
            crossing,
            crossing_fraction,
            ?ext,
            "board rectangle in an oversized region"
        );
        if outside < MIN_CUT_RETURNS.max(inside / MIN_CUT_SHARE) || outside > inside {
            self.rect_uv = uv;
            return;
        }
        let crosses_as_limb =
            crossing <= MAX_LIMB_CROSSING_M && crossing_fraction <= MAX_LIMB_CROSSING_FRACTION;
        for (&p, q) in self.first_px.iter().zip(&uv) {
            let (u, v) = to_uv(q);
            if !(u >= u0 && u <= u1 && v >= v0 && v <= v1) {
                self.visit[p as usize] = cut;
            }
        }
        if !crosses_as_limb && !self.cut_pieces_are_limbs(scan, plane, &mean, &b1, &b2, cut, smear)
        {
            // A larger surface: nothing is cut.
            for &p in &self.first_px {
                if self.visit[p as usize] == cut {
                    self.visit[p as usize] = member;
                }
            }
            self.rect_uv = uv;
            return;
        }
        let visit = &self.visit;
        let cut_px = &mut self.cut_px;
        self.first_px.retain(|&p| {
            let keep = visit[p as usize] != cut;
            if !keep {
                cut_px.push(p);
            }
            keep
        });
        self.rect_uv = uv;
    }

    /// The candidate's plane refitted `PLANE_BLOB_PASSES` times, each time without the returns
    /// (of `first_px`, marked `member` in `visit`, not yet blobs: NaN in `resid`) whose
    /// neighbourhood's mean residual against the last plane is off it (the blob test of
    /// `evaluate`), nor those left out of the fit before (`excl` marked `member`).
    // Indices: pixels from `first_px` and their grid neighbours (< h·w = the buffers' length).
    #[allow(clippy::indexing_slicing)]
    fn refine_without_blobs(
        &mut self,
        scan: &ScanView,
        fit: PlaneFit,
        member: u32,
        sigma: f64,
    ) -> PlaneFit {
        let (w, h) = (scan.width, scan.height);
        let local_gate2 = (LOCAL_MEAN_SIGMAS * sigma).powi(2);
        let mut fit = fit;
        for _ in 0..PLANE_BLOB_PASSES {
            for &p in &self.first_px {
                let p = p as usize;
                if !self.resid[p].is_nan() {
                    self.resid[p] = beam_residual(scan, &fit.plane, p).unwrap_or(0.0) as f32;
                }
            }
            self.kept_samples.clear();
            for &p in &self.first_px {
                let p = p as usize;
                if self.resid[p].is_nan() || self.excl[p] == member {
                    continue;
                }
                let (row, col) = (p / w, p % w);
                let (mut sum, mut n) = (0.0f64, 0usize);
                for r in row.saturating_sub(LOCAL_HALF)..=(row + LOCAL_HALF).min(h - 1) {
                    for dc in -(LOCAL_HALF as isize)..=LOCAL_HALF as isize {
                        let c = (col as isize + dc).rem_euclid(w as isize) as usize;
                        let q = r * w + c;
                        if self.visit[q] == member && !self.resid[q].is_nan() {
                            sum += self.resid[q] as f64;
                            n += 1;
                        }
                    }
                }
                if n >= LOCAL_MIN_COUNT && sum * sum > local_gate2 * n as f64 {
                    continue;
                }
                let o = scan.beam_origin_m[p];
                let u = scan.beam_dir[p];
                self.kept_samples.push(BeamSample {
                    origin: Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64),
                    dir: Vector3::new(u[0] as f64, u[1] as f64, u[2] as f64),
                    range: scan.range_m[p] as f64,
                });
            }
            match refine_plane_on_beams(
                &self.kept_samples,
                fit.plane,
                sigma,
                OUTLIER_SIGMAS,
                &mut self.keep,
            ) {
                Some(f) if f.inliers >= self.config.min_board_returns => fit = f,
                _ => break,
            }
        }
        fit
    }

    /// Whether every connected piece (within `PIECE_REACH_PX` on the grid) of the returns marked
    /// `cut` in `visit` is another surface than the board's: rougher against `plane` than the
    /// returns kept, or at most a limb's width across in the plane spanned by `b1`, `b2`
    /// (coordinates about `mean`; `smear` is the in-plane spread of the range noise) without
    /// reaching the edge of what the sensor sees. Pieces are marked `cut` in `excl` as they are
    /// flooded.
    // Indices: pixels from `first_px` and their grid neighbours (< h·w; `visit` and `excl` have
    // h·w entries, set up by `evaluate`).
    #[allow(clippy::indexing_slicing)]
    #[allow(clippy::too_many_arguments)]
    fn cut_pieces_are_limbs(
        &mut self,
        scan: &ScanView,
        plane: &Plane,
        mean: &Vector3<f64>,
        b1: &Vector3<f64>,
        b2: &Vector3<f64>,
        cut: u32,
        smear: f64,
    ) -> bool {
        let (w, h) = (scan.width, scan.height);
        let max_width2 = (MAX_LIMB_WIDTH_M + smear).powi(2);
        // The board's own roughness: the median absolute residual of the returns kept (a
        // median: a strip of another surface at a crease does not move it).
        let mut abs_e = std::mem::take(&mut self.rect_sorted);
        abs_e.clear();
        abs_e.extend(
            self.first_px
                .iter()
                .filter(|&&p| self.visit[p as usize] != cut)
                .filter_map(|&p| beam_residual(scan, plane, p as usize))
                .map(f64::abs),
        );
        let kept_median = median(&mut abs_e);
        let mut queue = std::mem::take(&mut self.piece_queue);
        let mut limbs = true;
        for &start in &self.first_px {
            let start = start as usize;
            if self.visit[start] != cut || self.excl[start] == cut {
                continue;
            }
            queue.clear();
            queue.push(start as u32);
            self.excl[start] = cut;
            let (mut sa, mut sb, mut saa, mut sab, mut sbb) = (0.0, 0.0, 0.0, 0.0, 0.0);
            abs_e.clear();
            // Reaching the first or last beam or the azimuth window, the piece may go on beyond
            // what the sensor sees: its width is only a lower bound, no evidence of a limb.
            let mut open = false;
            let mut head = 0;
            while let Some(&p) = queue.get(head) {
                head += 1;
                let p = p as usize;
                let x = scan.xyz_m[p];
                let v = Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64) - mean;
                let (a, b) = (v.dot(b1), v.dot(b2));
                sa += a;
                sb += b;
                saa += a * a;
                sab += a * b;
                sbb += b * b;
                if let Some(e) = beam_residual(scan, plane, p) {
                    abs_e.push(e.abs());
                }
                // Joined over gaps of up to PIECE_REACH_PX - 1 pixels: dropouts and rows or
                // columns without returns (a staggered window) do not split one surface into
                // strips a limb's width across.
                let (row, col) = (p / w, p % w);
                open |= row == 0
                    || row + 1 == h
                    || (1..=WINDOW_EDGE_PX).any(|k| {
                        !self.col_has_return[(col + k) % w]
                            || !self.col_has_return[(col + w - k) % w]
                    });
                let reach = PIECE_REACH_PX as isize;
                for r in row.saturating_sub(PIECE_REACH_PX)..=(row + PIECE_REACH_PX).min(h - 1) {
                    for dc in -reach..=reach {
                        let c = (col as isize + dc).rem_euclid(w as isize) as usize;
                        let q = r * w + c;
                        if self.visit[q] == cut && self.excl[q] != cut {
                            self.excl[q] = cut;
                            queue.push(q as u32);
                        }
                    }
                }
            }
            // Lesser eigenvalue of the piece's in-plane covariance: a strip of width W has
            // variance W²/12 across it.
            let n = queue.len() as f64;
            let (ma, mb) = (sa / n, sb / n);
            let (caa, cab, cbb) = (saa / n - ma * ma, sab / n - ma * mb, sbb / n - mb * mb);
            let half_tr = 0.5 * (caa + cbb);
            let det = caa * cbb - cab * cab;
            let lesser = half_tr - (half_tr * half_tr - det).max(0.0).sqrt();
            let rough = median(&mut abs_e)
                > kept_median * (1.0 + ROUGH_PIECE_SES * MEDIAN_ABS_REL_SE / n.sqrt());
            tracing::debug!(
                n,
                width = (12.0 * lesser).max(0.0).sqrt(),
                length = (12.0 * (2.0 * half_tr - lesser)).max(0.0).sqrt(),
                rough,
                open,
                "piece beyond the board rectangle"
            );
            if !(rough || (12.0 * lesser <= max_width2 && !open)) {
                limbs = false;
                break;
            }
        }
        tracing::debug!(limbs, "pieces beyond the board rectangle");
        self.piece_queue = queue;
        self.rect_sorted = abs_e;
        limbs
    }

    /// Marks `cut` in `visit` every blob return of the candidate (NaN residual, `member`)
    /// connected through blob returns to a return already cut.
    // Indices: pixels from `first_px` and their grid neighbours (< h·w = the buffers' length).
    #[allow(clippy::indexing_slicing)]
    fn extend_cut_over_blobs(&mut self, w: usize, h: usize, member: u32, cut: u32) {
        let mut queue = std::mem::take(&mut self.piece_queue);
        queue.clear();
        let nbrs = |p: usize| {
            let (row, col) = (p / w, p % w);
            let left = if col > 0 { p - 1 } else { p + w - 1 };
            let right = if col + 1 < w { p + 1 } else { p + 1 - w };
            [
                Some(left),
                Some(right),
                (row > 0).then(|| p - w),
                (row + 1 < h).then(|| p + w),
            ]
        };
        for &b in &self.blob {
            let b = b as usize;
            if self.visit[b] == member
                && self.resid[b].is_nan()
                && nbrs(b).into_iter().flatten().any(|q| self.visit[q] == cut)
            {
                self.visit[b] = cut;
                queue.push(b as u32);
            }
        }
        let mut head = 0;
        while let Some(&p) = queue.get(head) {
            head += 1;
            for q in nbrs(p as usize).into_iter().flatten() {
                if self.visit[q] == member && self.resid[q].is_nan() {
                    self.visit[q] = cut;
                    queue.push(q as u32);
                }
            }
        }
        self.piece_queue = queue;
    }

    /// Most beams (rows) within an elevation span of `span_rad`, from the measured row gaps.
    fn rows_within(&self, span_rad: f64) -> usize {
        let mut best = 1;
        let mut lo = 0;
        // Elevation of row k below row 0 is the sum of the gaps above it; both ends move down.
        let (mut pos_lo, mut pos_hi) = (0.0, 0.0);
        for hi in 0..self.row_gap_rad.len() {
            if hi > 0 {
                pos_hi += self.row_gap_rad.get(hi - 1).copied().unwrap_or(0.0);
            }
            while pos_hi - pos_lo > span_rad && lo < hi {
                pos_lo += self.row_gap_rad.get(lo).copied().unwrap_or(0.0);
                lo += 1;
            }
            best = best.max(hi + 1 - lo);
        }
        best
    }

    /// The plane of the patch around a seed, if the patch is planar (anchor-relative: normal,
    /// offset, centroid, smaller in-plane variance, point count).
    // Indices: the seed lattice keeps the patch inside the grid.
    #[allow(clippy::indexing_slicing)]
    fn seed_patch(
        &self,
        scan: &ScanView,
        seed: usize,
        anchor: Vector3<f64>,
        strict: bool,
    ) -> Option<GrowPlane> {
        let w = scan.width;
        let col_gap = std::f64::consts::TAU / w as f64;
        let tan_inc = MAX_INCIDENCE_DEG.to_radians().tan();
        let (row, col) = (seed / w, seed % w);
        let r0 = scan.range_m[seed] as f64;
        let sigma = self.config.range_sigma_m;
        let jump_h = 4.0 * sigma + r0 * col_gap * tan_inc;
        let jump_v = 4.0 * sigma + r0 * self.row_gap_rad[row] * tan_inc;
        let mut m = Moments::default();
        for r in row - SEED_HALF_ROWS..=row + SEED_HALF_ROWS {
            for c in col - SEED_HALF_COLS..=col + SEED_HALF_COLS {
                let q = r * w + c;
                let rq = self.eff_range[q];
                if rq <= 0.0 {
                    continue;
                }
                let allowed = jump_h * c.abs_diff(col) as f64 + jump_v * r.abs_diff(row) as f64;
                if (rq as f64 - r0).abs() > allowed {
                    continue;
                }
                let x = scan.xyz_m[q];
                m.add(&(Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64) - anchor));
            }
        }
        let full = (2 * SEED_HALF_ROWS + 1) * (2 * SEED_HALF_COLS + 1);
        let (need, max_rms) = if strict {
            (full, SEED_STRICT_RMS_SIGMAS)
        } else {
            (full * 3 / 4, SEED_MAX_RMS_SIGMAS)
        };
        if m.n < need {
            return None;
        }
        let (gp, ev) = GrowPlane::from_moments(&m)?;
        // Point-to-plane scatter of a plane seen with range noise σ is at most σ²; allow for the
        // fit's own loss of degrees of freedom and a little curvature.
        if ev[2] > max_rms * max_rms * sigma * sigma {
            return None;
        }
        Some(gp)
    }

    /// Robust fit, shape gates and confidence for one region.
    // Indices: region pixels come from `segment` (all < h·w); neighbour indices are bounds-checked
    // by row/col before use.
    #[allow(clippy::indexing_slicing)]
    fn evaluate(
        &mut self,
        scan: &ScanView,
        region: &Region,
        prior: Option<&BoardPrior>,
    ) -> Result<BoardDetection, Reject> {
        // Diagnostics name the region by its seed pixel (as `explain` lists it first).
        let _span = tracing::debug_span!("region", seed = self.order[region.start]).entered();
        // A copy (a few numbers): the evaluation also changes the extractor's scratch buffers.
        let cfg = &self.config.clone();
        let (w, h) = (scan.width, scan.height);
        let [long, short] = self.sides_m;
        let (axes0, ev) = region.moments.principal_axes().ok_or(Reject::Degenerate)?;
        // Quick reject of large planes (walls, ground) from the moments alone: a rectangle of side
        // L has variance L²/12 along it.
        // (Only for regions far larger than the board: a board merged with a forearm and part of
        // the torso is still worth the robust fit, which takes the board's plane out of it.)
        let max_side = long + cfg.size_margin_m;
        if 12.0 * ev[0] > (QUICK_REJECT_SIDES * max_side).powi(2) {
            return Err(Reject::TooLarge);
        }
        let centroid0 = region.anchor + region.moments.mean();
        // Most returns a board can give at this range (seen face-on): regions with several
        // times more are walls, ground or box faces, rejected before any fit.
        let r0 = centroid0.norm().max(cfg.min_range_m);
        let row0 = (self.order[region.start] as usize / w).min(h - 1);
        // Counted over the beams the board can span where they are densest: beam spacing is not
        // uniform on every sensor (the OS1-32 gradient layout: 0.33°–2.8°), and a count from
        // one row's spacing caps the regrowth of a near board below its own returns.
        let col_gap0 = std::f64::consts::TAU / w as f64;
        let cols = |side: f64| side / (r0 * col_gap0) + 1.0;
        let max_board_px = (self.rows_within(long / r0) as f64 * cols(short))
            .max(self.rows_within(short / r0) as f64 * cols(long))
            .ceil() as usize
            + 64;
        let max_board_px = max_board_px.min(w * h);
        if region.end - region.start > QUICK_REJECT_PIXELS * max_board_px {
            return Err(Reject::TooLarge);
        }
        // And regions far smaller than any visible part of a board (limbs, fragments): their
        // second side, with a generous allowance for sparse sampling at steep incidence, falls
        // short of half the least visible side.
        let coarse_spacing = r0 * (std::f64::consts::TAU / w as f64).max(self.row_gap_rad[row0])
            / MAX_BOARD_INCIDENCE_DEG.to_radians().cos();
        if (12.0 * ev[1].max(0.0)).sqrt() + 2.0 * coarse_spacing
            < 0.5 * FOV_EDGE_MIN_VISIBLE_FRACTION * short
        {
            return Err(Reject::TooSmall);
        }
        if let Some(p) = prior
            && (axes0[2].dot(&p.plane.normal).abs().acos() > p.max_angle_rad
                || (centroid0 - p.centre_m).norm() > p.radius_m)
        {
            return Err(Reject::OutsidePrior);
        }
        let count = region.end - region.start;
        // Grazing, judged on the region's own plane before any fit (with a few degrees' margin
        // for that plane's error).
        let cos0 = (axes0[2].dot(&centroid0) / centroid0.norm().max(1e-9)).abs();
        if cos0
            < (MAX_BOARD_INCIDENCE_DEG + QUICK_GRAZING_MARGIN_DEG)
                .to_radians()
                .cos()
        {
            return Err(Reject::Grazing);
        }

        // Robust fit: RANSAC on a deterministic subsample, then the beam-residual refinement.
        self.samples.clear();
        self.points.clear();
        let stride = count.div_ceil(RANSAC_MAX_POINTS).max(1);
        for (k, &p) in self.order[region.start..region.end].iter().enumerate() {
            let p = p as usize;
            let o = scan.beam_origin_m[p];
            let u = scan.beam_dir[p];
            let s = BeamSample {
                origin: Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64),
                dir: Vector3::new(u[0] as f64, u[1] as f64, u[2] as f64),
                range: scan.range_m[p] as f64,
            };
            if k % stride == 0 {
                self.points.push(s.point());
            }
            self.samples.push(s);
        }
        let mut rng = SplitMix64(region.start as u64 ^ 0x5EED);
        let (start_plane, _) = ransac_plane(
            &self.points,
            3.0 * cfg.range_sigma_m,
            RANSAC_ITERATIONS,
            &mut rng,
        )
        .ok_or(Reject::FitFailed)?;
        let first = refine_plane_on_beams(
            &self.samples,
            start_plane,
            cfg.range_sigma_m,
            OUTLIER_SIGMAS,
            &mut self.keep,
        )
        .ok_or(Reject::FitFailed)?;
        // Regrow the candidate with its fitted plane, now well known, over neighbours of any
        // label: board returns that another region took (a patch straddling the board's edge
        // and a forearm) come back, and nothing off the plane is followed.
        let n_px = w * h;
        if self.visit.len() != n_px || self.visit_stamp > u32::MAX - 6 {
            self.visit.clear();
            self.visit.resize(n_px, 0);
            self.excl.clear();
            self.excl.resize(n_px, 0);
            self.visit_stamp = 0;
        }
        self.visit_stamp += 3;
        let member = self.visit_stamp;
        let tested = member + 1;
        // Returns in the board's plane beyond the board's rectangle (a forearm lying in it).
        let cut = member + 2;
        self.first_px.clear();
        for (k, &p) in self.order[region.start..region.end].iter().enumerate() {
            if self.keep.get(k).copied().unwrap_or(false) {
                self.visit[p as usize] = member;
                self.first_px.push(p);
            }
        }
        let col_gap = std::f64::consts::TAU / w as f64;
        let tan_inc = MAX_INCIDENCE_DEG.to_radians().tan();
        let regrow_gate = OUTLIER_SIGMAS * cfg.range_sigma_m;
        let mut head = 0;
        let regrow_max = REGROW_MAX_FACTOR * max_board_px;
        while head < self.first_px.len() && self.first_px.len() < regrow_max {
            let p = self.first_px[head] as usize;
            head += 1;
            let rp = scan.range_m[p] as f64;
            let (row, col) = (p / w, p % w);
            let jump_h = 4.0 * cfg.range_sigma_m + rp * col_gap * tan_inc;
            let jump_v = 4.0 * cfg.range_sigma_m + rp * self.row_gap_rad[row] * tan_inc;
            let left = if col > 0 { p - 1 } else { p + w - 1 };
            let right = if col + 1 < w { p + 1 } else { p + 1 - w };
            let nbrs = [
                (Some(left), jump_h),
                (Some(right), jump_h),
                ((row > 0).then(|| p - w), jump_v),
                ((row + 1 < h).then(|| p + w), jump_v),
            ];
            for (q, jump) in nbrs {
                let Some(q) = q else { continue };
                if self.visit[q] == member || self.visit[q] == tested {
                    continue;
                }
                self.visit[q] = tested;
                let rq = self.eff_range[q];
                if rq <= 0.0
                    || (rq as f64 - rp).abs() > jump
                    || !beam_residual(scan, &first.plane, q).is_some_and(|e| e.abs() <= regrow_gate)
                {
                    continue;
                }
                self.visit[q] = member;
                self.first_px.push(q as u32);
            }
        }

        // A forearm or the hand lying in the board's plane joins it: the region outgrows the
        // board. Fit the board's rectangle inside it (the board's size is known) and cut what
        // lies beyond, if that is an appendage (it crosses the rectangle's outline over no more
        // than a limb's width per side, or what lies beyond is in pieces a limb's width across:
        // an arm held near the plane runs alongside a side); a larger surface crosses it all
        // along, goes on beyond it by more than a limb's width, and stays whole.
        self.cut_to_board_rectangle(scan, &first.plane, member, cut);

        // Hands hold the board from the front: their rims come within the residual gate but are
        // not the board and pull its normal. Leave out every return within
        // OCCLUDER_MARGIN_PX of something clearly in front of the plane, and refit.
        self.kept_px.clear();
        self.kept_samples.clear();
        let gate = OCCLUDER_SIGMAS * cfg.range_sigma_m;
        if self.excl.len() != n_px {
            self.excl.clear();
            self.excl.resize(n_px, 0);
        }
        // Occluders touching the candidate, then everything of it within the margin of them.
        self.front.clear();
        for &p in &self.first_px {
            let p = p as usize;
            let (row, col) = (p / w, p % w);
            let left = if col > 0 { p - 1 } else { p + w - 1 };
            let right = if col + 1 < w { p + 1 } else { p + 1 - w };
            for q in [
                Some(left),
                Some(right),
                (row > 0).then(|| p - w),
                (row + 1 < h).then(|| p + w),
            ]
            .into_iter()
            .flatten()
            {
                if self.visit[q] != member
                    && self.excl[q] != tested
                    && beam_residual(scan, &first.plane, q).is_some_and(|e| e > gate)
                {
                    self.excl[q] = tested;
                    self.front.push(q as u32);
                }
            }
        }
        // And of a limb cut off at the board's rectangle: it goes on into the rectangle's slack.
        for &f in self.front.iter().chain(&self.cut_px) {
            let f = f as usize;
            let (row, col) = (f / w, f % w);
            for r in row.saturating_sub(OCCLUDER_MARGIN_PX)..=(row + OCCLUDER_MARGIN_PX).min(h - 1)
            {
                for dc in -(OCCLUDER_MARGIN_PX as isize)..=OCCLUDER_MARGIN_PX as isize {
                    let c = (col as isize + dc).rem_euclid(w as isize) as usize;
                    let x = r * w + c;
                    if self.visit[x] == member {
                        self.excl[x] = member;
                    }
                }
            }
        }
        // Hands and forearms lying within the residual gate of the plane (at a large range noise
        // a hand 5 cm in front is within 3.5σ) are single points indistinguishable from noise but
        // blobs whose mean residual is not: leave out every return whose neighbourhood's mean
        // residual is off the plane by more than LOCAL_MEAN_SIGMAS standard errors.
        if self.resid.len() != n_px {
            self.resid.clear();
            self.resid.resize(n_px, 0.0);
        }
        let local_gate2 = (LOCAL_MEAN_SIGMAS * cfg.range_sigma_m).powi(2);
        // BLOB_PASSES rounds, each against the plane refitted without the last round's blobs.
        let mut fit = first;
        for _ in 0..BLOB_PASSES {
            let plane = fit.plane;
            for &p in &self.first_px {
                let p = p as usize;
                self.resid[p] = beam_residual(scan, &plane, p).unwrap_or(0.0) as f32;
            }
            self.blob.clear();
            for &p in &self.first_px {
                let p = p as usize;
                let (row, col) = (p / w, p % w);
                let (mut sum, mut n) = (0.0f64, 0usize);
                for r in row.saturating_sub(LOCAL_HALF)..=(row + LOCAL_HALF).min(h - 1) {
                    for dc in -(LOCAL_HALF as isize)..=LOCAL_HALF as isize {
                        let c = (col as isize + dc).rem_euclid(w as isize) as usize;
                        let q = r * w + c;
                        if self.visit[q] == member {
                            sum += self.resid[q] as f64;
                            n += 1;
                        }
                    }
                }
                // Mean of n residuals: standard error σ/√n.
                if n >= LOCAL_MIN_COUNT && sum * sum > local_gate2 * n as f64 {
                    self.blob.push(p as u32);
                }
            }
            // Marked after the pass (the pass reads the neighbours' residuals): left out of the
            // fit and, as not board, out of the measured extent (NaN residual).
            for &p in &self.blob {
                self.resid[p as usize] = f32::NAN;
            }
            self.kept_px.clear();
            self.kept_samples.clear();
            for &p in &self.first_px {
                let p = p as usize;
                if self.excl[p] != member && !self.resid[p].is_nan() {
                    let o = scan.beam_origin_m[p];
                    let u = scan.beam_dir[p];
                    self.kept_px.push(p as u32);
                    self.kept_samples.push(BeamSample {
                        origin: Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64),
                        dir: Vector3::new(u[0] as f64, u[1] as f64, u[2] as f64),
                        range: scan.range_m[p] as f64,
                    });
                }
            }
            fit = refine_plane_on_beams(
                &self.kept_samples,
                plane,
                cfg.range_sigma_m,
                OUTLIER_SIGMAS,
                &mut self.keep,
            )
            .ok_or(Reject::FitFailed)?;
        }
        let normal = fit.plane.normal;
        // A limb cut off at the rectangle goes on inside its slack (the noise's allowance), where
        // the blob test took it out: those returns are the limb too, not the board's rim.
        self.extend_cut_over_blobs(w, h, member, cut);

        // Inliers: their centroid, in-plane principal axes, beams, time and reflectivity.
        let mut inliers = Vec::with_capacity(fit.inliers);
        let mut rows_seen = std::mem::take(&mut self.rows_seen);
        rows_seen.clear();
        rows_seen.resize(h, false);
        let mut mom = Moments::default();
        let mut t_sum = 0u128;
        let mut refl = std::mem::take(&mut self.refl);
        refl.clear();
        for (&p, &k) in self.kept_px.iter().zip(&self.keep) {
            if !k {
                continue;
            }
            let p = p as usize;
            inliers.push(p as u32);
            rows_seen[p / w] = true;
            let x = scan.xyz_m[p];
            mom.add(&(Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64) - centroid0));
            t_sum += scan.column_time_ns[p % w] as u128;
            if let Some(rf) = scan.reflectivity {
                refl.push(rf[p]);
            }
        }
        let ni = inliers.len();
        let beams_hit = rows_seen.iter().filter(|&&b| b).count();
        let at_fov_edge = rows_seen.first().copied().unwrap_or(false)
            || rows_seen.last().copied().unwrap_or(false);
        self.rows_seen = rows_seen;
        // Cut by the azimuth window (or lost columns): a return of the candidate within
        // WINDOW_EDGE_PX columns of a column with no return at all.
        let at_window_edge = self.first_px.iter().any(|&p| {
            let col = p as usize % w;
            (1..=WINDOW_EDGE_PX).any(|k| {
                !self.col_has_return[(col + k) % w] || !self.col_has_return[(col + w - k) % w]
            })
        });
        let contrast = reflectivity_contrast(&refl);
        self.refl = refl;
        if ni < cfg.min_board_returns || beams_hit < MIN_BEAMS {
            return Err(Reject::TooFewInliers);
        }
        let centroid = centroid0 + mom.mean();
        let range = centroid.norm();
        let cos_inc = (normal.dot(&centroid) / range.max(1e-9)).abs();
        if cos_inc < MAX_BOARD_INCIDENCE_DEG.to_radians().cos() {
            return Err(Reject::Grazing);
        }
        let (b1, b2) = fit.plane.tangent_basis();
        let xyz = |p: u32| {
            let x = scan.xyz_m[p as usize];
            Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64)
        };
        // In-plane principal axes of the first fit's inliers (the board with the hands'
        // surroundings, which the refit left out but which are board too).
        let mut fm = Moments::default();
        for &p in &self.first_px {
            if !self.resid[p as usize].is_nan() {
                fm.add(&(xyz(p) - centroid));
            }
        }
        let cov = fm.covariance();
        let c2 = nalgebra::Matrix2::new(
            b1.dot(&(cov * b1)),
            b1.dot(&(cov * b2)),
            b2.dot(&(cov * b1)),
            b2.dot(&(cov * b2)),
        );
        let e2 = nalgebra::SymmetricEigen::new(c2);
        let (i0, i1) = if e2.eigenvalues[0] >= e2.eigenvalues[1] {
            (0, 1)
        } else {
            (1, 0)
        };
        let axis =
            |i: usize| (b1 * e2.eigenvectors[(0, i)] + b2 * e2.eigenvectors[(1, i)]).normalize();
        let axes = [axis(i0), axis(i1)];

        let p0 = inliers
            .iter()
            .copied()
            .min_by(|&a, &b| {
                (xyz(a) - centroid)
                    .norm_squared()
                    .total_cmp(&(xyz(b) - centroid).norm_squared())
            })
            .ok_or(Reject::TooFewInliers)? as usize;
        // Sample spacing on the plane along each axis: where the neighbouring beams of the pixel
        // nearest the centroid meet the plane.
        let (row, col) = (p0 / w, p0 % w);
        let on_plane = |q: usize| -> Option<Vector3<f64>> {
            let o = scan.beam_origin_m[q];
            let u = scan.beam_dir[q];
            let o = Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64);
            let u = Vector3::new(u[0] as f64, u[1] as f64, u[2] as f64);
            fit.plane.beam_range(&o, &u).map(|r| o + u * r)
        };
        let here = on_plane(p0).ok_or(Reject::Grazing)?;
        let right = if col + 1 < w { p0 + 1 } else { p0 + 1 - w };
        let below = if row + 1 < h { p0 + w } else { p0 - w };
        let dh = on_plane(right).ok_or(Reject::Grazing)? - here;
        let dv = on_plane(below).ok_or(Reject::Grazing)? - here;
        let spacing = [
            dh.dot(&axes[0]).abs().max(dv.dot(&axes[0]).abs()),
            dh.dot(&axes[1]).abs().max(dv.dot(&axes[1]).abs()),
        ];
        // Sides from the second moments of the first fit's inliers (the hands' surroundings
        // included: they are board): a rectangle of side L sampled every s has variance
        // ≈ (L² − s²)/12 along it, so √(12·var) ≈ L. Moments, unlike the extreme points, barely
        // move for the few pixels of a forearm lying against the board's edge.
        let fc = cov;
        let extent = [
            (12.0 * axes[0].dot(&(fc * axes[0]))).sqrt(),
            (12.0 * axes[1].dot(&(fc * axes[1]))).sqrt(),
        ];
        // Range noise moves points along the beam, which shifts them in the plane by σ·tan(inc).
        let smear = 3.0 * cfg.range_sigma_m * (1.0 - cos_inc * cos_inc).sqrt() / cos_inc;
        let sides = [long, short];
        let mut size_fit = [0.0; 2];
        // The final inliers' extent: without the hands and forearms the fit left out (but also
        // without the board returns around them, so only an upper bound's check uses it).
        let ic = mom.covariance();
        let inlier_extent = [
            (12.0 * axes[0].dot(&(ic * axes[0])).max(0.0)).sqrt(),
            (12.0 * axes[1].dot(&(ic * axes[1])).max(0.0)).sqrt(),
        ];
        for k in 0..2 {
            if extent[k].min(inlier_extent[k]) > sides[k] + cfg.size_margin_m + smear + spacing[k] {
                tracing::debug!(?extent, ?spacing, smear, cos_inc, ni, "too large");
                return Err(Reject::TooLarge);
            }
            let seen = (extent[k] + spacing[k]) / sides[k];
            // A board reaching the first or last beam may go on beyond the field of view.
            let min_seen = if at_fov_edge {
                FOV_EDGE_MIN_VISIBLE_FRACTION
            } else {
                cfg.min_visible_fraction
            };
            if seen < min_seen {
                tracing::debug!(?extent, ?spacing, cos_inc, ni, "too small");
                return Err(Reject::TooSmall);
            }
            size_fit[k] = seen.min(1.0);
        }
        // Returns before the hands' surroundings were left out: those are the board too. Each
        // return covers its own footprint on the plane (r²·Δaz·Δel / cos of its incidence): beam
        // spacing is not uniform on every sensor (the OS1-32 "gradient" layout spaces its beams
        // 0.33°–2.8° apart), so one footprint taken at the centre would misjudge the fill.
        let col_gap = std::f64::consts::TAU / w as f64;
        let mut covered = 0.0;
        for &p in &self.first_px {
            let p = p as usize;
            if self.resid[p].is_nan() {
                continue;
            }
            let row = p / w;
            let del = 0.5 * (self.row_gap_rad[row.saturating_sub(1)] + self.row_gap_rad[row]);
            let u = scan.beam_dir[p];
            let cos_p = normal
                .dot(&Vector3::new(u[0] as f64, u[1] as f64, u[2] as f64))
                .abs()
                .max(MAX_INCIDENCE_DEG.to_radians().cos());
            let r = scan.range_m[p] as f64;
            covered += r * r * col_gap * del / cos_p;
        }
        let fill = covered / ((extent[0] + spacing[0]) * (extent[1] + spacing[1]));

        // Boundary: classify each outside neighbour (stepping over a one-pixel hole).
        let (mut far, mut near, mut same) = (0usize, 0usize, 0usize);
        let mut near_blob = 0usize;
        // Per side of the outline (+long, −long, +short, −short): steps (far or near) and
        // continuations (`same`). A held board stands free: every side it shows ends in a step.
        let mut side_step = [0usize; 4];
        let mut side_same = [0usize; 4];
        self.edges.clear();
        // A step is what the noise cannot make between neighbours (6σ); an arm 5 cm behind the
        // rim is a step, a crease or the same surface going on is not.
        let edge_jump = EDGE_STEP_SIGMAS * cfg.range_sigma_m;
        let half = [0.5 * extent[0].max(1e-6), 0.5 * extent[1].max(1e-6)];
        for &p in &self.first_px {
            let p = p as usize;
            if self.resid[p].is_nan() {
                continue;
            }
            let (row, col) = (p / w, p % w);
            let rp = scan.range_m[p] as f64;
            let mut is_edge = false;
            let v = xyz(p as u32) - centroid;
            let (u0, u1) = (v.dot(&axes[0]) / half[0], v.dot(&axes[1]) / half[1]);
            let side = if u0.abs() >= u1.abs() {
                usize::from(u0 < 0.0)
            } else {
                2 + usize::from(u1 < 0.0)
            };
            let steps: [(isize, isize); 4] = [(0, -1), (0, 1), (-1, 0), (1, 0)];
            for (dr, dc) in steps {
                let at = |k: isize| -> Option<usize> {
                    let r = row as isize + dr * k;
                    let c = (col as isize + dc * k).rem_euclid(w as isize);
                    (r >= 0 && (r as usize) < h).then(|| r as usize * w + c as usize)
                };
                let Some(q) = at(1) else { continue };
                // Across the cut to a limb in the plane: neither a step nor the board going on.
                if self.visit[q] == cut {
                    continue;
                }
                if self.visit[q] == member {
                    // A forearm or hand the blob test took out: another surface, the board's
                    // rim, however close in range.
                    if self.resid[q].is_nan() {
                        near += 1;
                        near_blob += 1;
                        side_step[side] += 1;
                    }
                    continue;
                }
                let beyond_in_region = at(2).is_some_and(|q2| self.visit[q2] == member);
                // A surface goes on only if it is still there a forearm's width further out:
                // the hand and the wrist gripping the rim lie in or near the plane beyond it
                // (and at half a metre cover many pixels) but end within that width, where what
                // the board stands in front of shows. The probe: that pixel's range, residual and
                // whether its column is cast at all.
                let gap = if dr == 0 {
                    col_gap
                } else {
                    self.row_gap_rad[row]
                };
                let probe_k =
                    ((GRIP_WIDTH_M / (rp * gap).max(1e-6)).ceil() as isize).clamp(2, MAX_PROBE_PX);
                let probe = || {
                    let k = probe_k;
                    at(k).map(|qk| {
                        (
                            scan.range_m[qk] as f64,
                            beam_residual(scan, &fit.plane, qk),
                            self.col_has_return[qk % w],
                        )
                    })
                };
                let gate = OUTLIER_SIGMAS * cfg.range_sigma_m;
                let rq = scan.range_m[q] as f64;
                let rq = if rq > 0.0 {
                    // The same surface going on: a hole the growth left (noise beyond its gate)
                    // when the region resumes beyond it, else the surface continues (no rim).
                    if beam_residual(scan, &fit.plane, q)
                        .is_some_and(|e| e.abs() <= OUTLIER_SIGMAS * cfg.range_sigma_m)
                    {
                        if beyond_in_region {
                            continue;
                        }
                        match probe() {
                            Some((rk, _, true)) if rk <= 0.0 || rk > rp + edge_jump => {
                                far += 1;
                                side_step[side] += 1;
                            }
                            Some((rk, Some(e), _)) if rk < rp - edge_jump && e.abs() > gate => {
                                near += 1;
                                side_step[side] += 1;
                            }
                            _ => {
                                same += 1;
                                side_same[side] += 1;
                            }
                        }
                        continue;
                    }
                    rq
                } else {
                    // No return: a dropout inside the region, outside the field of view or
                    // azimuth window (no evidence either way), or open space behind the rim.
                    if beyond_in_region || !self.col_has_return[q % w] {
                        continue;
                    }
                    match at(2) {
                        Some(q2) => scan.range_m[q2] as f64,
                        None => 0.0,
                    }
                };
                if rq <= 0.0 || rq > rp + edge_jump {
                    far += 1;
                    side_step[side] += 1;
                    // A border return: the border lies between p and q only where q itself is
                    // off the board, a return far behind it. A missing q may be a dropout on the
                    // board, the border then a step or more beyond q (and with the return beyond
                    // it missing too, p may lie anywhere inside the board).
                    is_edge |= scan.range_m[q] > 0.0;
                } else if rq < rp - edge_jump {
                    near += 1;
                    side_step[side] += 1;
                } else if probe()
                    .is_some_and(|(rk, _, cast)| cast && (rk <= 0.0 || rk > rp + edge_jump))
                {
                    // Near the plane but not on it (a hand or wrist at the rim), and beyond it
                    // what the board stands in front of.
                    far += 1;
                    side_step[side] += 1;
                } else {
                    same += 1;
                    side_same[side] += 1;
                }
            }
            if is_edge {
                self.edges.push(p as u32);
            }
        }
        let front = far as f64 / (far + near + same).max(1) as f64;
        // The least stepped side among those with evidence (a side at the edge of the field of
        // view or the azimuth window has none).
        let free_side = side_step
            .iter()
            .zip(&side_same)
            .filter(|(a, b)| **a + **b >= MIN_SIDE_EVIDENCE)
            .map(|(a, b)| *a as f64 / (*a + *b) as f64)
            .fold(1.0f64, f64::min);
        if front < cfg.min_front_edge_fraction {
            tracing::debug!(
                far,
                near,
                near_blob,
                blob = self.blob.len(),
                first = self.first_px.len(),
                same,
                ?side_step,
                ?side_same,
                "not in front"
            );
            return Err(Reject::NotInFront);
        }

        // Confidence: each factor is 1 for a clear board and falls towards 0 as the evidence weakens.
        // A board cut by the field of view is not penalised for the side it cannot show. Both
        // sides must match the board's (a product, not a mean: a plate of the board's length
        // but half its width is not a partly seen board).
        // Longer than the board by more than a sample spacing and the noise's smear: the gate
        // above allows for hands and mixed pixels, the score does not credit them.
        let over = (0..2)
            .map(|k| {
                // The final inliers lack the hands' forearms, but also a band of
                // OCCLUDER_MARGIN_PX around anything in front (all round a box face at a crease).
                let e =
                    extent[k].min(inlier_extent[k] + 2.0 * OCCLUDER_MARGIN_PX as f64 * spacing[k]);
                (e - sides[k] - spacing[k] - smear).max(0.0) / sides[k]
            })
            .fold(0.0f64, f64::max);
        let oversize_score = (1.0 - over / OVERSIZE_TOLERANCE).clamp(0.0, 1.0);
        let front_score = ((front - 0.2) / 0.3).clamp(0.0, 1.0);
        let fill_score = if fill > 1.6 {
            1.6 / fill
        } else {
            ((fill - FILL_NONE) / (FILL_FULL - FILL_NONE)).clamp(0.0, 1.0)
        };
        // Planarity against the sensor's noise: a printed board on a backing is flat to well
        // under the noise; foliage, bodies, curved panels and mixed scenes are not.
        let rms_ratio = fit.rms_range_m / cfg.range_sigma_m;
        let fit_score = (1.0 - (rms_ratio - RMS_RATIO_FULL) / RMS_RATIO_SPAN).clamp(0.0, 1.0);
        let inlier_score = (first.inliers as f64 / count as f64 / 0.4).min(1.0);
        // The black and white squares, where the scan has reflectivity: 0 for a uniform surface,
        // 1 for a clear two-level pattern.
        let pattern = contrast.map_or(0.0, |c| {
            ((c - UNIFORM_CONTRAST) / (CHECKER_CONTRAST - UNIFORM_CONTRAST)).clamp(0.0, 1.0)
        });
        // A side cut by the edge of what the sensor sees (the first or last beam, the azimuth
        // window) is only a lower bound: a box face cut there measures the board's size as
        // easily as a board does (every false board of the board-free sweeps was a box face
        // cut by the bottom beam or the window). Its size is no evidence of identity, so that
        // side scores FOV_EDGE_SIZE_CREDIT — less than a side seen whole, however long — unless
        // the squares show in the reflectivity.
        let vertical = Vector3::z();
        let across_beams = vertical
            .cross(&centroid)
            .try_normalize(1e-9)
            .unwrap_or(axes[0]);
        let cut_along = |dir: &Vector3<f64>| {
            let (a0, a1) = (axes[0].dot(dir).abs(), axes[1].dot(dir).abs());
            [a0 >= a1, a1 > a0]
        };
        let (cut_v, cut_h) = (cut_along(&vertical), cut_along(&across_beams));
        // Only what is in front of the plane: blobs off the plane inside the candidate are also
        // where a box face's region took in a few returns of the face beyond its crease.
        let hand_returns = self
            .front
            .iter()
            .filter(|&&q| {
                beam_residual(scan, &first.plane, q as usize).is_some_and(|e| e <= HAND_DEPTH_M)
            })
            .count();
        let held = (hand_returns as f64 / HAND_RETURNS_FULL as f64).min(1.0);
        let cut_credit = FOV_EDGE_SIZE_CREDIT + (1.0 - FOV_EDGE_SIZE_CREDIT) * pattern.max(held);
        let size_score = (0..2)
            .map(|k| {
                if (at_fov_edge && cut_v[k]) || (at_window_edge && cut_h[k]) {
                    cut_credit
                } else {
                    size_fit[k]
                }
            })
            .product::<f64>();
        let refl_score = match contrast {
            Some(_) => UNIFORM_REFLECTIVITY_SCORE + (1.0 - UNIFORM_REFLECTIVITY_SCORE) * pattern,
            None => 1.0,
        };
        // Identity: a plate of about the board's size is only the board if its outline is
        // resolved (enough samples across each side to see it is this rectangle) or its squares
        // show. A far, coarsely sampled panel has neither.
        let samples_across = [
            (extent[0] + spacing[0]) / spacing[0].max(1e-6),
            (extent[1] + spacing[1]) / spacing[1].max(1e-6),
        ];
        let across = samples_across[0].min(samples_across[1]);
        let resolution = ((across - MIN_SAMPLES_ACROSS)
            / (FULL_SAMPLES_ACROSS - MIN_SAMPLES_ACROSS))
            .clamp(0.0, 1.0);
        let identity_score = resolution.max(pattern);
        // Standing free: a held board ends in a step on every side it shows (hands and forearms
        // only on parts of two); a patch of a larger surface goes on along at least one side.
        let free_score =
            ((free_side - FREE_SIDE_NONE) / (FREE_SIDE_FULL - FREE_SIDE_NONE)).clamp(0.0, 1.0);
        let confidence = size_score
            * oversize_score
            * front_score
            * fill_score
            * fit_score
            * inlier_score
            * refl_score
            * identity_score
            * free_score;
        tracing::debug!(
            count,
            ni,
            cut_returns = self.cut_px.len(),
            confidence,
            first_normal = ?first.plane.normal.as_slice(),
            first_inliers = first.inliers,
            normal = ?fit.plane.normal.as_slice(),
            "candidate"
        );
        // The plane only (not the figures above, which scored the candidate): more blob passes,
        // each against the plane refitted without the last one's blobs. Only for a candidate
        // that can be reported: the others' planes are never used.
        let plane_fit = if confidence >= cfg.min_confidence {
            self.refine_without_blobs(scan, fit, member, cfg.range_sigma_m)
        } else {
            fit
        };
        let quality = Quality {
            inliers: ni,
            beams_hit,
            rms_range_m: fit.rms_range_m,
            size_fit,
            front_edge_fraction: front,
            fill,
            free_side,
            samples_across,
            reflectivity_contrast: contrast,
            hand_returns,
            cut: at_fov_edge || at_window_edge,
            confidence,
        };
        Ok(BoardDetection {
            fit: plane_fit,
            inliers,
            edge_pixels: self.edges.clone(),
            centroid_m: centroid,
            axes,
            extent_m: extent,
            time_ns: (t_sum / ni as u128) as u64,
            quality,
        })
    }
}

/// The range noise of a scan, 1σ, from the second differences of range along its rows
/// (`r[c-1] - 2 r[c] + r[c+1]`, variance 6σ² on a surface flat over three columns; the
/// curvature of a plane over 3 columns is well under a millimetre): the median of their
/// magnitudes is 0.6745·√6·σ for Gaussian noise. Range steps (edges, occlusions) are
/// outliers: a first median sets a gate at `D2_GATE_MEDIANS` times it (2.7σ of the differences) and the median within it is the
/// estimate. About `D2_ROWS` rows evenly spread (more where those hold too few differences),
/// returns within `window` only; `None` with fewer than `D2_MIN_COUNT` differences in the whole
/// scan.
pub(super) fn estimate_range_sigma(
    range_m: &[f32],
    w: usize,
    window: (f64, f64),
    d2: &mut Vec<f32>,
) -> Option<f64> {
    // Rows read: enough for a median to a few per cent, few enough to cost ~1 % of a search.
    const D2_ROWS: usize = 16;
    const D2_MIN_COUNT: usize = 500;
    const D2_GATE_MEDIANS: f32 = 4.0;
    // 0.6745 · √6: the median of |N(0, 6σ²)| over σ.
    const MEDIAN_OVER_SIGMA: f32 = 1.652;
    let (lo, hi) = (window.0 as f32, window.1 as f32);
    d2.clear();
    if w < 3 {
        return None;
    }
    let row_step = (range_m.len() / w / D2_ROWS).max(1);
    // A sparse scan (few beams, a narrow azimuth window, rows above the horizon without a
    // return) may hold too few differences in the rows sampled first: the rows between them are
    // read in further passes until there are enough or none is left.
    for offset in 0..row_step {
        for row in range_m.chunks_exact(w).skip(offset).step_by(row_step) {
            for t in row.windows(3).step_by(2) {
                let &[a, b, c] = t else { continue };
                if a >= lo && a <= hi && b >= lo && b <= hi && c >= lo && c <= hi {
                    d2.push((a - 2.0 * b + c).abs());
                }
            }
        }
        if d2.len() >= D2_MIN_COUNT {
            break;
        }
    }
    if d2.len() < D2_MIN_COUNT {
        return None;
    }
    let mid = d2.len() / 2;
    let (_, &mut m0, _) = d2.select_nth_unstable_by(mid, f32::total_cmp);
    let gate = D2_GATE_MEDIANS * m0;
    d2.retain(|&v| v <= gate);
    let mid = d2.len() / 2;
    let (_, &mut m1, _) = d2.select_nth_unstable_by(mid, f32::total_cmp);
    Some((m1 / MEDIAN_OVER_SIGMA) as f64)
}

/// Range residual of pixel `q` against `plane`, if it has a return and meets the plane.
fn beam_residual(scan: &ScanView, plane: &Plane, q: usize) -> Option<f64> {
    let r = *scan.range_m.get(q)? as f64;
    if r <= 0.0 {
        return None;
    }
    let o = scan.beam_origin_m.get(q)?;
    let u = scan.beam_dir.get(q)?;
    let o = Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64);
    let u = Vector3::new(u[0] as f64, u[1] as f64, u[2] as f64);
    Some(plane.beam_range(&o, &u)? - r)
}

/// Median of `values` (reordered in place); 0 when empty.
fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Ratio of the mean of the brighter to the darker half of a two-level split at the mean
/// (black and white squares give ≫ 1; a uniform surface ≈ 1). `None` with fewer than 8 values.
fn reflectivity_contrast(values: &[u16]) -> Option<f64> {
    if values.len() < 8 {
        return None;
    }
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / values.len() as f64;
    let (mut lo, mut nlo, mut hi, mut nhi) = (0.0, 0usize, 0.0, 0usize);
    for &v in values.iter() {
        let v = v as f64;
        if v < mean {
            lo += v;
            nlo += 1;
        } else {
            hi += v;
            nhi += 1;
        }
    }
    if nlo == 0 || nhi == 0 {
        return Some(1.0);
    }
    Some((hi / nhi as f64) / (lo / nlo as f64).max(1.0))
}

/// Starts loading the points above and below pixel `i` (those its growth step will test) into the
/// cache: a hint, with no effect on any result.
#[inline(always)]
fn prefetch_vertical_neighbours(xyz: &[[f32; 3]], i: usize, w: usize) {
    #[cfg(target_arch = "x86_64")]
    for j in [i.wrapping_sub(w), i.wrapping_add(w)] {
        if let Some(x) = xyz.get(j) {
            // SAFETY: a prefetch never faults and changes nothing the program can read; the
            // pointer is to an element of the slice.
            unsafe {
                std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                    x.as_ptr().cast(),
                )
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (xyz, i, w);
}
