//! The camera model: lens models (project, unproject, Jacobians), intrinsics files, and the board
//! pose from detected corners (planar PnP with covariance).

pub mod intrinsics;
pub mod lens;
pub mod pnp;

pub use intrinsics::{CameraIntrinsics, IntrinsicsError, load_intrinsics};
pub use lens::{CameraModel, CameraModelError, Distortion};
pub use pnp::{
    AlternativePose, BoardPose, PixelNoise, PlaneInCamera, PnpError, estimate_board_pose,
};

use nalgebra::{Matrix2x3, Vector2, Vector3};

/// Why a pixel could not be turned back into a ray.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LensError {
    /// The iterative inversion of the distortion did not converge (the pixel lies where the
    /// distortion polynomial is not invertible, or outside the model's valid field of view).
    #[error(
        "undistortion of pixel ({u:.2}, {v:.2}) did not converge ({iterations} iterations, residual {residual_px:.2e} px)"
    )]
    NoConvergence {
        u: f64,
        v: f64,
        iterations: usize,
        residual_px: f64,
    },
}

/// A central camera: maps points in the camera's optical frame (x right, y down, z forward) to
/// pixels ((0, 0) is the centre of the top-left pixel) and back.
///
/// Every lens model of the project implements this; the detector, the pose fit, the estimators
/// and the renderer are written against it.
pub trait Projection: Send + Sync + std::fmt::Debug {
    /// Pixel of a point in the camera frame; `None` where the model is not defined (behind the
    /// camera for pinhole models, beyond the valid field of view).
    fn project(&self, p_in_camera: &Vector3<f64>) -> Option<Vector2<f64>>;

    /// Pixel and its 2×3 Jacobian with respect to the point in the camera frame.
    fn project_with_jacobian(
        &self,
        p_in_camera: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)>;

    /// Unit-length ray in the camera frame through a pixel.
    fn unproject(&self, pixel: &Vector2<f64>) -> Result<Vector3<f64>, LensError>;

    /// Image size in pixels, [width, height].
    fn image_size(&self) -> [u32; 2];
}

/// The shared third-party test data (`../shared/data` beside the checkout; `/work/shared/data`
/// from a worktree elsewhere).
#[cfg(test)]
pub(crate) fn shared_data_dir() -> std::path::PathBuf {
    let beside = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if beside.is_dir() {
        beside
    } else {
        std::path::PathBuf::from("/work/shared/data")
    }
}
