//! X-corner candidates: the ChESS response on a working level, non-maximum suppression, subpixel
//! peak, and the two edge directions through each candidate.

use super::GreyView;

/// The rings a candidate search looks through: the ChESS sampling ring, the non-maximum
/// suppression window and the orientation ring (where the edge lines are read off).
///
/// The standard rings are the published detector's (radius 5: squares of 7 px and up at the
/// working level). Squares of 3.5–7 px — a far board at full resolution, behind a fisheye's short
/// focal length or on a 640×480 sensor — put the board's next corners inside a radius-5 ring: the
/// ring then crosses eight edges, not four, and gives no response. The small rings (radius 3, the
/// 16-pixel Bresenham circle; orientation radius 2.5) stay inside the four squares around a corner
/// down to squares of about 3.5 px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Rings {
    /// The 16-sample ChESS ring in angular order (sample n + 8 opposite sample n).
    ring: &'static [(isize, isize); 16],
    /// Largest |dx|, |dy| of `ring`, pixels.
    ring_radius: isize,
    /// Non-maximum suppression radius, pixels: under the smallest corner spacing in x or y (a
    /// grid turned by 45° has neighbours √½ of a square apart in each coordinate).
    nms_radius: isize,
    /// Radius of the orientation ring, pixels.
    orientation_radius: f32,
    /// Shortest distance between neighbouring grid corners these rings can resolve, pixels.
    pub min_step_px: f32,
}

/// The published detector's rings, for squares of 7 px and up.
pub(crate) const STANDARD_RINGS: Rings = Rings {
    ring: &[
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
    ],
    ring_radius: 5,
    nms_radius: 3,
    orientation_radius: 5.0,
    min_step_px: 5.0,
};

/// Small rings for squares of 3.5–7 px (see [`Rings`]).
pub(crate) const SMALL_RINGS: Rings = Rings {
    ring: &[
        (3, 0),
        (3, 1),
        (2, 2),
        (1, 3),
        (0, 3),
        (-1, 3),
        (-2, 2),
        (-3, 1),
        (-3, 0),
        (-3, -1),
        (-2, -2),
        (-1, -3),
        (0, -3),
        (1, -3),
        (2, -2),
        (3, -1),
    ],
    ring_radius: 3,
    nms_radius: 2,
    orientation_radius: 2.5,
    min_step_px: 3.0,
};

/// Most candidates kept (strongest first): more than any board has corners, few enough to stay fast
/// on cluttered images.
const MAX_CANDIDATES: usize = 4000;
/// Samples on the orientation ring.
const ORIENTATION_SAMPLES: usize = 48;
/// Largest deviation from straightness of the two halves of one edge line through a corner, radians:
/// perspective keeps lines straight, distortion bends them only slightly over a few pixels.
const MAX_EDGE_KINK_RAD: f32 = 0.45;
/// Farthest a candidate is moved from its ChESS peak to the meeting point of its edge lines, as a
/// fraction of the orientation ring's radius (half: the ring must still surround the junction).
const MAX_RECENTRE_FRAC: f32 = 0.5;
/// Straightness required of a recentred candidate's edge lines, radians: seen from the junction a
/// straight line's two halves are opposite up to noise (a few hundredths of a radian).
const MAX_RECENTRED_KINK_RAD: f32 = 0.1;
/// Largest brightness difference of opposite sectors of a recentred candidate's ring, as a
/// fraction of the contrast between the light and the dark pair.
const MAX_SECTOR_ASYMMETRY: f32 = 0.25;

/// The image the candidates are searched on: a smoothed, possibly downsampled copy, in grey levels
/// rounded to integers (the candidates are only starting points for the full-resolution
/// refinement; a quarter grey level is far below the noise of any camera).
#[derive(Debug)]
pub(crate) struct WorkingLevel {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
    /// Full-resolution pixels per working-level pixel (1, 2 or 4).
    pub scale: usize,
}

