//! Subpixel corner refinement at full resolution: the gradient-orthogonality criterion of
//! `cv::cornerSubPix` (Förstner & Gülch 1987): at the corner q, every image gradient g at x in the
//! window is orthogonal to x − q, so q solves Σ w·g·gᵀ · q = Σ w·g·gᵀ · x.

use super::GreyView;
use super::grid::Grid;
use nalgebra::{Matrix2, Vector2};
use std::collections::BTreeMap;

/// Refinement window half-size as a fraction of the local square size (stays inside the four squares
/// around the corner), and its bounds in pixels.
const WINDOW_FRAC_OF_STEP: f64 = 0.35;
const MIN_WINDOW_HALF_PX: f64 = 2.0;
const MAX_WINDOW_HALF_PX: f64 = 15.0;
/// Iterations and the shift below which the refinement has converged, pixels.
const MAX_ITERATIONS: usize = 20;
const CONVERGED_SHIFT_PX: f64 = 1e-3;
/// A corner whose refinement moved it further than this fraction of the local step from the
/// grid's estimate is dropped (it slid to another feature).
const MAX_SHIFT_FRAC_OF_STEP: f64 = 0.25;
/// Largest point-symmetry defect ([`asymmetry`]) of an accepted refinement window: this many
/// times the grid's median, and at least `MIN_ASYMMETRY_LIMIT`. On renders with exact truth clean
/// windows score 0.0007 (median) to 0.0033 (worst) at noise σ = 2, and every corner under 0.02
/// is within 0.25 px of the truth while fingers reaching into a window score up to 1; on the shared
/// photographs clean windows score 0.002–0.015 (median) and up to 3× their image's median.
const ASYMMETRY_LIMIT_OVER_MEDIAN: f64 = 6.0;
const MIN_ASYMMETRY_LIMIT: f64 = 0.02;
/// Second look at a window over the asymmetry limit (see `refine_grid`): only a window at most
/// this many times over it (unequal lighting of opposite squares; fingers and the image border
/// score 3-30 times the limit on the renders), only windows of at least this half-size (smaller
/// ones are mostly the edge bands that [`sector_compensated_asymmetry`] leaves out), and the
/// compensated defect must be under this fraction of the limit and this many times the grid's
/// median (plain) defect: the four corners it recovers on the OpenCV samples score 0.12-0.37 of
/// the limit and 0.8-2.2 times their image's median, a biased corner under a rendered hand 0.31
/// of the limit but 6.2 times the median, one cut by the image border 0.54 and 6.8 times.
const SECOND_LOOK_MAX_OVER_LIMIT: f64 = 2.0;
const SECOND_LOOK_MIN_HALF_PX: isize = 4;
const COMPENSATED_LIMIT_FRAC: f64 = 0.5;
const COMPENSATED_LIMIT_OVER_MEDIAN: f64 = 3.0;
/// Farthest the half-size window's corner may lie from the full window's on a second look,
/// pixels: 0.04-0.15 px on the four recovered OpenCV corners, 0.22-0.41 px on rendered corners
/// under a hand that pass the compensated test and lie 0.3-0.4 px from their truth.
const SECOND_LOOK_MAX_MOVE_PX: f64 = 0.18;

/// The full-resolution image, sampled in place (no copy: only a few hundred windows are read).
#[derive(Debug)]
pub(crate) struct FloatImage<'a> {
    pub width: usize,
    pub height: usize,
    stride: usize,
    data: &'a [u8],
}

impl<'a> FloatImage<'a> {
    pub fn from_view(v: &GreyView<'a>) -> Self {
        FloatImage {
            width: v.width(),
            height: v.height(),
            stride: v.stride,
            data: v.data,
        }
    }

    fn at(&self, x: isize, y: isize) -> f32 {
        let xc = x.clamp(0, self.width as isize - 1) as usize;
        let yc = y.clamp(0, self.height as isize - 1) as usize;
        self.data
            .get(yc * self.stride + xc)
            .map_or(0.0, |&p| f32::from(p))
    }

