//! Arbitrary text as `board.toml` (`Board::from_toml_str`) and as `planecal.toml`
//! (`Config::from_toml_str`: parse, path resolution, validation), then what the daemon derives
//! from a valid config at start-up. Invalid UTF-8 is not fed: both are read with
//! `read_to_string`, which rejects it before any parser runs.
#![no_main]

use libfuzzer_sys::fuzz_target;
use planecal::board::Board;
use planecal::config::Config;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(board) = Board::from_toml_str(text, "/fuzz/board.toml") {
        let _ = board.corner_count();
        let _ = board.outline_polygon();
    }
    if let Ok(config) = Config::from_toml_str(text, Path::new("/fuzz/planecal.toml")) {
        let _ = config.ipc.prefix();
        let _ = config.camera.size_px();
        let _ = config.lidar.metadata_source();
        let _ = config.lidar.bind_socket_addr();
        let _ = config.detector.max_pair_gap_ns();
        let _ = config.detector.still_max_rotation_rad_per_s();
        let _ = config.solver.sigma_rotation_rad();
        let _ = config.boot_check.timeout();
        let _ = config.status.update_interval();
    }
});
