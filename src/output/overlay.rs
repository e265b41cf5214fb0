//! Checking a result by eye: LiDAR points drawn on the camera frame through `camera_from_lidar`
//! and the lens model, coloured by range, beside a coverage plot of the board poses the result
//! was solved from. Written as PNG (the `png` crate), atomically.
//!
//! A good extrinsic puts the board's LiDAR points on the board in the image and the range colours
//! follow the scene's depth edges; a bad one shifts or shears them. The solver writes one next to
//! every result (`overlay.png`); `planecal overlay` draws one for any recording and result.
//!
//! # Drawing rules
//!
//! - A point is drawn when it lies at least [`MIN_DEPTH_M`] in front of the camera (z in the
//!   optical frame), the lens model projects it, and its pixel (rounded: (0, 0) is the centre of
//!   the top-left pixel) is inside the image. Points behind the camera are never drawn, even by a
//!   fisheye model that would project them.
//! - Nearer points hide farther ones (a per-pixel depth buffer), as the camera sees them.
//! - Colour: [`viridis`] of the range from the LiDAR origin between [`OverlayStyle::range_min_m`]
//!   and [`OverlayStyle::range_max_m`]: dark violet near, yellow far. Viridis is perceptually
//!   uniform and its lightness increases monotonically, so "brighter = farther" reads correctly
//!   even in greyscale print, unlike a rainbow map.
//! - Pixels without a point keep the frame's grey.
//!
//! # Library use
//!
//! ```ignore
//! // Per accepted observation: its board outline in the image (board_outline_px of the
//! // observation's camera_from_board); the status's axes for the σ bars.
//! let plot = CoveragePlot { board_outlines_px: &outlines, axes: &status.axes };
//! let (image, stats) = render_overlay_with_coverage(&grey_view, &points_in_lidar,
//!     &camera_from_lidar, &camera_model, &OverlayStyle::default(), &plot)?;
//! write_png(&state_dir.join("overlay.png"), &image)?;
//! ```

use crate::board::detect::GreyView;
use crate::camera::Projection;
use crate::status::AxisProgress;
use nalgebra::{Isometry3, Point3, Vector3};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Points closer to the camera plane than this (or behind it) are not drawn, m. Also keeps the
/// projection away from the singularity at z = 0.
pub const MIN_DEPTH_M: f64 = 0.05;

/// Background of the coverage panel.
const PANEL_BACKGROUND: [u8; 3] = [24, 24, 24];
/// An axis bar's empty part.
const BAR_EMPTY: [u8; 3] = [70, 70, 70];
/// An axis bar that has reached its target.
const BAR_REACHED: [u8; 3] = [60, 200, 90];
/// An axis bar still short of its target.
const BAR_SHORT: [u8; 3] = [235, 140, 30];

/// The viridis colormap (matplotlib), sampled at 0, 0.1, …, 1; interpolated linearly between.
const VIRIDIS: [[u8; 3]; 11] = [
    [68, 1, 84],
    [72, 36, 117],
    [65, 68, 135],
    [53, 95, 141],
    [42, 120, 142],
    [33, 145, 140],
    [34, 168, 132],
    [68, 191, 112],
    [122, 209, 81],
    [189, 223, 38],
    [253, 231, 37],
];

