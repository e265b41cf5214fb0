//! The camera model: lens models (project, unproject, Jacobians), intrinsics files, and the board
//! pose from detected corners (planar PnP with covariance).
