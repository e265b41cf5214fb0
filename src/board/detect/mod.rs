//! Finding the checkerboard in an 8-bit grey image: inner corners with subpixel positions and their
//! board indices [c, r], for whole and partial boards, without a lens model.
//!
//! Pipeline (each stage in its own file):
//! 1. `response`: on a working level (the image, or a 2×/4× box-downsampled copy for large images),
//!    the ChESS X-corner response (Bennett & Lasenby 2014) on a 16-sample ring, non-maximum
//!    suppression, and for each candidate the two edge directions through it (sign changes of the
//!    intensity on a ring). When the working level yields no board, the whole search runs again
//!    at full resolution with smaller rings (radius 3, orientation ring 2.5;
//!    [`DetectorConfig::full_resolution_retry`]): a board 2–4 m away at 1280×800 has squares of
//!    7–16 px, too small for the radius-5 ring on a 2× level, and behind the simulator's 130°
//!    fisheye (f = 422 px) or on a 640×480 sensor squares of 3.5–7 px, too small for a radius-5
//!    ring at any level (the ring reaches the next corners and crosses eight edges, not four).
//! 2. `grid`: grid growing from seeds — a seed is a candidate with neighbours along both of its edge
//!    directions and the diagonal; the grid grows cell by cell, each new corner predicted by
//!    quadratic/linear extrapolation along rows and columns and by the parallelogram rule, so the
//!    prediction follows strong barrel and fisheye distortion.
//! 3. `refine`: subpixel refinement at full resolution by the gradient-orthogonality criterion
//!    (as `cv::cornerSubPix`), with a window sized to the local square size. A window that is not
//!    point-symmetric about its corner (a finger, the board's edge or the image border reaches into
//!    it) is shrunk, or the corner dropped: a biased corner is worse than a missing one.
//! 4. `label`: validation (smoothness of rows and columns, alternating square colours) and labelling:
//!    the rotation and offset of the detected grid on the board, from the colour of the squares
//!    (which fixes the parity of c + r) and the board's outer edge (one more square, then the white
//!    margin). A detection whose labelling is not unique is refused.
//!
//! # Labelling of 180°-symmetric boards
//! A board whose inner-corner counts sum to an even number (e.g. 5 × 7 inner corners, 6 × 8 squares)
//! looks the same turned by 180°, colours included; its labelling is defined only up to that turn. For
//! such boards the detector returns the labelling in which corner (0, 0) is the higher in the image
//! (smaller v; ties: smaller u) of the two candidates, and sets [`Detection::ambiguous_180`]. Boards
//! with an odd sum (the project's 8 × 5, OpenCV's 9 × 6) are labelled uniquely: the square in the
//! (+c, +r) quadrant of corner (c, r) is black when c + r is even (DESIGN.md).

//! # Why not `calib-targets` / `chess-corners`
//! Evaluated (calib-targets 0.16.1 with chess-corners 2.1, default chessboard parameters) on the
//! shared images: it found every OpenCV sample and both ACFR fisheye views in ~8 ms (640×480) and
//! ~90 ms (1920×1208) on the shared 2-core VM, but its grid indices are rebased to the visible
//! bounding box (no board indices for partial boards, no use of square colours or the board edge),
//! it returned spurious extra corners on left12 (55 of 54) and pose10 (37 of 35), and its corners
//! were 0.13–0.34 px RMS from OpenCV's where ours are 0.01–0.07 px (outside the images where OpenCV
//! itself is off). It also pulls in rayon, image with its default codecs, and eight workspace crates.
//! Labelling partial boards correctly is the requirement here, so the detector is our own.

mod grid;
mod label;
mod refine;
mod response;

use crate::board::Board;
use nalgebra::Vector2;

/// A borrowed 8-bit grey image: `height` rows of `width` pixels, rows `stride` bytes apart.
#[derive(Debug, Clone, Copy)]
pub struct GreyView<'a> {
    width: usize,
    height: usize,
    stride: usize,
    data: &'a [u8],
}

/// Smallest image side the detector accepts, pixels.
const MIN_IMAGE_SIDE_PX: usize = 16;

/// Why an image was refused (not: why no board was found — that is `Ok(None)`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DetectError {
    /// The image is smaller than the detector can work on.
    #[error("image {width}x{height} is too small (each side at least {min} px)")]
    TooSmall {
        width: usize,
        height: usize,
        min: usize,
    },
    /// The stride is smaller than the width.
    #[error("stride {stride} is smaller than the width {width}")]
    Stride { stride: usize, width: usize },
    /// The buffer is too short for the given size and stride.
    #[error(
        "image buffer has {len} bytes, {needed} needed for {width}x{height} at stride {stride}"
    )]
    BufferTooShort {
        len: usize,
        needed: usize,
        width: usize,
        height: usize,
        stride: usize,
    },
}

