//! The measurement model shared by the ML adjustment, the bound and the coverage: corner pixels
//! through the lens model, LiDAR ranges along each beam to the board plane, and the LiDAR returns
//! on the board's border.
//!
//! # Range likelihood
//!
//! The LiDAR measures a range `ρ` along a known beam (origin `o`, unit direction `b`) with Gaussian
//! noise `σ_r` along the beam. The board plane `n·p = d` (camera frame, after mapping the beam with
//! `camera_from_lidar`) predicts the range `ρ*(θ) = (d − n·o) / (n·b)`. The likelihood of the
//! measurement is therefore `N(ρ − ρ*(θ); 0, σ_r²)`: the residual is the *range* error, not the
//! point-to-plane distance `s = n·p − d = (n·b)(ρ − ρ*)`. Weighting `s` by `1/σ_r` would understate
//! the noise of oblique returns by the factor `n·b` (and bias the estimate towards frontal boards);
//! `s / (n·b)` is exact.
//!
//! # Jacobians
//!
//! With left perturbations in the camera frame, `δT = [ω, v]` on `camera_from_lidar` and
//! `δB = [φ, w]` on `camera_from_board`, and `q* = o + ρ* b` the predicted hit point (camera frame):
//! `∂(ρ − ρ*)/∂δT = [(q* × n)ᵀ, nᵀ] / (n·b)` and `∂/∂δB = −∂/∂δT` (a joint motion of sensor and board
//! changes no range). The rotation of the board about the camera origin leaves `d` unchanged
//! (`δd = n·w`), which is why no `t_B` term appears.
//!
//! # The board's border as LiDAR evidence
//!
//! A border return is the last return on the board before a neighbouring beam of the scan grid
//! (the next column along the scan line, or the next beam up or down) misses it. The border
//! therefore crosses between the return's hit `h` and the neighbour's: along the outward normal
//! `m` of the side it lies in `[m·h, m·h + a]`, `a` the largest shift along `m` of one grid step
//! (azimuth or elevation) at that range and incidence; the elevation step is the gap to the
//! return's own next row outwards, the rows of a real sensor being unevenly spaced. For a border at a random place relative to
//! the grid the crossing is uniform there: mean `m·h + a/2`, variance `a²/12`. The beam's footprint
//! makes the board look larger than it is (a return needs only part of the footprint on the
//! board): by an amount that depends on the range, the board's reflectivity and the sensor, and
//! is the same along the board's whole border in one hold, so it is a per-hold nuisance `β`
//! (the outline grown by `β` on all four sides), eliminated in closed form (the residuals'
//! weighted mean per hold is taken out); what the footprint varies by from return to return is
//! [`EDGE_FOOTPRINT_SIGMA_RAD`]. The residual of an edge return on side `s` (outward normal `m`,
//! position `x_s = m·(side)`) is `r = m·h + a/2 − x_s − β`, with `σ² = a²/12 + (σ_fp ρ)²`.
//!
//! A Gaussian of the uniform's variance is a quasi-likelihood: the estimate it gives is
//! unbiased with the covariance its information says (the variance is the uniform's), which is
//! what the bound then counts for the edges. (The exact uniform likelihood is not regular; its
//! estimate would converge faster, but it is brittle to a wrong step or a footprint.)
//!
//! Only the board's physical outline counts (`outline_m` in `board.toml`; without it the
//! printed pattern's edge need not be the sheet's and no edge is used). Returns near a corner of
//! the outline (within a step of the other side) and returns that cannot be on the border at
//! all (farther inside than a step, a return inside the board next to a hole; or outside the
//! sheet by more than [`EDGE_MAX_OUTSIDE_M`], a finger or a hand over the rim) are left out.

use crate::camera::Projection;
use crate::geometry::skew;
use nalgebra::{Isometry3, Matrix2x6, Matrix3, Point3, RowVector6, Vector2, Vector3};

use super::LidarPoint;

/// Beams meeting the board plane at a cosine below this are not used: the range there is
/// ill-conditioned in the plane's pose (and real returns at such angles are unreliable).
pub const MIN_BEAM_INCIDENCE_COS: f64 = 0.1;

/// Predicted pixel minus observed pixel, and its Jacobian with respect to the left perturbation of
/// `camera_from_board`. `None` where the lens model is undefined.
pub fn corner_residual(
    camera: &dyn Projection,
    camera_from_board: &Isometry3<f64>,
    corner_in_board: &Point3<f64>,
    pixel: &Vector2<f64>,
) -> Option<(Vector2<f64>, Matrix2x6<f64>)> {
    let p = camera_from_board * corner_in_board;
    let (uv, j_pi) = camera.project_with_jacobian(&p.coords)?;
    let mut dp = nalgebra::Matrix3x6::zeros();
    dp.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-skew(&p.coords)));
    dp.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&nalgebra::Matrix3::identity());
    Some((uv - pixel, j_pi * dp))
}

