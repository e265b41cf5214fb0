//! planecal: on-vehicle LiDAR–camera extrinsic calibration from a hand-held planar checkerboard.
//!
//! Each board pose is seen as a plane by the camera (checkerboard corners through the lens model,
//! planar PnP) and by the Ouster LiDAR (the board's points, robust plane fit); one joint robust SE(3)
//! problem over all poses gives `camera_from_lidar` with its covariance.
//!
//! # Conventions
//!
//! These hold everywhere in the project; they are stated here once.
//!
//! - **Units**: SI everywhere (metres, radians, seconds). Degrees and millimetres appear only in
//!   human-facing output.
//! - **Transforms** are named `a_from_b` (`camera_from_lidar` maps a point in the LiDAR frame into the
//!   camera frame) and are `nalgebra::Isometry3<f64>`. In files the same transform is `T_camera_lidar`.
//!   Points carry their frame in the name: `p_in_lidar`.
//! - **Camera frame**: optical — x right, y down, z forward.
//! - **LiDAR frame**: the Ouster *sensor* frame, i.e. the xyz the vendor SDK gives without user
//!   extrinsics (`lidar_to_sensor_transform` applied), in metres.
//! - **Board frame**: origin at the first inner corner; inner corner (c, r) at (c·s, r·s, 0) for square
//!   size s; x along c, y along r, z = x × y, pointing into the board (away from the printed face).
//! - **Pixels**: (0, 0) is the centre of the top-left pixel, as in OpenCV.
//! - **Time**: nanoseconds since the unix epoch on the host clock at which a frame or packet was
//!   received (the pcap record time in replay). The LiDAR's own column timestamps are used for
//!   intra-scan timing; their offset to host time is estimated, never assumed zero.
//! - **Covariances** of poses are 6×6 in the order [rotation vector (rad), translation (m)], for a
//!   perturbation applied on the left: `T' = exp(δ) · T`.

pub mod board;
pub mod camera;
pub mod cli;
pub mod config;
pub mod cpu_time;
pub mod daemon;
pub mod geometry;
pub mod ipc;
pub mod lidar;
pub mod output;
pub mod pipeline;
pub mod record;
pub mod sim;
pub mod solve;
pub mod status;