impl WorkingLevel {
    /// Downsamples by box averaging until the larger side is at most `max_side`, then smooths with
    /// a [1 2 1]/4 kernel along rows and columns (noise before the ring comparisons).
    pub fn new(image: &GreyView<'_>, max_side: usize) -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            return unsafe { Self::new_avx2(image, max_side) };
        }
        Self::new_generic(image, max_side)
    }

    /// [`WorkingLevel::new`] compiled for AVX2 (the same integer arithmetic).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn new_avx2(image: &GreyView<'_>, max_side: usize) -> Self {
        Self::new_generic(image, max_side)
    }

    #[inline(always)]
    fn new_generic(image: &GreyView<'_>, max_side: usize) -> Self {
        let mut scale = 1;
        while image.width().max(image.height()) / scale > max_side && scale < 4 {
            scale *= 2;
        }
        let (w, h) = (image.width() / scale, image.height() / scale);
        if scale == 1 {
            let data = smooth_121(w, h, |y| image.row(y));
            return WorkingLevel {
                width: w,
                height: h,
                data,
                scale,
            };
        }
        let mut data = vec![0u8; w * h];
        let area = (scale * scale) as u32;
        // Row sums in integers (exact), one pass over the source rows; rounded mean.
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
                // At most 255: the mean of `area` values of at most 255, rounded.
                *o = ((a + area / 2) / area) as u8;
            }
        }
        let data = smooth_121(w, h, |y| data.get(y * w..(y + 1) * w).unwrap_or(&[]));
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
            .map_or(0.0, |&v| f32::from(v))
    }

    fn bilinear(&self, x: f32, y: f32) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        (self.at(xi, yi) * (1.0 - fx) + self.at(xi + 1, yi) * fx) * (1.0 - fy)
            + (self.at(xi, yi + 1) * (1.0 - fx) + self.at(xi + 1, yi + 1) * fx) * fy
    }
}

/// [1 2 1]/4 smoothing along columns, then rows, rounded; the image is extended by repeating its
/// outermost rows and columns. `row(y)` gives source row y (`w` bytes).
///
/// In 16-bit integers (a column sum is at most 4·255, a full sum at most 16·255), so that the
/// loops vectorise eight pixels wide.
fn smooth_121<'a>(w: usize, h: usize, row: impl Fn(usize) -> &'a [u8]) -> Vec<u8> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { smooth_121_avx2(w, h, row) };
    }
    smooth_121_generic(w, h, row)
}

/// [`smooth_121`] compiled for AVX2 (the same integer arithmetic).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn smooth_121_avx2<'a>(w: usize, h: usize, row: impl Fn(usize) -> &'a [u8]) -> Vec<u8> {
    smooth_121_generic(w, h, row)
}

#[inline(always)]
fn smooth_121_generic<'a>(w: usize, h: usize, row: impl Fn(usize) -> &'a [u8]) -> Vec<u8> {
    let mut out = vec![0u8; w * h];
    let mut col = vec![0u16; w];
    for (y, o) in out.chunks_exact_mut(w).enumerate() {
        let (a, b, c) = (row(y.saturating_sub(1)), row(y), row((y + 1).min(h - 1)));
        for (((s, &a), &b), &c) in col.iter_mut().zip(a).zip(b).zip(c) {
            *s = u16::from(a) + 2 * u16::from(b) + u16::from(c);
        }
        let (Some(&first), Some(&second)) = (col.first(), col.get(1)) else {
            continue;
        };
        let (Some(&last), Some(&before)) = (col.last(), col.get(w.saturating_sub(2))) else {
            continue;
        };
        // (l + 2c + r + 8) / 16 ≤ 255.
        let mix = |l: u16, c: u16, r: u16| ((l + 2 * c + r + 8) >> 4) as u8;
        let left = col.get(..w - 2).unwrap_or(&[]);
        let mid = col.get(1..w - 1).unwrap_or(&[]);
        let right = col.get(2..).unwrap_or(&[]);
        if let Some(inner) = o.get_mut(1..w - 1) {
            for (((o, &l), &c), &r) in inner.iter_mut().zip(left).zip(mid).zip(right) {
                *o = mix(l, c, r);
            }
        }
        if let Some(o0) = o.first_mut() {
            *o0 = mix(first, first, second);
        }
        if let Some(on) = o.last_mut() {
            *on = mix(before, last, last);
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

/// Five times the ChESS response on `rings.ring` at every pixel at least its radius + 1 from the border (0
/// elsewhere): 5·R with R = Σₙ |(Iₙ + Iₙ₊₈) − (Iₙ₊₄ + Iₙ₊₁₂)| − Σₙ |Iₙ − Iₙ₊₈| − 16·|ring mean − local
/// mean|, exact in 16-bit integers (see [`response_block`]).
///
/// Computed a row at a time on 21 shifted row slices (the ring and the 5-pixel centre), in blocks
/// of `LANES` pixels that vectorise; the last block of a row overlaps the one before it.
pub(crate) fn chess_response(level: &WorkingLevel, rings: &Rings) -> Vec<i16> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { chess_response_avx2(level, rings) };
    }
    chess_response_generic(level, rings)
}

/// [`chess_response`] compiled for AVX2: the same integer arithmetic (so the same response to the
/// bit), sixteen 16-bit lanes in one register instead of two SSE2 registers. The full-resolution
/// level of a 1280×800 frame is a million pixels; the response is most of its search time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn chess_response_avx2(level: &WorkingLevel, rings: &Rings) -> Vec<i16> {
    chess_response_generic(level, rings)
}