/// A range residual and what it says about the board.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeResidual {
    /// Measured minus predicted range, metres.
    pub residual_m: f64,
    /// Jacobian of the residual with respect to the left perturbation of `camera_from_lidar`; the
    /// Jacobian with respect to `camera_from_board` is its negative.
    pub d_extrinsic: RowVector6<f64>,
    /// The predicted hit point in the board frame (for the outline test).
    pub hit_in_board: Point3<f64>,
    /// Cosine between the beam and the board normal.
    pub incidence_cos: f64,
}

/// The range residual of one LiDAR return against the board plane (`z = 0` of `camera_from_board`).
/// `None` when the beam runs (nearly) parallel to the plane or the plane is behind the beam.
pub fn range_residual(
    camera_from_lidar: &Isometry3<f64>,
    camera_from_board: &Isometry3<f64>,
    point: &LidarPoint,
) -> Option<RangeResidual> {
    RangeModel::new(camera_from_lidar, camera_from_board).residual(point)
}

/// [`range_residual`] with everything that depends only on the two poses computed once, for the
/// inner loops over thousands of returns.
#[derive(Debug, Clone, Copy)]
pub struct RangeModel {
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
    normal: Vector3<f64>,
    d: f64,
    // `board_from_camera` as a matrix and a translation: a quaternion rotation per return costs
    // twice the multiplications, in the loop the ML adjustment spends most of its time in.
    board_from_camera_rotation: Matrix3<f64>,
    board_from_camera_translation: Vector3<f64>,
}

impl RangeModel {
    /// The model for one extrinsic and one board pose.
    pub fn new(camera_from_lidar: &Isometry3<f64>, camera_from_board: &Isometry3<f64>) -> Self {
        let normal: Vector3<f64> = camera_from_board.rotation * Vector3::z();
        let board_from_camera = camera_from_board.inverse();
        RangeModel {
            rotation: camera_from_lidar.rotation.to_rotation_matrix().into_inner(),
            translation: camera_from_lidar.translation.vector,
            normal,
            d: normal.dot(&camera_from_board.translation.vector),
            board_from_camera_rotation: board_from_camera
                .rotation
                .to_rotation_matrix()
                .into_inner(),
            board_from_camera_translation: board_from_camera.translation.vector,
        }
    }

    /// Where `point`'s beam meets the board plane: the beam direction `b` (camera frame),
    /// `c = n·b`, the range `ρ*` along the beam and the hit `q` (camera frame); `None` at
    /// grazing incidence or when the plane is behind the beam's origin.
    fn beam_hit(&self, point: &LidarPoint) -> Option<(Vector3<f64>, f64, f64, Vector3<f64>)> {
        let n = &self.normal;
        let o = self.rotation * point.beam_origin_in_lidar + self.translation;
        let b = self.rotation * point.beam_direction_in_lidar;
        let c = n.dot(&b);
        if c.abs() < MIN_BEAM_INCIDENCE_COS {
            return None;
        }
        let rho = (self.d - n.dot(&o)) / c;
        if rho <= 0.0 {
            return None;
        }
        Some((b, c, rho, o + b * rho))
    }

    /// The residual of one return.
    pub fn residual(&self, point: &LidarPoint) -> Option<RangeResidual> {
        let n = &self.normal;
        let (_, c, rho_pred, q) = self.beam_hit(point)?;
        let rot = q.cross(n) / c;
        let tr = n / c;
        Some(RangeResidual {
            residual_m: point.range_m - rho_pred,
            d_extrinsic: RowVector6::new(rot.x, rot.y, rot.z, tr.x, tr.y, tr.z),
            hit_in_board: Point3::from(
                self.board_from_camera_rotation * q + self.board_from_camera_translation,
            ),
            incidence_cos: c.abs(),
        })
    }
}

impl RangeModel {
    /// The board-frame outward coordinate `u = m·h` of the hit of `point`'s beam on the board
    /// plane (`h` the hit point in the board frame, `m` the unit outward normal of one side of
    /// the outline, in the board plane), its Jacobian with respect to the left perturbation of
    /// `camera_from_lidar` (that with respect to `camera_from_board` is its negative: the hit
    /// depends on `board_from_lidar` only), and the predicted range. The measured range is not
    /// used: a border return says where the beam is, not how far.
    ///
    /// With `q = o + ρ* b` the hit (camera frame), `dq = P (ω × q + v)` for
    /// `P = I − b nᵀ/(n·b)` (the hit slides along the beam back onto the plane), so with
    /// `m_c` the side normal in the camera frame and `w = Pᵀ m_c = m_c − n (b·m_c)/(n·b)`:
    /// `∂u/∂ω = (q × w)ᵀ`, `∂u/∂v = wᵀ`.
    pub fn outward(
        &self,
        point: &LidarPoint,
        side_normal_in_board: &Vector3<f64>,
    ) -> Option<(f64, RowVector6<f64>, f64)> {
        let n = &self.normal;
        let (b, c, rho, q) = self.beam_hit(point)?;
        let h = self.board_from_camera_rotation * q + self.board_from_camera_translation;
        let m_c = self.board_from_camera_rotation.transpose() * side_normal_in_board;
        let w = m_c - n * (b.dot(&m_c) / c);
        let rot = q.cross(&w);
        Some((
            side_normal_in_board.dot(&h),
            RowVector6::new(rot.x, rot.y, rot.z, w.x, w.y, w.z),
            rho,
        ))
    }