/// Why an overlay could not be made or written.
#[derive(Debug, thiserror::Error)]
pub enum OverlayError {
    /// The frame is not the size the lens model was calibrated at.
    #[error(
        "camera frame is {frame_w}×{frame_h} px but the camera model is for {model_w}×{model_h} px"
    )]
    SizeMismatch {
        /// Frame width.
        frame_w: u32,
        /// Frame height.
        frame_h: u32,
        /// Model width.
        model_w: u32,
        /// Model height.
        model_h: u32,
    },
    /// An image has a zero side or too many pixels to address.
    #[error("image size {width}×{height} px cannot be drawn")]
    BadSize {
        /// Width.
        width: usize,
        /// Height.
        height: usize,
    },
    /// The range scale is not an increasing pair of finite numbers.
    #[error("colour range {min_m} m … {max_m} m: expected finite 0 ≤ min < max")]
    BadRangeScale {
        /// Near end.
        min_m: f64,
        /// Far end.
        max_m: f64,
    },
    /// PNG encoding failed.
    #[error("encoding PNG: {0}")]
    Encode(String),
    /// Writing the file failed.
    #[error("writing {}: {source}", path.display())]
    Io {
        /// The file (or its temporary sibling).
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// An 8-bit RGB image, row-major, tightly packed (`3 × width` bytes per row).
#[derive(Clone, PartialEq, Eq)]
pub struct RgbImage {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl std::fmt::Debug for RgbImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The pixels would be megabytes of output.
        f.debug_struct("RgbImage")
            .field("width", &self.width)
            .field("height", &self.height)
            .finish_non_exhaustive()
    }
}

impl RgbImage {
    /// An image filled with one colour.
    pub fn filled(width: u32, height: u32, colour: [u8; 3]) -> Result<Self, OverlayError> {
        let n = pixel_count(width as usize, height as usize)?;
        Ok(Self {
            width,
            height,
            data: colour.repeat(n),
        })
    }

    /// The grey frame as RGB (each channel = the grey value).
    pub fn from_grey(frame: &GreyView<'_>) -> Result<Self, OverlayError> {
        let (w, h) = (frame.width(), frame.height());
        let bad = || OverlayError::BadSize {
            width: w,
            height: h,
        };
        let width = u32::try_from(w).map_err(|_| bad())?;
        let height = u32::try_from(h).map_err(|_| bad())?;
        let n = pixel_count(w, h)?;
        let mut data = Vec::with_capacity(n * 3);
        for y in 0..h {
            for &g in frame.row(y).iter().take(w) {
                data.extend_from_slice(&[g, g, g]);
            }
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// [width, height].
    pub fn size(&self) -> [u32; 2] {
        [self.width, self.height]
    }

    /// The packed RGB bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &self.data
    }

    /// The colour at (x, y), if inside.
    pub fn get(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        let i = self.offset(i64::from(x), i64::from(y))?;
        match self.data.get(i..i + 3)? {
            &[r, g, b] => Some([r, g, b]),
            _ => None,
        }
    }

    /// Sets (x, y) if it is inside; outside is silently clipped (drawing primitives rely on it).
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if let Some(i) = self.offset(x, y)
            && let Some(p) = self.data.get_mut(i..i + 3)
        {
            p.copy_from_slice(&c);
        }
    }

    fn offset(&self, x: i64, y: i64) -> Option<usize> {
        if x < 0 || y < 0 || x >= i64::from(self.width) || y >= i64::from(self.height) {
            return None;
        }
        usize::try_from((y * i64::from(self.width) + x) * 3).ok()
    }
}

fn pixel_count(width: usize, height: usize) -> Result<usize, OverlayError> {
    width
        .checked_mul(height)
        .filter(|&n| n > 0 && n.checked_mul(3).is_some())
        .ok_or(OverlayError::BadSize { width, height })
}

/// How points are drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OverlayStyle {
    /// Range drawn with the first colour of the map (and anything nearer), m.
    pub range_min_m: f64,
    /// Range drawn with the last colour (and anything farther), m.
    pub range_max_m: f64,
    /// Radius of a point's disc, pixels (0: a single pixel).
    pub point_radius_px: u32,
}

impl Default for OverlayStyle {
    /// 0.5–15 m: a board held 1–5 m away sits in the dark-to-middle part of the map, walls
    /// behind it in the bright part; one-pixel-radius discs stay legible at 1–4 Mpx.
    fn default() -> Self {
        Self {
            range_min_m: 0.5,
            range_max_m: 15.0,
            point_radius_px: 1,
        }
    }
}

