//! Camera images of the checkerboard with exact corner truth.
//!
//! The board (squares and white margin, `Board::outline`, `Board::square_is_black`) is rendered at a
//! pose `camera_from_board` through any [`Projection`], antialiased by supersampling every pixel whose
//! footprint crosses an edge (squares, outline, clutter, occluders); pixels wholly inside one region
//! take that region's value. The pixel → board-plane map is evaluated exactly (lens unprojection and
//! ray–plane intersection) at every pixel corner of the 8 × 8 blocks a board edge may cross (the
//! other blocks lie wholly inside one region, which their corners establish) and interpolated
//! bilinearly inside a pixel: the
//! map is smooth at the pixel scale, so the interpolation error is far below 1e-3 px even under
//! strong distortion (the supersampling-convergence test checks the effect on corner positions).
//!
//! Then, in this order: uneven illumination (a multiplicative gain field), motion blur (a box kernel
//! along a vector, symmetric about zero), defocus (Gaussian), Gaussian noise, 8-bit quantisation.
//! Every kernel is point-symmetric, so the saddle point of an X-junction stays where the lens puts
//! the corner: the truth is the projection of the corner through the same lens.

use super::Rng;
use crate::board::Board;
use crate::board::detect::GreyImage;
use crate::camera::Projection;
use nalgebra::{Isometry3, Point3, Vector2, Vector3};

/// Largest image side accepted, pixels (a guard against a lens reporting a nonsense size).
const MAX_IMAGE_SIDE_PX: u32 = 16_384;
/// Largest supersampling factor per axis.
const MAX_SUPERSAMPLING: u32 = 64;
/// A pixel whose centre lies within this distance of an image-space edge (clutter, occluder) is
/// supersampled; half the pixel diagonal plus a little.
const MIXED_PIXEL_DISTANCE_PX: f64 = 0.75;
/// Side of the blocks on which the board-plane map is sampled first, pixels.
const BLOCK_PX: usize = 8;
/// A block counts as inside one board region when its corners are inside it by at least this
/// fraction of the block's extent on the plane: the map is smooth, so over a block it departs from
/// the bilinear interpolation of its corners by orders of magnitude less.
const UNIFORM_MARGIN_FRAC: f64 = 0.1;

/// Why an image could not be rendered.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RenderError {
    /// The lens reports an image size that is zero or larger than the renderer accepts.
    #[error("image size {width}x{height} is not renderable (each side 1..={max})")]
    ImageSize { width: u32, height: u32, max: u32 },
    /// The supersampling factor is outside 1..=64.
    #[error("supersampling {0} per axis is outside 1..=64")]
    Supersampling(u32),
    /// A parameter is not finite or out of its range.
    #[error("render parameter `{0}` is not finite or out of range")]
    Parameter(&'static str),
}

/// What is rendered: the board, where it is, and the lens it is seen through.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    /// The board geometry.
    pub board: &'a Board,
    /// The board's pose in the camera frame.
    pub camera_from_board: Isometry3<f64>,
    /// The lens; its `image_size` is the size of the rendered image.
    pub lens: &'a dyn Projection,
}

/// An image-space occluder: a capsule (a segment swept by a disc), uniformly shaded. A hand is a few
/// of them ([`hand`]); a disc is a capsule with `a == b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capsule {
    /// Segment start, pixels.
    pub a: [f64; 2],
    /// Segment end, pixels.
    pub b: [f64; 2],
    /// Radius, pixels.
    pub radius_px: f64,
    /// Grey level, 0..=255 (before illumination).
    pub level: f64,
}

