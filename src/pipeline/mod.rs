//! The offline calibration pipeline: a recording (DESIGN.md layout) in, an [`Extrinsic`] or the
//! reason there is none out, in one process.
//!
//! Stages, each pure so the daemon's detector and solver processes can reuse them:
//! [`camera::CameraStage`] (frame → corners and board pose), [`lidar::LidarStage`] (scan → board
//! returns and plane, with the packets' clock pairs), the hold tracker
//! ([`crate::solve::hold::HoldTracker`]: one observation per still hold) and
//! [`solver::SolverStage`] (coverage, stop rule, solve). [`calibrate`] feeds camera frames and
//! LiDAR scans to the tracker in host-time order (a scan at the host time its last packet
//! arrived, a frame at its capture time) and never writes anything: the caller writes the result.
//!
//! A scan is searched for the board where it takes its place in that order, not when it is
//! read: with a known extrinsic ([`CalibrateOptions::prior`]) the camera detections before it
//! predict where the board is ([`prior::Predictor`]), and the detector process, which has the
//! frames before a scan only once its merger releases the scan, searches it at the same point.
//! The capture is read as the order reaches it (one assembled scan ahead), not all at first.

pub mod camera;
pub mod lidar;
pub mod prior;
pub mod recording;
pub mod solver;

use crate::board::detect::{DetectorConfig, GreyView};
use crate::board::{Board, BoardError};
use crate::camera::intrinsics::IntrinsicsError;
use crate::lidar::ExtractConfig;
use crate::output::extrinsic::{Extrinsic, ExtrinsicError, Residuals};
use crate::solve::Targets;
use crate::solve::coverage::{CoverageConfig, Decision, QuarantineReason};
use crate::solve::hold::{HoldConfig, HoldStats, HoldTracker};
use crate::solve::pairing::{LidarBoardScan, PacketTime};
use ::camera::source::{FrameSource, NextFrame};
use ouster::capture::{CaptureError, CaptureReader};
use ouster::meta::MetaError;
use ouster::scan::{DatagramKind, classify};
use ouster::{ScanBatcher, SensorInfo};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

pub use recording::Recording;
pub use solver::{Refusal, Solution, SolveMode, SolverOutcome};

/// The LiDAR capture in a recording.
pub const LIDAR_CAPTURE: &str = "lidar.pcap";
/// The LiDAR metadata in a recording.
pub const LIDAR_METADATA: &str = "lidar.json";
/// The camera intrinsics in a recording.
pub const CAMERA_INTRINSICS: &str = "camera.yaml";
/// The optional board definition in a recording.
pub const BOARD_FILE: &str = "board.toml";
/// The frame directory in a recording.
pub const CAMERA_DIR: &str = "camera";

