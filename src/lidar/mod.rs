//! The board in LiDAR scans: segmentation of the organised range image and robust plane fitting.
//!
//! - [`scan`]: the organised scan view the extractor reads (destaggered range, xyz, beam LUT,
//!   reflectivity, column times), independent of the driver crate.
//! - [`extract`]: finding the board in one scan with no manual region (optionally a predicted one).
//! - [`plane`]: RANSAC and the refinement on range residuals along each beam, with covariance.
//! - [`tracker`]: across scans — what moved in front of the background ranks first, and a plate
//!   standing where it was first seen is scene (a board brought onto a stand is not).
//! - [`sim`]: a scene simulator (Ouster beam model, analytic ray casting) for tests and benchmarks.
//! - [`bench`]: the `planecal bench extract` measurement.

pub mod adapter;
pub mod bench;
pub mod extract;
pub mod plane;
pub mod scan;
pub mod sim;
pub mod tracker;

pub use extract::{BoardDetection, BoardPrior, ExtractConfig, Extractor, Quality};
pub use plane::{Plane, PlaneFit};
pub use scan::{Scan, ScanView};
pub use tracker::{TrackedBoard, Tracker};

/// Why a scan could not be searched.
#[derive(Debug, thiserror::Error)]
pub enum LidarError {
    /// A grid of the scan view does not have the size its dimensions imply.
    #[error("scan field `{field}` has {len} entries, expected {expected}")]
    BadShape {
        /// The field.
        field: &'static str,
        /// Its length.
        len: usize,
        /// The length expected from `height`, `width`.
        expected: usize,
    },
}

#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_recording;
