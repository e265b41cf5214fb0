//! `planecal inspect board`: find the checkerboard in one image and print corners, indices and pose
//! as JSON.

use crate::board::Board;
use crate::board::detect::{self, DetectorConfig, GreyImage};
use anyhow::Context;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `planecal inspect board`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The image (PNG, JPEG or binary PGM; colour is converted to grey).
    pub image: PathBuf,
    /// Camera intrinsics (ROS camera_info YAML or OpenCV FileStorage YAML).
    #[arg(long)]
    pub camera: PathBuf,
    /// Board definition (board.toml).
    #[arg(long)]
    pub board: PathBuf,
}

/// Decodes an image file into 8-bit grey with the camera driver's still-image decoder (the one
/// decoder in the product: PNG, JPEG, binary PGM; colour reduced with BT.601 luma, as OpenCV's
/// `IMREAD_GRAYSCALE`). The format comes from the file's magic bytes, else its extension.
pub fn load_grey(path: &Path) -> anyhow::Result<GreyImage> {
    use camera::still::{StillFormat, decode_still};
    let bytes = std::fs::read(path).with_context(|| format!("reading image {}", path.display()))?;
    let format = if bytes.starts_with(b"\x89PNG") {
        Some(StillFormat::Png)
    } else if bytes.starts_with(&[0xFF, 0xD8]) {
        Some(StillFormat::Jpeg)
    } else if bytes.starts_with(b"P5") {
        Some(StillFormat::Pgm)
    } else {
        path.extension()
            .and_then(|e| e.to_str())
            .and_then(StillFormat::from_extension)
    };
    let format = format.with_context(|| {
        format!(
            "image {}: not a PNG, JPEG or binary PGM (by content or extension)",
            path.display()
        )
    })?;
    let img = decode_still(format, &bytes, false)
        .with_context(|| format!("decoding image {}", path.display()))?;
    Ok(GreyImage {
        width: img.width as usize,
        height: img.height as usize,
        data: img.grey,
    })
}

/// The JSON printed by `inspect board`.
#[derive(Debug, serde::Serialize)]
pub struct InspectOutput {
    /// Whether the board was found.
    pub found: bool,
    /// Corner pixels [[x, y], …], (0, 0) = centre of the top-left pixel.
    pub corners: Vec<[f64; 2]>,
    /// Board indices [[c, r], …], same order as `corners`.
    pub indices: Vec<[usize; 2]>,
    /// Board pose, 4×4 row-major, when found.
    pub camera_from_board: Option<[[f64; 4]; 4]>,
    /// RMS reprojection error of the pose fit, pixels.
    pub reprojection_rms_px: Option<f64>,
    /// Whether every inner corner was found.
    pub complete: bool,
    /// The board is 180°-symmetric; the labelling follows the documented convention.
    pub ambiguous_180: bool,
    /// Detection time (decoding excluded), milliseconds.
    pub time_ms: f64,
    /// When not found: why, one entry per stage or grid that refused (empty when found).
    pub refusals: Vec<String>,
}

/// Runs the subcommand.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let board = Board::from_file(&args.board)?;
    let lens = load_camera(&args.camera)?;
    let img = load_grey(&args.image)?;
    let view = img
        .view()
        .with_context(|| format!("image {}", args.image.display()))?;
    let t0 = Instant::now();
    let outcome = detect::detect_explained(&view, &board, &DetectorConfig::default())
        .with_context(|| format!("image {}", args.image.display()))?;
    let det = outcome.detection;
    let time_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut out = InspectOutput {
        found: false,
        corners: Vec::new(),
        indices: Vec::new(),
        camera_from_board: None,
        reprojection_rms_px: None,
        complete: false,
        ambiguous_180: false,
        time_ms,
        refusals: outcome.refusals,
    };
    if let Some(d) = det {
        match fit_detection(lens.as_ref(), &board, &d) {
            Ok(pose) => {
                out.found = true;
                out.corners = d.corners.iter().map(|c| [c.pixel.x, c.pixel.y]).collect();
                out.indices = d.corners.iter().map(|c| c.index).collect();
                out.camera_from_board =
                    Some(crate::geometry::isometry_to_rows(&pose.camera_from_board));
                out.reprojection_rms_px = Some(pose.reprojection_rms_px);
                out.complete = d.complete;
                out.ambiguous_180 = d.ambiguous_180;
            }
            Err(reason) => {
                let reason = format!("{reason:#}");
                tracing::info!(%reason, "detection refused by the pose fit");
                out.refusals.push(format!("pose fit: {reason}"));
            }
        }
    }
    let text = serde_json::to_string(&out).context("encoding the result as JSON")?;
    use std::io::Write;
    writeln!(std::io::stdout(), "{text}").context("writing to stdout")?;
    Ok(())
}

/// Reads camera intrinsics.
pub fn load_camera(path: &Path) -> anyhow::Result<Box<dyn crate::camera::Projection>> {
    let intrinsics = crate::camera::intrinsics::load_intrinsics(path)?;
    Ok(Box::new(intrinsics.model))
}

/// Largest RMS reprojection error of the pose fit for a detection to be reported, pixels: a
/// correctly labelled board fits to a fraction of a pixel with a good lens model; a mislabelled or
/// non-planar grid does not.
const MAX_POSE_RMS_PX: f64 = 2.0;

/// Fits the board pose to a detection with the project's planar PnP
/// ([`crate::camera::pnp::estimate_board_pose`], noise estimated from the residuals), and refuses
/// a fit whose RMS reprojection error exceeds `MAX_POSE_RMS_PX`.
pub fn fit_detection(
    lens: &dyn crate::camera::Projection,
    board: &Board,
    det: &detect::Detection,
) -> anyhow::Result<crate::camera::pnp::BoardPose> {
    let board_points: Vec<nalgebra::Point3<f64>> = det
        .corners
        .iter()
        .map(|c| board.corner(c.index[0], c.index[1]))
        .collect();
    let pixels: Vec<nalgebra::Vector2<f64>> = det.corners.iter().map(|c| c.pixel).collect();
    let pose = crate::camera::pnp::estimate_board_pose(
        lens,
        &board_points,
        &pixels,
        crate::camera::pnp::PixelNoise::FromResiduals,
    )
    .context("board pose")?;
    anyhow::ensure!(
        pose.reprojection_rms_px <= MAX_POSE_RMS_PX,
        "pose fit RMS {:.2} px exceeds {MAX_POSE_RMS_PX} px",
        pose.reprojection_rms_px
    );
    Ok(pose)
}