/// Why the pipeline could not run on a recording. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A required input file or directory is missing.
    #[error("{}: missing ({what})", path.display())]
    Missing {
        /// The path looked for.
        path: PathBuf,
        /// What it should hold.
        what: &'static str,
    },
    /// The camera intrinsics could not be loaded.
    #[error(transparent)]
    Intrinsics(#[from] IntrinsicsError),
    /// The board definition could not be loaded.
    #[error(transparent)]
    Board(#[from] BoardError),
    /// The LiDAR metadata could not be loaded.
    #[error("{}: {source}", path.display())]
    Metadata {
        /// The metadata file.
        path: PathBuf,
        /// What was wrong.
        source: MetaError,
    },
    /// The metadata's packet profile cannot be decoded.
    #[error("{}: lidar packets cannot be decoded: {message}", path.display())]
    Profile {
        /// The metadata file.
        path: PathBuf,
        /// The decoder's reason.
        message: String,
    },
    /// The capture could not be opened or is not a capture.
    #[error("{}: {source}", path.display())]
    Capture {
        /// The capture file.
        path: PathBuf,
        /// What was wrong.
        source: CaptureError,
    },
    /// The capture holds no LiDAR scan for this metadata.
    #[error("{}: no lidar scan matching the metadata {}", capture.display(), metadata.display())]
    NoScans {
        /// The capture.
        capture: PathBuf,
        /// The metadata.
        metadata: PathBuf,
    },
    /// The frame directory could not be listed.
    #[error("{}: {message}", path.display())]
    Frames {
        /// The frame directory.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// The frame directory holds no frame named `<t_ns>.png|.jpg|.pgm`.
    #[error("{}: no camera frames (<t_ns>.png|.jpg|.pgm)", path.display())]
    NoFrames {
        /// The frame directory.
        path: PathBuf,
    },
    /// No frame could be decoded.
    #[error("{}: none of its {count} frames could be decoded (first: {first})", path.display())]
    UndecodableFrames {
        /// The frame directory.
        path: PathBuf,
        /// Frames tried.
        count: usize,
        /// The first error.
        first: String,
    },
    /// The inputs could not be read for the provenance digest.
    #[error(transparent)]
    Digest(#[from] ExtrinsicError),
}

/// Settings of a calibration run.
#[derive(Debug, Clone, Default)]
pub struct CalibrateOptions {
    /// Estimator.
    pub mode: SolveMode,
    /// Board file to use when the recording has no `board.toml` (else the default A3 board).
    pub board: Option<PathBuf>,
    /// Checkerboard detector.
    pub detector: DetectorConfig,
    /// LiDAR board extractor.
    pub extract: ExtractConfig,
    /// Hold segmentation.
    pub hold: HoldConfig,
    /// Acceptance and stop rule.
    pub coverage: CoverageConfig,
    /// A known extrinsic (an earlier result): the LiDAR search prefers the board where the
    /// camera's pose and it put the board. `None`: the search as without it.
    pub prior: Option<prior::ExtrinsicPrior>,
}

/// What a run saw and concluded.
#[derive(Debug, Clone)]
pub struct CalibrationReport {
    /// The recording.
    pub recording: PathBuf,
    /// Camera frames read.
    pub frames: usize,
    /// Frames in which the board was found with a pose.
    pub frames_with_board: usize,
    /// Frames that could not be decoded (skipped).
    pub frames_undecodable: usize,
    /// LiDAR scans assembled.
    pub scans: usize,
    /// Scans in which the extractor found the board.
    pub scans_with_board: usize,
    /// Problems that did not stop the run (a truncated capture, undecodable frames).
    pub warnings: Vec<String>,
    /// What the hold tracker did.
    pub holds: HoldStats,
    /// Each observation's host time and the coverage's decision, in order.
    pub decisions: Vec<(u64, Decision)>,
    /// Every observation the hold tracker made, in the order offered to the solver (accepted or
    /// not): to re-solve the same data another way, or to log it.
    pub observations: Vec<crate::solve::Observation>,
    /// Quarantined observations (host time, reason).
    pub quarantined: Vec<(u64, QuarantineReason)>,
    /// Observations accepted.
    pub accepted: usize,
    /// The 1σ targets of the stop rule.
    pub targets: Targets,
    /// Solved or refused.
    pub outcome: SolverOutcome,
    /// The record to write, when solved.
    pub extrinsic: Option<Extrinsic>,
}

/// A LiDAR scan ready for the tracker, with its packet clock pairs.
struct TimedScan {
    scan: LidarBoardScan,
    packets: Vec<PacketTime>,
}

/// Runs the whole pipeline on `recording`. Input errors are `Err` (naming the file); a run that
/// read its inputs but could not produce a result is `Ok` with [`SolverOutcome::Refused`].
pub fn calibrate(
    recording: &Path,
    options: &CalibrateOptions,
) -> Result<CalibrationReport, PipelineError> {
    let rec = Recording::open(recording, options.board.as_deref())?;
    let Recording {
        capture: capture_path,
        metadata: meta_path,
        frames_dir,
        intrinsics,
        board,
        info,
        ..
    } = rec.clone();

    let mut warnings = Vec::new();
    let mut stream = ScanStream::open(&capture_path, &meta_path, &info, &board, options)?;
    // The first scan now: a capture without one is an input error before any frame is read.
    let mut next = stream.next_times(&mut warnings);
    if stream.assembled == 0 {
        return Err(PipelineError::NoScans {
            capture: capture_path.clone(),
            metadata: meta_path.clone(),
        });
    }
    let mut predictor = options
        .prior
        .map(|p| prior::Predictor::new(p, &board, &options.extract));

    let mut source = rec.frames()?;
    let frame_files: Vec<PathBuf> = source
        .frame_files()
        .iter()
        .map(|f| f.path.clone())
        .collect();
    if frame_files.is_empty() {
        return Err(PipelineError::NoFrames { path: frames_dir });
    }

    let camera_stage = camera::CameraStage::new(
        Box::new(intrinsics.model.clone()),
        board.clone(),
        options.detector.clone(),
    );
    let mut solver = solver::SolverStage::new(
        Box::new(intrinsics.model.clone()),
        board.clone(),
        options.mode,
        options.coverage,
    );
    let mut tracker = HoldTracker::new(&board, options.hold);
    let mut decisions = Vec::new();
    let mut offered = Vec::new();
    let mut offer = |obs: Vec<crate::solve::Observation>, solver: &mut solver::SolverStage| {
        for o in obs {
            offered.push(o.clone());
            let t = o.host_time_ns;
            let d = solver.push(o);
            tracing::info!(host_time_ns = t, decision = ?d, "observation");
            decisions.push((t, d));
        }
    };

    let mut frames = 0usize;
    let mut frames_with_board = 0usize;
    let mut undecodable = 0usize;
    let mut first_frame_error: Option<String> = None;
    loop {
        let frame = match source.next_frame(Duration::ZERO) {
            Ok(NextFrame::Frame(f)) => f,
            Ok(_) => break,
            Err(e) => {
                undecodable += 1;
                tracing::warn!(error = %e, "skipping camera frame");
                first_frame_error.get_or_insert_with(|| e.to_string());
                continue;
            }
        };
        frames += 1;
        // Every scan that had arrived by the frame's capture time goes first.
        while let Some(t) = next.filter(|t| t.arrival_host_ns <= frame.t_ns) {
            if let Some(s) = stream.search(t, predictor.as_ref()) {
                push_scan(&mut tracker, s, &mut solver, &mut offer);
            }
            next = stream.next_times(&mut warnings);
        }
        let width = frame.width as usize;
        let height = frame.height as usize;
        let detection = match GreyView::new(width, height, width, &frame.grey)
            .map_err(camera::CameraStageError::from)
            .and_then(|view| camera_stage.process(frame.t_ns, &view))
        {
            Ok(d) => d,
            Err(e) => {
                undecodable += 1;
                tracing::warn!(t_ns = frame.t_ns, error = %e, "skipping camera frame");
                first_frame_error.get_or_insert_with(|| e.to_string());
                continue;
            }
        };
        if detection.board.is_some() {
            frames_with_board += 1;
        }
        tracing::debug!(
            t_ns = frame.t_ns,
            corners = detection.board.as_ref().map_or(0, |b| b.corners.len()),
            sigma_px = detection.board.as_ref().map(|b| b.pose.sigma_px),
            "camera frame"
        );
        if let Some(p) = &mut predictor {
            p.observe(&detection);
        }
        let obs = tracker.push_camera(detection);
        offer(obs, &mut solver);
    }
    while let Some(t) = next {
        if let Some(s) = stream.search(t, predictor.as_ref()) {
            push_scan(&mut tracker, s, &mut solver, &mut offer);
        }
        next = stream.next_times(&mut warnings);
    }
    let obs = tracker.finish();
    offer(obs, &mut solver);

    if frames == 0 {
        return Err(PipelineError::UndecodableFrames {
            path: frames_dir,
            count: frame_files.len(),
            first: first_frame_error.unwrap_or_default(),
        });
    }
    if undecodable > 0 {
        warnings.push(format!(
            "{}: {undecodable} frames skipped (first: {})",
            frames_dir.display(),
            first_frame_error.unwrap_or_default()
        ));
    }

    let outcome = solver.finish();
    let extrinsic = match &outcome {
        SolverOutcome::Solved(s) => {
            let provenance = rec.provenance()?;
            Some(Extrinsic::new(
                &s.camera_from_lidar,
                &s.covariance,
                u32::try_from(s.observations).unwrap_or(u32::MAX),
                Residuals {
                    camera_rms_px: s.camera_rms_px,
                    lidar_rms_m: s.lidar_rms_m,
                },
                SystemTime::now(),
                provenance,
            ))
        }
        SolverOutcome::Refused(_) => None,
    };
    Ok(CalibrationReport {
        recording: recording.to_path_buf(),
        frames,
        frames_with_board,
        frames_undecodable: undecodable,
        scans: stream.assembled,
        scans_with_board: stream.with_board,
        warnings,
        holds: tracker.stats(),
        decisions,
        observations: offered,
        quarantined: solver.quarantined().to_vec(),
        accepted: solver.accepted(),
        targets: solver.targets(),
        outcome,
        extrinsic,
    })
}

fn push_scan(
    tracker: &mut HoldTracker,
    s: TimedScan,
    solver: &mut solver::SolverStage,
    offer: &mut impl FnMut(Vec<crate::solve::Observation>, &mut solver::SolverStage),
) {
    for p in &s.packets {
        tracker.observe_packet(*p);
    }
    let obs = tracker.push_scan(s.scan);
    offer(obs, solver);
}

/// When a scan's packets arrived (host clock): the first and the last.
#[derive(Debug, Clone, Copy)]
struct ScanTimes {
    first_host_ns: u64,
    arrival_host_ns: u64,
}

/// The capture's scans, assembled one at a time as the merged order reaches them, and the LiDAR
/// stage that searches them. A capture that ends mid-record is a warning, not an error:
/// everything before the damage is used.
struct ScanStream {
    capture_path: PathBuf,
    info: SensorInfo,
    batcher: ScanBatcher,
    reader: CaptureReader<'static>,
    stage: lidar::LidarStage,
    /// The last scan assembled (until the next is).
    scan: ouster::LidarScan,
    /// The capture has more records.
    reading: bool,
    /// Scans assembled.
    assembled: usize,
    /// Scans in which the board was found.
    with_board: usize,
}

impl ScanStream {
    fn open(
        capture_path: &Path,
        meta_path: &Path,
        info: &SensorInfo,
        board: &Board,
        options: &CalibrateOptions,
    ) -> Result<Self, PipelineError> {
        let batcher = ScanBatcher::new(info).map_err(|e| PipelineError::Profile {
            path: meta_path.to_path_buf(),
            message: e.to_string(),
        })?;
        let stage = lidar::LidarStage::new(
            info,
            board,
            options.extract.clone(),
            batcher.format().columns_per_packet,
        )
        .map_err(|e| PipelineError::Profile {
            path: meta_path.to_path_buf(),
            message: e.to_string(),
        })?;
        let reader =
            CaptureReader::open(capture_path).map_err(|source| PipelineError::Capture {
                path: capture_path.to_path_buf(),
                source,
            })?;
        Ok(ScanStream {
            capture_path: capture_path.to_path_buf(),
            info: info.clone(),
            scan: batcher.new_scan(),
            batcher,
            reader,
            stage,
            reading: true,
            assembled: 0,
            with_board: 0,
        })
    }

    /// Assembles the next scan into `self.scan`; false at the end of the capture.
    fn advance(&mut self, warnings: &mut Vec<String>) -> bool {
        while self.reading {
            let d = match self.reader.next() {
                Ok(Some(d)) => d,
                Ok(None) => {
                    self.reading = false;
                    break;
                }
                Err(e) => {
                    let w = format!(
                        "{}: {e}; using the scans before it",
                        self.capture_path.display()
                    );
                    tracing::warn!("{w}");
                    warnings.push(w);
                    self.reading = false;
                    break;
                }
            };
            let kind = classify(
                &self.info,
                Some(self.batcher.format()),
                d.dst.port(),
                d.payload.len(),
            );
            if kind != DatagramKind::Lidar {
                continue;
            }
            match self.batcher.push(d.payload, d.host_time_ns, &mut self.scan) {
                Ok(true) => {
                    self.assembled += 1;
                    return true;
                }
                Ok(false) => {}
                Err(e) => tracing::debug!(error = %e, "lidar packet rejected"),
            }
        }
        let flushed = self.batcher.flush(&mut self.scan);
        self.assembled += usize::from(flushed);
        flushed
    }

    /// Assembles the next scan with a packet that has a valid column and gives its packets'
    /// times; `None` at the end of the capture.
    fn next_times(&mut self, warnings: &mut Vec<String>) -> Option<ScanTimes> {
        while self.advance(warnings) {
            let packets = self.stage.packet_times(&self.scan);
            let first = packets.iter().map(|p| p.host_ns).min();
            let last = packets.iter().map(|p| p.host_ns).max();
            if let (Some(first_host_ns), Some(arrival_host_ns)) = (first, last) {
                return Some(ScanTimes {
                    first_host_ns,
                    arrival_host_ns,
                });
            }
        }
        None
    }

    /// Searches the scan assembled last (whose packets arrived at `times`) for the board, with
    /// the prediction of `predictor` if any.
    fn search(
        &mut self,
        times: ScanTimes,
        predictor: Option<&prior::Predictor>,
    ) -> Option<TimedScan> {
        let board_prior =
            predictor.and_then(|p| p.predict(times.first_host_ns, times.arrival_host_ns));
        match self.stage.process(&self.scan, board_prior.as_ref()) {
            Ok(Some((scan, packets))) => {
                if scan.board.is_some() {
                    self.with_board += 1;
                }
                Some(TimedScan { scan, packets })
            }
            Ok(None) => None,
            Err(e) => {
                tracing::warn!(frame_id = self.scan.frame_id, error = %e, "skipping lidar scan");
                None
            }
        }
    }
}
