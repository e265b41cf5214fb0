//! `planecal replay <recording> --out <dir> [--mode ml|plane] [--realtime] [--prior FILE]`: the four processes on
//! a recording. Exit status as `planecal calibrate`: 0 with a result in `<dir>/extrinsic.json`, 2
//! when coverage is not reached (the weak directions are named), 1 for input errors (nothing is
//! written).

use crate::daemon::EXIT_INPUT_ERROR;
use crate::daemon::supervisor::{ReplayOptions, replay};
use crate::pipeline::SolveMode;
use std::path::PathBuf;
use std::process::ExitCode;

/// Arguments of `planecal replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The recording directory (lidar.pcap, lidar.json, camera.yaml, camera/, optional board.toml).
    pub recording: PathBuf,
    /// Directory to write extrinsic.json into (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Estimator: `ml` (default) or `plane`.
    #[arg(long, default_value = "ml", value_parser = ["ml", "plane"])]
    pub mode: String,
    /// Board definition when the recording has no board.toml.
    #[arg(long)]
    pub board: Option<PathBuf>,
    /// Publish frames and scans at their recorded times (default: as fast as possible, nothing
    /// dropped).
    #[arg(long)]
    pub realtime: bool,
    /// Replace an existing result even if the new one has a larger uncertainty.
    #[arg(long)]
    pub force: bool,
    /// A known extrinsic (an earlier extrinsic.json): the LiDAR search prefers the board where
    /// it and the camera's pose put it (as `planecal calibrate --prior`).
    #[arg(long)]
    pub prior: Option<PathBuf>,
    /// iceoryx2 instance name (default: derived from the process id).
    #[arg(long)]
    pub instance: Option<String>,
    /// iceoryx2 root directory (default: $XDG_RUNTIME_DIR/planecal or a directory in the temp dir).
    #[arg(long)]
    pub ipc_root: Option<PathBuf>,
}

/// Runs the replay and maps the outcome to the exit status.
pub fn main(args: &Args) -> ExitCode {
    let options = ReplayOptions {
        recording: args.recording.clone(),
        out: args.out.clone(),
        mode: if args.mode == "plane" {
            SolveMode::Plane
        } else {
            SolveMode::Ml
        },
        board: args.board.clone(),
        realtime: args.realtime,
        force: args.force,
        prior: args.prior.clone(),
        instance: args.instance.clone(),
        ipc_root: args.ipc_root.clone(),
        exe: None,
    };
    match replay(&options) {
        Ok(outcome) => {
            if outcome.exit != 0 {
                eprintln!("planecal: {}", outcome.message);
            }
            ExitCode::from(outcome.exit)
        }
        Err(e) => {
            eprintln!(
                "planecal: replaying {}: {:#}",
                args.recording.display(),
                anyhow::Error::from(e)
            );
            ExitCode::from(EXIT_INPUT_ERROR)
        }
    }
}
