//! `planecal solver --config FILE [--boot-check]`: the live solver (state directory, σ targets and
//! boot check from the configuration); with `--boot-check`, the boot-time check of the stored
//! calibration (`planecal run --boot-check` starts it).
//!
//! `planecal solver --recording <dir> --out <dir> [--mode ml|plane] [--force] …`: the solver of a
//! replay.
//!
//! Exit 0: a result was written (or, boot check: verified or recalibrated); 2: coverage not
//! reached (the reason names the weak directions), or the boot check gave up; 1: an error.

use crate::config::Config;
use crate::daemon::solver::SolverOptions;
use crate::daemon::{EXIT_INPUT_ERROR, IpcArgs, recording::Recording};
use crate::pipeline::SolveMode;
use anyhow::{Context, bail};
use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Arguments of `planecal solver`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Live: the configuration (IPC instance, inputs, state directory, targets, boot check).
    #[arg(long, conflicts_with_all = ["instance", "ipc_root", "lossless", "recording", "board", "out", "mode", "force", "status_rate_hz"])]
    pub config: Option<PathBuf>,
    /// Live: the boot-time check of the stored calibration instead of a calibration.
    #[arg(long, requires = "config")]
    pub boot_check: bool,
    /// Replay: iceoryx2 instance name.
    #[arg(long, required_unless_present = "config")]
    pub instance: Option<String>,
    /// Replay: iceoryx2 root directory (absolute).
    #[arg(long, required_unless_present = "config")]
    pub ipc_root: Option<PathBuf>,
    /// Replay: lossless delivery.
    #[arg(long)]
    pub lossless: bool,
    /// Replay: the recording (intrinsics, board, provenance).
    #[arg(long, required_unless_present = "config")]
    pub recording: Option<PathBuf>,
    /// Replay: board when the recording has none.
    #[arg(long)]
    pub board: Option<PathBuf>,
    /// Replay: output directory: extrinsic.json, history/, observations.log.
    #[arg(long, required_unless_present = "config")]
    pub out: Option<PathBuf>,
    /// Replay: estimator.
    #[arg(long, default_value = "ml", value_parser = ["ml", "plane"])]
    pub mode: String,
    /// Replay: replace an existing result even if the new one has a larger uncertainty.
    #[arg(long)]
    pub force: bool,
    /// Replay: status messages per second ([status] update_rate_hz).
    #[arg(long, default_value_t = 2.0)]
    pub status_rate_hz: f64,
}

/// Runs the solver and maps its verdict to the exit status.
pub fn main(args: &Args) -> ExitCode {
    match run(args) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("planecal solver: {e:#}");
            ExitCode::from(EXIT_INPUT_ERROR)
        }
    }
}

fn run(args: &Args) -> anyhow::Result<u8> {
    if let Some(path) = &args.config {
        let config = Config::from_file(path).context("reading the configuration")?;
        let report = crate::daemon::live::run_solver(&config, path, args.boot_check).context(
            if args.boot_check {
                "boot check"
            } else {
                "solver"
            },
        )?;
        writeln!(std::io::stdout().lock(), "{}", report.message)?;
        return Ok(report.exit);
    }
    let (Some(instance), Some(ipc_root), Some(recording), Some(out)) =
        (&args.instance, &args.ipc_root, &args.recording, &args.out)
    else {
        bail!(
            "give --config FILE (live), or --recording, --out, --instance and --ipc-root (replay)"
        );
    };
    let ipc = IpcArgs {
        instance: instance.clone(),
        ipc_root: ipc_root.clone(),
        lossless: args.lossless,
    };
    let rec = Recording::open(recording, args.board.as_deref())
        .with_context(|| format!("reading {}", recording.display()))?;
    let rate = if args.status_rate_hz.is_finite() && args.status_rate_hz > 0.0 {
        args.status_rate_hz
    } else {
        anyhow::bail!(
            "--status-rate-hz {}: expected a positive rate",
            args.status_rate_hz
        );
    };
    let options = SolverOptions {
        mode: if args.mode == "plane" {
            SolveMode::Plane
        } else {
            SolveMode::Ml
        },
        out: out.clone(),
        force: args.force,
        status_interval: Duration::from_secs_f64(1.0 / rate),
    };
    let report = crate::daemon::solver::run(&ipc.config(), &rec, &options).context("solver")?;
    let d = &report.detector;
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "replay {}: {} frames ({} with the board, {} skipped), {} lidar scans ({} with the board), {} holds, {} observations",
        rec.dir.display(),
        d.frames,
        d.frames_with_board,
        d.frames_skipped,
        d.scans,
        d.scans_with_board,
        d.holds,
        d.observations
    )?;
    writeln!(out, "{}", report.message)?;
    Ok(report.exit)
}
