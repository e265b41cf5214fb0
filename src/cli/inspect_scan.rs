//! `planecal inspect scan <capture> --meta <json> --board <toml>`: the LiDAR board extractor on
//! every frame of a capture, one JSON object per searched frame on stdout, a summary on stderr.
//!
//! Keys of each line:
//! - `frame_id`: the packets' frame id;
//! - `board_found`: whether a board reached the extractor's confidence threshold;
//! - `points`: returns in the board's final plane fit (0 without a board);
//! - `plane`: `[nx, ny, nz, d]`, `n · p = d` in the Ouster sensor frame, `n` unit and oriented away
//!   from the sensor (d ≥ 0, metres); `null` without a board;
//! - `plane_sigma`: `[σ_angle_rad, σ_d_m]`, 1σ of the normal's direction (the square root of the
//!   largest eigenvalue of its 2 × 2 tangent covariance: the tilt in the worst direction, radians)
//!   and the marginal 1σ of `d` (metres); `null` without a board;
//! - `time_ms`: wall time of the extraction on this frame (adapting the scan not included), ms.
//!
//! Frames are searched in order by one [`Tracker`] (the last board is the prior for the next
//! scans, moving surfaces are favoured), with no camera prior. A frame is searched when at least
//! [`MIN_WINDOW_FRACTION`] of its column window arrived; the others are counted on stderr.

use crate::board::Board;
use crate::lidar::adapter::Adapter;
use crate::lidar::{ExtractConfig, Extractor, Tracker};
use anyhow::{Context, bail};
use ouster::capture::CaptureReader;
use ouster::meta::SensorInfo;
use ouster::packet::PacketError;
use ouster::scan::{DatagramKind, LidarScan, ScanBatcher, classify};
use ouster::xyz::XyzLut;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// Least fraction of the column window that must have arrived for a frame to be searched (a board
/// cut by missing columns would be measured short; half a rotation still shows a held board).
pub const MIN_WINDOW_FRACTION: f64 = 0.5;

/// Arguments of `planecal inspect scan`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Ouster capture (pcap or pcapng).
    pub capture: PathBuf,
    /// Sensor metadata JSON, as the sensor or the vendor SDK writes it.
    #[arg(long)]
    pub meta: PathBuf,
    /// Board definition (board.toml).
    #[arg(long)]
    pub board: PathBuf,
}

/// One output line.
#[derive(Debug, serde::Serialize)]
pub struct FrameLine {
    /// Frame id.
    pub frame_id: u32,
    /// Whether a board was found.
    pub board_found: bool,
    /// Returns in the board's plane fit (0 without a board).
    pub points: usize,
    /// `[nx, ny, nz, d]` in the sensor frame.
    pub plane: Option<[f64; 4]>,
    /// `[σ_angle_rad, σ_d_m]`.
    pub plane_sigma: Option<[f64; 2]>,
    /// Extraction time, ms.
    pub time_ms: f64,
}

/// `[σ of the normal's direction in its worst direction (rad), σ of d (m)]` from a plane fit.
pub fn plane_sigma(fit: &crate::lidar::PlaneFit) -> [f64; 2] {
    let c = &fit.tangent_covariance;
    let n = nalgebra::Matrix2::new(c[(0, 0)], c[(0, 1)], c[(1, 0)], c[(1, 1)]);
    let worst = nalgebra::SymmetricEigen::new(n)
        .eigenvalues
        .iter()
        .copied()
        .fold(0.0f64, f64::max);
    [worst.max(0.0).sqrt(), c[(2, 2)].max(0.0).sqrt()]
}

/// What the capture held (for the summary and the exit status).
#[derive(Debug, Default)]
struct Counts {
    lidar: u64,
    other: u64,
    frames: u64,
    searched: u64,
    boards: u64,
    skipped_partial: u64,
}

struct Pipeline {
    info: SensorInfo,
    adapter: Adapter,
    tracker: Tracker,
}

impl Pipeline {
    fn frame(
        &mut self,
        scan: &LidarScan,
        counts: &mut Counts,
    ) -> anyhow::Result<Option<FrameLine>> {
        counts.frames += 1;
        let window = f64::from(self.info.window_columns().max(1));
        let arrived = (0..self.info.columns_per_frame)
            .filter(|&m| {
                self.info.in_window(m) && scan.status.get(m as usize).is_some_and(|s| s & 1 != 0)
            })
            .count() as f64;
        if arrived < MIN_WINDOW_FRACTION * window {
            counts.skipped_partial += 1;
            tracing::debug!(
                frame_id = scan.frame_id,
                arrived,
                window,
                "partial frame skipped"
            );
            return Ok(None);
        }
        let view = self
            .adapter
            .adapt(scan)
            .with_context(|| format!("adapting frame {}", scan.frame_id))?;
        let t0 = Instant::now();
        let found = self
            .tracker
            .update(&view)
            .with_context(|| format!("searching frame {}", scan.frame_id))?;
        let time_ms = t0.elapsed().as_secs_f64() * 1e3;
        counts.searched += 1;
        let line = match found {
            Some(tb) => {
                counts.boards += 1;
                let fit = &tb.detection.fit;
                let n = fit.plane.normal;
                FrameLine {
                    frame_id: scan.frame_id,
                    board_found: true,
                    points: fit.inliers,
                    plane: Some([n.x, n.y, n.z, fit.plane.d]),
                    plane_sigma: Some(plane_sigma(fit)),
                    time_ms,
                }
            }
            None => FrameLine {
                frame_id: scan.frame_id,
                board_found: false,
                points: 0,
                plane: None,
                plane_sigma: None,
                time_ms,
            },
        };
        Ok(Some(line))
    }
}

