//! `planecal overlay <recording> --extrinsic <extrinsic.json> [--frame <t_ns> | --index <N>]
//! --out <png>`: a result checked by eye. The LiDAR scan of the recording nearest the chosen
//! camera frame is drawn on it through `T_camera_lidar` and the recording's lens model, coloured
//! by range; beside it, a coverage panel with the board found in that frame and the result's σ per
//! axis against the default targets. See `planecal::output::overlay` for the drawing rules.

use crate::board::Board;
use crate::board::detect::{DetectorConfig, GreyView, detect};
use crate::camera::{PixelNoise, estimate_board_pose, load_intrinsics};
use crate::config::SolverSection;
use crate::output::overlay::{
    CoveragePlot, OverlayStyle, board_outline_px, render_coverage, render_overlay, side_by_side,
    write_png,
};
use crate::output::read_extrinsic;
use crate::pipeline::{BOARD_FILE, CAMERA_DIR, CAMERA_INTRINSICS, LIDAR_CAPTURE, LIDAR_METADATA};
use crate::solve::Axis;
use crate::status::AxisProgress;
use anyhow::{Context, bail};
use ouster::capture::CaptureReader;
use ouster::scan::{DatagramKind, classify};
use ouster::xyz::XyzLut;
use ouster::{LidarScan, ScanBatcher, SensorInfo};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Scans that start this long after the frame cannot be nearer than one already found: stop
/// reading the capture there (a scan lasts 0.05–0.1 s).
const SCAN_SEARCH_AFTER_FRAME_NS: u64 = 1_000_000_000;
/// Points along each board edge in the coverage panel (so lens distortion bends the outline).
const OUTLINE_POINTS_PER_EDGE: usize = 16;

/// Arguments of `planecal overlay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The recording (lidar.pcap, lidar.json, camera.yaml, camera/).
    pub recording: PathBuf,
    /// The result to check (extrinsic.json).
    #[arg(long)]
    pub extrinsic: PathBuf,
    /// The frame by its capture time (the file name's t_ns).
    #[arg(long, conflicts_with = "index")]
    pub frame: Option<u64>,
    /// The frame by its index in time order (0 = first). Default: the middle frame.
    #[arg(long)]
    pub index: Option<usize>,
    /// The PNG to write (atomically).
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs the subcommand.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let rec = &args.recording;
    let ex = read_extrinsic(&args.extrinsic).context("reading the result to draw")?;
    let camera_from_lidar = ex
        .validate(&args.extrinsic)
        .context("reading the result to draw")?;
    let intrinsics = load_intrinsics(&rec.join(CAMERA_INTRINSICS))
        .context("reading the recording's camera intrinsics")?;
    let model = &intrinsics.model;

    let frames_dir = rec.join(CAMERA_DIR);
    let listing = ::camera::replay::list_frames(&frames_dir)
        .with_context(|| format!("listing frames in {}", frames_dir.display()))?;
    let frames = &listing.frames;
    if frames.is_empty() {
        bail!(
            "{}: no camera frames (<t_ns>.png|.jpg|.pgm)",
            frames_dir.display()
        );
    }
    let frame = match (args.frame, args.index) {
        (Some(t), _) => match frames.iter().find(|f| f.t_ns == t) {
            Some(f) => f,
            None => {
                let near = frames.iter().min_by_key(|f| f.t_ns.abs_diff(t));
                bail!(
                    "{}: no frame at t_ns {t} (nearest: {})",
                    frames_dir.display(),
                    near.map_or(0, |f| f.t_ns)
                );
            }
        },
        (None, Some(i)) => frames.get(i).with_context(|| {
            format!(
                "{}: frame index {i} out of range (the recording has {} frames)",
                frames_dir.display(),
                frames.len()
            )
        })?,
        (None, None) => frames.get(frames.len() / 2).context("no middle frame")?,
    };
    let bytes =
        std::fs::read(&frame.path).with_context(|| format!("reading {}", frame.path.display()))?;
    let image = ::camera::still::decode_still(frame.format, &bytes, false)
        .with_context(|| format!("decoding {}", frame.path.display()))?;
    let (w, h) = (image.width as usize, image.height as usize);
    let view = GreyView::new(w, h, w, &image.grey)
        .with_context(|| format!("{}: unusable image", frame.path.display()))?;

    let (scan, info, gap_ns) = nearest_scan(rec, frame.t_ns)?;
    let lut = XyzLut::new(&info);
    let mut planes: [Vec<f32>; 3] = Default::default();
    lut.cartesian_f32(&scan.range, &mut planes);
    let [xs, ys, zs] = &planes;
    let points: Vec<[f32; 3]> = xs
        .iter()
        .zip(ys)
        .zip(zs)
        .map(|((x, y), z)| [*x, *y, *z])
        .collect();

    let (overlay, stats) = render_overlay(
        &view,
        &points,
        &camera_from_lidar,
        model,
        &OverlayStyle::default(),
    )
    .with_context(|| format!("drawing on {}", frame.path.display()))?;

    // The coverage panel: the board of this frame (if the detector finds it) and the result's σ
    // against the default targets.
    let board_path = rec.join(BOARD_FILE);
    let board = if board_path.is_file() {
        Some(Board::from_file(&board_path).context("reading the recording's board")?)
    } else {
        None
    };
    let mut outlines = Vec::new();
    if let Some(b) = &board
        && let Ok(Some(det)) = detect(&view, b, &DetectorConfig::default())
    {
        let (pts, px): (Vec<_>, Vec<_>) = det
            .corners
            .iter()
            .map(|c| (b.corner(c.index[0], c.index[1]), c.pixel))
            .unzip();
        if let Ok(pose) = estimate_board_pose(model, &pts, &px, PixelNoise::FromResiduals) {
            outlines.push(board_outline_px(
                b.outline(),
                &pose.camera_from_board,
                model,
                OUTLINE_POINTS_PER_EDGE,
            ));
        }
    }
    let targets = SolverSection::default();
    let axes: Vec<AxisProgress> = Axis::ALL
        .iter()
        .map(|a| {
            let i = a.index();
            let rot = i < 3;
            AxisProgress {
                axis: a.name().to_owned(),
                sigma: if rot {
                    ex.sigma_rotation_deg.get(i).copied()
                } else {
                    ex.sigma_translation_mm.get(i - 3).copied()
                },
                target: if rot {
                    targets.sigma_rotation_deg
                } else {
                    targets.sigma_translation_m * 1e3
                },
                unit: if rot { "deg" } else { "mm" }.to_owned(),
            }
        })
        .collect();
    let coverage = render_coverage(
        overlay.size(),
        &CoveragePlot {
            board_outlines_px: &outlines,
            axes: &axes,
        },
    )?;
    let both = side_by_side(&overlay, &coverage)?;
    write_png(&args.out, &both).with_context(|| format!("writing {}", args.out.display()))?;
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "wrote {}: frame {} (t_ns {}), scan {} ({:.1} ms from the frame), {} points drawn, {} behind the camera, {} outside the image",
        args.out.display(),
        frame.path.display(),
        frame.t_ns,
        scan.frame_id,
        gap_ns as f64 * 1e-6,
        stats.drawn,
        stats.behind,
        stats.outside
    )
    .context("writing to stdout")?;
    Ok(())
}

