//! Capturing a recording from live sensors (`planecal record`), in the layout of DESIGN.md that
//! `planecal calibrate` and `planecal replay` read:
//!
//! ```text
//! <dir>/lidar.pcap            every datagram the LiDAR source delivered, with its host receive time
//!                             (nanosecond pcap, Ethernet/IPv4/UDP, fragmented at the 1500-byte MTU
//!                             as the sensor's own packets were — the `drivers/ouster` writer)
//! <dir>/lidar.json            the sensor metadata, as given
//! <dir>/camera/<t_ns>.png     every frame, t_ns = capture time on the same host clock; grey, or RGB
//!                             when the source kept colour
//! <dir>/camera.yaml           the camera intrinsics, copied
//! <dir>/board.toml            the board definition, copied
//! ```
//!
//! The recorder is written over the driver traits — [`FrameSource`] for the camera (V4L2 live,
//! synthetic in tests) and [`PacketSource`] for the LiDAR (the UDP receiver live, synthetic or
//! replayed in tests) — so the path a test drives is the path the vehicle runs. Each sensor has
//! its own thread: encoding a 2 Mpx PNG takes tens of milliseconds, and the LiDAR socket must be
//! drained meanwhile or the kernel drops packets.
//!
//! Nothing is lost on a clean stop: the stop flag (SIGTERM/SIGINT in the CLI, or the duration)
//! ends both loops at their next timeout, the pcap is flushed and fsynced, every frame file was
//! written to a temporary name, fsynced and renamed (a killed recorder never leaves a truncated
//! frame under a frame name), and the directories are fsynced last.

use ::camera::source::{FrameSource, NextFrame, SourceError as CameraSourceError};
use ouster::capture::writer::{PcapWriter, WriteError, WriterOptions};
use ouster::source::{Next, PacketSource, SourceError as LidarSourceError};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crate::pipeline::{BOARD_FILE, CAMERA_DIR, CAMERA_INTRINSICS, LIDAR_CAPTURE, LIDAR_METADATA};

/// Longest a sensor loop blocks in its source before it looks at the stop flag again. Bounds the
/// delay of a stop; a live source returns earlier whenever data arrives.
pub const STOP_CHECK_INTERVAL: Duration = Duration::from_millis(100);

/// Buffer of the pcap writer, bytes: a 128-beam sensor sends ~40 MB/s, so 1 MiB is ~25 ms of data
/// per write system call.
const PCAP_BUFFER_BYTES: usize = 1 << 20;