fn emit(out: &mut impl Write, line: Option<FrameLine>) -> anyhow::Result<()> {
    if let Some(l) = line {
        writeln!(out, "{}", serde_json::to_string(&l)?)?;
    }
    Ok(())
}

/// The metadata's lidar profile cannot be decoded: succeed (zero frames) only when the capture
/// holds nothing but IMU and zone-monitor packets.
fn no_lidar_profile(args: &Args, info: &SensorInfo, e: PacketError) -> anyhow::Result<()> {
    let mut reader = CaptureReader::open(&args.capture)
        .with_context(|| format!("opening capture {}", args.capture.display()))?;
    let mut other = 0u64;
    while let Some(d) = reader
        .next()
        .with_context(|| format!("reading capture {}", args.capture.display()))?
    {
        if classify(info, None, d.dst.port(), d.payload.len()) == DatagramKind::Other {
            other += 1;
        }
    }
    if other > 0 {
        bail!(
            "{}: {other} datagrams may be lidar packets but {} cannot be decoded: {e}",
            args.capture.display(),
            args.meta.display()
        );
    }
    eprintln!(
        "{}: 0 frames (no lidar packets; profile {} not decodable)",
        args.capture.display(),
        info.udp_profile.name()
    );
    Ok(())
}

/// Runs the subcommand.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let info = SensorInfo::from_path(&args.meta)
        .with_context(|| format!("reading metadata {}", args.meta.display()))?;
    let board = Board::from_file(&args.board)
        .with_context(|| format!("reading board {}", args.board.display()))?;
    let mut batcher = match ScanBatcher::new(&info) {
        Ok(b) => b,
        // A capture of IMU and zone packets only has nothing to search, whatever the lidar profile;
        // any other datagram may be lidar data that cannot be decoded.
        Err(e) => return no_lidar_profile(args, &info, e),
    };
    let lut = XyzLut::new(&info);
    let adapter = Adapter::new(&info, &lut)
        .with_context(|| format!("beam table from {}", args.meta.display()))?;
    let mut reader = CaptureReader::open(&args.capture)
        .with_context(|| format!("opening capture {}", args.capture.display()))?;
    let mut pipe = Pipeline {
        info,
        adapter,
        tracker: Tracker::new(Extractor::new(&board, ExtractConfig::default())),
    };
    let mut scan = batcher.new_scan();
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let mut counts = Counts::default();
    let mut first_error: Option<PacketError> = None;

    while let Some(d) = reader
        .next()
        .with_context(|| format!("reading capture {}", args.capture.display()))?
    {
        match classify(
            &pipe.info,
            Some(batcher.format()),
            d.dst.port(),
            d.payload.len(),
        ) {
            DatagramKind::Lidar => {
                counts.lidar += 1;
                match batcher.push(d.payload, d.host_time_ns, &mut scan) {
                    Ok(true) => emit(&mut out, pipe.frame(&scan, &mut counts)?)?,
                    Ok(false) => {}
                    Err(e) => {
                        first_error.get_or_insert(e);
                    }
                }
            }
            DatagramKind::Other => counts.other += 1,
            DatagramKind::Imu | DatagramKind::ZoneMonitor => {}
        }
    }
    while batcher.flush(&mut scan) {
        emit(&mut out, pipe.frame(&scan, &mut counts)?)?;
    }
    out.flush()?;

    let st = batcher.stats();
    eprintln!(
        "{}: {} frames, {} searched ({} skipped: less than {:.0} % of the column window arrived), \
         board found in {}; lidar packets: {} batched, {} wrong size, {} serial/init_id mismatch, \
         {} bad CRC",
        args.capture.display(),
        counts.frames,
        counts.searched,
        counts.skipped_partial,
        MIN_WINDOW_FRACTION * 100.0,
        counts.boards,
        st.lidar_packets,
        st.size_mismatch,
        st.id_mismatch,
        st.bad_crc,
    );
    if let Some(e) = &first_error {
        eprintln!("first rejected lidar packet: {e}");
    }
    if counts.other > 0 && counts.lidar == 0 {
        bail!(
            "{} is not an Ouster capture for this metadata: none of its {} UDP datagrams is a \
             {}-byte {} packet",
            args.capture.display(),
            counts.other,
            batcher.format().packet_bytes,
            pipe.info.udp_profile.name()
        );
    }
    if counts.lidar > 0 && st.lidar_packets == 0 {
        bail!(
            "{}: no lidar packet matched the metadata {} ({})",
            args.capture.display(),
            args.meta.display(),
            first_error.map(|e| e.to_string()).unwrap_or_default()
        );
    }
    Ok(())
}
