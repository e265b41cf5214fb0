//! `planecal record --out <dir> [--config FILE] [--duration S]`: a recording from the live sensors
//! of the configuration (the V4L2 camera of `[camera]`, the Ouster UDP stream of `[lidar]`), in the
//! layout `planecal calibrate` and `planecal replay` read. Stops on Ctrl-C / SIGTERM or after the
//! duration, with everything flushed. Refuses an existing non-empty `--out`. See
//! `planecal::record` for the files and guarantees.

use crate::config::{Config, DEFAULT_CONFIG_PATH, MetadataSource};
use crate::record::{RecordProgress, RecordingInputs, StopRule, check_out_dir, record};
use ::camera::device::DeviceSelector;
use ::camera::negotiate::ModeRequest;
use ::camera::source::FrameOptions;
use ::camera::{PixelFormat, V4l2Config, V4l2Source};
use anyhow::{Context, bail};
use ouster::udp::{UdpConfig, UdpReceiver};
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

/// Arguments of `planecal record`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The new recording directory (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// The configuration naming the sensors (default /etc/planecal/planecal.toml).
    #[arg(long, default_value = DEFAULT_CONFIG_PATH)]
    pub config: PathBuf,
    /// Stop after this many seconds (default: until Ctrl-C or SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
}

/// The stop flag the signal handler sets. A static because a signal handler gets no context; set
/// once before the handler is installed.
static STOP: OnceLock<Arc<AtomicBool>> = OnceLock::new();

extern "C" fn on_signal(_: libc::c_int) {
    // Async-signal-safe: an atomic load of an initialised OnceLock and an atomic store.
    if let Some(flag) = STOP.get() {
        flag.store(true, Ordering::Release);
    }
}

fn install_stop_handler(flag: &Arc<AtomicBool>) -> anyhow::Result<()> {
    if STOP.set(Arc::clone(flag)).is_err() {
        bail!("the stop handler is already installed");
    }
    for sig in [libc::SIGINT, libc::SIGTERM] {
        let handler = on_signal as extern "C" fn(libc::c_int);
        // SAFETY: installs a handler that only touches atomics (async-signal-safe); glibc's
        // signal() has BSD semantics (the handler stays installed, system calls restart) and
        // every blocking call of the recorder has a timeout, so the flag is seen promptly.
        let previous = unsafe { libc::signal(sig, handler as libc::sighandler_t) };
        if previous == libc::SIG_ERR {
            bail!("installing the handler of signal {sig}");
        }
    }
    Ok(())
}

/// Runs the subcommand.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let config = Config::from_file(&args.config).context("reading the configuration")?;
    // Before any device is opened: the commonest mistake fails at once, touching nothing.
    check_out_dir(&args.out).context("checking the recording directory")?;
    let duration = match args.duration {
        None => None,
        Some(s) if s.is_finite() && s > 0.0 => Some(Duration::from_secs_f64(s)),
        Some(s) => bail!("--duration {s}: expected a positive number of seconds"),
    };
    let metadata = match config.lidar.metadata_source() {
        Some(MetadataSource::File(p)) => std::fs::read_to_string(p)
            .with_context(|| format!("reading the LiDAR metadata {}", p.display()))?,
        // The recording keeps the metadata exactly as the sensor sent it (its lidar.json).
        Some(MetadataSource::Sensor(host)) => {
            crate::daemon::live::fetch_sensor_metadata(&config, host)
                .with_context(|| format!("fetching the LiDAR metadata from {host}"))?
                .0
        }
        None => bail!("the configuration names no LiDAR metadata (lidar.metadata)"),
    };
    let inputs = RecordingInputs {
        lidar_metadata_json: metadata,
        camera_intrinsics: config.camera.intrinsics.clone(),
        board: config.board.file.clone(),
    };

    let c = &config.camera;
    let formats = c
        .formats
        .iter()
        .map(|f| {
            f.parse::<PixelFormat>()
                .map_err(|e| anyhow::anyhow!("camera.formats: {f:?}: {e}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let camera_config = V4l2Config {
        mode: ModeRequest {
            formats,
            size: c.size_px(),
            fps: c.fps,
        },
        options: FrameOptions {
            keep_colour: c.keep_colour,
        },
        ..V4l2Config::new(DeviceSelector::parse(&c.device))
    };
    let mut camera = V4l2Source::open(camera_config).context("opening the camera")?;
    let l = &config.lidar;
    let udp = UdpConfig {
        sensor_ip: l.sensor_address,
        recv_buffer_bytes: usize::try_from(l.recv_buffer_bytes).unwrap_or(usize::MAX),
        ..UdpConfig::new(l.bind_socket_addr())
    };
    let mut lidar = UdpReceiver::bind(udp)
        .with_context(|| format!("listening for LiDAR packets on {}", l.bind_socket_addr()))?;

    let stop = StopRule {
        flag: Arc::new(AtomicBool::new(false)),
        duration,
    };
    install_stop_handler(&stop.flag)?;
    tracing::info!(out = %args.out.display(), "recording; Ctrl-C to stop");
    let progress = RecordProgress::default();
    let report = record(
        &args.out,
        &inputs,
        &mut camera,
        &mut lidar,
        &stop,
        &progress,
    )
    .with_context(|| format!("recording into {}", args.out.display()))?;
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "recorded {}: {} lidar datagrams ({} dropped by the receiver, {} not recordable), {} camera frames ({} dropped by the camera)",
        args.out.display(),
        report.datagrams,
        report.lidar_source_dropped,
        report.datagrams_skipped,
        report.frames,
        report.camera_source_dropped
    )
    .context("writing to stdout")?;
    if report.datagrams == 0 {
        bail!("no LiDAR packet arrived on {}", l.bind_socket_addr());
    }
    if report.frames == 0 {
        bail!("no camera frame arrived");
    }
    Ok(())
}
