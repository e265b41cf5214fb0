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
        let norm = 1.0 / (scale * scale) as f32;
        for y in 0..h {
            let out = data.get_mut(y * w..(y + 1) * w).unwrap_or(&mut []);
            for sy in 0..scale {
                let row = image.row(y * scale + sy);
                for (x, o) in out.iter_mut().enumerate() {
                    let px = row.get(x * scale..(x + 1) * scale).unwrap_or(&[]);
                    *o += px.iter().map(|&v| f32::from(v)).sum::<f32>();
                }
            }
            for o in out.iter_mut() {
                *o *= norm;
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

fn smooth_121(src: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut tmp = src.to_vec();
    for y in 0..h {
        for x in 1..w.saturating_sub(1) {
            let i = y * w + x;
            let (a, b, c) = (
                src.get(i - 1).copied().unwrap_or(0.0),
                src.get(i).copied().unwrap_or(0.0),
                src.get(i + 1).copied().unwrap_or(0.0),
            );
            if let Some(t) = tmp.get_mut(i) {
                *t = 0.25 * (a + 2.0 * b + c);
            }
        }
    }
    let mut out = tmp.clone();
    for y in 1..h.saturating_sub(1) {
        for x in 0..w {
            let i = y * w + x;
            let (a, b, c) = (
                tmp.get(i - w).copied().unwrap_or(0.0),
                tmp.get(i).copied().unwrap_or(0.0),
                tmp.get(i + w).copied().unwrap_or(0.0),
            );
            if let Some(o) = out.get_mut(i) {
                *o = 0.25 * (a + 2.0 * b + c);
            }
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
#[allow(clippy::indexing_slicing)] // ring offsets stay within RING_RADIUS of (x, y), which the loop bounds keep inside the image
fn chess_response(level: &WorkingLevel) -> Vec<f32> {
    let (w, h) = (level.width, level.height);
    let mut out = vec![0.0f32; w * h];
    let m = (RING_RADIUS + 1) as usize;
    if w <= 2 * m || h <= 2 * m {
        return out;
    }
    let offs: Vec<isize> = RING.iter().map(|&(dx, dy)| dy * w as isize + dx).collect();
    let d = &level.data;
    for y in m..h - m {
        for x in m..w - m {
            let c = (y * w + x) as isize;
            let mut s = [0.0f32; 16];
            for (k, o) in offs.iter().enumerate() {
                s[k] = d[(c + o) as usize];
            }
            let mut sr = 0.0;
            for n in 0..4 {
                sr += ((s[n] + s[n + 8]) - (s[n + 4] + s[n + 12])).abs();
            }
            let mut dr = 0.0;
            for n in 0..8 {
                dr += (s[n] - s[n + 8]).abs();
            }
            let ring_mean = s.iter().sum::<f32>() / 16.0;
            let cu = c as usize;
            let local_mean = (d[cu] + d[cu - 1] + d[cu + 1] + d[cu - w] + d[cu + w]) / 5.0;
            out[cu] = sr - dr - 16.0 * (ring_mean - local_mean).abs();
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
    for y in NMS_RADIUS..h - NMS_RADIUS {
        for x in NMS_RADIUS..w - NMS_RADIUS {
            let r = at(x, y);
            if r <= threshold {
                continue;
            }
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
            edge_axes(level, x, y).map(|axes| Candidate {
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

/// The two edge-line directions through an X-junction at (x, y): the four crossings of the ring
/// intensity through its mean, paired opposite to opposite. `None` if the ring is not X-like.
fn edge_axes(level: &WorkingLevel, x: f32, y: f32) -> Option<[f32; 2]> {
    let n = ORIENTATION_SAMPLES;
    let step = std::f32::consts::TAU / n as f32;
    let raw: Vec<f32> = (0..n)
        .map(|k| {
            let a = k as f32 * step;
            level.bilinear(
                x + ORIENTATION_RADIUS * a.cos(),
                y + ORIENTATION_RADIUS * a.sin(),
            )
        })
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
    let mut crossings = Vec::with_capacity(4);
    for k in 0..n {
        let a = ring.get(k).copied().unwrap_or(0.0) - mean;
        let b = ring.get((k + 1) % n).copied().unwrap_or(0.0) - mean;
        if (a < 0.0) != (b < 0.0) {
            let t = if (a - b).abs() > 1e-6 {
                a / (a - b)
            } else {
                0.5
            };
            crossings.push((k as f32 + t) * step);
        }
    }
    if crossings.len() != 4 {
        return None;
    }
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

/// Distance between two line directions, modulo π, in [0, π/2].
pub(crate) fn angle_diff_mod_pi(a: f32, b: f32) -> f32 {
    let d = (a - b).rem_euclid(std::f32::consts::PI);
    d.min(std::f32::consts::PI - d)
}