impl Capsule {
    /// Signed distance of a pixel to the capsule's boundary: negative inside.
    pub fn signed_distance(&self, u: f64, v: f64) -> f64 {
        let (ax, ay) = (self.a[0], self.a[1]);
        let (dx, dy) = (self.b[0] - ax, self.b[1] - ay);
        let len2 = dx * dx + dy * dy;
        let t = if len2 > 0.0 {
            (((u - ax) * dx + (v - ay) * dy) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (px, py) = (ax + t * dx - u, ay + t * dy - v);
        (px * px + py * py).sqrt() - self.radius_px
    }
}

/// A hand-like occluder: a palm and five fingers, `size_px` across the palm, pointing along
/// `angle_rad` (0 = fingers towards +u), palm centred at `centre`.
pub fn hand(centre: [f64; 2], size_px: f64, angle_rad: f64, level: f64) -> Vec<Capsule> {
    let (c, s) = (angle_rad.cos(), angle_rad.sin());
    // Local frame: x along the fingers, y across the palm; rotate into the image.
    let at = |x: f64, y: f64| [centre[0] + c * x - s * y, centre[1] + s * x + c * y];
    let r = size_px * 0.5;
    let mut parts = vec![
        Capsule {
            a: at(-0.3 * r, 0.0),
            b: at(0.3 * r, 0.0),
            radius_px: r,
            level,
        },
        // The wrist, leaving the image or the board behind the palm.
        Capsule {
            a: at(-0.5 * r, 0.0),
            b: at(-4.0 * r, 0.0),
            radius_px: 0.7 * r,
            level,
        },
    ];
    let finger_width = 0.18 * r;
    for (k, len) in [1.4, 1.6, 1.5, 1.2].iter().enumerate() {
        let y = (-0.6 + 0.4 * k as f64) * r;
        parts.push(Capsule {
            a: at(0.6 * r, y),
            b: at((0.6 + len) * r, y * 1.1),
            radius_px: finger_width,
            level,
        });
    }
    // Thumb, sideways.
    parts.push(Capsule {
        a: at(0.0, 0.8 * r),
        b: at(0.9 * r, 1.7 * r),
        radius_px: finger_width * 1.2,
        level,
    });
    parts
}

/// A textured, cluttered background rectangle (image space, rotated).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClutterRect {
    /// Centre, pixels.
    pub centre: [f64; 2],
    /// Half extents, pixels.
    pub half_size: [f64; 2],
    /// Rotation, radians.
    pub angle_rad: f64,
    /// Grey level, 0..=255.
    pub level: f64,
}

impl ClutterRect {
    fn prepared(&self) -> PreparedRect {
        let (s, c) = self.angle_rad.sin_cos();
        let e = self.half_size[0].hypot(self.half_size[1]);
        PreparedRect {
            rect: *self,
            cos: c,
            sin: s,
            lo: [self.centre[0] - e, self.centre[1] - e],
            hi: [self.centre[0] + e, self.centre[1] + e],
        }
    }
}

/// A clutter rectangle with its rotation's sine and cosine and its bounding box, computed once.
#[derive(Debug, Clone, Copy)]
struct PreparedRect {
    rect: ClutterRect,
    cos: f64,
    sin: f64,
    lo: [f64; 2],
    hi: [f64; 2],
}

impl PreparedRect {
    fn signed_distance(&self, u: f64, v: f64) -> f64 {
        let (c, s) = (self.cos, self.sin);
        let r = &self.rect;
        let (du, dv) = (u - r.centre[0], v - r.centre[1]);
        let (x, y) = (c * du + s * dv, -s * du + c * dv);
        let qx = x.abs() - r.half_size[0];
        let qy = y.abs() - r.half_size[1];
        let outside = (qx.max(0.0).powi(2) + qy.max(0.0).powi(2)).sqrt();
        outside + qx.max(qy).min(0.0)
    }
}

/// How the scene looks: levels, background, light, blur, noise, occluders.
#[derive(Debug, Clone, PartialEq)]
pub struct Appearance {
    /// Grey level of the black squares, 0..=255.
    pub black_level: f64,
    /// Grey level of the white squares and the margin.
    pub white_level: f64,
    /// Mean grey level of the background.
    pub background_level: f64,
    /// Amplitude of the smooth background texture, grey levels.
    pub background_texture: f64,
    /// Background clutter (drawn over the smooth background, under the board).
    pub clutter: Vec<ClutterRect>,
    /// Illumination gain gradient: gain = 1 + g·((u, v) − centre)/width, per axis.
    pub light_gradient: [f64; 2],
    /// Vignetting: gain falls by this fraction at the image corners (quadratic in radius).
    pub vignetting: f64,
    /// Occluders in front of everything (hands).
    pub occluders: Vec<Capsule>,
    /// Linear motion blur: displacement over the exposure, pixels (kernel symmetric about zero).
    pub motion_blur_px: [f64; 2],
    /// Defocus blur, Gaussian σ in pixels (0: none).
    pub defocus_sigma_px: f64,
    /// Gaussian noise σ, grey levels (0: none).
    pub noise_sigma: f64,
    /// Samples per axis in pixels that cross an edge.
    pub supersampling: u32,
    /// Seed of the background texture and the noise.
    pub seed: u64,
}

impl Default for Appearance {
    /// A clean, evenly lit board on a mid-grey flat background.
    fn default() -> Self {
        Appearance {
            black_level: 30.0,
            white_level: 220.0,
            background_level: 120.0,
            background_texture: 0.0,
            clutter: Vec::new(),
            light_gradient: [0.0, 0.0],
            vignetting: 0.0,
            occluders: Vec::new(),
            motion_blur_px: [0.0, 0.0],
            defocus_sigma_px: 0.0,
            noise_sigma: 0.0,
            supersampling: 16,
            seed: 0,
        }
    }
}

impl Appearance {
    /// Adds `count` random clutter rectangles and a smooth texture of amplitude `texture` to the
    /// background, from `seed`, for an image of `size`.
    pub fn with_random_clutter(
        mut self,
        size: [u32; 2],
        count: usize,
        texture: f64,
        seed: u64,
    ) -> Self {
        let mut rng = Rng::new(seed);
        let (w, h) = (f64::from(size[0]), f64::from(size[1]));
        for _ in 0..count {
            self.clutter.push(ClutterRect {
                centre: [rng.range(0.0, w), rng.range(0.0, h)],
                half_size: [rng.range(5.0, w * 0.12), rng.range(5.0, h * 0.12)],
                angle_rad: rng.range(0.0, std::f64::consts::PI),
                level: rng.range(20.0, 235.0),
            });
        }
        self.background_texture = texture;
        self
    }
}

/// The truth for one inner corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrueCorner {
    /// Board index [c, r].
    pub index: [usize; 2],
    /// Its pixel through the lens (`None` behind the camera or outside the lens's domain).
    pub pixel: Option<Vector2<f64>>,
    /// In the image, in front of the camera and not covered by an occluder.
    pub visible: bool,
    /// Distance from the pixel to the nearest occluder boundary or image border, pixels (negative
    /// when hidden): how much clean neighbourhood the corner has.
    pub clearance_px: f64,
}

