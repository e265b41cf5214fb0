//! `planecal solver --recording <dir> --out <dir> [--mode ml|plane] [--force] …`: the solver
//! process. Exit 0: a result was written; 2: coverage not reached (the reason names the weak
//! directions); 1: an error.

use crate::daemon::solver::SolverOptions;
use crate::daemon::{EXIT_INPUT_ERROR, IpcArgs, recording::Recording};
use crate::pipeline::SolveMode;
use anyhow::Context;
use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Arguments of `planecal solver`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// IPC instance.
    #[command(flatten)]
    pub ipc: IpcArgs,
    /// The recording (intrinsics, board, provenance).
    #[arg(long)]
    pub recording: PathBuf,
    /// Board when the recording has none.
    #[arg(long)]
    pub board: Option<PathBuf>,
    /// Output directory: extrinsic.json, history/, observations.log.
    #[arg(long)]
    pub out: PathBuf,
    /// Estimator.
    #[arg(long, default_value = "ml", value_parser = ["ml", "plane"])]
    pub mode: String,
    /// Replace an existing result even if the new one has a larger uncertainty.
    #[arg(long)]
    pub force: bool,
    /// Status messages per second ([status] update_rate_hz).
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
    let rec = Recording::open(&args.recording, args.board.as_deref())
        .with_context(|| format!("reading {}", args.recording.display()))?;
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
        out: args.out.clone(),
        force: args.force,
        status_interval: Duration::from_secs_f64(1.0 / rate),
    };
    let report =
        crate::daemon::solver::run(&args.ipc.config(), &rec, &options).context("solver")?;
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