    /// Bilinear sample, clamped at the border.
    pub fn sample(&self, x: f64, y: f64) -> f64 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let (xi, yi) = (x0 as isize, y0 as isize);
        f64::from(
            (self.at(xi, yi) * (1.0 - fx) + self.at(xi + 1, yi) * fx) * (1.0 - fy)
                + (self.at(xi, yi + 1) * (1.0 - fx) + self.at(xi + 1, yi + 1) * fx) * fy,
        )
    }

    /// Mean over a small disc of radius `r` (13 bilinear samples).
    pub fn patch_mean(&self, x: f64, y: f64, r: f64) -> f64 {
        let mut acc = self.sample(x, y);
        for k in 0..12 {
            let a = k as f64 * std::f64::consts::TAU / 12.0;
            let rr = if k % 2 == 0 { r } else { 0.5 * r };
            acc += self.sample(x + rr * a.cos(), y + rr * a.sin());
        }
        acc / 13.0
    }

    pub fn contains(&self, x: f64, y: f64, margin: f64) -> bool {
        x >= margin
            && y >= margin
            && x <= self.width as f64 - 1.0 - margin
            && y <= self.height as f64 - 1.0 - margin
    }
}

/// A refined corner of a grid.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RefinedCorner {
    pub i: i32,
    pub j: i32,
    pub pixel: Vector2<f64>,
    pub response: f32,
    pub sigma_px: f64,
    /// Distance to the nearest grid neighbour, pixels.
    pub step_px: f64,
}

/// Refines every corner of `grid` (full-resolution positions); drops corners that do not converge
/// and corners whose refinement window holds more than the X-junction (see [`asymmetry`]).
pub(crate) fn refine_grid(img: &FloatImage<'_>, grid: &Grid) -> Option<Vec<RefinedCorner>> {
    let at: BTreeMap<(i32, i32), (f64, f64)> = grid
        .corners
        .iter()
        .map(|c| ((c.i, c.j), (c.x, c.y)))
        .collect();
    // First pass: every corner with the window its squares allow.
    struct First {
        step: f64,
        hw: isize,
        fit: Option<(Vector2<f64>, f64, f64)>,
        /// Directions of the corner's two edge lines (towards its grid neighbours).
        axes: Option<(Vector2<f64>, Vector2<f64>)>,
    }
    let mut first: Vec<(usize, First)> = Vec::with_capacity(grid.corners.len());
    for (k, c) in grid.corners.iter().enumerate() {
        let nb = |di: i32, dj: i32| {
            at.get(&(c.i + di, c.j + dj))
                .map(|&(x, y)| Vector2::new(x - c.x, y - c.y))
        };
        let step = [(1, 0), (-1, 0), (0, 1), (0, -1)]
            .iter()
            .filter_map(|&(di, dj)| nb(di, dj))
            .map(|d| d.norm())
            .fold(f64::INFINITY, f64::min);
        if !step.is_finite() {
            continue;
        }
        // Under strong foreshortening a square is a thin parallelogram: its height (area over the
        // longer side), not its side, bounds the window that stays inside the four squares.
        let mut size = step;
        for (a, b) in [
            ((1, 0), (0, 1)),
            ((0, 1), (-1, 0)),
            ((-1, 0), (0, -1)),
            ((0, -1), (1, 0)),
        ] {
            if let (Some(u), Some(v)) = (nb(a.0, a.1), nb(b.0, b.1)) {
                let area = (u.x * v.y - u.y * v.x).abs();
                size = size.min(area / u.norm().max(v.norm()).max(1e-9));
            }
        }
        // The edge lines through the corner run to its neighbours along i and along j (straight
        // under perspective; lens curvature bends them by a fraction of a pixel over a window).
        let line = |a: (i32, i32), b: (i32, i32)| nb(a.0, a.1).or_else(|| nb(b.0, b.1));
        let axes = line((1, 0), (-1, 0)).zip(line((0, 1), (0, -1)));
        let hw = (WINDOW_FRAC_OF_STEP * size)
            .clamp(MIN_WINDOW_HALF_PX, MAX_WINDOW_HALF_PX)
            .round() as isize;
        let fit = corner_subpix(img, Vector2::new(c.x, c.y), hw)
            .map(|(p, sigma)| (p, sigma, asymmetry(img, p, hw)));
        first.push((
            k,
            First {
                step,
                hw,
                fit,
                axes,
            },
        ));
    }
    // Blur, noise and lens curvature make every window of an image somewhat asymmetric; a window
    // with something else in it stands out against the grid's typical value.
    let mut typical: Vec<f64> = first
        .iter()
        .filter_map(|(_, f)| f.fit.map(|x| x.2))
        .collect();
    typical.sort_by(f64::total_cmp);
    let median = typical.get(typical.len() / 2).copied().unwrap_or(0.0);
    let max_asym = MIN_ASYMMETRY_LIMIT.max(ASYMMETRY_LIMIT_OVER_MEDIAN * median);
    let mut out = Vec::with_capacity(first.len());
    for (k, f) in first {
        let Some(c) = grid.corners.get(k) else {
            continue;
        };
        let start = Vector2::new(c.x, c.y);
        // A window that is not point-symmetric about the refined corner holds something other
        // than the X-junction (a finger, a shadow, the image border): shrink it until the
        // junction alone fills it, or drop the corner (a biased corner is worse than a missing
        // one).
        //
        // Light falling off across the board makes opposite squares unequally bright, which
        // breaks point symmetry without biasing the corner (every edge still runs through it);
        // at the board's border, where an outer square meets a margin lit differently, this
        // alone can exceed the limit (left06/08/11/12 of the OpenCV samples: 1.1-1.4 times
        // it). A full window that is only mildly over the limit and lies inside the image gets
        // a second look with the sector brightness taken out ([`sector_compensated_asymmetry`]),
        // which must then be well under the limit and near the grid's typical window (an edge
        // that does not run through the corner, a finger or the board's edge, stays in that
        // measure), and the half-size window must find the same corner.
        let second_look = |p: Vector2<f64>, plain: f64| {
            plain <= SECOND_LOOK_MAX_OVER_LIMIT * max_asym
                && f.hw >= SECOND_LOOK_MIN_HALF_PX
                && img.contains(p.x, p.y, (f.hw + 2) as f64)
                && f.axes.is_some_and(|(u, v)| {
                    sector_compensated_asymmetry(img, p, f.hw, u, v)
                        <= (COMPENSATED_LIMIT_FRAC * max_asym)
                            .min(COMPENSATED_LIMIT_OVER_MEDIAN * median)
                })
                // Structure at the window's rim pulls the full window's corner; the half window
                // sees less of it. Unequal lighting moves neither.
                && corner_subpix(img, start, f.hw / 2)
                    .is_some_and(|(q, _)| (q - p).norm() <= SECOND_LOOK_MAX_MOVE_PX)
        };
        let mut accepted = f
            .fit
            .filter(|x| x.2 <= max_asym || second_look(x.0, x.2))
            .map(|x| (x.0, x.1));
        let mut hw = f.hw;
        while accepted.is_none() && f.fit.is_some() {
            let smaller = (hw / 2).max(MIN_WINDOW_HALF_PX as isize);
            if smaller == hw {
                break;
            }
            hw = smaller;
            let Some((p, sigma)) = corner_subpix(img, start, hw) else {
                break;
            };
            if asymmetry(img, p, hw) <= max_asym {
                accepted = Some((p, sigma));
            }
        }
        let Some((pixel, sigma_px)) = accepted else {
            continue;
        };
        if (pixel - start).norm() > MAX_SHIFT_FRAC_OF_STEP * f.step
            || !img.contains(pixel.x, pixel.y, 0.0)
        {
            continue;
        }
        out.push(RefinedCorner {
            i: c.i,
            j: c.j,
            pixel,
            response: c.response,
            sigma_px,
            step_px: f.step,
        });
    }
    Some(out)
}