impl<'a> GreyView<'a> {
    /// A view of `data`, checked against the size and stride.
    pub fn new(
        width: usize,
        height: usize,
        stride: usize,
        data: &'a [u8],
    ) -> Result<Self, DetectError> {
        if width < MIN_IMAGE_SIDE_PX || height < MIN_IMAGE_SIDE_PX {
            return Err(DetectError::TooSmall {
                width,
                height,
                min: MIN_IMAGE_SIDE_PX,
            });
        }
        if stride < width {
            return Err(DetectError::Stride { stride, width });
        }
        let needed = stride * (height - 1) + width;
        if data.len() < needed {
            return Err(DetectError::BufferTooShort {
                len: data.len(),
                needed,
                width,
                height,
                stride,
            });
        }
        Ok(GreyView {
            width,
            height,
            stride,
            data,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Row `y` (`width` bytes), or an empty slice past the end.
    pub fn row(&self, y: usize) -> &'a [u8] {
        let start = y * self.stride;
        self.data.get(start..start + self.width).unwrap_or(&[])
    }
}

/// An owned 8-bit grey image, rows packed (stride = width).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GreyImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height` rows of `width` bytes.
    pub data: Vec<u8>,
}

impl GreyImage {
    /// The image as a view.
    pub fn view(&self) -> Result<GreyView<'_>, DetectError> {
        GreyView::new(self.width, self.height, self.width, &self.data)
    }
}

/// Tuning of the detector. The defaults are meant to work on every camera; change them only with
/// evidence.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorConfig {
    /// Images whose larger side exceeds this are searched on a 2× (or 4×) downsampled level; the
    /// corners are always refined at full resolution.
    pub max_working_side_px: usize,
    /// Smallest grey-level contrast between black and white squares accepted.
    pub min_contrast: f64,
    /// Fewest corners a detection must have (a partial board with fewer is not reported).
    pub min_corners: usize,
    /// Most seeds tried before giving up (strongest responses first).
    pub max_seeds: usize,
    /// When the working level finds no board, search again at full resolution with the small
    /// rings: a far board's squares (under ~14 px) are too small for the ChESS ring at a 2× level,
    /// and under 7 px for the standard ring at any level.
    pub full_resolution_retry: bool,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        DetectorConfig {
            max_working_side_px: 1100,
            min_contrast: 20.0,
            min_corners: 6,
            max_seeds: 24,
            full_resolution_retry: true,
        }
    }
}

/// One detected inner corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectedCorner {
    /// Board index [c, r].
    pub index: [usize; 2],
    /// Subpixel position, pixels ((0, 0) = centre of the top-left pixel).
    pub pixel: Vector2<f64>,
    /// ChESS response at the working level (grey levels; larger is a clearer X-junction).
    pub response: f64,
    /// Estimated standard deviation of the position from the refinement's structure tensor and the
    /// image noise, pixels: a relative quality figure, comparable between corners of one image.
    pub sigma_px: f64,
}

/// A board found in an image.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// The visible corners, sorted by (r, c).
    pub corners: Vec<DetectedCorner>,
    /// Whether every inner corner of the board was found.
    pub complete: bool,
    /// The board is 180°-symmetric and the labelling follows the convention in the module docs.
    pub ambiguous_180: bool,
    /// The print's colours are the opposite of DESIGN.md's (white square at the origin); only
    /// whole boards are labelled then, and the turn follows the colours as if they were inverted.
    pub opposite_colours: bool,
    /// Black/white contrast of the board, grey levels.
    pub contrast: f64,
}

/// Time spent in each stage of one [`detect`] call, for `planecal bench board`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Working level: conversion to float, downsampling, smoothing, seconds.
    pub level_s: f64,
    /// ChESS response over the working level, seconds.
    pub response_s: f64,
    /// Non-maximum suppression and edge directions of the candidates, seconds.
    pub candidates_s: f64,
    /// Grid growing, seconds.
    pub grid_s: f64,
    /// Subpixel refinement (with the symmetry check), seconds.
    pub refine_s: f64,
    /// Validation and labelling, seconds.
    pub label_s: f64,
    /// Candidates found.
    pub candidates: usize,
    /// Grids refined and labelled (the first accepted one ends the search).
    pub grids_tried: usize,
    /// Working levels searched: 2 when the full-resolution retry ran.
    pub levels: usize,
}

/// Finds `board` in `image`. `Ok(None)`: no board, or no board whose labelling could be made sure of.
pub fn detect(
    image: &GreyView<'_>,
    board: &Board,
    config: &DetectorConfig,
) -> Result<Option<Detection>, DetectError> {
    detect_timed(image, board, config).map(|(d, _)| d)
}

/// [`detect`], with the time spent in each stage.
pub fn detect_timed(
    image: &GreyView<'_>,
    board: &Board,
    config: &DetectorConfig,
) -> Result<(Option<Detection>, StageTimes), DetectError> {
    detect_explained(image, board, config).map(|o| (o.detection, o.times))
}

