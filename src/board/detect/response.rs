//! X-corner candidates: the ChESS response on a working level, non-maximum suppression, subpixel
//! peak, and the two edge directions through each candidate.

use super::GreyView;

/// Ring radius of the ChESS response, working-level pixels (the published detector's choice: squares
/// of 7 px and up at the working level).
const RING_RADIUS: isize = 5;
/// The 16-sample ChESS ring of radius 5, in angular order.
const RING: [(isize, isize); 16] = [
    (5, 0),
    (5, 2),
    (4, 4),
    (2, 5),
    (0, 5),
    (-2, 5),
    (-4, 4),
    (-5, 2),
    (-5, 0),
    (-5, -2),
    (-4, -4),
    (-2, -5),
    (0, -5),
    (2, -5),
    (4, -4),
    (5, -2),
];
/// Non-maximum suppression radius, working-level pixels.
const NMS_RADIUS: isize = 3;
/// Most candidates kept (strongest first): more than any board has corners, few enough to stay fast
/// on cluttered images.
const MAX_CANDIDATES: usize = 4000;
/// Samples on the orientation ring.
const ORIENTATION_SAMPLES: usize = 48;
/// Radius of the orientation ring, working-level pixels.
const ORIENTATION_RADIUS: f32 = 5.0;
/// Largest deviation from straightness of the two halves of one edge line through a corner, radians:
/// perspective keeps lines straight, distortion bends them only slightly over a few pixels.
const MAX_EDGE_KINK_RAD: f32 = 0.45;
/// Farthest a candidate is moved from its ChESS peak to the meeting point of its edge lines,
/// working-level pixels (half the ring radius: the ring must still surround the junction).
const MAX_RECENTRE_PX: f32 = 2.5;
/// Straightness required of a recentred candidate's edge lines, radians: seen from the junction a
/// straight line's two halves are opposite up to noise (a few hundredths of a radian).
const MAX_RECENTRED_KINK_RAD: f32 = 0.1;
/// Largest brightness difference of opposite sectors of a recentred candidate's ring, as a
/// fraction of the contrast between the light and the dark pair.
const MAX_SECTOR_ASYMMETRY: f32 = 0.25;

/// The image the candidates are searched on: a smoothed, possibly downsampled float copy.
#[derive(Debug)]
pub(crate) struct WorkingLevel {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
    /// Full-resolution pixels per working-level pixel (1, 2 or 4).
    pub scale: usize,
}

impl WorkingLevel {
    /// Downsamples by box averaging until the larger side is at most `max_side`, then smooths with
    /// a [1 2 1]/4 kernel (noise before the ring comparisons).
    pub fn new(image: &GreyView<'_>, max_side: usize) -> Self {
        let mut scale = 1;
        while image.width().max(image.height()) / scale > max_side && scale < 4 {
            scale *= 2;
        }
        let (w, h) = (image.width() / scale, image.height() / scale);
        let mut data = vec![0.0f32; w * h];
        if scale == 1 {
            for (y, out) in data.chunks_exact_mut(w).enumerate() {
                for (o, &v) in out.iter_mut().zip(image.row(y)) {
                    *o = f32::from(v);
                }
            }
            let data = smooth_121(&data, w, h);
            return WorkingLevel {
                width: w,
                height: h,
                data,
                scale,
            };
        }
        let norm = 1.0 / (scale * scale) as f32;
        // Row sums in integers (exact), one pass over the source rows.
        let mut acc = vec![0u32; w];
        for (y, out) in data.chunks_exact_mut(w).enumerate() {
            acc.fill(0);
            for sy in 0..scale {
                let row = image.row(y * scale + sy);
                if scale == 2 {
                    for (a, px) in acc.iter_mut().zip(row.chunks_exact(2)) {
                        if let &[p, q] = px {
                            *a += u32::from(p) + u32::from(q);
                        }
                    }
                } else {
                    for (a, px) in acc.iter_mut().zip(row.chunks_exact(scale)) {
                        *a += px.iter().map(|&v| u32::from(v)).sum::<u32>();
                    }
                }
            }
            for (o, &a) in out.iter_mut().zip(&acc) {
                *o = a as f32 * norm;
            }
        }
        let data = smooth_121(&data, w, h);
        WorkingLevel {
            width: w,
            height: h,
            data,
            scale,
        }
    }