#[inline(always)]
fn chess_response_generic(level: &WorkingLevel, rings: &Rings) -> Vec<i16> {
    let (w, h) = (level.width, level.height);
    let mut out = vec![0i16; w * h];
    let m = (rings.ring_radius + 1) as usize;
    if w <= 2 * m || h <= 2 * m {
        return out;
    }
    let n = w - 2 * m;
    let d = &level.data;
    const CENTRE: [(isize, isize); 5] = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)];
    for (y, out_row) in out.chunks_exact_mut(w).enumerate().take(h - m).skip(m) {
        // Row slices starting at column m + dx of row y + dy, each `n` long: inside the image
        // because |dx|, |dy| ≤ the ring radius < m.
        let slice = |(dx, dy): (isize, isize)| -> &[u8] {
            let start = ((y as isize + dy) * w as isize + m as isize + dx) as usize;
            d.get(start..start + n).unwrap_or(&[])
        };
        let mut rows: [&[u8]; 21] = [&[]; 21];
        for (r, &off) in rows.iter_mut().zip(rings.ring.iter().chain(&CENTRE)) {
            *r = slice(off);
        }
        let Some(o) = out_row.get_mut(m..m + n) else {
            continue;
        };
        if n >= LANES {
            let mut x = 0;
            while x < n {
                let at = x.min(n - LANES);
                if let (Some(block), Some(dst)) = (
                    response_block::<LANES>(&rows, at),
                    o.get_mut(at..at + LANES),
                ) {
                    dst.copy_from_slice(&block);
                }
                x += LANES;
            }
        } else {
            for (x, v) in o.iter_mut().enumerate() {
                if let Some([r]) = response_block::<1>(&rows, x) {
                    *v = r;
                }
            }
        }
    }
    out
}

/// Pixels per block of the candidates' threshold scan.
const SCAN_BLOCK: usize = 32;

/// Pixels per block of [`response_block`]: sixteen 16-bit lanes, two SSE2 registers.
const LANES: usize = 16;

/// 5·R for the `L` pixels from column `x` of the row slices `s` (16 ring samples in order, then the
/// centre, left, right, up and down neighbours), `None` if a slice is too short.
///
/// Exact in 16-bit integers: 5·R = 5·SR − 5·DR − |5·ring sum − 16·local sum| with SR and DR at most
/// 2040, the ring sum at most 4080 and the local sum at most 1275, so every intermediate lies
/// within ±30600. Wrapping operations say so and keep the loop vectorised in builds with overflow
/// checks (the tests).
#[inline(always)]
#[allow(clippy::indexing_slicing)] // fixed-size arrays indexed by constants and by j < L
fn response_block<const L: usize>(s: &[&[u8]; 21], x: usize) -> Option<[i16; L]> {
    let mut a = [[0i16; L]; 21];
    for (ak, sk) in a.iter_mut().zip(s) {
        let chunk: &[u8; L] = sk.get(x..x + L)?.try_into().ok()?;
        for (o, &v) in ak.iter_mut().zip(chunk) {
            *o = i16::from(v);
        }
    }
    let ad = |p: i16, q: i16| p.wrapping_sub(q).wrapping_abs();
    let mut out = [0i16; L];
    for j in 0..L {
        let p: [i16; 8] = std::array::from_fn(|k| a[k][j].wrapping_add(a[k + 8][j]));
        let mut sr = 0i16;
        let mut dr = 0i16;
        let mut ring_sum = 0i16;
        for k in 0..4 {
            sr = sr.wrapping_add(ad(p[k], p[k + 4]));
        }
        for k in 0..8 {
            dr = dr.wrapping_add(ad(a[k][j], a[k + 8][j]));
            ring_sum = ring_sum.wrapping_add(p[k]);
        }
        let local = a[16][j]
            .wrapping_add(a[17][j])
            .wrapping_add(a[18][j])
            .wrapping_add(a[19][j])
            .wrapping_add(a[20][j]);
        let mr = ad(ring_sum.wrapping_mul(5), local.wrapping_mul(16));
        out[j] = sr.wrapping_sub(dr).wrapping_mul(5).wrapping_sub(mr);
    }
    Some(out)
}