/// A rendered image and the truth about it.
#[derive(Debug, Clone)]
pub struct Rendered {
    /// The 8-bit grey image.
    pub image: GreyImage,
    /// Every inner corner, row-major over (r, c): index r·columns + c.
    pub corners: Vec<TrueCorner>,
}

/// What a pixel-corner sample of the board plane is: board coordinates, or not on the plane.
#[derive(Clone, Copy)]
struct PlaneSample {
    x: f64,
    y: f64,
    ok: bool,
}

/// Renders `scene` as `look` describes.
pub fn render(scene: &Scene<'_>, look: &Appearance) -> Result<Rendered, RenderError> {
    let [w, h] = scene.lens.image_size();
    if w == 0 || h == 0 || w > MAX_IMAGE_SIDE_PX || h > MAX_IMAGE_SIDE_PX {
        return Err(RenderError::ImageSize {
            width: w,
            height: h,
            max: MAX_IMAGE_SIDE_PX,
        });
    }
    if look.supersampling == 0 || look.supersampling > MAX_SUPERSAMPLING {
        return Err(RenderError::Supersampling(look.supersampling));
    }
    let finite = [
        ("black_level", look.black_level),
        ("white_level", look.white_level),
        ("background_level", look.background_level),
        ("background_texture", look.background_texture),
        ("vignetting", look.vignetting),
        ("defocus_sigma_px", look.defocus_sigma_px),
        ("noise_sigma", look.noise_sigma),
    ];
    for (name, v) in finite {
        if !v.is_finite() || v < 0.0 {
            return Err(RenderError::Parameter(name));
        }
    }
    if !look
        .motion_blur_px
        .iter()
        .chain(look.light_gradient.iter())
        .all(|v| v.is_finite())
    {
        return Err(RenderError::Parameter("motion_blur_px / light_gradient"));
    }
    let (w, h) = (w as usize, h as usize);
    let shader = Shader::new(scene.board, look, w, h);
    let mut img = vec![0.0f64; w * h];
    // The plane map is first evaluated at the corners of BLOCK_PX-pixel blocks; a block whose
    // corners all fall well inside one convex board region (a square, a strip of the margin, one
    // side outside the outline) or all miss the plane lies wholly in that region, and its pixels
    // need no exact map. Only the other blocks — those an edge of the board crosses — get the exact
    // map at every pixel corner. The result is the same image, with the map evaluated on a small
    // fraction of the pixel corners.
    let coarse_u: Vec<usize> = (0..w.div_ceil(BLOCK_PX))
        .map(|k| k * BLOCK_PX)
        .chain(std::iter::once(w))
        .collect();
    let coarse_v: Vec<usize> = (0..h.div_ceil(BLOCK_PX))
        .map(|k| k * BLOCK_PX)
        .chain(std::iter::once(h))
        .collect();
    let cw = coarse_u.len();
    let coarse: Vec<PlaneSample> = coarse_v
        .iter()
        .flat_map(|&v| coarse_u.iter().map(move |&u| (u, v)))
        .map(|(u, v)| plane_sample(scene, u as f64 - 0.5, v as f64 - 0.5))
        .collect();
    let mut lattice: Vec<PlaneSample> = Vec::with_capacity((BLOCK_PX + 1) * (BLOCK_PX + 1));
    for (bj, vv) in coarse_v.windows(2).enumerate() {
        let &[v0, v1] = vv else { continue };
        for (bi, uu) in coarse_u.windows(2).enumerate() {
            let &[u0, u1] = uu else { continue };
            let at = |i: usize, j: usize| coarse.get(j * cw + i).copied().unwrap_or(NO_PLANE);
            let block = [
                at(bi, bj),
                at(bi + 1, bj),
                at(bi, bj + 1),
                at(bi + 1, bj + 1),
            ];
            let uniform = shader.uniform_block(&block);
            let bw = u1 - u0;
            if uniform.is_none() {
                lattice.clear();
                for v in v0..=v1 {
                    for u in u0..=u1 {
                        lattice.push(plane_sample(scene, u as f64 - 0.5, v as f64 - 0.5));
                    }
                }
            }
            let (bwf, bhf) = ((u1 - u0) as f64, (v1 - v0) as f64);
            // The value of a uniform block's pixels that nothing in image space touches.
            let block_value = uniform.map(|r| match r {
                Some(Region::Square(i, j)) => Some(if Board::square_is_black(i, j) {
                    look.black_level
                } else {
                    look.white_level
                }),
                Some(Region::Margin) => Some(look.white_level),
                Some(Region::Off) | None => None,
            });
            for v in v0..v1 {
                for u in u0..u1 {
                    let pix = v * w + u;
                    let near = shader.near.get(pix).copied().unwrap_or(true);
                    let value = match block_value {
                        Some(board) if near => shade_uniform_mixed(&shader, look, pix, u, v, board),
                        Some(board) => {
                            let occ = shader.occluder.get(pix).copied().unwrap_or(f64::NAN);
                            if !occ.is_nan() {
                                occ
                            } else {
                                board.unwrap_or_else(|| {
                                    shader.background.get(pix).copied().unwrap_or(0.0)
                                })
                            }
                        }
                        _ => {
                            let q = match uniform {
                                // Pixel corners by interpolation in the block: they stay in the
                                // block's region, which is all that is read from them.
                                Some(_) => {
                                    let f = |du: usize, dv: usize| {
                                        let (fx, fy) = (
                                            (u + du - u0) as f64 / bwf,
                                            (v + dv - v0) as f64 / bhf,
                                        );
                                        let (x, y) = bilinear(&block, fx, fy);
                                        PlaneSample {
                                            x,
                                            y,
                                            ok: block[0].ok,
                                        }
                                    };
                                    [f(0, 0), f(1, 0), f(0, 1), f(1, 1)]
                                }
                                None => {
                                    let l = |du: usize, dv: usize| {
                                        lattice
                                            .get((v + dv - v0) * (bw + 1) + (u + du - u0))
                                            .copied()
                                            .unwrap_or(NO_PLANE)
                                    };
                                    [l(0, 0), l(1, 0), l(0, 1), l(1, 1)]
                                }
                            };
                            shade_pixel(&shader, scene, look, pix, u, v, &q, uniform.is_some())
                        }
                    };
                    if let Some(px) = img.get_mut(pix) {
                        *px = value * shader.gain(u as f64, v as f64);
                    }
                }
            }
        }
    }
    if look.motion_blur_px != [0.0, 0.0] {
        img = motion_blur(&img, w, h, look.motion_blur_px);
    }
    if look.defocus_sigma_px > 0.0 {
        img = gaussian_blur(&img, w, h, look.defocus_sigma_px);
    }
    let mut rng = Rng::new(
        look.seed
            .wrapping_mul(0x2545_F491_4F6C_DD1D)
            .wrapping_add(1),
    );
    if look.noise_sigma > 0.0 {
        // Box–Muller, both normals of each pair used.
        for pair in img.chunks_mut(2) {
            let u1 = rng.uniform().max(1e-300);
            let u2 = rng.uniform();
            let r = look.noise_sigma * (-2.0 * u1.ln()).sqrt();
            let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
            for (x, n) in pair.iter_mut().zip([r * c, r * s]) {
                *x += n;
            }
        }
    }
    // Round half away from zero, as `f64::round` (the values are clamped at 0 first).
    let data: Vec<u8> = img
        .iter()
        .map(|&x| (x.clamp(0.0, 255.0) + 0.5).floor().min(255.0) as u8)
        .collect();
    let image = GreyImage {
        width: w,
        height: h,
        data,
    };
    let corners = true_corners(scene, look, w, h);
    Ok(Rendered { image, corners })
}

