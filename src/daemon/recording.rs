//! The inputs of a recording as the replay processes load them: the same files, the same board
//! rule and the same errors as [`crate::pipeline::calibrate`], and a pre-flight check the
//! supervisor runs before it starts any process, so a bad recording is an error naming the file
//! and nothing is written.

use crate::board::Board;
use crate::camera::intrinsics::{CameraIntrinsics, load_intrinsics};
use crate::output::extrinsic::{Mode, Provenance, input_digest};
use crate::pipeline::{
    BOARD_FILE, CAMERA_DIR, CAMERA_INTRINSICS, LIDAR_CAPTURE, LIDAR_METADATA, PipelineError,
};
use ::camera::replay::ReplaySource;
use ::camera::source::{FrameOptions, FrameSource, NextFrame};
use ouster::capture::CaptureReader;
use ouster::scan::{DatagramKind, classify};
use ouster::{ScanBatcher, SensorInfo};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The board used when neither the recording nor the caller gives one (as `calibrate`).
const DEFAULT_BOARD_TOML: &str = include_str!("../../config/boards/a3_9x6_40mm.toml");

/// The loaded inputs of a recording.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The recording directory.
    pub dir: PathBuf,
    /// `lidar.pcap`.
    pub capture: PathBuf,
    /// `lidar.json`.
    pub metadata: PathBuf,
    /// `camera.yaml`.
    pub intrinsics_path: PathBuf,
    /// `camera/`.
    pub frames_dir: PathBuf,
    /// The camera intrinsics.
    pub intrinsics: CameraIntrinsics,
    /// The board.
    pub board: Board,
    /// The board file, when not the built-in default.
    pub board_file: Option<PathBuf>,
    /// The LiDAR metadata.
    pub info: SensorInfo,
}

impl Recording {
    /// Loads the small inputs (metadata, intrinsics, board) of `dir`, like `calibrate`.
    pub fn open(dir: &Path, board: Option<&Path>) -> Result<Self, PipelineError> {
        if !dir.is_dir() {
            return Err(PipelineError::Missing {
                path: dir.to_path_buf(),
                what: "the recording directory",
            });
        }
        let need = |name: &str, what: &'static str| {
            let path = dir.join(name);
            if path.exists() {
                Ok(path)
            } else {
                Err(PipelineError::Missing { path, what })
            }
        };
        let capture = need(LIDAR_CAPTURE, "the Ouster capture")?;
        let metadata = need(LIDAR_METADATA, "the Ouster sensor metadata")?;
        let intrinsics_path = need(CAMERA_INTRINSICS, "the camera intrinsics")?;
        let frames_dir = need(CAMERA_DIR, "the camera frame directory")?;
        let intrinsics = load_intrinsics(&intrinsics_path)?;
        let board_path = dir.join(BOARD_FILE);
        let (board, board_file) = if board_path.exists() {
            (Board::from_file(&board_path)?, Some(board_path))
        } else if let Some(p) = board {
            (Board::from_file(p)?, Some(p.to_path_buf()))
        } else {
            (
                Board::from_toml_str(DEFAULT_BOARD_TOML, "config/boards/a3_9x6_40mm.toml")?,
                None,
            )
        };
        let info = SensorInfo::from_path(&metadata).map_err(|source| PipelineError::Metadata {
            path: metadata.clone(),
            source,
        })?;
        Ok(Recording {
            dir: dir.to_path_buf(),
            capture,
            metadata,
            intrinsics_path,
            frames_dir,
            intrinsics,
            board,
            board_file,
            info,
        })
    }

    /// A packet batcher for the metadata's profile.
    pub fn batcher(&self) -> Result<ScanBatcher, PipelineError> {
        ScanBatcher::new(&self.info).map_err(|e| PipelineError::Profile {
            path: self.metadata.clone(),
            message: e.to_string(),
        })
    }

    /// The frame source of the recording.
    pub fn frames(&self) -> Result<ReplaySource, PipelineError> {
        ReplaySource::open(&self.frames_dir, FrameOptions::default()).map_err(|e| {
            PipelineError::Frames {
                path: self.frames_dir.clone(),
                message: e.to_string(),
            }
        })
    }

    /// The result's provenance, as `calibrate` writes it.
    pub fn provenance(&self) -> Result<Provenance, PipelineError> {
        let mut inputs = vec![
            self.capture.clone(),
            self.metadata.clone(),
            self.intrinsics_path.clone(),
        ];
        inputs.extend(self.board_file.clone());
        inputs.extend(self.frames()?.frame_files().iter().map(|f| f.path.clone()));
        Ok(Provenance {
            lidar_serial: self.info.serial.to_string(),
            lidar_firmware: self.info.firmware.clone(),
            camera: self.intrinsics.camera_name.clone().unwrap_or_else(|| {
                self.dir
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            }),
            software: Provenance::this_software(),
            input: input_digest(&inputs)?,
            mode: Mode::Replay,
        })
    }
}

/// What the pre-flight check read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Preflight {
    /// Camera frame files.
    pub frames: usize,
    /// LiDAR scans assembled.
    pub scans: usize,
    /// Earliest host time in the recording (first frame or packet), ns.
    pub first_time_ns: u64,
}

/// Reads the whole capture and the first decodable frame, so that every input error surfaces
/// before a process starts. A capture that ends mid-record is refused (the daemon replays a
/// recording to validate it; `calibrate` uses the prefix with a warning).
pub fn preflight(rec: &Recording) -> Result<Preflight, super::DaemonError> {
    let mut batcher = rec.batcher()?;
    let capture_err = |source| PipelineError::Capture {
        path: rec.capture.clone(),
        source,
    };
    let mut reader = CaptureReader::open(&rec.capture).map_err(capture_err)?;
    let mut scan = batcher.new_scan();
    let mut scans = 0usize;
    let mut first_time_ns = u64::MAX;
    while let Some(d) = reader.next().map_err(capture_err)? {
        let kind = classify(
            &rec.info,
            Some(batcher.format()),
            d.dst.port(),
            d.payload.len(),
        );
        if kind != DatagramKind::Lidar {
            continue;
        }
        first_time_ns = first_time_ns.min(d.host_time_ns);
        if let Ok(true) = batcher.push(d.payload, d.host_time_ns, &mut scan) {
            scans += 1;
        }
    }
    while batcher.flush(&mut scan) {
        scans += 1;
    }
    if reader.counters().truncated {
        return Err(super::DaemonError::TruncatedCapture {
            path: rec.capture.clone(),
        });
    }
    if scans == 0 {
        return Err(super::DaemonError::Input(PipelineError::NoScans {
            capture: rec.capture.clone(),
            metadata: rec.metadata.clone(),
        }));
    }
    let mut source = rec.frames()?;
    let frames = source.frame_files().len();
    if frames == 0 {
        return Err(super::DaemonError::Input(PipelineError::NoFrames {
            path: rec.frames_dir.clone(),
        }));
    }
    let mut first_error = None;
    let mut decoded = false;
    loop {
        match source.next_frame(Duration::ZERO) {
            Ok(NextFrame::Frame(f)) => {
                first_time_ns = first_time_ns.min(f.t_ns);
                decoded = true;
                break;
            }
            Ok(_) => break,
            Err(e) => {
                first_error.get_or_insert_with(|| e.to_string());
            }
        }
    }
    if !decoded {
        return Err(super::DaemonError::Input(
            PipelineError::UndecodableFrames {
                path: rec.frames_dir.clone(),
                count: frames,
                first: first_error.unwrap_or_default(),
            },
        ));
    }
    Ok(Preflight {
        frames,
        scans,
        first_time_ns,
    })
}