/// What [`render_overlay`] did with the points.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OverlayStats {
    /// Points drawn (their centre pixel was not hidden by a nearer point).
    pub drawn: usize,
    /// Points hidden by a nearer point at the same pixel.
    pub hidden: usize,
    /// Points behind the camera or closer than [`MIN_DEPTH_M`].
    pub behind: usize,
    /// Points in front that project outside the image (or where the lens model is undefined).
    pub outside: usize,
    /// No-return points (all zero) and non-finite ones.
    pub invalid: usize,
}

/// The viridis colour at `t` ∈ [0, 1] (clamped; NaN gives the first colour).
pub fn viridis(t: f64) -> [u8; 3] {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (VIRIDIS.len() - 1) as f64;
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // x ∈ [0, 10]
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f64;
    let (Some(a), Some(b)) = (VIRIDIS.get(i), VIRIDIS.get(i + 1)) else {
        return VIRIDIS[0];
    };
    let lerp = |x: u8, y: u8| {
        let v = f64::from(x) + f * (f64::from(y) - f64::from(x));
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // between two u8
        let v = v.round() as u8;
        v
    };
    [lerp(a[0], b[0]), lerp(a[1], b[1]), lerp(a[2], b[2])]
}

/// The colour of a point at `range_m` from the LiDAR under `style`.
pub fn range_colour(range_m: f64, style: &OverlayStyle) -> [u8; 3] {
    viridis((range_m - style.range_min_m) / (style.range_max_m - style.range_min_m))
}

/// Draws `points_in_lidar` (m, LiDAR sensor frame; all-zero points are no-returns and skipped)
/// on the grey `frame` through `camera_from_lidar` and `camera`, per the module's drawing rules.
///
/// The frame must have the size the camera model was calibrated at. Cost: one transform and one
/// projection per point plus the frame copy; a 128 × 2048 scan on a 2 Mpx frame takes a few
/// milliseconds.
pub fn render_overlay(
    frame: &GreyView<'_>,
    points_in_lidar: &[[f32; 3]],
    camera_from_lidar: &Isometry3<f64>,
    camera: &dyn Projection,
    style: &OverlayStyle,
) -> Result<(RgbImage, OverlayStats), OverlayError> {
    let [model_w, model_h] = camera.image_size();
    let mut image = RgbImage::from_grey(frame)?;
    if image.size() != [model_w, model_h] {
        return Err(OverlayError::SizeMismatch {
            frame_w: image.width,
            frame_h: image.height,
            model_w,
            model_h,
        });
    }
    let (lo, hi) = (style.range_min_m, style.range_max_m);
    if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && lo < hi) {
        return Err(OverlayError::BadRangeScale {
            min_m: lo,
            max_m: hi,
        });
    }
    let (w, h) = (i64::from(image.width), i64::from(image.height));
    // Depth of what is drawn at each pixel (camera z, m); infinity where nothing is.
    let mut depth = vec![f32::INFINITY; pixel_count(frame.width(), frame.height())?];
    let r = i64::from(style.point_radius_px);
    let mut stats = OverlayStats::default();
    for p in points_in_lidar {
        let p_in_lidar = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        if !p_in_lidar.coords.iter().all(|v| v.is_finite()) || p_in_lidar.coords == Vector3::zeros()
        {
            stats.invalid += 1;
            continue;
        }
        let p_in_camera = camera_from_lidar * p_in_lidar;
        if p_in_camera.z < MIN_DEPTH_M {
            stats.behind += 1;
            continue;
        }
        let Some(px) = camera.project(&p_in_camera.coords) else {
            stats.outside += 1;
            continue;
        };
        if !(px.x.is_finite() && px.y.is_finite()) {
            stats.outside += 1;
            continue;
        }
        let (u, v) = (px.x.round(), px.y.round());
        if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
            stats.outside += 1;
            continue;
        }
        #[allow(clippy::cast_possible_truncation)] // inside [0, w) × [0, h)
        let (u, v) = (u as i64, v as i64);
        #[allow(clippy::cast_possible_truncation)] // depth for ordering only
        let z = p_in_camera.z as f32;
        let colour = range_colour(p_in_lidar.coords.norm(), style);
        let mut centre_drawn = false;
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy > r * r {
                    continue;
                }
                let (x, y) = (u + dx, v + dy);
                if x < 0 || y < 0 || x >= w || y >= h {
                    continue;
                }
                let Some(d) = usize::try_from(y * w + x)
                    .ok()
                    .and_then(|i| depth.get_mut(i))
                else {
                    continue;
                };
                if z < *d {
                    *d = z;
                    image.put(x, y, colour);
                    centre_drawn |= dx == 0 && dy == 0;
                }
            }
        }
        if centre_drawn {
            stats.drawn += 1;
        } else {
            stats.hidden += 1;
        }
    }
    Ok((image, stats))
}