/// The value of pixel (u, v) (before illumination) from the board-plane points at its four corners.
/// `uniform`: the pixel lies in a block known to be inside one board region.
#[allow(clippy::too_many_arguments)] // one pixel's whole context; a struct would only rename it
fn shade_pixel(
    shader: &Shader<'_>,
    scene: &Scene<'_>,
    look: &Appearance,
    pix: usize,
    u: usize,
    v: usize,
    q: &[PlaneSample; 4],
    uniform: bool,
) -> f64 {
    let (uc, vc) = (u as f64, v as f64);
    let all_on = q.iter().all(|p| p.ok);
    let none_on = q.iter().all(|p| !p.ok);
    let near = shader.near.get(pix).copied().unwrap_or(true);
    // A pixel whose four corners all miss the plane (board behind the camera, sky) is
    // background; one with some on and some off straddles the horizon.
    let mixed = (!all_on && !none_on) || (all_on && !uniform && !same_region(shader, q)) || near;
    if !mixed && none_on {
        return shader.shade_centre(pix, None);
    }
    if !mixed {
        // All four pixel corners in one region: the value at the centre is the pixel's.
        let (x, y) = (
            0.25 * (q[0].x + q[1].x + q[2].x + q[3].x),
            0.25 * (q[0].y + q[1].y + q[2].y + q[3].y),
        );
        return shader.shade_centre(pix, Some((x, y)));
    }
    let s = look.supersampling as usize;
    let inv_s = 1.0 / s as f64;
    // Only the image-space shapes whose box reaches this pixel can cover one of its samples.
    let (occ, clut) = shader.shapes_near(uc, vc);
    let mut acc = 0.0;
    for sj in 0..s {
        let fy = (sj as f64 + 0.5) * inv_s;
        for si in 0..s {
            let fx = (si as f64 + 0.5) * inv_s;
            let plane = if all_on {
                Some(bilinear(q, fx, fy))
            } else if none_on {
                None
            } else {
                // Near the horizon or the lens's domain edge: the sample's own ray.
                sample_plane(scene, uc - 0.5 + fx, vc - 0.5 + fy)
            };
            acc += shader.shade(pix, uc - 0.5 + fx, vc - 0.5 + fy, plane, &occ, &clut);
        }
    }
    acc * inv_s * inv_s
}

