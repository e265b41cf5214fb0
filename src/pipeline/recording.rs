//! The inputs of a recording (DESIGN.md layout), loaded once with the same files, board rule and
//! errors for [`super::calibrate`] and the replay processes.

use super::{
    BOARD_FILE, CAMERA_DIR, CAMERA_INTRINSICS, LIDAR_CAPTURE, LIDAR_METADATA, PipelineError,
};
use crate::board::Board;
use crate::camera::intrinsics::{CameraIntrinsics, load_intrinsics};
use crate::output::extrinsic::{Mode, Provenance, input_digest};
use ::camera::replay::ReplaySource;
use ::camera::source::FrameOptions;
use ouster::{ScanBatcher, SensorInfo};
use std::path::{Path, PathBuf};

/// The board used when neither the recording nor the caller gives one .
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
    /// Loads the small inputs (metadata, intrinsics, board) of `dir`.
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

    /// The result's provenance.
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
