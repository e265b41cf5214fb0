//! `planecal camera --config FILE`: the live camera driver (the V4L2 device or frame directory of
//! `[camera]`), as the systemd unit and `planecal run` start it.
//!
//! `planecal camera --recording <dir> --instance <name> --ipc-root <dir> [--lossless]
//! [--pace-origin <rec_ns>:<wall_ns>]`: the replay driver of a recording's frames, started by
//! `planecal replay`; runnable by hand for debugging.

use crate::config::Config;
use crate::daemon::{IpcArgs, Pace};
use anyhow::{Context, bail};
use std::path::{Path, PathBuf};

/// The flags every process (`planecal camera|lidar|detector|solver`) shares: live from a
/// configuration, or replay of a recording over the IPC settings the supervisor passes. Flattened
/// into each process's `Args`; the names are those the systemd units and the supervisor use.
#[derive(Debug, clap::Args)]
pub struct ProcessArgs {
    /// Live: the configuration naming the sensors, the IPC instance, the inputs (and for the
    /// solver the state directory, targets and boot check). Without it the process replays
    /// `--recording`.
    #[arg(long, conflicts_with_all = ["instance", "ipc_root", "lossless", "recording", "board"])]
    pub config: Option<PathBuf>,
    /// Replay: iceoryx2 instance name (resource prefix `planecal_<instance>_`).
    #[arg(long, required_unless_present = "config")]
    pub instance: Option<String>,
    /// Replay: iceoryx2 root directory (absolute).
    #[arg(long, required_unless_present = "config")]
    pub ipc_root: Option<PathBuf>,
    /// Replay: lossless delivery (publishers wait for room instead of dropping).
    #[arg(long)]
    pub lossless: bool,
    /// Replay: the recording.
    #[arg(long, required_unless_present = "config")]
    pub recording: Option<PathBuf>,
    /// Replay: board when the recording has none (unused by the drivers; accepted for a uniform
    /// command line).
    #[arg(long)]
    pub board: Option<PathBuf>,
}

/// Arguments of a driver or the detector (`planecal camera|lidar|detector`).
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Live or replay, and the inputs of either.
    #[command(flatten)]
    pub process: ProcessArgs,
    /// Replay: publish at the recorded times: recording time REC_NS maps to host time WALL_NS
    /// (both ns since the unix epoch). Without it, as fast as the detector takes the samples.
    #[arg(long, value_name = "REC_NS:WALL_NS", conflicts_with = "config")]
    pub pace_origin: Option<String>,
}

/// What a process was asked to do.
#[derive(Debug)]
pub enum Work<'a> {
    /// Live, from this configuration (loaded) and its path.
    Live(Box<Config>, &'a Path),
    /// Replay of this recording over these IPC settings.
    Replay(IpcArgs, &'a Path),
}

impl ProcessArgs {
    /// Live or replay, with the inputs of either.
    pub fn work(&self) -> anyhow::Result<Work<'_>> {
        if let Some(path) = &self.config {
            let config = Config::from_file(path).context("reading the configuration")?;
            return Ok(Work::Live(Box::new(config), path));
        }
        match (&self.instance, &self.ipc_root, &self.recording) {
            (Some(instance), Some(ipc_root), Some(recording)) => Ok(Work::Replay(
                IpcArgs {
                    instance: instance.clone(),
                    ipc_root: ipc_root.clone(),
                    lossless: self.lossless,
                },
                recording,
            )),
            _ => bail!(
                "give --config FILE (live), or --recording, --instance and --ipc-root (replay)"
            ),
        }
    }
}

impl Args {
    /// Live or replay, with the inputs of either.
    pub fn work(&self) -> anyhow::Result<Work<'_>> {
        self.process.work()
    }
}

/// Parses `--pace-origin`.
pub fn pace(origin: Option<&str>) -> anyhow::Result<Pace> {
    let Some(s) = origin else {
        return Ok(Pace::Fast);
    };
    let Some((a, b)) = s.split_once(':') else {
        bail!("--pace-origin {s:?}: expected REC_NS:WALL_NS");
    };
    Ok(Pace::Recorded {
        recording_t0_ns: a
            .parse()
            .with_context(|| format!("--pace-origin {s:?}: REC_NS"))?,
        wall_t0_ns: b
            .parse()
            .with_context(|| format!("--pace-origin {s:?}: WALL_NS"))?,
    })
}

/// Runs the camera driver.
pub fn run(args: &Args) -> anyhow::Result<()> {
    match args.work()? {
        Work::Live(config, path) => {
            crate::daemon::live::run_camera(&config, path).context("camera")?;
        }
        Work::Replay(ipc, recording) => {
            let pace = pace(args.pace_origin.as_deref())?;
            let frames = recording.join(crate::pipeline::CAMERA_DIR);
            crate::daemon::camera::run_replay(&ipc.config(), &frames, pace)
                .with_context(|| format!("camera replay of {}", frames.display()))?;
        }
    }
    Ok(())
}