/// The value of a pixel that an image-space edge (clutter, occluder) passes near, inside a block
/// wholly in one board region of value `board` (`None`: off the board): only the image-space
/// shapes vary over its samples. Clutter lies under the board, so on the board only occluders do.
fn shade_uniform_mixed(
    shader: &Shader<'_>,
    look: &Appearance,
    pix: usize,
    u: usize,
    v: usize,
    board: Option<f64>,
) -> f64 {
    let (uc, vc) = (u as f64, v as f64);
    let (occ, clut) = shader.shapes_near(uc, vc);
    if let Some(b) = board
        && occ.is_empty()
    {
        return b;
    }
    let s = look.supersampling as usize;
    let inv_s = 1.0 / s as f64;
    let mut acc = 0.0;
    for sj in 0..s {
        let y = vc - 0.5 + (sj as f64 + 0.5) * inv_s;
        for si in 0..s {
            let x = uc - 0.5 + (si as f64 + 0.5) * inv_s;
            acc += shader.shade_image_space(pix, x, y, board, &occ, &clut);
        }
    }
    acc * inv_s * inv_s
}

fn true_corners(scene: &Scene<'_>, look: &Appearance, w: usize, h: usize) -> Vec<TrueCorner> {
    let [nc, nr] = scene.board.inner_corners;
    let mut out = Vec::with_capacity(nc * nr);
    for r in 0..nr {
        for c in 0..nc {
            let p_in_camera = scene.camera_from_board * scene.board.corner(c, r);
            let pixel = scene.lens.project(&p_in_camera.coords);
            let (visible, clearance_px) = match pixel {
                Some(px) => {
                    let border =
                        px.x.min(px.y)
                            .min((w - 1) as f64 - px.x)
                            .min((h - 1) as f64 - px.y);
                    let occ = look
                        .occluders
                        .iter()
                        .map(|o| o.signed_distance(px.x, px.y))
                        .fold(f64::INFINITY, f64::min);
                    let clearance = border.min(occ);
                    (clearance > 0.0, clearance)
                }
                None => (false, f64::NEG_INFINITY),
            };
            out.push(TrueCorner {
                index: [c, r],
                pixel,
                visible,
                clearance_px,
            });
        }
    }
    out
}

const NO_PLANE: PlaneSample = PlaneSample {
    x: 0.0,
    y: 0.0,
    ok: false,
};

fn plane_sample(scene: &Scene<'_>, u: f64, v: f64) -> PlaneSample {
    match sample_plane(scene, u, v) {
        Some((x, y)) => PlaneSample { x, y, ok: true },
        None => NO_PLANE,
    }
}

/// The board-plane point seen at pixel (u, v), if the ray meets the plane in front of the camera.
fn sample_plane(scene: &Scene<'_>, u: f64, v: f64) -> Option<(f64, f64)> {
    let ray = scene.lens.unproject(&Vector2::new(u, v)).ok()?;
    let t = scene.camera_from_board.translation.vector;
    let n = scene.camera_from_board.rotation * Vector3::z();
    let denom = n.dot(&ray);
    if denom.abs() < 1e-12 {
        return None;
    }
    let lambda = n.dot(&t) / denom;
    if lambda.is_nan() || lambda <= 0.0 || !lambda.is_finite() {
        return None;
    }
    let p_in_board = scene
        .camera_from_board
        .inverse_transform_point(&Point3::from(ray * lambda));
    Some((p_in_board.x, p_in_board.y))
}

fn bilinear(q: &[PlaneSample; 4], fx: f64, fy: f64) -> (f64, f64) {
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let x = lerp(lerp(q[0].x, q[1].x, fx), lerp(q[2].x, q[3].x, fx), fy);
    let y = lerp(lerp(q[0].y, q[1].y, fx), lerp(q[2].y, q[3].y, fx), fy);
    (x, y)
}

/// Which board region a plane point is in: a square (i, j) of the checkerboard grid, the margin, or
/// off the board.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Region {
    Square(i64, i64),
    Margin,
    Off,
}

fn same_region(shader: &Shader<'_>, q: &[PlaneSample; 4]) -> bool {
    let r0 = shader.region(q[0].x, q[0].y);
    q.iter().skip(1).all(|p| shader.region(p.x, p.y) == r0)
}

struct Shader<'a> {
    board: &'a Board,
    look: &'a Appearance,
    outline: [f64; 4],
    w: f64,
    h: f64,
    /// Per pixel: the smooth background texture at the pixel centre.
    texture: Vec<f64>,
    /// Per pixel: the background (clutter included) at the pixel centre.
    background: Vec<f64>,
    /// Per pixel: the occluder's level at the pixel centre, NaN where none.
    occluder: Vec<f64>,
    /// Per pixel: an image-space edge (clutter, occluder) passes within the pixel.
    near: Vec<bool>,
    /// The clutter, prepared for many distance queries.
    clutter: Vec<PreparedRect>,
    /// Bounding boxes of the occluders, pixels.
    occluder_boxes: Vec<([f64; 2], [f64; 2])>,
}