/// The window weights along one axis, exp(−d²/hw²) for d in −hw..=hw: the 2-D Gaussian of the
/// window is their product.
fn gaussian_1d(hw: isize) -> Vec<f64> {
    let hw2 = (hw * hw).max(1) as f64;
    (-hw..=hw)
        .map(|d| (-((d * d) as f64) / hw2).exp())
        .collect()
}

/// Resamples the (2·hw + 3)² patch centred on `q` into `patch`: patch pixel (a, b) is the image at
/// q + (a − hw − 1, b − hw − 1), one bilinear interpolation with weights shared by the whole patch.
#[allow(clippy::indexing_slicing)] // the fast path reads only inside the image (checked by `inside`); `patch` has side² entries
fn sample_patch(img: &FloatImage<'_>, q: Vector2<f64>, hw: isize, patch: &mut [f32]) {
    let side = (2 * hw + 3) as usize;
    let (x0, y0) = ((q.x - (hw + 1) as f64), (q.y - (hw + 1) as f64));
    let (fx0, fy0) = (x0.floor(), y0.floor());
    let (fx, fy) = ((x0 - fx0) as f32, (y0 - fy0) as f32);
    let (ix, iy) = (fx0 as isize, fy0 as isize);
    let (w00, w10, w01, w11) = (
        (1.0 - fx) * (1.0 - fy),
        fx * (1.0 - fy),
        (1.0 - fx) * fy,
        fx * fy,
    );
    let inside = ix >= 0
        && iy >= 0
        && ix + side as isize + 1 < img.width as isize
        && iy + side as isize + 1 < img.height as isize;
    for b in 0..side {
        for a in 0..side {
            let (xx, yy) = (ix + a as isize, iy + b as isize);
            patch[b * side + a] = if inside {
                let (i, st, d) = (yy as usize * img.stride + xx as usize, img.stride, img.data);
                w00 * f32::from(d[i])
                    + w10 * f32::from(d[i + 1])
                    + w01 * f32::from(d[i + st])
                    + w11 * f32::from(d[i + st + 1])
            } else {
                w00 * img.at(xx, yy)
                    + w10 * img.at(xx + 1, yy)
                    + w01 * img.at(xx, yy + 1)
                    + w11 * img.at(xx + 1, yy + 1)
            };
        }
    }
}

