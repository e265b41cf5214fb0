//! `planecal run [--config FILE] [--boot-check]`: the daemon on live sensors — the four processes
//! (camera, LiDAR, detector, solver) from this binary with the configuration, supervised (crashed
//! roles restarted, SIGTERM forwarded). What systemd's `planecal.target` does on a vehicle, in one
//! command.
//!
//! Each start is a new session: the previous session's observation log in the state directory is
//! renamed aside (never deleted); a role restarted within the session restores it.
//!
//! Without `--boot-check`: a calibration session. The solver collects board poses until the σ
//! targets are met, writes `[state] dir/extrinsic.json` (the previous one to `history/`), and the
//! processes keep running (status served) until Ctrl-C / SIGTERM. Exit 0 on a stop; 1 when the
//! configuration or an input is bad (a one-line error naming the file and field) or a role keeps
//! failing.
//!
//! With `--boot-check`: the boot-time check of the stored calibration. Exit 0: verified (recorded
//! in `verified.json` and `boot_check.json`) or recalibrated after significant drift (the new
//! extrinsic written, the old one in `history/`, the drift in mm and degrees printed); 2: gave up
//! (no board in view within `[boot_check] timeout_s`, too few poses, or drift that the new estimate
//! is not confident enough to correct) with the stored calibration untouched; 1: input error.
//! The check tests once the poses meet the σ targets (and `[boot_check] min_observations`); at the
//! timeout it tests what it has if that determines the pose (a verification then says from how
//! many poses), else gives up.

use crate::config::DEFAULT_CONFIG_PATH;
use crate::daemon::EXIT_INPUT_ERROR;
use crate::daemon::supervisor::{RunOptions, run_live};
use std::path::PathBuf;
use std::process::ExitCode;

/// Arguments of `planecal run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The configuration (default /etc/planecal/planecal.toml).
    #[arg(long, default_value = DEFAULT_CONFIG_PATH)]
    pub config: PathBuf,
    /// Check the stored calibration against fresh observations instead of calibrating.
    #[arg(long)]
    pub boot_check: bool,
}

/// Runs the supervisor and maps the outcome to the exit status.
pub fn main(args: &Args) -> ExitCode {
    let options = RunOptions {
        config: args.config.clone(),
        boot_check: args.boot_check,
        exe: None,
    };
    match run_live(&options) {
        Ok(outcome) => {
            if outcome.exit != 0 {
                eprintln!("planecal: {}", outcome.message);
            }
            ExitCode::from(outcome.exit)
        }
        Err(e) => {
            eprintln!("planecal run: {:#}", anyhow::Error::from(e));
            ExitCode::from(EXIT_INPUT_ERROR)
        }
    }
}