/// Pixels of the bounding box of a shape of centre-ish extent, clamped to the image.
fn bbox(lo: [f64; 2], hi: [f64; 2], w: usize, h: usize) -> (usize, usize, usize, usize) {
    let x0 = (lo[0] - 2.0).floor().clamp(0.0, w as f64) as usize;
    let y0 = (lo[1] - 2.0).floor().clamp(0.0, h as f64) as usize;
    let x1 = (hi[0] + 2.0).ceil().clamp(0.0, w as f64) as usize;
    let y1 = (hi[1] + 2.0).ceil().clamp(0.0, h as f64) as usize;
    (x0, y0, x1, y1)
}

impl<'a> Shader<'a> {
    fn new(board: &'a Board, look: &'a Appearance, w: usize, h: usize) -> Self {
        let mut rng = Rng::new(look.seed ^ 0x5151_5151);
        // Texture: a sum of plane waves, separable as sin(a·u + b·v + φ) =
        // sin(a·u)·cos(b·v + φ) + cos(a·u)·sin(b·v + φ).
        let waves: Vec<(f64, f64, f64)> = (0..6)
            .map(|_| {
                let f = rng.range(0.005, 0.05);
                let a = rng.range(0.0, std::f64::consts::TAU);
                (
                    f * a.cos(),
                    f * a.sin(),
                    rng.range(0.0, std::f64::consts::TAU),
                )
            })
            .collect();
        let mut texture = vec![0.0; w * h];
        let amp = look.background_texture / waves.len().max(1) as f64;
        for &(fu, fv, ph) in &waves {
            let cols: Vec<(f64, f64)> = (0..w).map(|u| (fu * u as f64).sin_cos()).collect();
            for v in 0..h {
                let (sv, cv) = (fv * v as f64 + ph).sin_cos();
                let row = texture.get_mut(v * w..(v + 1) * w).unwrap_or(&mut []);
                for (t, &(su, cu)) in row.iter_mut().zip(&cols) {
                    *t += amp * (su * cv + cu * sv);
                }
            }
        }
        let mut background: Vec<f64> = texture.iter().map(|t| look.background_level + t).collect();
        let mut occluder = vec![f64::NAN; w * h];
        let mut near = vec![false; w * h];
        let clutter: Vec<PreparedRect> = look.clutter.iter().map(ClutterRect::prepared).collect();
        for c in &clutter {
            let (x0, y0, x1, y1) = bbox(c.lo, c.hi, w, h);
            for v in y0..y1 {
                for u in x0..x1 {
                    let d = c.signed_distance(u as f64, v as f64);
                    let i = v * w + u;
                    if d < 0.0
                        && let Some(b) = background.get_mut(i)
                    {
                        *b = c.rect.level;
                    }
                    if d.abs() < MIXED_PIXEL_DISTANCE_PX
                        && let Some(n) = near.get_mut(i)
                    {
                        *n = true;
                    }
                }
            }
        }
        // Occluders in reverse so that the first one listed wins, as in `shade`.
        for o in look.occluders.iter().rev() {
            let (x0, y0, x1, y1) = bbox(
                [
                    o.a[0].min(o.b[0]) - o.radius_px,
                    o.a[1].min(o.b[1]) - o.radius_px,
                ],
                [
                    o.a[0].max(o.b[0]) + o.radius_px,
                    o.a[1].max(o.b[1]) + o.radius_px,
                ],
                w,
                h,
            );
            for v in y0..y1 {
                for u in x0..x1 {
                    let d = o.signed_distance(u as f64, v as f64);
                    let i = v * w + u;
                    if d < 0.0
                        && let Some(b) = occluder.get_mut(i)
                    {
                        *b = o.level;
                    }
                    if d.abs() < MIXED_PIXEL_DISTANCE_PX
                        && let Some(n) = near.get_mut(i)
                    {
                        *n = true;
                    }
                }
            }
        }
        let occluder_boxes = look
            .occluders
            .iter()
            .map(|o| {
                (
                    [
                        o.a[0].min(o.b[0]) - o.radius_px,
                        o.a[1].min(o.b[1]) - o.radius_px,
                    ],
                    [
                        o.a[0].max(o.b[0]) + o.radius_px,
                        o.a[1].max(o.b[1]) + o.radius_px,
                    ],
                )
            })
            .collect();
        Shader {
            board,
            look,
            outline: board.outline(),
            w: w as f64,
            h: h as f64,
            texture,
            background,
            occluder,
            near,
            clutter,
            occluder_boxes,
        }
    }

    /// Indices of the occluders and the clutter whose bounding boxes reach pixel (u, v) (its samples
    /// lie within half a pixel of it).
    fn shapes_near(&self, u: f64, v: f64) -> (Vec<usize>, Vec<usize>) {
        let reaches = |lo: [f64; 2], hi: [f64; 2]| {
            u + 1.0 >= lo[0] && u - 1.0 <= hi[0] && v + 1.0 >= lo[1] && v - 1.0 <= hi[1]
        };
        let occ = self
            .occluder_boxes
            .iter()
            .enumerate()
            .filter(|(_, b)| reaches(b.0, b.1))
            .map(|(k, _)| k)
            .collect();
        let clut = self
            .clutter
            .iter()
            .enumerate()
            .filter(|(_, c)| reaches(c.lo, c.hi))
            .map(|(k, _)| k)
            .collect();
        (occ, clut)
    }