/// Point-symmetry defect of the (2·hw + 1)² window centred on `q`, in [0, 1]: the Gaussian-weighted
/// energy of I(q + d) − I(q − d) over twice the weighted variance of the window. An X-junction is
/// point-symmetric about its saddle (lens distortion bends the edges only slightly over a window,
/// and blur kernels are symmetric), so a clean corner scores near 0 (noise of σ grey levels on a
/// contrast C adds about 4σ²/C²); a finger, a shadow edge or the image border inside the window
/// breaks the symmetry and biases the gradient-orthogonality estimate.
#[allow(clippy::indexing_slicing)] // window offsets stay within 1..side − 1 of the patch
pub(crate) fn asymmetry(img: &FloatImage<'_>, q: Vector2<f64>, hw: isize) -> f64 {
    let side = (2 * hw + 3) as usize;
    let mut patch = vec![0.0f32; side * side];
    sample_patch(img, q, hw, &mut patch);
    let g = gaussian_1d(hw);
    let c = (hw + 1) as usize;
    let (mut sw, mut s1, mut s2, mut sd) = (0.0, 0.0, 0.0, 0.0);
    for dy in -hw..=hw {
        for dx in -hw..=hw {
            let w = g[(dx + hw) as usize] * g[(dy + hw) as usize];
            let p =
                f64::from(patch[(c as isize + dy) as usize * side + (c as isize + dx) as usize]);
            let m =
                f64::from(patch[(c as isize - dy) as usize * side + (c as isize - dx) as usize]);
            sw += w;
            s1 += w * p;
            s2 += w * p * p;
            sd += w * (p - m) * (p - m);
        }
    }
    let var = (s2 / sw - (s1 / sw).powi(2)).max(1e-9);
    (sd / sw / (2.0 * var)).min(1.0)
}

/// Half-width of the band along each edge line left out of [`sector_compensated_asymmetry`],
/// pixels: blur mixes the two sectors there, so that their brightness model does not hold.
const EDGE_BAND_HALF_PX: f64 = 1.5;