    fn at(&self, x: isize, y: isize) -> f32 {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return 0.0;
        }
        self.data
            .get(y as usize * self.width + x as usize)
            .copied()
            .unwrap_or(0.0)
    }

    fn bilinear(&self, x: f32, y: f32) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        (self.at(xi, yi) * (1.0 - fx) + self.at(xi + 1, yi) * fx) * (1.0 - fy)
            + (self.at(xi, yi + 1) * (1.0 - fx) + self.at(xi + 1, yi + 1) * fx) * fy
    }
}

/// [1 2 1]/4 smoothing along rows, then columns; the outermost row and column keep the value of
/// the pass that cannot reach them.
fn smooth_121(src: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut tmp = src.to_vec();
    for (s, t) in src.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        for (o, x) in t.iter_mut().skip(1).zip(s.windows(3)) {
            if let &[a, b, c] = x {
                *o = 0.25 * (a + 2.0 * b + c);
            }
        }
    }
    let mut out = tmp.clone();
    for y in 1..h.saturating_sub(1) {
        let (Some(a), Some(b), Some(c)) = (
            tmp.get((y - 1) * w..y * w),
            tmp.get(y * w..(y + 1) * w),
            tmp.get((y + 1) * w..(y + 2) * w),
        ) else {
            continue;
        };
        let Some(o) = out.get_mut(y * w..(y + 1) * w) else {
            continue;
        };
        for (((o, &a), &b), &c) in o.iter_mut().zip(a).zip(b).zip(c) {
            *o = 0.25 * (a + 2.0 * b + c);
        }
    }
    out
}

/// An X-corner candidate at the working level.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Candidate {
    /// Subpixel position, working-level pixels.
    pub x: f32,
    pub y: f32,
    /// ChESS response.
    pub response: f32,
    /// The two edge-line directions through the corner, angles in [0, π).
    pub axes: [f32; 2],
}

/// ChESS response at every pixel at least `RING_RADIUS + 1` from the border (0 elsewhere):
/// R = Σₙ |(Iₙ + Iₙ₊₈) − (Iₙ₊₄ + Iₙ₊₁₂)| − Σₙ |Iₙ − Iₙ₊₈| − 16·|ring mean − local mean|.
///
/// Computed a row at a time on 16 shifted row slices of equal length, so that the inner loop has no
/// bounds checks and vectorises.
#[allow(clippy::indexing_slicing)] // every slice is cut to `n` and the loop runs over 0..n; the row offsets stay within RING_RADIUS + 1 of rows m..h − m
fn chess_response(level: &WorkingLevel) -> Vec<f32> {
    let (w, h) = (level.width, level.height);
    let mut out = vec![0.0f32; w * h];
    let m = (RING_RADIUS + 1) as usize;
    if w <= 2 * m || h <= 2 * m {
        return out;
    }
    let n = w - 2 * m;
    let d = &level.data;
    for y in m..h - m {
        let row = |dx: isize, dy: isize| -> &[f32] {
            let start = ((y as isize + dy) * w as isize + m as isize + dx) as usize;
            &d[start..start + n]
        };
        let s: [&[f32]; 16] = RING.map(|(dx, dy)| row(dx, dy));
        let [
            s0,
            s1,
            s2,
            s3,
            s4,
            s5,
            s6,
            s7,
            s8,
            s9,
            s10,
            s11,
            s12,
            s13,
            s14,
            s15,
        ] = s;
        let (c, l, r, u, dn) = (row(0, 0), row(-1, 0), row(1, 0), row(0, -1), row(0, 1));
        let o = &mut out[y * w + m..y * w + m + n];
        for x in 0..n {
            let (a0, a1, a2, a3) = (s0[x], s1[x], s2[x], s3[x]);
            let (a4, a5, a6, a7) = (s4[x], s5[x], s6[x], s7[x]);
            let (a8, a9, a10, a11) = (s8[x], s9[x], s10[x], s11[x]);
            let (a12, a13, a14, a15) = (s12[x], s13[x], s14[x], s15[x]);
            let (p0, p1, p2, p3) = (a0 + a8, a1 + a9, a2 + a10, a3 + a11);
            let (p4, p5, p6, p7) = (a4 + a12, a5 + a13, a6 + a14, a7 + a15);
            let sr = (p0 - p4).abs() + (p1 - p5).abs() + (p2 - p6).abs() + (p3 - p7).abs();
            let dr = (a0 - a8).abs()
                + (a1 - a9).abs()
                + (a2 - a10).abs()
                + (a3 - a11).abs()
                + (a4 - a12).abs()
                + (a5 - a13).abs()
                + (a6 - a14).abs()
                + (a7 - a15).abs();
            let ring_sum = p0 + p1 + p2 + p3 + p4 + p5 + p6 + p7;
            let local = c[x] + l[x] + r[x] + u[x] + dn[x];
            // 16·|ring mean − local mean| = |ring sum − 16·local sum / 5|.
            o[x] = sr - dr - (ring_sum - 3.2 * local).abs();
        }
    }
    out
}