    /// What a block whose corners map to the plane points `q` is wholly inside of: `Some(None)`
    /// for no plane at all (every corner's ray misses it: the board is finite, so it cannot lie
    /// between them), `Some(Some(region))` for one convex board region with margin, `None` when
    /// the block may straddle an edge.
    fn uniform_block(&self, q: &[PlaneSample; 4]) -> Option<Option<Region>> {
        if q.iter().all(|p| !p.ok) {
            return Some(None);
        }
        if !q.iter().all(|p| p.ok) {
            return None;
        }
        let mut extent: f64 = 0.0;
        for (k, a) in q.iter().enumerate() {
            for b in q.iter().skip(k + 1) {
                extent = extent.max((a.x - b.x).hypot(a.y - b.y));
            }
        }
        let m = UNIFORM_MARGIN_FRAC * extent;
        let inside = |x0: f64, y0: f64, x1: f64, y1: f64| {
            q.iter()
                .all(|p| p.x >= x0 + m && p.x < x1 - m && p.y >= y0 + m && p.y < y1 - m)
        };
        let inf = f64::INFINITY;
        let [ox0, oy0, ox1, oy1] = self.outline;
        // Off the board: all beyond one side of the outline.
        if inside(-inf, -inf, ox0, inf)
            || inside(ox1, -inf, inf, inf)
            || inside(-inf, -inf, inf, oy0)
            || inside(-inf, oy1, inf, inf)
        {
            return Some(Some(Region::Off));
        }
        let s = self.board.square_m;
        let [nc, nr] = self.board.inner_corners;
        let (sx1, sy1) = (nc as f64 * s, nr as f64 * s);
        // One square (clipped to the outline, as `region` clips it).
        let r0 = self.region(q[0].x, q[0].y);
        if let Region::Square(i, j) = r0 {
            let (x0, y0) = (-s + i as f64 * s, -s + j as f64 * s);
            if inside(
                x0.max(ox0),
                y0.max(oy0),
                (x0 + s).min(ox1),
                (y0 + s).min(oy1),
            ) {
                return Some(Some(r0));
            }
            return None;
        }
        // One of the four strips of the margin.
        if inside(ox0, oy0, -s, oy1)
            || inside(sx1, oy0, ox1, oy1)
            || inside(ox0, oy0, ox1, -s)
            || inside(ox0, sy1, ox1, oy1)
        {
            return Some(Some(Region::Margin));
        }
        None
    }

    fn region(&self, x: f64, y: f64) -> Region {
        let [x0, y0, x1, y1] = self.outline;
        if x < x0 || x >= x1 || y < y0 || y >= y1 {
            return Region::Off;
        }
        let s = self.board.square_m;
        let [nc, nr] = self.board.inner_corners;
        // Squares span [-s, nc·s] × [-s, nr·s]: indices 0..=nc, 0..=nr.
        let i = ((x + s) / s).floor() as i64;
        let j = ((y + s) / s).floor() as i64;
        if i < 0 || j < 0 || i > nc as i64 || j > nr as i64 {
            Region::Margin
        } else {
            Region::Square(i, j)
        }
    }

    fn board_value(&self, plane: Option<(f64, f64)>) -> Option<f64> {
        match plane.map_or(Region::Off, |(x, y)| self.region(x, y)) {
            Region::Square(i, j) => Some(if Board::square_is_black(i, j) {
                self.look.black_level
            } else {
                self.look.white_level
            }),
            Region::Margin => Some(self.look.white_level),
            Region::Off => None,
        }
    }

    /// The value of pixel `pix` when it lies wholly inside one region.
    fn shade_centre(&self, pix: usize, plane: Option<(f64, f64)>) -> f64 {
        let occ = self.occluder.get(pix).copied().unwrap_or(f64::NAN);
        if !occ.is_nan() {
            return occ;
        }
        self.board_value(plane)
            .unwrap_or_else(|| self.background.get(pix).copied().unwrap_or(0.0))
    }

    /// The value at sample (u, v) of pixel `pix` (exact occluder and clutter edges; the smooth
    /// texture from the pixel centre).
    /// `occ` and `clut`: the indices of the occluders and clutter that may cover the sample.
    fn shade(
        &self,
        pix: usize,
        u: f64,
        v: f64,
        plane: Option<(f64, f64)>,
        occ: &[usize],
        clut: &[usize],
    ) -> f64 {
        if let Some(o) = occ
            .iter()
            .filter_map(|&k| self.look.occluders.get(k))
            .find(|o| o.signed_distance(u, v) < 0.0)
        {
            return o.level;
        }
        self.shade_image_space(pix, u, v, self.board_value(plane), occ, clut)
    }