    /// How far the hit of `point`'s beam moves along the side normal (camera frame `m_c`) when
    /// the beam direction turns by `db` (LiDAR frame): `ρ* w·(R db)`.
    fn hit_shift_along(
        &self,
        point: &LidarPoint,
        side_normal_in_board: &Vector3<f64>,
        db_in_lidar: &Vector3<f64>,
        rho: f64,
    ) -> f64 {
        let n = &self.normal;
        let b = self.rotation * point.beam_direction_in_lidar;
        let c = n.dot(&b);
        let m_c = self.board_from_camera_rotation.transpose() * side_normal_in_board;
        let w = m_c - n * (b.dot(&m_c) / c);
        rho * w.dot(&(self.rotation * db_in_lidar))
    }
}

/// What the footprint's reach varies by from one border return to the next, as an angle (the
/// 1σ added to the step's, times the range): the mean reach is the per-hold `β`.
pub const EDGE_FOOTPRINT_SIGMA_RAD: f64 = 1e-3;

/// An edge return outside the outline by more than this is not the board's border (the hands
/// grip the board at its edges and wrap over the rim), metres. The footprint inflation is below
/// it for a ~3 mrad beam up to 4 m.
pub const EDGE_MAX_OUTSIDE_M: f64 = 0.008;

/// Slack beyond one step (inside) and beyond the corner test, metres: what the starting pose's
/// error may shift a hit by.
pub const EDGE_SELECTION_SLACK_M: f64 = 0.005;

/// Fewest border returns on a side for it to count (a line through them).
const EDGE_MIN_PER_SIDE: usize = 3;

/// Small denominators `q` of the phase advance tried by [`edge_measurements`]' count of
/// independent returns per side.
const EDGE_MAX_STRATA: u32 = 4;

/// One usable border return, with its side and the step that bounds where the border crosses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeMeasurement {
    /// The return (its beam; the range is not used).
    pub point: LidarPoint,
    /// Unit outward normal of its side of the outline, board frame (±x or ±y).
    pub side_normal_in_board: Vector3<f64>,
    /// Position of the side along that normal, metres (`m·p` for any `p` on the side).
    pub side_position_m: f64,
    /// The step `a` along the normal within which the border crosses, metres.
    pub step_m: f64,
    /// Position along the side (board frame, along `z × m`) at selection, metres.
    pub along_m: f64,
}

/// One side of one hold's outline as the border returns on it see it: the returns, and the
/// variances of the two things they tell (see the module docs), the side's offset along its
/// normal (the mean residual) and its direction (the residuals' slope along the side).
#[derive(Debug, Clone, PartialEq)]
pub struct EdgeSide {
    /// The side's returns.
    pub returns: Vec<EdgeMeasurement>,
    /// Mean position along the side of the returns, metres.
    pub along_mean_m: f64,
    /// `Σ (t − t̄)²` over the returns, m².
    pub along_spread_m2: f64,
    /// Variance of the mean residual (the side's offset), m².
    pub offset_variance_m2: f64,
    /// Variance of the residuals' slope along the side (the side's direction), rad².
    pub slope_variance: f64,
}

/// A side's offset and slope residuals and their Jacobians with respect to the extrinsic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SideResiduals {
    /// Mean residual (before the hold's inflation `β` is taken out), metres.
    pub offset_m: f64,
    /// Its Jacobian.
    pub d_offset: RowVector6<f64>,
    /// Slope of the residuals along the side.
    pub slope: f64,
    /// Its Jacobian.
    pub d_slope: RowVector6<f64>,
    /// Returns used (those the model could evaluate, within a step of the side's line).
    pub used: usize,
    /// Returns left out.
    pub rejected: usize,
}

/// One return on a side's line: (residual, its Jacobian, position along the side about the mean,
/// step), metres.
type LineSample = (f64, RowVector6<f64>, f64, f64);

/// A return whose residual from its side's line exceeds this many steps is not on the border
/// (the uniform allows half a step): a finger, a hole's edge.
const EDGE_LINE_MAX_STEPS: f64 = 0.75;