/// Candidates: local maxima of the ChESS response above the threshold implied by `min_contrast`,
/// strongest first, with their edge directions. A candidate whose ring does not cross its mean
/// exactly four times, in two nearly straight lines, is not an X-junction and is dropped.
pub(crate) fn candidates(level: &WorkingLevel, min_contrast: f64) -> Vec<Candidate> {
    let resp = chess_response(level);
    let (w, h) = (level.width as isize, level.height as isize);
    // An ideal X-junction of contrast C gives R = 8C; blur and the ring's discretisation take up
    // to half of that.
    let threshold = (4.0 * min_contrast) as f32;
    let at = |x: isize, y: isize| -> f32 {
        if x < 0 || y < 0 || x >= w || y >= h {
            return 0.0;
        }
        resp.get((y * w + x) as usize).copied().unwrap_or(0.0)
    };
    let mut peaks = Vec::new();
    let m = NMS_RADIUS as usize;
    for y in NMS_RADIUS..h - NMS_RADIUS {
        // Most pixels are below the threshold: scan the row slice for those above it.
        let row = resp
            .get(y as usize * w as usize..(y as usize + 1) * w as usize)
            .unwrap_or(&[]);
        let above = row
            .iter()
            .enumerate()
            .take(row.len().saturating_sub(m))
            .skip(m)
            .filter(|&(_, &r)| r > threshold);
        for (x, &r) in above {
            let x = x as isize;
            let mut is_max = true;
            'nms: for dy in -NMS_RADIUS..=NMS_RADIUS {
                for dx in -NMS_RADIUS..=NMS_RADIUS {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let o = at(x + dx, y + dy);
                    // Ties broken towards the first in raster order.
                    if o > r || (o == r && (dy < 0 || (dy == 0 && dx < 0))) {
                        is_max = false;
                        break 'nms;
                    }
                }
            }
            if is_max {
                // Parabolic subpixel peak per axis.
                let (l, rr) = (at(x - 1, y), at(x + 1, y));
                let (u, d) = (at(x, y - 1), at(x, y + 1));
                let ox = parabola_offset(l, r, rr);
                let oy = parabola_offset(u, r, d);
                peaks.push((x as f32 + ox, y as f32 + oy, r));
            }
        }
    }
    peaks.sort_by(|a, b| b.2.total_cmp(&a.2));
    peaks.truncate(MAX_CANDIDATES);
    peaks
        .into_iter()
        .filter_map(|(x, y, response)| {
            edge_axes(level, x, y).map(|(axes, (x, y))| Candidate {
                x,
                y,
                response,
                axes,
            })
        })
        .collect()
}