    /// The value at sample (u, v) of pixel `pix` given the board's value there (`None`: no board).
    fn shade_image_space(
        &self,
        pix: usize,
        u: f64,
        v: f64,
        board: Option<f64>,
        occ: &[usize],
        clut: &[usize],
    ) -> f64 {
        if let Some(o) = occ
            .iter()
            .filter_map(|&k| self.look.occluders.get(k))
            .find(|o| o.signed_distance(u, v) < 0.0)
        {
            return o.level;
        }
        if let Some(b) = board {
            return b;
        }
        if let Some(c) = clut
            .iter()
            .rev()
            .filter_map(|&k| self.clutter.get(k))
            .find(|c| c.signed_distance(u, v) < 0.0)
        {
            return c.rect.level;
        }
        self.look.background_level + self.texture.get(pix).copied().unwrap_or(0.0)
    }

    fn gain(&self, u: f64, v: f64) -> f64 {
        let (du, dv) = ((u - 0.5 * self.w) / self.w, (v - 0.5 * self.h) / self.w);
        let r2 = (du * du + dv * dv) / (0.25 + 0.25 * (self.h / self.w).powi(2));
        (1.0 + self.look.light_gradient[0] * du + self.look.light_gradient[1] * dv)
            * (1.0 - self.look.vignetting * r2)
    }
}

/// Box blur along `d` (total displacement), symmetric about zero: the mean of samples at
/// `t·d` for t uniform in [−½, ½], bilinear.
fn motion_blur(img: &[f64], w: usize, h: usize, d: [f64; 2]) -> Vec<f64> {
    let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
    let n = (len * 2.0).ceil().max(1.0) as usize * 2 + 1;
    let mut out = vec![0.0; w * h];
    let clamp = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
    let norm = 1.0 / n as f64;
    for k in 0..n {
        let t = k as f64 / (n - 1) as f64 - 0.5;
        let (ou, ov) = (t * d[0], t * d[1]);
        // One offset shifts the whole image by the same amount: the bilinear weights are shared,
        // and clamping the sample indices is the same as clamping the sample position.
        let (fu, fv) = (ou.floor(), ov.floor());
        let (ax, ay) = (ou - fu, ov - fv);
        let (iu, iv) = (fu as isize, fv as isize);
        let cols: Vec<(usize, usize)> = (0..w as isize)
            .map(|u| (clamp(u + iu, w), clamp(u + iu + 1, w)))
            .collect();
        let (w00, w10, w01, w11) = (
            (1.0 - ax) * (1.0 - ay) * norm,
            ax * (1.0 - ay) * norm,
            (1.0 - ax) * ay * norm,
            ax * ay * norm,
        );
        for (v, dst) in out.chunks_exact_mut(w).enumerate() {
            let (y0, y1) = (clamp(v as isize + iv, h), clamp(v as isize + iv + 1, h));
            let (Some(r0), Some(r1)) =
                (img.get(y0 * w..(y0 + 1) * w), img.get(y1 * w..(y1 + 1) * w))
            else {
                continue;
            };
            for (o, &(x0, x1)) in dst.iter_mut().zip(&cols) {
                let (a, b, c, e) = (
                    r0.get(x0).copied().unwrap_or(0.0),
                    r0.get(x1).copied().unwrap_or(0.0),
                    r1.get(x0).copied().unwrap_or(0.0),
                    r1.get(x1).copied().unwrap_or(0.0),
                );
                *o += w00 * a + w10 * b + w01 * c + w11 * e;
            }
        }
    }
    out
}

/// Separable Gaussian blur with clamped borders.
pub(crate) fn gaussian_blur(img: &[f64], w: usize, h: usize, sigma: f64) -> Vec<f64> {
    let radius = (3.0 * sigma).ceil() as usize;
    let kernel: Vec<f64> = (0..=2 * radius)
        .map(|k| {
            let d = k as f64 - radius as f64;
            (-(d * d) / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let norm: f64 = kernel.iter().sum();
    let kernel: Vec<f64> = kernel.iter().map(|k| k / norm).collect();
    // Rows: each row padded by its edge values, then a plain convolution over slices.
    let mut tmp = vec![0.0; w * h];
    let mut padded = vec![0.0; w + 2 * radius];
    for (src, dst) in img.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        let (first, last) = (
            src.first().copied().unwrap_or(0.0),
            src.last().copied().unwrap_or(0.0),
        );
        for (k, p) in padded.iter_mut().enumerate() {
            *p = if k < radius {
                first
            } else if k >= radius + w {
                last
            } else {
                src.get(k - radius).copied().unwrap_or(0.0)
            };
        }
        for (k, &kv) in kernel.iter().enumerate() {
            for (d, &p) in dst.iter_mut().zip(padded.get(k..).unwrap_or(&[])) {
                *d += kv * p;
            }
        }
    }
    // Columns: each output row accumulates whole (clamped) source rows.
    let mut out = vec![0.0; w * h];
    for (v, dst) in out.chunks_exact_mut(w).enumerate() {
        for (k, &kv) in kernel.iter().enumerate() {
            let vv = (v + k).saturating_sub(radius).min(h - 1);
            let Some(src) = tmp.get(vv * w..(vv + 1) * w) else {
                continue;
            };
            for (d, &t) in dst.iter_mut().zip(src) {
                *d += kv * t;
            }
        }
    }
    out
}