impl EdgeSide {
    /// The side's offset and slope at the given poses: a straight-line fit (unweighted, the
    /// selection's positions along the side) to the returns' residuals, with one pass that
    /// drops returns off that line by more than [`EDGE_LINE_MAX_STEPS`]. `None` with fewer than
    /// two usable returns.
    pub fn residuals(&self, model: &RangeModel) -> Option<SideResiduals> {
        let res: Vec<LineSample> = self
            .returns
            .iter()
            .filter_map(|e| {
                let (r, j) = e.residual(model)?;
                Some((r, j, e.along_m - self.along_mean_m, e.step_m))
            })
            .collect();
        let fit = |keep: &dyn Fn(&LineSample) -> bool| {
            let (mut n, mut st, mut stt) = (0.0, 0.0, 0.0);
            let (mut sr, mut str_) = (0.0, 0.0);
            let (mut sj, mut stj) = (RowVector6::zeros(), RowVector6::zeros());
            for x in res.iter().filter(|x| keep(x)) {
                n += 1.0;
                st += x.2;
                stt += x.2 * x.2;
                sr += x.0;
                str_ += x.2 * x.0;
                sj += x.1;
                stj += x.1 * x.2;
            }
            if n < 2.0 {
                return None;
            }
            let tm = st / n;
            let var = stt - n * tm * tm;
            if var <= 0.0 {
                return None;
            }
            let slope = (str_ - tm * sr) / var;
            let d_slope = (stj - sj * tm) / var;
            let offset = sr / n - slope * tm;
            let d_offset = sj / n - d_slope * tm;
            Some((offset, d_offset, slope, d_slope, n as usize))
        };
        let (c0, _, k0, _, _) = fit(&|_| true)?;
        let on_line = |x: &LineSample| (x.0 - c0 - k0 * x.2).abs() <= EDGE_LINE_MAX_STEPS * x.3;
        let (offset_m, d_offset, slope, d_slope, used) = fit(&on_line)?;
        Some(SideResiduals {
            offset_m,
            d_offset,
            slope,
            d_slope,
            used,
            rejected: self.returns.len() - used,
        })
    }
}

impl EdgeMeasurement {
    /// The residual `m·h + a/2 − x_s` (before the per-hold inflation `β` is taken out) and its
    /// Jacobian with respect to the extrinsic (the board's is its negative).
    pub fn residual(&self, model: &RangeModel) -> Option<(f64, RowVector6<f64>)> {
        let (u, j, _) = model.outward(&self.point, &self.side_normal_in_board)?;
        Some((u + 0.5 * self.step_m - self.side_position_m, j))
    }
}

/// The angular steps of the scan grid, (azimuth, elevation) radians, from the beams of the
/// returns: the median gap between neighbouring distinct azimuths of one beam, and between
/// neighbouring distinct beam elevations. `None` with too few returns to tell.
///
/// A beam's returns share its elevation only to within rounding (the sensor's direction table
/// is single precision, and a direction is normalised again here), so a beam's returns are
/// gathered by elevation first and only then put in azimuth order: sorted by (elevation,
/// azimuth) at once, the last bits of the elevation ordered them, and the median azimuth gap
/// of a real scan came out 3–10 steps.
pub fn scan_steps(points: &[LidarPoint]) -> Option<(f64, f64)> {
    const SAME_RAD: f64 = 1e-5;
    let mut beams: Vec<(f64, f64)> = points
        .iter()
        .filter_map(|p| {
            let b = p.beam_direction_in_lidar.try_normalize(f64::EPSILON)?;
            Some((b.z.clamp(-1.0, 1.0).asin(), b.y.atan2(b.x)))
        })
        .filter(|(e, a)| e.is_finite() && a.is_finite())
        .collect();
    beams.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.total_cmp(&y.1)));
    let mut elevation_gaps = Vec::new();
    let mut azimuth_gaps = Vec::new();
    let mut start = 0;
    while start < beams.len() {
        let e0 = beams.get(start).map_or(0.0, |b| b.0);
        let mut end = start;
        while beams.get(end).is_some_and(|b| b.0 - e0 < SAME_RAD) {
            end += 1;
        }
        if let Some(row) = beams.get_mut(start..end) {
            row.sort_by(|x, y| x.1.total_cmp(&y.1));
            azimuth_gaps.extend(
                row.windows(2)
                    .filter_map(|w| match w {
                        [x, y] => Some(y.1 - x.1),
                        _ => None,
                    })
                    .filter(|g| *g > SAME_RAD),
            );
        }
        if let Some(next) = beams.get(end) {
            elevation_gaps.push(next.0 - e0);
        }
        start = end;
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied()
    };
    Some((median(azimuth_gaps)?, median(elevation_gaps)?))
}

/// Rows of the scan grid closer than this in elevation are one row, radians (see
/// [`scan_steps`]).
const SAME_ELEVATION_RAD: f64 = 1e-5;

/// The distinct beam elevations (rows) among the returns, ascending, radians.
fn elevation_levels<'a>(points: impl Iterator<Item = &'a LidarPoint>) -> Vec<f64> {
    let mut e: Vec<f64> = points
        .filter_map(|p| {
            let b = p.beam_direction_in_lidar.try_normalize(f64::EPSILON)?;
            let e = b.z.clamp(-1.0, 1.0).asin();
            e.is_finite().then_some(e)
        })
        .collect();
    e.sort_by(f64::total_cmp);
    e.dedup_by(|a, b| (*a - *b).abs() < SAME_ELEVATION_RAD);
    e
}

