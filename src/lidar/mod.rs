//! The board in LiDAR scans: segmentation of the organised range image and robust plane fitting.