/// What one [`detect_explained`] call found, how long it took, and why nothing was found.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectOutcome {
    /// The board, or `None`.
    pub detection: Option<Detection>,
    /// Time spent in each stage.
    pub times: StageTimes,
    /// When `detection` is `None`: why — too few candidates, no grid grown, or for each grid
    /// tried (largest first) the reason it was refused, prefixed with its corner count.
    pub refusals: Vec<String>,
}

/// [`detect`], with the stage times and, when no board is reported, the reasons.
pub fn detect_explained(
    image: &GreyView<'_>,
    board: &Board,
    config: &DetectorConfig,
) -> Result<DetectOutcome, DetectError> {
    let mut refusals = Vec::new();
    let mut times = StageTimes::default();
    let mut clock = std::time::Instant::now();
    let mut lap = |slot: &mut f64| {
        let now = std::time::Instant::now();
        *slot += (now - clock).as_secs_f64();
        clock = now;
    };
    let mut full: Option<refine::FloatImage<'_>> = None;
    // The configured working level with the standard rings first; when it finds nothing, the full
    // resolution with the small rings: a far board's squares (3.5–14 px at 1280×800, under 7 px
    // behind a fisheye or on a 640×480 sensor) give no candidates on a 2× level nor, under 7 px, in
    // the radius-5 ring (`response::Rings`). Squares of 7 px and up are found by the small rings
    // too, so the full-resolution pass needs only them (one pass, not two, on an empty frame).
    let mut level = response::WorkingLevel::new(image, config.max_working_side_px);
    times.levels += 1;
    lap(&mut times.level_s);
    let mut rings = response::STANDARD_RINGS;
    // Whether a grid was refused only because more than one placement fits it.
    let mut not_unique = false;
    loop {
        let resp = response::chess_response(&level, &rings);
        lap(&mut times.response_s);
        let candidates = response::candidates(&level, &resp, config.min_contrast, &rings);
        lap(&mut times.candidates_s);
        times.candidates += candidates.len();
        tracing::debug!(
            candidates = candidates.len(),
            scale = level.scale,
            small_rings = rings == response::SMALL_RINGS,
            "checkerboard candidates"
        );
        let at = if rings == response::SMALL_RINGS {
            format!("at scale {}, small rings", level.scale)
        } else {
            format!("at scale {}", level.scale)
        };
        if candidates.len() < config.min_corners {
            refusals.push(format!(
                "{at}: {} X-corner candidates, fewer than {}",
                candidates.len(),
                config.min_corners
            ));
        } else {
            let full = full.get_or_insert_with(|| refine::FloatImage::from_view(image));
            let grids = grid::grow_grids(
                &candidates,
                rings.min_step_px,
                config.max_seeds,
                config.min_corners,
                board.corner_count(),
            );
            lap(&mut times.grid_s);
            if grids.is_empty() {
                refusals.push(format!(
                    "{at}: no grid of at least {} corners grown from {} candidates",
                    config.min_corners,
                    candidates.len()
                ));
            }
            for g in grids {
                times.grids_tried += 1;
                let scaled = g.scaled(level.scale);
                let refined = refine::refine_grid(full, &scaled);
                lap(&mut times.refine_s);
                let Some(refined) = refined else {
                    refusals.push(format!(
                        "{at}: grid of {} corners: too few corners left after subpixel refinement",
                        scaled.corners.len()
                    ));
                    continue;
                };
                let labelled = label::validate_and_label(full, &refined, board, config);
                lap(&mut times.label_s);
                match labelled {
                    Ok(det) => {
                        return Ok(DetectOutcome {
                            detection: Some(det),
                            times,
                            refusals: Vec::new(),
                        });
                    }
                    Err(reason) => {
                        not_unique |= matches!(reason, label::Refusal::NotUnique { .. });
                        tracing::debug!(%reason, corners = refined.len(), scale = level.scale, "grid refused");
                        refusals.push(format!("{at}: grid of {} corners: {reason}", refined.len()));
                    }
                }
            }
        }
        // At full resolution a grid grown with the standard rings means the squares are big
        // enough for them: the small rings would grow the same grid (and on a cluttered
        // 640×480 photo try a dozen more, 4× the time of the first pass). Unless a grid was a
        // board with more than one placement: the small rings find the corners a finger or thumb
        // reaches within 5 px of, and those often settle it (a board held by both hands at
        // 640×480 with squares of 5–6 px: the corners at the board's ends).
        let grown_at_full = level.scale == 1 && times.grids_tried > 0 && !not_unique;
        if !config.full_resolution_retry || rings == response::SMALL_RINGS || grown_at_full {
            break;
        }
        if level.scale != 1 {
            level = response::WorkingLevel::new(image, usize::MAX);
            times.levels += 1;
            lap(&mut times.level_s);
        }
        rings = response::SMALL_RINGS;
    }
    Ok(DetectOutcome {
        detection: None,
        times,
        refusals,
    })
}