/// The elevation gap from the row at `elevation` to the next row up (`up`) or down, radians:
/// the two rows' elevations where both are among `levels` and their gap is one row's
/// (`median_gap` within a factor [`ROW_GAP_MAX_RATIO`]), else `median_gap`.
///
/// A real sensor's rows are not evenly spaced (an OS1-128's gaps run from 0.29° to 0.39°, median
/// 0.34°), so the median gap put a border return's step off by up to 15 %, and the side's offset
/// by half that share of a step. The next row beyond a side is among the returns wherever the
/// side crosses rows (the returns of the same row farther along it); a side along one row has
/// its offset from one draw of the uniform, which the median's few per cent do not change.
fn elevation_gap(levels: &[f64], elevation: f64, up: bool, median_gap: f64) -> f64 {
    let k = levels.partition_point(|&e| e < elevation - SAME_ELEVATION_RAD);
    let here = levels
        .get(k)
        .copied()
        .filter(|e| (e - elevation).abs() < SAME_ELEVATION_RAD);
    let next = if up {
        levels.get(k + 1).copied()
    } else {
        k.checked_sub(1).and_then(|j| levels.get(j).copied())
    };
    match (here, next) {
        (Some(h), Some(n)) => {
            let gap = (n - h).abs();
            if gap * ROW_GAP_MAX_RATIO >= median_gap && gap <= median_gap * ROW_GAP_MAX_RATIO {
                gap
            } else {
                median_gap
            }
        }
        _ => median_gap,
    }
}

/// A gap between two rows among the returns farther from the median gap than this factor is
/// not one row's (a row missing between them, or a lone return): the median is used.
const ROW_GAP_MAX_RATIO: f64 = 1.5;

/// The usable border returns of one observation at the given poses (see
/// the module docs for the model and the selection). Empty without a physical
/// outline, without edge returns, or when the scan grid's steps cannot be told.
pub fn edge_measurements(
    board: &crate::board::Board,
    observation: &super::Observation,
    camera_from_lidar: &Isometry3<f64>,
    camera_from_board: &Isometry3<f64>,
) -> Vec<EdgeSide> {
    let Some([x0, y0, x1, y1]) = board.outline_m else {
        return Vec::new();
    };
    if observation.lidar_edge_points.is_empty() {
        return Vec::new();
    }
    let Some((d_az, d_el)) = scan_steps(
        &[
            observation.lidar_points.as_slice(),
            &observation.lidar_edge_points,
        ]
        .concat(),
    ) else {
        return Vec::new();
    };
    let sides = [
        (Vector3::x(), x1),
        (-Vector3::x(), -x0),
        (Vector3::y(), y1),
        (-Vector3::y(), -y0),
    ];
    let levels = elevation_levels(
        observation
            .lidar_points
            .iter()
            .chain(&observation.lidar_edge_points),
    );
    let model = RangeModel::new(camera_from_lidar, camera_from_board);
    // Per usable return: its side, the step along the side's normal, the other grid direction's
    // step along the side, its position along the side, its predicted range, and the share of a
    // step the other grid direction moves the border's place in the step by.
    type Usable = (usize, f64, f64, f64, f64, LidarPoint, f64);
    let mut usable: Vec<Usable> = Vec::new();
    for p in &observation.lidar_edge_points {
        let b = p.beam_direction_in_lidar;
        let (se, ce) = (b.z.clamp(-1.0, 1.0), b.xy().norm());
        let az = b.y.atan2(b.x);
        // One grid step in azimuth (about the LiDAR's z), LiDAR frame, and the beam's turn per
        // radian of elevation (the step up and the step down differ: the rows are not evenly
        // spaced).
        let db_az = Vector3::new(-b.y, b.x, 0.0) * d_az;
        let db_el_rad = Vector3::new(-se * az.cos(), -se * az.sin(), ce);
        let el = se.asin();
        // (outward distance, step, other step along the side, position along the side, range,
        // side, phase advance)
        let mut per_side: Vec<(f64, f64, f64, f64, f64, usize, f64)> = Vec::with_capacity(4);
        for (k, (m, x)) in sides.iter().enumerate() {
            let Some((u, _, rho)) = model.outward(p, m) else {
                break;
            };
            let tangent = Vector3::z().cross(m);
            let Some((v, _, _)) = model.outward(p, &tangent) else {
                break;
            };
            let shift = |db: &Vector3<f64>| {
                (
                    model.hit_shift_along(p, m, db, rho).abs(),
                    model.hit_shift_along(p, &tangent, db, rho).abs(),
                )
            };
            // The neighbour beyond the side in elevation is the next row up when going up moves
            // the hit outwards, else the next row down.
            let up = model.hit_shift_along(p, m, &db_el_rad, rho) > 0.0;
            let db_el = db_el_rad * elevation_gap(&levels, el, up, d_el);
            let ((az_m, az_t), (el_m, el_t)) = (shift(&db_az), shift(&db_el));
            let (step, other_m, other_t) = if az_m >= el_m {
                (az_m, el_m, el_t)
            } else {
                (el_m, az_m, az_t)
            };
            // (the other grid direction's step along the side, and the share of a step it moves
            // the border's place in the step by)
            per_side.push((u - x, step, other_t, v, rho, k, other_m / step.max(1e-12)));
        }
        if per_side.len() != sides.len() {
            continue;
        }
        per_side.sort_by(|a, b| b.0.total_cmp(&a.0));
        let (Some(&(dist, step, along_step, along, rho, k, advance)), Some(&(dist2, step2, ..))) =
            (per_side.first(), per_side.get(1))
        else {
            continue;
        };
        if step.is_finite()
            && step > 0.0
            && dist <= EDGE_MAX_OUTSIDE_M
            && dist >= -(step + EDGE_SELECTION_SLACK_M)
            && dist2 < -(step2 + EDGE_SELECTION_SLACK_M)
        {
            usable.push((k, step, along_step, along, rho, *p, advance));
        }
    }
    // Along one side the border's place in its step is not independent from return to return:
    // each grid step along the side moves it by a share `r` of a step (mod 1). The residuals of
    // a side are a sawtooth in the position along it, and what a line fitted to them is off by
    // is what counts: a side that runs along a grid direction (`r` near 0) or diagonally across
    // a square grid (`r` near 1) has all its returns at the same place in the step, so its
    // offset is one uniform draw (`a²/12`) and its slope is off by up to a step over the side's
    // length. A drift of `D` steps over the side averages the offset to at most
    // `a²/(192 D²)` (the worst phase, f(1−f)/… at half a period left over) and leaves a slope
    // error of about `a/(D L)` (the ramps of the sawtooth). `r` near `p/q` is `q` interleaved
    // sequences drifting by `‖q r‖` per `q` steps; the most pessimistic of `q = 1 … 4` is kept.
    let mut out = Vec::new();
    for (k, (m, x)) in sides.iter().enumerate() {
        let side: Vec<&Usable> = usable.iter().filter(|u| u.0 == k).collect();
        if side.len() < EDGE_MIN_PER_SIDE {
            continue;
        }
        let median = |f: fn(&Usable) -> f64| {
            let mut v: Vec<f64> = side.iter().map(|u| f(u)).collect();
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0)
        };
        let n = side.len() as f64;
        let along_mean = side.iter().map(|u| u.3).sum::<f64>() / n;
        let spread: f64 = side.iter().map(|u| (u.3 - along_mean).powi(2)).sum();
        let (lo, hi) = side
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), u| {
                (lo.min(u.3), hi.max(u.3))
            });
        let length = hi - lo;
        if !(length > 0.0 && spread > 0.0) {
            continue;
        }
        let step = median(|u| u.1);
        let steps_along = length / median(|u| u.2).max(1e-12);
        let advance = median(|u| u.6);
        let (mut offset_var, mut slope_var) = (0.0_f64, 0.0_f64);
        for q in 1..=EDGE_MAX_STRATA {
            let q = f64::from(q);
            let drift = steps_along / q * (q * advance - (q * advance).round()).abs();
            let d = drift.max(1.0);
            offset_var =
                offset_var.max(step * step / (12.0 * q * q * (16.0 * drift * drift).max(1.0)));
            slope_var = slope_var.max((step / (length * q * d)).powi(2));
        }
        let rho = median(|u| u.4);
        let footprint = (EDGE_FOOTPRINT_SIGMA_RAD * rho).powi(2);
        out.push(EdgeSide {
            returns: side
                .iter()
                .map(|u| EdgeMeasurement {
                    point: u.5,
                    side_normal_in_board: *m,
                    side_position_m: *x,
                    step_m: u.1,
                    along_m: u.3,
                })
                .collect(),
            along_mean_m: along_mean,
            along_spread_m2: spread,
            offset_variance_m2: offset_var + footprint / n,
            slope_variance: slope_var + footprint / spread,
        });
    }
    out
}