/// Candidates: local maxima of the ChESS response above the threshold implied by `min_contrast`,
/// strongest first, with their edge directions. A candidate whose ring does not cross its mean
/// exactly four times, in two nearly straight lines, is not an X-junction and is dropped.
pub(crate) fn candidates(
    level: &WorkingLevel,
    resp: &[i16],
    min_contrast: f64,
    rings: &Rings,
) -> Vec<Candidate> {
    let nms = rings.nms_radius;
    let (w, h) = (level.width as isize, level.height as isize);
    // An ideal X-junction of contrast C gives R = 8C; blur and the ring's discretisation take up
    // to half of that. `resp` holds 5·R.
    let threshold = (5.0 * 4.0 * min_contrast).min(f64::from(i16::MAX)) as i16;
    let at = |x: isize, y: isize| -> i16 {
        if x < 0 || y < 0 || x >= w || y >= h {
            return 0;
        }
        resp.get((y * w + x) as usize).copied().unwrap_or(0)
    };
    let mut peaks = Vec::new();
    let m = nms as usize;
    for y in nms..h - nms {
        // Most pixels are below the threshold: scan the row slice for those above it.
        let row = resp
            .get(y as usize * w as usize..(y as usize + 1) * w as usize)
            .unwrap_or(&[]);
        let above = above_threshold(row, m, threshold);
        for (x, &r) in above {
            let x = x as isize;
            let mut is_max = true;
            'nms: for dy in -nms..=nms {
                for dx in -nms..=nms {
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
                let f = |v: i16| f32::from(v) / 5.0;
                let ox = parabola_offset(f(l), f(r), f(rr));
                let oy = parabola_offset(f(u), f(r), f(d));
                peaks.push((x as f32 + ox, y as f32 + oy, f(r)));
            }
        }
    }
    peaks.sort_by(|a, b| b.2.total_cmp(&a.2));
    peaks.truncate(MAX_CANDIDATES);
    peaks
        .into_iter()
        .filter_map(|(x, y, response)| {
            edge_axes(level, x, y, rings.orientation_radius).map(|(axes, (x, y))| Candidate {
                x,
                y,
                response,
                axes,
            })
        })
        .collect()
}

