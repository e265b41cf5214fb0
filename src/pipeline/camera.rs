//! The camera stage: one grey frame → a [`CameraDetection`] (checkerboard corners, planar PnP with
//! its covariance). Ambiguous poses (the mirror pose fits nearly as well) are passed on with their
//! flag: the hold tracker drops them and counts them, so they neither become measurements nor
//! look like motion.

use crate::board::Board;
use crate::board::detect::{DetectError, DetectorConfig, GreyView, detect};
use crate::camera::Projection;
use crate::camera::pnp::{PixelNoise, PnpError, estimate_board_pose};
use crate::solve::Corner;
use crate::solve::pairing::{CameraDetection, FrameBoard};

/// The corner σ the PnP covariance uses is never below this, pixels: with few corners the
/// residual estimate can come out implausibly small, and a sub-0.05 px corner is not what a
/// printed board under real optics gives.
pub const MIN_CORNER_SIGMA_PX: f64 = 0.05;

/// Fewest corners the stage fits a pose to (a homography's worth, with margin).
pub const MIN_POSE_CORNERS: usize = 6;

/// Why a frame could not be processed (the frame is then skipped, not the recording).
#[derive(Debug, thiserror::Error)]
pub enum CameraStageError {
    /// The image buffer does not match its size.
    #[error("image: {0}")]
    Image(#[from] DetectError),
}

/// Frame in, detection out. Pure.
pub struct CameraStage {
    camera: Box<dyn Projection + Send + Sync>,
    board: Board,
    detector: DetectorConfig,
}

impl std::fmt::Debug for CameraStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraStage")
            .field("board", &self.board)
            .finish()
    }
}

impl CameraStage {
    /// A stage for `camera` (the lens model of the raw image) and `board`.
    pub fn new(
        camera: Box<dyn Projection + Send + Sync>,
        board: Board,
        detector: DetectorConfig,
    ) -> Self {
        CameraStage {
            camera,
            board,
            detector,
        }
    }

    /// Finds the board in the frame taken at `host_time_ns` and fits its pose. A frame without a
    /// board, or whose corners give no pose, is a detection without a board (it ends a hold).
    pub fn process(
        &self,
        host_time_ns: u64,
        image: &GreyView<'_>,
    ) -> Result<CameraDetection, CameraStageError> {
        let none = CameraDetection {
            host_time_ns,
            board: None,
        };
        let Some(found) = detect(image, &self.board, &self.detector)? else {
            return Ok(none);
        };
        if found.corners.len() < MIN_POSE_CORNERS {
            return Ok(none);
        }
        let points: Vec<_> = found
            .corners
            .iter()
            .map(|c| self.board.corner(c.index[0], c.index[1]))
            .collect();
        let pixels: Vec<_> = found.corners.iter().map(|c| c.pixel).collect();
        match self.fit(&points, &pixels) {
            Ok(pose) => {
                let corners = found
                    .corners
                    .iter()
                    .map(|c| Corner {
                        index: [
                            u32::try_from(c.index[0]).unwrap_or(u32::MAX),
                            u32::try_from(c.index[1]).unwrap_or(u32::MAX),
                        ],
                        pixel: c.pixel,
                    })
                    .collect();
                Ok(CameraDetection {
                    host_time_ns,
                    board: Some(FrameBoard { corners, pose }),
                })
            }
            Err(e) => {
                tracing::debug!(host_time_ns, error = %e, "board found but no pose");
                Ok(none)
            }
        }
    }

    /// PnP with σ from the residuals, floored at [`MIN_CORNER_SIGMA_PX`].
    fn fit(
        &self,
        points: &[nalgebra::Point3<f64>],
        pixels: &[nalgebra::Vector2<f64>],
    ) -> Result<crate::camera::pnp::BoardPose, PnpError> {
        let pose = estimate_board_pose(
            self.camera.as_ref(),
            points,
            pixels,
            PixelNoise::FromResiduals,
        )?;
        if pose.sigma_px >= MIN_CORNER_SIGMA_PX {
            Ok(pose)
        } else {
            estimate_board_pose(
                self.camera.as_ref(),
                points,
                pixels,
                PixelNoise::SigmaPx(MIN_CORNER_SIGMA_PX),
            )
        }
    }
}