/// The host-time span of a scan's packets, ns (`None` if no packet time was recorded).
fn scan_span(scan: &LidarScan) -> Option<(u64, u64)> {
    let times = scan.packet_host_time_ns.iter().copied().filter(|&t| t > 0);
    let lo = times.clone().min()?;
    let hi = times.max()?;
    Some((lo, hi))
}

/// The scan of the recording whose packets arrived nearest `t_ns` (0 when the frame falls inside
/// the scan's span), with the metadata and that distance.
fn nearest_scan(rec: &Path, t_ns: u64) -> anyhow::Result<(LidarScan, SensorInfo, u64)> {
    let meta = rec.join(LIDAR_METADATA);
    let info =
        SensorInfo::from_path(&meta).with_context(|| format!("reading {}", meta.display()))?;
    let mut batcher = ScanBatcher::new(&info)
        .with_context(|| format!("{}: lidar packets cannot be decoded", meta.display()))?;
    let capture = rec.join(LIDAR_CAPTURE);
    let mut reader =
        CaptureReader::open(&capture).with_context(|| format!("opening {}", capture.display()))?;
    let mut scan = batcher.new_scan();
    let mut best: Option<(u64, LidarScan)> = None;
    let consider = |scan: &LidarScan, best: &mut Option<(u64, LidarScan)>| -> bool {
        let Some((lo, hi)) = scan_span(scan) else {
            return false;
        };
        let gap = if t_ns < lo {
            lo - t_ns
        } else {
            t_ns.saturating_sub(hi)
        };
        if best.as_ref().is_none_or(|(g, _)| gap < *g) {
            *best = Some((gap, scan.clone()));
        }
        // Past the frame by more than a scan can be long: no later scan is nearer.
        lo > t_ns.saturating_add(SCAN_SEARCH_AFTER_FRAME_NS)
    };
    loop {
        let d = match reader.next() {
            Ok(Some(d)) => d,
            Ok(None) => break,
            Err(e) => {
                tracing::warn!("{}: {e}; using the scans before it", capture.display());
                break;
            }
        };
        if classify(&info, Some(batcher.format()), d.dst.port(), d.payload.len())
            != DatagramKind::Lidar
        {
            continue;
        }
        match batcher.push(d.payload, d.host_time_ns, &mut scan) {
            Ok(true) => {
                if consider(&scan, &mut best) {
                    break;
                }
            }
            Ok(false) => {}
            Err(e) => tracing::debug!(error = %e, "lidar packet rejected"),
        }
    }
    while batcher.flush(&mut scan) {
        consider(&scan, &mut best);
    }
    let Some((gap, scan)) = best else {
        bail!(
            "{}: no lidar scan matching {}",
            capture.display(),
            meta.display()
        );
    };
    Ok((scan, info, gap))
}