/// The whole picture in one call, for the solver after a result: [`render_overlay`] of the
/// frame, [`render_coverage`] of `plot` at the frame's size, side by side. Write it with
/// [`write_png`].
pub fn render_overlay_with_coverage(
    frame: &GreyView<'_>,
    points_in_lidar: &[[f32; 3]],
    camera_from_lidar: &Isometry3<f64>,
    camera: &dyn Projection,
    style: &OverlayStyle,
    plot: &CoveragePlot<'_>,
) -> Result<(RgbImage, OverlayStats), OverlayError> {
    let (overlay, stats) =
        render_overlay(frame, points_in_lidar, camera_from_lidar, camera, style)?;
    let coverage = render_coverage(overlay.size(), plot)?;
    Ok((side_by_side(&overlay, &coverage)?, stats))
}

/// What the coverage panel shows.
#[derive(Debug, Clone, Copy)]
pub struct CoveragePlot<'a> {
    /// Per accepted board pose, its outline in the image (pixels, in order around the board),
    /// e.g. the board's `outline_m` corners through `camera_from_board` and the lens model.
    /// Drawn as closed polygons coloured by pose order (viridis, first dark, last bright), so the
    /// technician sees which parts of the image the poses covered.
    pub board_outlines_px: &'a [Vec<[f64; 2]>],
    /// Per-axis σ against target, drawn as bars along the bottom in the given order (the status
    /// order: rotation x y z, then translation x y z); green when reached, orange when not.
    pub axes: &'a [AxisProgress],
}

/// The coverage panel, the same size as the image it goes beside.
pub fn render_coverage(size: [u32; 2], plot: &CoveragePlot<'_>) -> Result<RgbImage, OverlayError> {
    let [w, h] = size;
    let mut panel = RgbImage::filled(w, h, PANEL_BACKGROUND)?;
    let n = plot.board_outlines_px.len();
    for (k, outline) in plot.board_outlines_px.iter().enumerate() {
        let colour = viridis(if n > 1 {
            k as f64 / (n - 1) as f64
        } else {
            1.0
        });
        for (i, a) in outline.iter().enumerate() {
            let b = outline.get((i + 1) % outline.len()).unwrap_or(a);
            draw_line(&mut panel, *a, *b, colour);
        }
    }
    // Bars: one row each along the bottom, a gap between rotation and translation.
    let (wi, hi) = (i64::from(w), i64::from(h));
    let row = (hi / 40).max(2);
    let margin = (wi / 40).max(1);
    let bar_len = (wi - 2 * margin).max(1);
    let rows = plot.axes.len() as i64;
    let top = hi - margin - rows * row * 3 / 2 - row;
    for (i, a) in plot.axes.iter().enumerate() {
        let i = i as i64;
        let gap = if i >= 3 { row } else { 0 };
        let y0 = top + i * row * 3 / 2 + gap;
        #[allow(clippy::cast_possible_truncation)] // fraction ∈ [0, 1]
        let filled = (a.fraction() * bar_len as f64).floor() as i64;
        let colour = if a.reached() { BAR_REACHED } else { BAR_SHORT };
        for y in y0..y0 + row {
            for x in 0..bar_len {
                panel.put(margin + x, y, if x < filled { colour } else { BAR_EMPTY });
            }
        }
    }
    Ok(panel)
}