fn parabola_offset(a: f32, b: f32, c: f32) -> f32 {
    let den = a - 2.0 * b + c;
    if den.abs() < 1e-6 {
        0.0
    } else {
        (0.5 * (a - c) / den).clamp(-0.5, 0.5)
    }
}

/// The two edge-line directions through an X-junction near (x, y), and the junction's position:
/// the four crossings of the ring intensity through its mean, paired opposite to opposite. `None` if
/// the ring is not X-like.
///
/// The ChESS peak can sit a pixel or two off the junction where the board is strongly foreshortened
/// (thin squares, edges meeting at acute angles); seen from off-centre, each straight edge line
/// crosses the ring at two points that are no longer opposite, and the line looks kinked. The two
/// chords through the crossings still meet at the junction, so a ring that fails the straightness
/// test is looked at once more from the chords' intersection.
fn edge_axes(level: &WorkingLevel, x: f32, y: f32) -> Option<([f32; 2], (f32, f32))> {
    let ring = ring_crossings(level, x, y)?;
    if let Some(axes) = straight_axes(&ring.crossings) {
        return Some((axes, (x, y)));
    }
    let (cx, cy) = chord_intersection(&ring.crossings, x, y)?;
    if (cx - x).hypot(cy - y) > MAX_RECENTRE_PX {
        return None;
    }
    let again = ring_crossings(level, cx, cy)?;
    // Seen from the junction itself the ring must be a clean X: nearly opposite crossings and
    // opposite sectors of equal brightness. Junctions of the board's edge with a cluttered
    // background (a light margin between a dark square and a dark object) fail this.
    let [c0, c1, c2, c3] = again.crossings;
    let straight = angle_diff_mod_pi(c0, c2).max(angle_diff_mod_pi(c1, c3));
    let [m0, m1, m2, m3] = again.sector_means;
    let contrast = (0.5 * (m0 + m2) - 0.5 * (m1 + m3)).abs();
    let symmetric = (m0 - m2).abs().max((m1 - m3).abs()) <= MAX_SECTOR_ASYMMETRY * contrast;
    if straight > MAX_RECENTRED_KINK_RAD || !symmetric {
        return None;
    }
    straight_axes(&again.crossings).map(|axes| (axes, (cx, cy)))
}

/// The ring around a point: its four mean crossings and the mean intensity of the four sectors
/// between them (sector k runs from crossing k to crossing k + 1).
struct RingCrossings {
    crossings: [f32; 4],
    sector_means: [f32; 4],
}

/// The orientation ring's sample offsets (radius `ORIENTATION_RADIUS`, `ORIENTATION_SAMPLES`
/// angles from 0), computed once.
fn ring_offsets() -> &'static [(f32, f32)] {
    static OFFSETS: std::sync::OnceLock<Vec<(f32, f32)>> = std::sync::OnceLock::new();
    OFFSETS.get_or_init(|| {
        let step = std::f32::consts::TAU / ORIENTATION_SAMPLES as f32;
        (0..ORIENTATION_SAMPLES)
            .map(|k| {
                let (s, c) = (k as f32 * step).sin_cos();
                (ORIENTATION_RADIUS * c, ORIENTATION_RADIUS * s)
            })
            .collect()
    })
}

