//! The binary's subcommands. Each submodule turns parsed arguments into work and output; the
//! computation itself lives in the library modules so tests can drive it without a process.

pub mod inspect_lidar;
pub mod bench_lidar;