/// A line from `a` to `b` (pixels), one pixel wide, clipped to the image. Non-finite ends draw
/// nothing.
fn draw_line(img: &mut RgbImage, a: [f64; 2], b: [f64; 2], colour: [u8; 3]) {
    if !a.iter().chain(&b).all(|v| v.is_finite()) {
        return;
    }
    let span = (b[0] - a[0]).abs().max((b[1] - a[1]).abs());
    // Clipped lines far outside the image would otherwise take as long as they are long.
    let limit = 4.0 * f64::from(img.width.max(img.height));
    let steps = span.ceil().clamp(1.0, limit);
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // in [1, limit]
    let n = steps as u64;
    for s in 0..=n {
        let t = s as f64 / steps;
        let x = a[0] + t * (b[0] - a[0]);
        let y = a[1] + t * (b[1] - a[1]);
        #[allow(clippy::cast_possible_truncation)] // clipped by put
        img.put(x.round() as i64, y.round() as i64, colour);
    }
}

/// `left` and `right` next to each other (the taller one sets the height; the rest is black).
pub fn side_by_side(left: &RgbImage, right: &RgbImage) -> Result<RgbImage, OverlayError> {
    let width = left.width.saturating_add(right.width);
    let height = left.height.max(right.height);
    let mut out = RgbImage::filled(width, height, [0, 0, 0])?;
    for (img, x0) in [(left, 0usize), (right, left.width as usize)] {
        let row_bytes = img.width as usize * 3;
        for (y, src) in img.data.chunks_exact(row_bytes).enumerate() {
            let start = (y * width as usize + x0) * 3;
            if let Some(dst) = out.data.get_mut(start..start + row_bytes) {
                dst.copy_from_slice(src);
            }
        }
    }
    Ok(out)
}

/// The image as PNG bytes (8-bit RGB, default compression).
pub fn encode_png(image: &RgbImage) -> Result<Vec<u8>, OverlayError> {
    let err = |e: png::EncodingError| OverlayError::Encode(e.to_string());
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, image.width, image.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(err)?;
        writer.write_image_data(&image.data).map_err(err)?;
        writer.finish().map_err(err)?;
    }
    Ok(bytes)
}