/// Angles of the four crossings of the smoothed ring around (x, y) through its mean, ascending in
/// [0, 2π), and the sectors' mean intensities; `None` unless there are exactly four.
fn ring_crossings(level: &WorkingLevel, x: f32, y: f32) -> Option<RingCrossings> {
    let n = ORIENTATION_SAMPLES;
    let step = std::f32::consts::TAU / n as f32;
    let raw: Vec<f32> = ring_offsets()
        .iter()
        .map(|&(dx, dy)| level.bilinear(x + dx, y + dy))
        .collect();
    // Circular [1 2 1] smoothing against noise.
    let ring: Vec<f32> = (0..n)
        .map(|k| {
            let p = raw.get((k + n - 1) % n).copied().unwrap_or(0.0);
            let c = raw.get(k).copied().unwrap_or(0.0);
            let q = raw.get((k + 1) % n).copied().unwrap_or(0.0);
            0.25 * (p + 2.0 * c + q)
        })
        .collect();
    let mean = ring.iter().sum::<f32>() / n as f32;
    let mut crossings = [0.0f32; 4];
    let mut count = 0;
    for k in 0..n {
        let a = ring.get(k).copied().unwrap_or(0.0) - mean;
        let b = ring.get((k + 1) % n).copied().unwrap_or(0.0) - mean;
        if (a < 0.0) != (b < 0.0) {
            let t = if (a - b).abs() > 1e-6 {
                a / (a - b)
            } else {
                0.5
            };
            if let Some(c) = crossings.get_mut(count) {
                *c = (k as f32 + t) * step;
            }
            count += 1;
        }
    }
    if count != 4 {
        return None;
    }
    // Sample k (at angle k·step) lies in the sector after the last crossing below it; samples
    // before the first crossing belong to the last sector.
    let (mut sums, mut counts) = ([0.0f32; 4], [0usize; 4]);
    for (k, v) in ring.iter().enumerate() {
        let a = k as f32 * step;
        let sector = (crossings.iter().filter(|&&c| c <= a).count() + 3) % 4;
        if let (Some(s), Some(n)) = (sums.get_mut(sector), counts.get_mut(sector)) {
            *s += v;
            *n += 1;
        }
    }
    let mut sector_means = [0.0f32; 4];
    for ((m, s), n) in sector_means.iter_mut().zip(sums).zip(counts) {
        *m = s / n.max(1) as f32;
    }
    Some(RingCrossings {
        crossings,
        sector_means,
    })
}

/// The two line directions (mod π) if crossings k and k + 2 are nearly opposite for both lines.
fn straight_axes(crossings: &[f32; 4]) -> Option<[f32; 2]> {
    let mut axes = [0.0f32; 2];
    for (line, axis) in axes.iter_mut().enumerate() {
        let a = crossings.get(line).copied().unwrap_or(0.0);
        let b = crossings.get(line + 2).copied().unwrap_or(0.0);
        // Opposite halves of one straight line differ by π.
        let kink = angle_diff_mod_pi(a, b);
        if kink > MAX_EDGE_KINK_RAD {
            return None;
        }
        // Mean direction mod π via doubled angles.
        let (s, c) = (
            (2.0 * a).sin() + (2.0 * b).sin(),
            (2.0 * a).cos() + (2.0 * b).cos(),
        );
        *axis = (0.5 * s.atan2(c)).rem_euclid(std::f32::consts::PI);
    }
    Some(axes)
}

/// Where the chord through crossings 0 and 2 meets the chord through crossings 1 and 3 (points on
/// the ring around (x, y)).
fn chord_intersection(crossings: &[f32; 4], x: f32, y: f32) -> Option<(f32, f32)> {
    let pt = |a: f32| {
        (
            x + ORIENTATION_RADIUS * a.cos(),
            y + ORIENTATION_RADIUS * a.sin(),
        )
    };
    let [c0, c1, c2, c3] = *crossings;
    let (p0, p2, p1, p3) = (pt(c0), pt(c2), pt(c1), pt(c3));
    let (d1, d2) = ((p2.0 - p0.0, p2.1 - p0.1), (p3.0 - p1.0, p3.1 - p1.1));
    let den = d1.0 * d2.1 - d1.1 * d2.0;
    if den.abs() < 1e-3 * ORIENTATION_RADIUS * ORIENTATION_RADIUS {
        return None;
    }
    let t = ((p1.0 - p0.0) * d2.1 - (p1.1 - p0.1) * d2.0) / den;
    Some((p0.0 + t * d1.0, p0.1 + t * d1.1))
}

/// Distance between two line directions, modulo π, in [0, π/2].
pub(crate) fn angle_diff_mod_pi(a: f32, b: f32) -> f32 {
    let d = (a - b).rem_euclid(std::f32::consts::PI);
    d.min(std::f32::consts::PI - d)
}
