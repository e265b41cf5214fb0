//! `planecal solver --config FILE [--boot-check]`: the live solver (state directory, σ targets and
//! boot check from the configuration); with `--boot-check`, the boot-time check of the stored
//! calibration (`planecal run --boot-check` starts it).
//!
//! `planecal solver --recording <dir> --out <dir> [--mode ml|plane] [--force] …`: the solver of a
//! replay.
//!
//! Exit 0: a result was written (or, boot check: verified or recalibrated); 2: coverage not
//! reached (the reason names the weak directions), or the boot check gave up; 1: an error.

use super::camera::ProcessArgs;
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
    /// Live (`--config`) or replay, and the inputs of either.
    #[command(flatten)]
    pub process: ProcessArgs,
    /// Live: the boot-time check of the stored calibration instead of a calibration.
    #[arg(long, requires = "config")]
    pub boot_check: bool,
    /// Replay: output directory: extrinsic.json, history/, observations.log.
    #[arg(long, required_unless_present = "config", conflicts_with = "config")]
    pub out: Option<PathBuf>,
    /// Replay: estimator.
    #[arg(long, default_value = "ml", value_parser = ["ml", "plane"], conflicts_with = "config")]
    pub mode: String,
    /// Replay: replace an existing result even if the new one has a larger uncertainty.
    #[arg(long, conflicts_with = "config")]
    pub force: bool,
    /// Replay: status messages per second ([status] update_rate_hz).
    #[arg(long, default_value_t = 2.0, conflicts_with = "config")]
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
    let p = &args.process;
    if args.boot_check && p.config.is_none() {
        bail!("--boot-check checks the live calibration: give it with --config FILE, not a replay");
    }
    if let Some(path) = &p.config {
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
        (&p.instance, &p.ipc_root, &p.recording, &args.out)
    else {
        bail!(
            "give --config FILE (live), or --recording, --out, --instance and --ipc-root (replay)"
        );
    };
    let ipc = IpcArgs {
        instance: instance.clone(),
        ipc_root: ipc_root.clone(),
        lossless: p.lossless,
    };
    let rec = Recording::open(recording, p.board.as_deref())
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    /// The process CLIs as `main` mounts them (a subcommand each).
    #[derive(Debug, clap::Parser)]
    enum Cli {
        Camera(super::super::camera::Args),
        Lidar(super::super::lidar::Args),
        Detector(super::super::detector::Args),
        Solver(Args),
    }

    fn parse(line: &str) -> Result<Cli, clap::Error> {
        Cli::try_parse_from(std::iter::once("planecal").chain(line.split_whitespace()))
    }

    /// The command lines the supervisor and the systemd units give (`daemon::supervisor`,
    /// `systemd/*.service`) parse to the same fields; the conflicts live/replay hold.
    #[test]
    fn the_supervisor_and_unit_command_lines_parse() {
        let replay = "--instance i --ipc-root /r --lossless --recording /rec --board /b.toml";
        let Cli::Camera(a) = parse(&format!("camera {replay} --pace-origin 5:6")).unwrap() else {
            panic!()
        };
        let p = &a.process;
        assert_eq!(p.instance.as_deref(), Some("i"));
        assert_eq!(p.ipc_root.as_deref(), Some(std::path::Path::new("/r")));
        assert!(p.lossless && p.config.is_none());
        assert_eq!(p.recording.as_deref(), Some(std::path::Path::new("/rec")));
        assert_eq!(p.board.as_deref(), Some(std::path::Path::new("/b.toml")));
        assert_eq!(a.pace_origin.as_deref(), Some("5:6"));
        assert!(matches!(
            parse(&format!("lidar {replay}")),
            Ok(Cli::Lidar(_))
        ));
        assert!(matches!(
            parse(&format!("detector {replay}")),
            Ok(Cli::Detector(_))
        ));
        let Cli::Solver(s) = parse(&format!(
            "solver {replay} --out /o --mode plane --force --status-rate-hz 4"
        ))
        .unwrap() else {
            panic!()
        };
        assert_eq!(s.out.as_deref(), Some(std::path::Path::new("/o")));
        assert_eq!(
            (s.mode.as_str(), s.force, s.status_rate_hz),
            ("plane", true, 4.0)
        );
        assert!(!s.boot_check);
        // Live, as the units and `planecal run` start them.
        for role in ["camera", "lidar", "detector", "solver"] {
            assert!(parse(&format!("{role} --config /etc/planecal/planecal.toml")).is_ok());
        }
        let Cli::Solver(s) = parse("solver --config /c.toml --boot-check").unwrap() else {
            panic!()
        };
        assert!(s.boot_check && s.process.config.is_some());
        // Live excludes every replay flag; replay needs its inputs; --boot-check needs --config.
        for bad in [
            "camera --config /c --instance i",
            "camera --config /c --pace-origin 1:2",
            "detector --config /c --recording /r",
            "solver --config /c --out /o",
            "solver --config /c --mode plane",
            "solver --config /c --force",
            "solver --config /c --lossless",
            "solver --instance i --ipc-root /r --recording /rec",
            "lidar --instance i --ipc-root /r",
        ] {
            assert!(parse(bad).is_err(), "{bad} parsed");
        }
        // clap drops `requires = "config"` once a flag that conflicts with --config is given, so
        // a replay with --boot-check parses; `run` refuses it.
        let Cli::Solver(s) =
            parse("solver --boot-check --instance i --ipc-root /r --recording /rec --out /o")
                .unwrap()
        else {
            panic!()
        };
        let e = run(&s).unwrap_err().to_string();
        assert!(e.contains("--boot-check"), "{e}");
    }
}