/// [`asymmetry`] after taking out what unequal brightness of opposite squares explains: with edge
/// lines along `u` and `v` through `q`, the point-reflection difference I(q + d) − I(q − d) of an
/// X-junction is a constant ±δ per pair of opposite sectors (+ in one sector, − in the other);
/// the two δ are fitted by weighted least squares and only the residual counts, over twice the
/// window's weighted variance as in [`asymmetry`]. Pixels within `EDGE_BAND_HALF_PX` of either
/// line are left out of the fit and the residual.
///
/// A finger, a shadow edge, the board's outer edge or the image border adds an edge that does not
/// run through `q`: the difference then changes within a sector and stays in the residual.
#[allow(clippy::indexing_slicing)] // window offsets stay within 1..side − 1 of the patch
fn sector_compensated_asymmetry(
    img: &FloatImage<'_>,
    q: Vector2<f64>,
    hw: isize,
    u: Vector2<f64>,
    v: Vector2<f64>,
) -> f64 {
    let (nu, nv) = (u.norm(), v.norm());
    if nu < 1e-9 || nv < 1e-9 {
        return 1.0;
    }
    let (u, v) = (u / nu, v / nv);
    let side = (2 * hw + 3) as usize;
    let mut patch = vec![0.0f32; side * side];
    sample_patch(img, q, hw, &mut patch);
    let g = gaussian_1d(hw);
    let c = hw + 1;
    let (mut sw, mut s1, mut s2) = (0.0, 0.0, 0.0);
    // Per sector pair: Σw, Σw·σ·D, Σw·D² (σ = ±1 by sector within the pair).
    let mut pair = [[0.0f64; 3]; 2];
    for dy in -hw..=hw {
        for dx in -hw..=hw {
            let w = g[(dx + hw) as usize] * g[(dy + hw) as usize];
            let p = f64::from(patch[(c + dy) as usize * side + (c + dx) as usize]);
            sw += w;
            s1 += w * p;
            s2 += w * p * p;
            let (fx, fy) = (dx as f64, dy as f64);
            // Signed distances to the two lines.
            let (du, dv) = (u.x * fy - u.y * fx, v.x * fy - v.y * fx);
            if du.abs() < EDGE_BAND_HALF_PX || dv.abs() < EDGE_BAND_HALF_PX {
                continue;
            }
            let m = f64::from(patch[(c - dy) as usize * side + (c - dx) as usize]);
            let d = p - m;
            let (k, sign) = if (du > 0.0) == (dv > 0.0) {
                (0, du.signum())
            } else {
                (1, du.signum())
            };
            let acc = &mut pair[k];
            acc[0] += w;
            acc[1] += w * sign * d;
            acc[2] += w * d * d;
        }
    }
    let var = (s2 / sw - (s1 / sw).powi(2)).max(1e-9);
    // Residual of the fit σ·δ per pair: Σw·D² − (Σw·σ·D)² / Σw.
    let (mut resid, mut used) = (0.0, 0.0);
    for [w, sd, dd] in pair {
        if w > 0.0 {
            resid += (dd - sd * sd / w).max(0.0);
            used += w;
        }
    }
    if used <= 0.0 {
        return 1.0;
    }
    (resid / used / (2.0 * var)).min(1.0)
}

/// Iterated gradient-orthogonality refinement from `start` with a (2·hw + 1)² window, Gaussian
/// weighted (σ = hw/√2 as OpenCV's). Returns the corner and its standard deviation estimate.
///
/// Each iteration resamples a (2·hw + 3)² patch centred on the current estimate (one bilinear
/// interpolation with constant weights, since the whole patch shares the subpixel offset) and takes
/// central-difference gradients on it, as `cv::cornerSubPix` does. The residual of the criterion
/// (for the standard deviation) is evaluated once, on the last iteration's patch.
#[allow(clippy::indexing_slicing)] // patch rows are cut at b·side for b in 0..side; gradient arrays have win² entries
pub(crate) fn corner_subpix(
    img: &FloatImage<'_>,
    start: Vector2<f64>,
    hw: isize,
) -> Option<(Vector2<f64>, f64)> {
    let side = (2 * hw + 3) as usize;
    let win = (2 * hw + 1) as usize;
    let g: Vec<f32> = gaussian_1d(hw).iter().map(|&v| v as f32).collect();
    let offsets: Vec<f32> = (0..win).map(|k| k as f32 - hw as f32).collect();
    let mut patch = vec![0.0f32; side * side];
    let (mut gx, mut gy) = (vec![0.0f32; win * win], vec![0.0f32; win * win]);
    let mut q = start;
    for iteration in 0..MAX_ITERATIONS {
        // Patch pixel (a, b) samples the image at q + (a − hw − 1, b − hw − 1).
        sample_patch(img, q, hw, &mut patch);
        let (mut a11, mut a12, mut a22, mut b1, mut b2) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for wy in 0..win {
            let b = wy + 1;
            let (up, row, down) = (
                &patch[(b - 1) * side..b * side],
                &patch[b * side..(b + 1) * side],
                &patch[(b + 1) * side..(b + 2) * side],
            );
            let (rx, ry) = (
                &mut gx[wy * win..(wy + 1) * win],
                &mut gy[wy * win..(wy + 1) * win],
            );
            for (((o, &l), &r), (p, (&u, &d))) in
                rx.iter_mut().zip(&row[..win]).zip(&row[2..win + 2]).zip(
                    ry.iter_mut()
                        .zip(up[1..win + 1].iter().zip(&down[1..win + 1])),
                )
            {
                *o = 0.5 * (r - l);
                *p = 0.5 * (d - u);
            }
            // Row sums in f32 (at most 31 terms), the row's Gaussian factor and dy applied in f64.
            let m = row_moments(rx, ry, &g, &offsets);
            let (wrow, dy) = (f64::from(g[wy]), f64::from(offsets[wy]));
            let [sxx, sxy, syy, sxx_dx, sxy_dx] = m.map(f64::from);
            a11 += wrow * sxx;
            a12 += wrow * sxy;
            a22 += wrow * syy;
            // Relative to q: solving for the shift keeps the sums well conditioned.
            b1 += wrow * (sxx_dx + sxy * dy);
            b2 += wrow * (sxy_dx + syy * dy);
        }
        let a = Matrix2::new(a11, a12, a12, a22);
        let inv = a.try_inverse()?;
        let shift = inv * Vector2::new(b1, b2);
        if !shift.x.is_finite() || !shift.y.is_finite() {
            return None;
        }
        let next = q + shift;
        let converged = shift.norm() < CONVERGED_SHIFT_PX;
        if converged || iteration + 1 == MAX_ITERATIONS {
            // Residual of the criterion at the new estimate, for the uncertainty.
            let mut ss = 0.0f64;
            for wy in 0..win {
                let dy = f64::from(offsets[wy]) - shift.y;
                let mut acc = 0.0f64;
                for wx in 0..win {
                    let dx = f64::from(offsets[wx]) - shift.x;
                    let r = f64::from(gx[wy * win + wx]) * dx + f64::from(gy[wy * win + wx]) * dy;
                    acc += f64::from(g[wx]) * r * r;
                }
                ss += f64::from(g[wy]) * acc;
            }
            let n = (win * win) as f64;
            let s2 = ss / (n - 2.0).max(1.0);
            let result = (next, (s2 * 0.5 * inv.trace()).max(0.0).sqrt());
            if !converged && (next - start).norm() > 2.0 * hw as f64 {
                return None;
            }
            return Some(result);
        }
        q = next;
        if (q - start).norm() > 2.0 * hw as f64 {
            return None;
        }
    }
    None
}