/// Whether a hit point (board frame) lies inside the outline grown by `margin_m`.
pub fn inside_outline(hit_in_board: &Point3<f64>, outline: &[f64; 4], margin_m: f64) -> bool {
    let [x0, y0, x1, y1] = *outline;
    hit_in_board.x >= x0 - margin_m
        && hit_in_board.x <= x1 + margin_m
        && hit_in_board.y >= y0 - margin_m
        && hit_in_board.y <= y1 + margin_m
}

/// Gauss–Newton iterations of [`refine_board_pose`].
const POSE_REFINE_ITERATIONS: usize = 8;

/// Refines a board pose from its corners (the PnP's final step: reprojection error, pixels of
/// equal noise `sigma_px`) and returns it with its covariance `σ²(JᵀJ)⁻¹`. `None` when a corner
/// index lies outside the board, the lens model is undefined at a corner, or the system is
/// singular (fewer than 3 usable corners).
pub fn refine_board_pose(
    camera: &dyn Projection,
    board: &crate::board::Board,
    corners: &[super::Corner],
    sigma_px: f64,
    initial: &Isometry3<f64>,
) -> Option<(Isometry3<f64>, nalgebra::Matrix6<f64>)> {
    let mut pose = *initial;
    let mut cov = nalgebra::Matrix6::zeros();
    for _ in 0..POSE_REFINE_ITERATIONS {
        let mut h = nalgebra::Matrix6::zeros();
        let mut g = nalgebra::Vector6::zeros();
        for c in corners {
            let x = corner_in_board(board, c.index)?;
            let (r, j) = corner_residual(camera, &pose, &x, &c.pixel)?;
            h += j.transpose() * j;
            g += j.transpose() * r;
        }
        let chol = h.cholesky()?;
        let step = -chol.solve(&g);
        cov = chol.inverse() * (sigma_px * sigma_px);
        pose = crate::geometry::perturb_left(&pose, &step);
        if step.norm() < 1e-12 {
            break;
        }
    }
    Some((pose, cov))
}

