//! The binary's subcommands. Each submodule turns parsed arguments into work and output; the
//! computation itself lives in the library modules so tests can drive it without a process.

pub mod bench_accuracy;
pub mod bench_board;
pub mod bench_camera;
pub mod bench_extract;
pub mod bench_lidar;
pub mod bench_pipeline;
pub mod calibrate;
pub mod camera;
pub mod demo;
pub mod detector;
pub mod export;
pub mod inspect_board;
pub mod inspect_lidar;
pub mod inspect_scan;
pub mod lidar;
pub mod overlay;
pub mod record;
pub mod replay;
pub mod run;
pub mod simulate;
pub mod solver;
pub mod status;