/// Lanes of the row sums in [`row_moments`]: two SSE registers of f32.
const MOMENT_LANES: usize = 8;

/// Σ g·gx², Σ g·gx·gy, Σ g·gy², Σ g·gx²·dx, Σ g·gx·gy·dx along one window row (g the Gaussian
/// weight, dx the column offset), in `MOMENT_LANES` partial sums so that the loop vectorises.
fn row_moments(gx: &[f32], gy: &[f32], g: &[f32], dx: &[f32]) -> [f32; 5] {
    let mut acc = [[0.0f32; MOMENT_LANES]; 5];
    let (cx, cy, cg, cd) = (
        gx.chunks_exact(MOMENT_LANES),
        gy.chunks_exact(MOMENT_LANES),
        g.chunks_exact(MOMENT_LANES),
        dx.chunks_exact(MOMENT_LANES),
    );
    let tail = (
        cx.remainder(),
        cy.remainder(),
        cg.remainder(),
        cd.remainder(),
    );
    let [sxx, sxy, syy, sxxd, sxyd] = &mut acc;
    for (((x, y), w), d) in cx.zip(cy).zip(cg).zip(cd) {
        for k in 0..MOMENT_LANES {
            if let (Some(&x), Some(&y), Some(&w), Some(&d)) =
                (x.get(k), y.get(k), w.get(k), d.get(k))
            {
                let wx = w * x;
                let (xx, xy) = (wx * x, wx * y);
                if let (Some(a), Some(b), Some(c), Some(e), Some(f)) = (
                    sxx.get_mut(k),
                    sxy.get_mut(k),
                    syy.get_mut(k),
                    sxxd.get_mut(k),
                    sxyd.get_mut(k),
                ) {
                    *a += xx;
                    *b += xy;
                    *c += w * y * y;
                    *e += xx * d;
                    *f += xy * d;
                }
            }
        }
    }
    let mut out = acc.map(|lanes| lanes.iter().sum::<f32>());
    let (tx, ty, tg, td) = tail;
    for (((&x, &y), &w), &d) in tx.iter().zip(ty).zip(tg).zip(td) {
        let wx = w * x;
        let (xx, xy) = (wx * x, wx * y);
        let [a, b, c, e, f] = &mut out;
        *a += xx;
        *b += xy;
        *c += w * y * y;
        *e += xx * d;
        *f += xy * d;
    }
    out
}