/// The board-frame position of a corner index; `None` outside the board's inner-corner grid.
pub fn corner_in_board(board: &crate::board::Board, index: [u32; 2]) -> Option<Point3<f64>> {
    let [c, r] = index.map(|v| v as usize);
    (c < board.inner_corners[0] && r < board.inner_corners[1]).then(|| board.corner(c, r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::perturb_left;
    use crate::solve::synth::PinholeCamera;
    use nalgebra::Vector6;

    /// A 2 m return of the beam from `origin` (LiDAR frame) through `in_board` (board frame),
    /// with `camera_from_lidar` `t` and `camera_from_board` `b`.
    fn beam_through(
        t: &Isometry3<f64>,
        b: &Isometry3<f64>,
        in_board: Point3<f64>,
        origin: Vector3<f64>,
    ) -> LidarPoint {
        let target_in_lidar = t.inverse() * (b * in_board);
        let dir = (target_in_lidar.coords - origin).normalize();
        LidarPoint {
            p_in_lidar: origin + dir * 2.0,
            beam_origin_in_lidar: origin,
            beam_direction_in_lidar: dir,
            range_m: 2.0,
        }
    }

    fn poses() -> (Isometry3<f64>, Isometry3<f64>) {
        let t = Isometry3::new(
            Vector3::new(0.03, -0.12, 0.05),
            Vector3::new(1.2, -1.1, 1.3),
        );
        let b = Isometry3::new(Vector3::new(-0.2, -0.1, 2.1), Vector3::new(0.3, -0.4, 0.2));
        (t, b)
    }

    #[test]
    fn corner_jacobian_matches_finite_differences() {
        let cam = PinholeCamera::new(800.0, 810.0, 640.0, 480.0, [1280, 960]);
        let (_, b) = poses();
        let x = Point3::new(0.12, 0.08, 0.0);
        let px = Vector2::new(600.0, 500.0);
        let (r0, j) = corner_residual(&cam, &b, &x, &px).unwrap();
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let (r1, _) = corner_residual(&cam, &perturb_left(&b, &d), &x, &px).unwrap();
            let num = (r1 - r0) / h;
            assert!(
                (num - j.column(k)).norm() < 1e-3 * (1.0 + num.norm()),
                "col {k}: {num} vs {}",
                j.column(k)
            );
        }
    }

    #[test]
    fn range_jacobians_match_finite_differences() {
        let (t, b) = poses();
        // A beam from a 15 mm-offset origin that hits the board near its middle.
        let point = beam_through(
            &t,
            &b,
            Point3::new(0.15, 0.1, 0.0),
            Vector3::new(0.015, 0.0, 0.0),
        );
        let r0 = range_residual(&t, &b, &point).unwrap();
        assert!((r0.hit_in_board - Point3::new(0.15, 0.1, 0.0)).norm() < 1e-9);
        let h = 1e-7;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let rt = range_residual(&perturb_left(&t, &d), &b, &point).unwrap();
            let rb = range_residual(&t, &perturb_left(&b, &d), &point).unwrap();
            let num_t = (rt.residual_m - r0.residual_m) / h;
            let num_b = (rb.residual_m - r0.residual_m) / h;
            assert!(
                (num_t - r0.d_extrinsic[k]).abs() < 1e-5,
                "T col {k}: {num_t} vs {}",
                r0.d_extrinsic[k]
            );
            assert!(
                (num_b + r0.d_extrinsic[k]).abs() < 1e-5,
                "B col {k}: {num_b} vs {}",
                -r0.d_extrinsic[k]
            );
        }
    }

    #[test]
    fn outward_jacobian_matches_finite_differences() {
        let (t, b) = poses();
        let point = beam_through(
            &t,
            &b,
            Point3::new(0.33, 0.1, 0.0),
            Vector3::new(0.0, 0.015, 0.0),
        );
        for m in [Vector3::x(), -Vector3::y()] {
            let (u0, j, _) = RangeModel::new(&t, &b).outward(&point, &m).unwrap();
            assert!(
                (u0 - m.dot(&Vector3::new(0.33, 0.1, 0.0))).abs() < 1e-9,
                "{u0}"
            );
            let h = 1e-7;
            for k in 0..6 {
                let mut d = Vector6::zeros();
                d[k] = h;
                let ut = RangeModel::new(&perturb_left(&t, &d), &b)
                    .outward(&point, &m)
                    .unwrap()
                    .0;
                let ub = RangeModel::new(&t, &perturb_left(&b, &d))
                    .outward(&point, &m)
                    .unwrap()
                    .0;
                let (num_t, num_b) = ((ut - u0) / h, (ub - u0) / h);
                assert!(
                    (num_t - j[k]).abs() < 1e-5,
                    "T col {k}: {num_t} vs {}",
                    j[k]
                );
                assert!(
                    (num_b + j[k]).abs() < 1e-5,
                    "B col {k}: {num_b} vs {}",
                    -j[k]
                );
            }
        }
    }

    #[test]
    fn scan_steps_are_the_grid_of_the_beams() {
        let beams = crate::solve::synth::BeamModel::ouster_like_128();
        let mut points = Vec::new();
        // A patch of 20 × 12 beams, some missing (dropouts), each twice (two scans).
        for col in 500..520 {
            for &alt in beams.altitudes_rad.iter().skip(60).take(12) {
                if (col * 7 + (alt * 1e4) as usize).is_multiple_of(11) {
                    continue;
                }
                let (o, d) = beams.beam(alt, beams.azimuth(col));
                for _ in 0..2 {
                    points.push(LidarPoint {
                        p_in_lidar: o + d * 2.0,
                        beam_origin_in_lidar: o,
                        beam_direction_in_lidar: d,
                        range_m: 2.0,
                    });
                }
            }
        }
        let (az, el) = scan_steps(&points).unwrap();
        // As a real sensor's table gives them: single precision (a beam's elevation then
        // differs from column to column in the last bits).
        let rounded: Vec<LidarPoint> = points
            .iter()
            .map(|p| {
                let f = |v: Vector3<f64>| v.map(|x| f64::from(x as f32));
                LidarPoint {
                    beam_direction_in_lidar: f(p.beam_direction_in_lidar),
                    beam_origin_in_lidar: f(p.beam_origin_in_lidar),
                    ..*p
                }
            })
            .collect();
        let (az_rounded, el_rounded) = scan_steps(&rounded).unwrap();
        let want_az = 2.0 * std::f64::consts::PI / beams.columns as f64;
        let want_el = 45_f64.to_radians() / 127.0;
        assert!((az / want_az - 1.0).abs() < 1e-6, "{az} vs {want_az}");
        assert!((el / want_el - 1.0).abs() < 1e-6, "{el} vs {want_el}");
        assert!(
            (az_rounded / want_az - 1.0).abs() < 1e-4,
            "{az_rounded} vs {want_az}"
        );
        assert!(
            (el_rounded / want_el - 1.0).abs() < 1e-4,
            "{el_rounded} vs {want_el}"
        );
        assert!(scan_steps(&points[..1]).is_none());
    }

    #[test]
    fn the_elevation_step_is_the_gap_to_the_next_row_outwards() {
        // Uneven rows, as an OS1-128's (degrees), the median gap 0.34°.
        let rows: Vec<f64> = [0.0_f64, 0.31, 0.65, 0.99, 1.38, 1.72, 2.02]
            .iter()
            .map(|d| d.to_radians())
            .collect();
        let median = 0.34_f64.to_radians();
        let gap = |row: usize, up| elevation_gap(&rows, rows[row], up, median).to_degrees();
        assert!((gap(3, true) - 0.39).abs() < 1e-9, "{}", gap(3, true));
        assert!((gap(3, false) - 0.34).abs() < 1e-9, "{}", gap(3, false));
        assert!((gap(6, false) - 0.30).abs() < 1e-9, "{}", gap(6, false));
        // No row beyond among the returns: the median.
        assert!((gap(6, true) - 0.34).abs() < 1e-9);
        assert!((gap(0, false) - 0.34).abs() < 1e-9);
        // A row missing between two (a gap of two rows): the median.
        let holed: Vec<f64> = rows.iter().copied().filter(|e| *e != rows[4]).collect();
        assert!((elevation_gap(&holed, rows[3], true, median) - median).abs() < 1e-12);
        // A return whose row is not among the levels (never in use, but no panic): the median.
        assert!((elevation_gap(&rows, 0.5_f64.to_radians(), true, median) - median).abs() < 1e-12);
        assert!((elevation_gap(&[], 0.0, true, median) - median).abs() < 1e-12);
        // The levels merge a row's single-precision copies.
        let points: Vec<LidarPoint> = [0.0, 1e-7, 0.006, 0.006 + 2e-7]
            .iter()
            .map(|e: &f64| LidarPoint {
                p_in_lidar: Vector3::zeros(),
                beam_origin_in_lidar: Vector3::zeros(),
                beam_direction_in_lidar: Vector3::new(e.cos(), 0.0, e.sin()),
                range_m: 2.0,
            })
            .collect();
        assert_eq!(elevation_levels(points.iter()).len(), 2);
    }

    #[test]
    fn range_residual_is_the_range_error_not_the_plane_distance() {
        let (t, b) = poses();
        let target_in_lidar = t.inverse() * (b * Point3::new(0.1, 0.1, 0.0));
        let dir = target_in_lidar.coords.normalize();
        let true_range = target_in_lidar.coords.norm();
        let point = LidarPoint {
            p_in_lidar: dir * (true_range + 0.01),
            beam_origin_in_lidar: Vector3::zeros(),
            beam_direction_in_lidar: dir,
            range_m: true_range + 0.01,
        };
        let r = range_residual(&t, &b, &point).unwrap();
        assert!((r.residual_m - 0.01).abs() < 1e-9, "{}", r.residual_m);
        assert!(r.incidence_cos < 0.99, "the test wants an oblique beam");
    }
}