/// Writes the image to `path` as PNG, atomically: a temporary file in the same directory,
/// fsync, rename over `path`, fsync the directory. A reader never sees a half-written file, and a
/// crash leaves either the old file or the new one.
pub fn write_png(path: &Path, image: &RgbImage) -> Result<(), OverlayError> {
    let bytes = encode_png(image)?;
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let name = path.file_name().map_or_else(
        || "overlay.png".into(),
        |n| n.to_string_lossy().into_owned(),
    );
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| OverlayError::Io { path: p, source }
    };
    let result = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(io(&tmp))?;
        f.write_all(&bytes).map_err(io(&tmp))?;
        f.sync_all().map_err(io(&tmp))?;
        std::fs::rename(&tmp, path).map_err(io(path))?;
        std::fs::File::open(&dir)
            .and_then(|d| d.sync_all())
            .map_err(io(&dir))
    })();
    if result.is_err() {
        // Best effort: do not leave the temporary file behind.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// The outline of a board pose in the image: the corners of `outline_m` (xmin, ymin, xmax, ymax
/// in the board frame), with `per_edge` points along each edge so distortion bends it, through
/// `camera_from_board` and the lens model. Points the model cannot project are left out.
pub fn board_outline_px(
    outline_m: [f64; 4],
    camera_from_board: &Isometry3<f64>,
    camera: &dyn Projection,
    per_edge: usize,
) -> Vec<[f64; 2]> {
    let [x0, y0, x1, y1] = outline_m;
    let corners = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]];
    let n = per_edge.max(1);
    let mut out = Vec::with_capacity(4 * n);
    for (i, a) in corners.iter().enumerate() {
        let b = corners.get((i + 1) % 4).unwrap_or(a);
        for s in 0..n {
            let t = s as f64 / n as f64;
            let p = Point3::new(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), 0.0);
            let q = camera_from_board * p;
            if q.z >= MIN_DEPTH_M
                && let Some(px) = camera.project(&q.coords)
            {
                out.push([px.x, px.y]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::IdealPinhole;

    #[test]
    fn viridis_lightness_increases_with_range() {
        let style = OverlayStyle::default();
        let luma = |c: [u8; 3]| {
            0.2126 * f64::from(c[0]) + 0.7152 * f64::from(c[1]) + 0.0722 * f64::from(c[2])
        };
        // Channels are rounded to 8 bits, so between neighbouring colours the lightness may dip by
        // at most one rounding step of red and blue; over every 1 % of the scale it rises clearly.
        let rounding = 0.2126 + 0.0722;
        let mut last = -1.0;
        for k in 0..=2000 {
            let range =
                style.range_min_m + (style.range_max_m - style.range_min_m) * k as f64 / 2000.0;
            let l = luma(range_colour(range, &style));
            assert!(l >= last - rounding, "lightness fell at {range} m");
            last = l;
        }
        for k in 0..100 {
            let (a, b) = (f64::from(k) / 100.0, f64::from(k + 1) / 100.0);
            assert!(luma(viridis(b)) > luma(viridis(a)) + rounding, "{a}..{b}");
        }
        // Strictly brighter across each tenth of the scale, clamped outside it.
        for k in 0..10 {
            assert!(luma(viridis(f64::from(k + 1) / 10.0)) > luma(viridis(f64::from(k) / 10.0)));
        }
        assert_eq!(range_colour(0.0, &style), VIRIDIS[0]);
        assert_eq!(range_colour(1e9, &style), VIRIDIS[10]);
        assert_eq!(viridis(f64::NAN), VIRIDIS[0]);
    }

    fn camera() -> IdealPinhole {
        IdealPinhole {
            fx: 200.0,
            fy: 200.0,
            cx: 79.5,
            cy: 59.5,
            width: 160,
            height: 120,
        }
    }

    #[test]
    fn points_behind_or_outside_are_not_drawn_and_nearer_points_win() {
        let grey: Vec<u8> = (0..160 * 120).map(|i| (i % 251) as u8).collect();
        let view = GreyView::new(160, 120, 160, &grey).unwrap();
        let style = OverlayStyle {
            point_radius_px: 0,
            ..OverlayStyle::default()
        };
        // Identity extrinsic: LiDAR frame = camera frame here.
        let t = Isometry3::identity();
        let points = [
            [0.0, 0.0, 2.0],  // centre pixel (79.5 → 80, 59.5 → 60), 2 m
            [0.0, 0.0, 10.0], // same pixel, farther: hidden
            [0.0, 0.0, -3.0], // behind
            [0.0, 0.0, 0.01], // too close
            [5.0, 0.0, 1.0],  // far right, outside
            [0.0, 0.0, 0.0],  // no return
            [f32::NAN, 0.0, 1.0],
        ];
        let (img, stats) = render_overlay(&view, &points, &t, &camera(), &style).unwrap();
        assert_eq!(
            stats,
            OverlayStats {
                drawn: 1,
                hidden: 1,
                behind: 2,
                outside: 1,
                invalid: 2
            }
        );
        assert_eq!(img.get(80, 60), Some(range_colour(2.0, &style)));
        let changed = (0..120u32)
            .flat_map(|y| (0..160u32).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let g = grey[(y * 160 + x) as usize];
                img.get(x, y) != Some([g, g, g])
            })
            .count();
        assert_eq!(changed, 1);
        // The far point alone is drawn in its own colour.
        let (img, _) = render_overlay(&view, &points[1..2], &t, &camera(), &style).unwrap();
        assert_eq!(img.get(80, 60), Some(range_colour(10.0, &style)));
    }

    #[test]
    fn size_mismatch_and_bad_scale_are_errors() {
        let grey = vec![0u8; 100 * 100];
        let view = GreyView::new(100, 100, 100, &grey).unwrap();
        let t = Isometry3::identity();
        assert!(matches!(
            render_overlay(&view, &[], &t, &camera(), &OverlayStyle::default()),
            Err(OverlayError::SizeMismatch { .. })
        ));
        let grey = vec![0u8; 160 * 120];
        let view = GreyView::new(160, 120, 160, &grey).unwrap();
        let bad = OverlayStyle {
            range_min_m: 5.0,
            range_max_m: 5.0,
            point_radius_px: 1,
        };
        assert!(matches!(
            render_overlay(&view, &[], &t, &camera(), &bad),
            Err(OverlayError::BadRangeScale { .. })
        ));
    }

    #[test]
    fn png_round_trips_and_replaces_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("o.png");
        let mut img = RgbImage::filled(37, 23, [1, 2, 3]).unwrap();
        for y in 0..23 {
            for x in 0..37 {
                img.put(x, y, [(x * 7) as u8, (y * 11) as u8, ((x + y) * 3) as u8]);
            }
        }
        for _ in 0..2 {
            write_png(&path, &img).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            let back =
                ::camera::still::decode_still(::camera::still::StillFormat::Png, &bytes, true)
                    .unwrap();
            assert_eq!([back.width, back.height], [37, 23]);
            assert_eq!(back.rgb.as_deref(), Some(img.as_bytes()));
        }
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().flatten().collect();
        assert_eq!(names.len(), 1, "no temporary file left behind");
    }

    #[test]
    fn side_by_side_keeps_both_images() {
        let a = RgbImage::filled(3, 2, [9, 9, 9]).unwrap();
        let b = RgbImage::filled(2, 4, [200, 1, 1]).unwrap();
        let c = side_by_side(&a, &b).unwrap();
        assert_eq!(c.size(), [5, 4]);
        assert_eq!(c.get(2, 1), Some([9, 9, 9]));
        assert_eq!(c.get(2, 3), Some([0, 0, 0]));
        assert_eq!(c.get(3, 3), Some([200, 1, 1]));
    }

    #[test]
    fn coverage_bars_show_progress_and_outlines_are_drawn() {
        let axes: Vec<AxisProgress> = [Some(0.05), Some(0.2), None]
            .into_iter()
            .map(|sigma| AxisProgress {
                axis: "a".into(),
                sigma,
                target: 0.1,
                unit: "deg".into(),
            })
            .collect();
        let outline = vec![vec![
            [10.0, 10.0],
            [100.0, 10.0],
            [100.0, 60.0],
            [10.0, 60.0],
        ]];
        let p = render_coverage(
            [400, 400],
            &CoveragePlot {
                board_outlines_px: &outline,
                axes: &axes,
            },
        )
        .unwrap();
        assert_eq!(p.get(50, 10), Some(viridis(1.0)));
        assert_eq!(p.get(50, 30), Some(PANEL_BACKGROUND));
        // Row i of the bars: reached → all green; 0.2 vs 0.1 → a quarter orange; none → empty.
        let row_y = |i: i64| (400 - 10 - 3 * 10 * 3 / 2 - 10 + i * 15 + 1) as u32;
        let count = |y: u32, c: [u8; 3]| (0..400).filter(|&x| p.get(x, y) == Some(c)).count();
        assert_eq!(count(row_y(0), BAR_REACHED), 380);
        assert_eq!(count(row_y(1), BAR_SHORT), 95);
        assert_eq!(count(row_y(2), BAR_EMPTY), 380);
    }
}