/// The pixels of `row` more than `margin` from either end whose value exceeds `threshold`, with
/// their columns, in order. Blocks whose maximum is at or below the threshold are skipped whole: a
/// maximum vectorises, a per-pixel filter does not.
fn above_threshold(
    row: &[i16],
    margin: usize,
    threshold: i16,
) -> impl Iterator<Item = (usize, &i16)> {
    let inner = row
        .get(margin..row.len().saturating_sub(margin))
        .unwrap_or(&[]);
    inner
        .chunks(SCAN_BLOCK)
        .enumerate()
        .filter(move |(_, block)| block.iter().fold(i16::MIN, |a, &b| a.max(b)) > threshold)
        .flat_map(move |(k, block)| {
            block
                .iter()
                .enumerate()
                .map(move |(i, r)| (margin + k * SCAN_BLOCK + i, r))
        })
        .filter(move |&(_, &r)| r > threshold)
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
fn edge_axes(level: &WorkingLevel, x: f32, y: f32, radius: f32) -> Option<([f32; 2], (f32, f32))> {
    let ring = ring_crossings(level, x, y, radius)?;
    if let Some(axes) = straight_axes(&ring.crossings) {
        return Some((axes, (x, y)));
    }
    let (cx, cy) = chord_intersection(&ring.crossings, x, y, radius)?;
    if (cx - x).hypot(cy - y) > MAX_RECENTRE_FRAC * radius {
        return None;
    }
    let again = ring_crossings(level, cx, cy, radius)?;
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

/// The unit orientation ring's sample offsets (`ORIENTATION_SAMPLES` angles from 0), computed once.
fn ring_offsets() -> &'static [(f32, f32)] {
    static OFFSETS: std::sync::OnceLock<Vec<(f32, f32)>> = std::sync::OnceLock::new();
    OFFSETS.get_or_init(|| {
        let step = std::f32::consts::TAU / ORIENTATION_SAMPLES as f32;
        (0..ORIENTATION_SAMPLES)
            .map(|k| {
                let (s, c) = (k as f32 * step).sin_cos();
                (c, s)
            })
            .collect()
    })
}

/// Angles of the four crossings of the smoothed ring around (x, y) through its mean, ascending in
/// [0, 2π), and the sectors' mean intensities; `None` unless there are exactly four.
fn ring_crossings(level: &WorkingLevel, x: f32, y: f32, radius: f32) -> Option<RingCrossings> {
    let n = ORIENTATION_SAMPLES;
    let step = std::f32::consts::TAU / n as f32;
    let raw: Vec<f32> = ring_offsets()
        .iter()
        .map(|&(dx, dy)| level.bilinear(x + radius * dx, y + radius * dy))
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
fn chord_intersection(crossings: &[f32; 4], x: f32, y: f32, radius: f32) -> Option<(f32, f32)> {
    let pt = |a: f32| (x + radius * a.cos(), y + radius * a.sin());
    let [c0, c1, c2, c3] = *crossings;
    let (p0, p2, p1, p3) = (pt(c0), pt(c2), pt(c1), pt(c3));
    let (d1, d2) = ((p2.0 - p0.0, p2.1 - p0.1), (p3.0 - p1.0, p3.1 - p1.1));
    let den = d1.0 * d2.1 - d1.1 * d2.0;
    if den.abs() < 1e-3 * radius * radius {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::synth::SynthRng;

    /// A test image: a checkerboard of `square` px (some seeds without), noise, a gradient.
    fn image(seed: u64, w: usize, h: usize) -> Vec<u8> {
        let mut rng = SynthRng::new(seed);
        let square = 4 + (seed % 13) as usize;
        let board = !seed.is_multiple_of(4);
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let base = if board && ((x / square) + (y / square)).is_multiple_of(2) {
                    200.0
                } else {
                    40.0
                };
                (base + rng.range(-30.0, 30.0) + (x as f64) * 0.05).clamp(0.0, 255.0) as u8
            })
            .collect()
    }

    /// The AVX2 builds of the level and the response give the portable build's bytes exactly,
    /// over many sizes (odd widths, the 16-pixel minimum, strides wider than the
    /// image) and all three downsampling factors.
    #[test]
    fn avx2_level_and_response_equal_the_portable_ones() {
        for seed in 0..60u64 {
            let w = 16 + (seed as usize * 37) % 300;
            let h = 16 + (seed as usize * 53) % 200;
            let stride = w + (seed as usize % 3) * 7;
            let mut data = image(seed, stride, h);
            data.truncate(stride * h);
            let view = GreyView::new(w, h, stride, &data).unwrap();
            for max_side in [usize::MAX, w.max(h) / 2, w.max(h) / 4] {
                let generic = WorkingLevel::new_generic(&view, max_side);
                let dispatched = WorkingLevel::new(&view, max_side);
                assert_eq!(
                    generic.data, dispatched.data,
                    "seed {seed} level {max_side}"
                );
                for rings in [&STANDARD_RINGS, &SMALL_RINGS] {
                    assert_eq!(
                        chess_response_generic(&generic, rings),
                        chess_response(&dispatched, rings),
                        "seed {seed} response {max_side} rings {rings:?}"
                    );
                }
            }
        }
    }

    /// The block-skipping threshold scan visits exactly the pixels a per-pixel filter does.
    #[test]
    fn threshold_scan_equals_the_per_pixel_filter() {
        let mut rng = SynthRng::new(5);
        for len in 0..200usize {
            let row: Vec<i16> = (0..len)
                .map(|_| {
                    if rng.uniform() < 0.05 {
                        rng.range(0.0, 3000.0) as i16
                    } else {
                        rng.range(-500.0, 200.0) as i16
                    }
                })
                .collect();
            for margin in [0, 3, 40] {
                let want: Vec<(usize, i16)> = row
                    .iter()
                    .enumerate()
                    .take(row.len().saturating_sub(margin))
                    .skip(margin)
                    .filter(|&(_, &r)| r > 100)
                    .map(|(x, &r)| (x, r))
                    .collect();
                let got: Vec<(usize, i16)> = above_threshold(&row, margin, 100)
                    .map(|(x, &r)| (x, r))
                    .collect();
                assert_eq!(got, want, "len {len} margin {margin}");
            }
        }
    }
}
