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
    /// The image (PNG, JPEG or PGM/PPM; colour is converted to grey).
    pub image: PathBuf,
    /// Camera intrinsics (ROS camera_info YAML or OpenCV FileStorage YAML).
    #[arg(long)]
    pub camera: PathBuf,
    /// Board definition (board.toml).
    #[arg(long)]
    pub board: PathBuf,
}

/// Decodes an image file into 8-bit grey (ITU-R 601 luma for colour images, as OpenCV's
/// `IMREAD_GRAYSCALE`).
pub fn load_grey(path: &Path) -> anyhow::Result<GreyImage> {
    let img = image::ImageReader::open(path)
        .with_context(|| format!("opening image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("reading image {}", path.display()))?
        .decode()
        .with_context(|| format!("decoding image {}", path.display()))?;
    let grey = img.to_luma8();
    let (w, h) = grey.dimensions();
    Ok(GreyImage {
        width: w as usize,
        height: h as usize,
        data: grey.into_raw(),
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
    let det = detect::detect(&view, &board, &DetectorConfig::default())
        .with_context(|| format!("image {}", args.image.display()))?;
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
    };
    if let Some(d) = det {
        let fit = fit_pose(lens.as_ref(), &board, &d);
        match fit {
            Ok((pose, rms)) => {
                out.found = true;
                out.corners = d.corners.iter().map(|c| [c.pixel.x, c.pixel.y]).collect();
                out.indices = d.corners.iter().map(|c| c.index).collect();
                out.camera_from_board = Some(crate::geometry::isometry_to_rows(&pose));
                out.reprojection_rms_px = Some(rms);
                out.complete = d.complete;
                out.ambiguous_180 = d.ambiguous_180;
            }
            Err(reason) => tracing::info!(%reason, "detection refused by the pose fit"),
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
/// Gauss–Newton / Levenberg–Marquardt iterations of the pose fit.
const POSE_ITERATIONS: usize = 30;

/// Fits the board pose to a detection: (camera_from_board, RMS reprojection error in pixels).
///
/// Start: the homography from the board plane to the normalised image plane (DLT on the
/// unprojected pixels, so it works for every lens model), decomposed into R, t. Then
/// Levenberg–Marquardt on the pixel residuals through the lens, with the pose perturbed on the
/// left (crate conventions). This is the minimal fit `inspect board` needs until the project's
/// planar PnP (`camera::pnp`) lands; it refuses a fit whose RMS exceeds `MAX_POSE_RMS_PX`.
#[allow(clippy::indexing_slicing)] // `a` is built 2n × 9 for n points and a row of `v_t` has 9 entries
pub fn fit_pose(
    lens: &dyn crate::camera::Projection,
    board: &Board,
    det: &detect::Detection,
) -> Result<(nalgebra::Isometry3<f64>, f64), String> {
    use nalgebra::{
        DMatrix, Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3,
        Vector6,
    };
    let pts: Vec<(Vector3<f64>, nalgebra::Vector2<f64>)> = det
        .corners
        .iter()
        .map(|c| (board.corner(c.index[0], c.index[1]).coords, c.pixel))
        .collect();
    if pts.len() < 4 {
        return Err(format!(
            "{} corners, at least 4 needed for a pose",
            pts.len()
        ));
    }
    // DLT homography board (X, Y) -> normalised (x, y), with the board coordinates scaled to unit
    // size for conditioning.
    let scale = board.square_m * board.inner_corners[0].max(board.inner_corners[1]) as f64;
    let mut a = DMatrix::<f64>::zeros(2 * pts.len(), 9);
    for (k, (pb, px)) in pts.iter().enumerate() {
        let ray = lens.unproject(px).map_err(|e| e.to_string())?;
        if ray.z <= 1e-6 {
            return Err("a corner's ray points sideways or backwards".into());
        }
        let (x, y) = (ray.x / ray.z, ray.y / ray.z);
        let (bx, by) = (pb.x / scale, pb.y / scale);
        let r0 = [bx, by, 1.0, 0.0, 0.0, 0.0, -x * bx, -x * by, -x];
        let r1 = [0.0, 0.0, 0.0, bx, by, 1.0, -y * bx, -y * by, -y];
        for (c, (u, v)) in r0.iter().zip(r1.iter()).enumerate() {
            a[(2 * k, c)] = *u;
            a[(2 * k + 1, c)] = *v;
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t.ok_or("homography SVD failed")?;
    let (imin, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))
        .ok_or("empty SVD")?;
    let h = v_t.row(imin);
    let hm = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let (h1, h2, h3) = (
        hm.column(0).into_owned(),
        hm.column(1).into_owned(),
        hm.column(2).into_owned(),
    );
    let mut lambda = 2.0 / (h1.norm() + h2.norm());
    if h3.z * lambda < 0.0 {
        lambda = -lambda;
    }
    let r1 = h1 * lambda;
    let r2 = h2 * lambda;
    let t = h3 * lambda;
    let rm = Matrix3::from_columns(&[r1, r2, r1.cross(&r2)]);
    let rsvd = rm.svd(true, true);
    let (u, vt) = (rsvd.u.ok_or("SVD")?, rsvd.v_t.ok_or("SVD")?);
    let mut rot = u * vt;
    if rot.determinant() < 0.0 {
        rot = -rot;
    }
    // The DLT saw the board in units of `scale`: the translation comes out in those units.
    let mut pose = Isometry3::from_parts(
        Translation3::from(t * scale),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot)),
    );
    let cost = |p: &Isometry3<f64>| -> Option<f64> {
        let mut acc = 0.0;
        for (pb, px) in &pts {
            let q = lens.project(&(p * nalgebra::Point3::from(*pb)).coords)?;
            acc += (q - px).norm_squared();
        }
        Some(acc)
    };
    let mut mu = 1e-3;
    let mut current = cost(&pose).ok_or("initial pose projects outside the lens")?;
    for _ in 0..POSE_ITERATIONS {
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        for (pb, px) in &pts {
            let p = (pose * nalgebra::Point3::from(*pb)).coords;
            let (q, jp) = lens
                .project_with_jacobian(&p)
                .ok_or("a corner projects outside the lens")?;
            let r = q - px;
            // d p / d δ for p' = exp(δ)·p: [−[p]×, I].
            let mut jd = nalgebra::Matrix3x6::<f64>::zeros();
            jd.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&(-crate::geometry::skew(&p)));
            jd.fixed_view_mut::<3, 3>(0, 3)
                .copy_from(&Matrix3::identity());
            let j = jp * jd;
            jtj += j.transpose() * j;
            jtr += j.transpose() * r;
        }
        let mut improved = false;
        for _ in 0..10 {
            let damped = jtj + Matrix6::from_diagonal(&jtj.diagonal()) * mu;
            let Some(delta) = damped.try_inverse().map(|m| -(m * jtr)) else {
                mu *= 10.0;
                continue;
            };
            let cand = crate::geometry::perturb_left(&pose, &delta);
            match cost(&cand) {
                Some(c) if c < current => {
                    let done = current - c < 1e-12 * current.max(1e-30);
                    pose = cand;
                    current = c;
                    mu = (mu * 0.3).max(1e-9);
                    improved = !done;
                    break;
                }
                _ => mu *= 10.0,
            }
        }
        if !improved {
            break;
        }
    }
    let rms = (current / pts.len() as f64).sqrt();
    if rms > MAX_POSE_RMS_PX {
        return Err(format!(
            "pose fit RMS {rms:.2} px exceeds {MAX_POSE_RMS_PX} px"
        ));
    }
    Ok((pose, rms))
}