/// Why a recording could not be made. Every variant names the file or the sensor.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The output directory exists and holds something: a recording is never mixed into or
    /// written over another one.
    #[error("{}: exists and is not empty; give a new or empty directory", path.display())]
    OutNotEmpty {
        /// The directory.
        path: PathBuf,
    },
    /// A file could not be created, written, copied or synced.
    #[error("{op} {}: {source}", path.display())]
    Io {
        /// What was being done ("creating", "writing", "copying to", "syncing").
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The pcap writer failed.
    #[error("{}: {source}", path.display())]
    Pcap {
        /// The capture file.
        path: PathBuf,
        /// The writer's error.
        source: WriteError,
    },
    /// A frame could not be encoded as PNG.
    #[error("{}: encoding PNG: {detail}", path.display())]
    Png {
        /// The frame file.
        path: PathBuf,
        /// The encoder's error.
        detail: String,
    },
    /// The camera source failed (and did not recover).
    #[error("camera: {0}")]
    Camera(#[from] CameraSourceError),
    /// The LiDAR source failed.
    #[error("lidar: {0}")]
    Lidar(#[from] LidarSourceError),
    /// A recording thread panicked (a bug); what was written so far is flushed.
    #[error("the {0} recording thread failed unexpectedly")]
    Thread(&'static str),
}

/// The files copied into the recording beside the sensor data.
#[derive(Debug, Clone)]
pub struct RecordingInputs {
    /// The Ouster metadata text (lidar.json as the sensor gives it).
    pub lidar_metadata_json: String,
    /// The camera intrinsics file (ROS camera_info YAML) to copy as camera.yaml.
    pub camera_intrinsics: PathBuf,
    /// The board definition to copy as board.toml.
    pub board: PathBuf,
}

/// Live counters of a recording in progress, shared with whoever watches it (a progress line,
/// a test waiting for its packets).
#[derive(Debug, Default)]
pub struct RecordProgress {
    /// LiDAR datagrams written to the pcap.
    pub datagrams: AtomicU64,
    /// Camera frames written.
    pub frames: AtomicU64,
}

/// When to stop.
#[derive(Debug, Clone, Default)]
pub struct StopRule {
    /// Set from outside (a signal handler, a test) to stop at the next [`STOP_CHECK_INTERVAL`].
    pub flag: Arc<AtomicBool>,
    /// Stop after this long (wall clock from the start).
    pub duration: Option<Duration>,
}

/// What a finished recording holds.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RecordReport {
    /// Datagrams written to lidar.pcap.
    pub datagrams: u64,
    /// Datagrams the writer could not represent (not IPv4) and left out.
    pub datagrams_skipped: u64,
    /// Datagrams the LiDAR source dropped (its counters: foreign, oversize, malformed).
    pub lidar_source_dropped: u64,
    /// Frames written to camera/.
    pub frames: u64,
    /// Frames the camera source reported dropped.
    pub camera_source_dropped: u64,
    /// Host-time span of the datagrams, ns (first, last).
    pub lidar_span_ns: Option<(u64, u64)>,
    /// Capture-time span of the frames, ns (first, last).
    pub camera_span_ns: Option<(u64, u64)>,
    /// Whether the recording ended by the stop flag or duration (not by both sources ending).
    pub stopped: bool,
}

/// Checks that `out` can take a new recording: it does not exist, or is an empty directory.
/// Touches nothing (a caller checks this before opening the sensors).
pub fn check_out_dir(out: &Path) -> Result<(), RecordError> {
    match std::fs::read_dir(out) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                return Err(RecordError::OutNotEmpty {
                    path: out.to_path_buf(),
                });
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(source) => Err(RecordError::Io {
            op: "reading",
            path: out.to_path_buf(),
            source,
        }),
    }
}

/// Creates `out` for a new recording ([`check_out_dir`] first) with its frame directory.
pub fn prepare_dir(out: &Path) -> Result<(), RecordError> {
    check_out_dir(out)?;
    let camera = out.join(CAMERA_DIR);
    std::fs::create_dir_all(&camera).map_err(|source| RecordError::Io {
        op: "creating",
        path: camera,
        source,
    })
}

/// Records from `camera` and `lidar` into `out` until `stop` says so or both sources end, then
/// flushes and syncs everything. `out` must be new or empty ([`prepare_dir`]). The metadata,
/// intrinsics and board are written first, so an interrupted recording is still readable.
pub fn record<F, P>(
    out: &Path,
    inputs: &RecordingInputs,
    camera: &mut F,
    lidar: &mut P,
    stop: &StopRule,
    progress: &RecordProgress,
) -> Result<RecordReport, RecordError>
where
    F: FrameSource + Send,
    P: PacketSource + Send,
{
    prepare_dir(out)?;
    write_file(
        &out.join(LIDAR_METADATA),
        inputs.lidar_metadata_json.as_bytes(),
    )?;
    copy_file(&inputs.camera_intrinsics, &out.join(CAMERA_INTRINSICS))?;
    copy_file(&inputs.board, &out.join(BOARD_FILE))?;

    let start = Instant::now();
    let should_stop =
        || stop.flag.load(Ordering::Acquire) || stop.duration.is_some_and(|d| start.elapsed() >= d);
    let camera_dir = out.join(CAMERA_DIR);
    let pcap_path = out.join(LIDAR_CAPTURE);
    // Either loop failing stops the other: a recording with one sensor silently missing is
    // worse than a clear error.
    let failed = AtomicBool::new(false);
    let (lidar_result, camera_result) = std::thread::scope(|s| {
        let lidar_thread = s.spawn(|| {
            let r = record_lidar(
                &pcap_path,
                lidar,
                &|| should_stop() || failed.load(Ordering::Acquire),
                progress,
            );
            if r.is_err() {
                failed.store(true, Ordering::Release);
            }
            r
        });
        let camera_thread = s.spawn(|| {
            let r = record_camera(
                &camera_dir,
                camera,
                &|| should_stop() || failed.load(Ordering::Acquire),
                progress,
            );
            if r.is_err() {
                failed.store(true, Ordering::Release);
            }
            r
        });
        (
            lidar_thread
                .join()
                .map_err(|_| RecordError::Thread("lidar")),
            camera_thread
                .join()
                .map_err(|_| RecordError::Thread("camera")),
        )
    });
    let lidar = lidar_result??;
    let camera = camera_result??;
    sync_dir(&camera_dir)?;
    sync_dir(out)?;
    Ok(RecordReport {
        datagrams: lidar.written,
        datagrams_skipped: lidar.skipped,
        lidar_source_dropped: lidar.source_dropped,
        frames: camera.written,
        camera_source_dropped: camera.source_dropped,
        lidar_span_ns: lidar.span,
        camera_span_ns: camera.span,
        stopped: lidar.stopped || camera.stopped,
    })
}

#[derive(Debug, Default)]
struct LoopReport {
    written: u64,
    skipped: u64,
    source_dropped: u64,
    span: Option<(u64, u64)>,
    stopped: bool,
}

fn widen(span: &mut Option<(u64, u64)>, t: u64) {
    *span = Some(match *span {
        Some((lo, hi)) => (lo.min(t), hi.max(t)),
        None => (t, t),
    });
}

fn record_lidar<P: PacketSource>(
    path: &Path,
    lidar: &mut P,
    should_stop: &dyn Fn() -> bool,
    progress: &RecordProgress,
) -> Result<LoopReport, RecordError> {
    let file = File::create(path).map_err(|source| RecordError::Io {
        op: "creating",
        path: path.to_path_buf(),
        source,
    })?;
    let pcap_err = |source| RecordError::Pcap {
        path: path.to_path_buf(),
        source,
    };
    let mut writer = PcapWriter::new(
        BufWriter::with_capacity(PCAP_BUFFER_BYTES, file),
        WriterOptions::default(),
    )
    .map_err(pcap_err)?;
    let mut report = LoopReport::default();
    let result = loop {
        if should_stop() {
            report.stopped = true;
            break Ok(());
        }
        match lidar.next_datagram(STOP_CHECK_INTERVAL) {
            Ok(Next::Datagram(d)) => match writer.write(&d) {
                Ok(()) => {
                    report.written += 1;
                    widen(&mut report.span, d.host_time_ns);
                    progress.datagrams.fetch_add(1, Ordering::AcqRel);
                }
                // A datagram the format cannot hold (IPv6, oversize) is left out and counted;
                // the rest of the recording is still good.
                Err(e @ (WriteError::NotIpv4 { .. } | WriteError::PayloadTooLarge { .. })) => {
                    if report.skipped == 0 {
                        tracing::warn!(error = %e, "lidar datagram not recordable; skipping such datagrams");
                    }
                    report.skipped += 1;
                }
                Err(e) => break Err(pcap_err(e)),
            },
            Ok(Next::Timeout) => {}
            Ok(Next::End) => break Ok(()),
            Err(e) => break Err(RecordError::Lidar(e)),
        }
    };
    report.source_dropped = lidar.counters().dropped;
    // Flush what was written even when the loop failed: never lose data already received.
    let flushed = writer
        .into_inner()
        .map_err(pcap_err)
        .and_then(|buf| {
            buf.into_inner().map_err(|e| RecordError::Io {
                op: "writing",
                path: path.to_path_buf(),
                source: e.into_error(),
            })
        })
        .and_then(|f| {
            f.sync_all().map_err(|source| RecordError::Io {
                op: "syncing",
                path: path.to_path_buf(),
                source,
            })
        });
    result?;
    flushed?;
    Ok(report)
}

fn record_camera<F: FrameSource>(
    dir: &Path,
    camera: &mut F,
    should_stop: &dyn Fn() -> bool,
    progress: &RecordProgress,
) -> Result<LoopReport, RecordError> {
    let mut report = LoopReport::default();
    let mut bytes = Vec::new();
    loop {
        if should_stop() {
            report.stopped = true;
            break;
        }
        match camera.next_frame(STOP_CHECK_INTERVAL)? {
            NextFrame::Frame(f) => {
                let path = dir.join(format!("{}.png", f.t_ns));
                bytes.clear();
                let (colour, plane) = match &f.rgb {
                    Some(rgb) => (png::ColorType::Rgb, rgb.as_slice()),
                    None => (png::ColorType::Grayscale, f.grey.as_slice()),
                };
                encode_png(&mut bytes, f.width, f.height, colour, plane).map_err(|detail| {
                    RecordError::Png {
                        path: path.clone(),
                        detail,
                    }
                })?;
                write_file(&path, &bytes)?;
                report.written += 1;
                widen(&mut report.span, f.t_ns);
                progress.frames.fetch_add(1, Ordering::AcqRel);
            }
            NextFrame::TimedOut => {}
            NextFrame::EndOfStream => break,
        }
    }
    report.source_dropped = camera.counters().dropped;
    Ok(report)
}

/// 8-bit PNG with fast compression: lossless (corner detection sees the sensor's pixels) at a cost
/// the camera thread keeps up with.
fn encode_png(
    out: &mut Vec<u8>,
    width: u32,
    height: u32,
    colour: png::ColorType,
    data: &[u8],
) -> Result<(), String> {
    let mut encoder = png::Encoder::new(out, width, height);
    encoder.set_color(colour);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder.write_header().map_err(|e| e.to_string())?;
    writer.write_image_data(data).map_err(|e| e.to_string())?;
    writer.finish().map_err(|e| e.to_string())
}

/// Writes `bytes` to `path` through a temporary sibling (fsync, rename), so `path` is either
/// absent or complete.
fn write_file(path: &Path, bytes: &[u8]) -> Result<(), RecordError> {
    let name = path
        .file_name()
        .map_or_else(|| "file".into(), |n| n.to_string_lossy().into_owned());
    // A leading dot: the frame lister and the pipeline ignore it if a crash leaves it behind.
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    let io = |op, p: &Path| {
        let p = p.to_path_buf();
        move |source| RecordError::Io {
            op,
            path: p,
            source,
        }
    };
    let mut f = File::create(&tmp).map_err(io("creating", &tmp))?;
    f.write_all(bytes).map_err(io("writing", &tmp))?;
    f.sync_all().map_err(io("syncing", &tmp))?;
    std::fs::rename(&tmp, path).map_err(io("renaming to", path))
}

fn copy_file(from: &Path, to: &Path) -> Result<(), RecordError> {
    let bytes = std::fs::read(from).map_err(|source| RecordError::Io {
        op: "reading",
        path: from.to_path_buf(),
        source,
    })?;
    write_file(to, &bytes)
}

fn sync_dir(dir: &Path) -> Result<(), RecordError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|source| RecordError::Io {
            op: "syncing",
            path: dir.to_path_buf(),
            source,
        })
}
