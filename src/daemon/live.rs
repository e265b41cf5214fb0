//! The four processes on live sensors: `planecal camera|lidar|detector|solver --config FILE`, started
//! by `planecal run` or by the systemd units (one per role).
//!
//! Everything comes from `planecal.toml`: the iceoryx2 instance and root (`[ipc]`), the camera
//! (`[camera]`: a V4L2 device, or a directory another program writes frames into), the Ouster UDP
//! stream (`[lidar]`), the board, the intrinsics, the state directory (`[state]`), the σ targets
//! (`[solver]`) and the boot check (`[boot_check]`). The computation is the replay's: the same
//! [`DetectorCore`] (with a [`Merger::live`] that never waits on a silent sensor for long) and the
//! same [`SolverCore`] with its observation log, so a live run decides as `calibrate` would on a
//! recording of the same data.
//!
//! Delivery is [`Delivery::Live`]: a slow detector loses frames rather than stalling a sensor.
//!
//! Each process tells systemd `READY=1` once its IPC services are up, `WATCHDOG=1` from its main
//! loop (which wakes at least every [`HOUSEKEEPING_TICK`] even without data) and `STOPPING=1` when
//! SIGTERM arrives.
//!
//! Times: frames and packets carry the host clock at which they were captured or received (V4L2
//! buffer time mapped to the realtime clock; the socket's receive time), as DESIGN.md fixes.

use super::boot::{self, Estimate, Verdict};
use super::camera::stopped_or;
use super::detector::{DetectorCore, Merger};
use super::lidar::publish_scan;
use super::notify::Notifier;
use super::recording::Recording;
use super::solver::SolverCore;
use super::{DaemonError, DetectorMessage, EXIT_NOT_REACHED, EXIT_OK};
use crate::config::{CameraSourceKind, Config, MetadataSource};
use crate::ipc::{Delivery, FLAG_END_OF_STREAM, Flow, Ipc, IpcConfig, Role, RunEnd, Woken};
use crate::output::extrinsic::{
    Extrinsic, Mode, Provenance, Residuals, WriteOutcome, WritePolicy, input_digest,
    read_extrinsic, rfc3339_utc, write_extrinsic,
};
use crate::pipeline::solver::{Solution, SolveMode, SolverOutcome};
use crate::solve::Targets;
use crate::solve::coverage::{CoverageConfig, Decision, StopStatus};
use crate::status::{Phase, ResultSummary, Status};
use ::camera::source::{FrameSource, NextFrame, SourceCounters, SourceError};
use ::camera::{Frame, PixelFormat, TimestampOrigin};
use ouster::scan::{DatagramKind, classify};
use ouster::udp::{UdpConfig, UdpReceiver};
use serde::Serialize;
use std::collections::VecDeque;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

/// How long a detector's merger holds an item back waiting for the other sensor's stream (a
/// scan's packets arrive over 0.1 s and are published when the next scan starts).
pub const LIVE_MERGE_WAIT: Duration = Duration::from_secs(1);

/// When neither sensor delivered anything for this long, the hold in progress is complete: the
/// detector hands it to the tracker and publishes its observation (a camera that stopped, or a
/// frame source that ran out, must not keep the last board pose back forever).
pub const IDLE_FLUSH: Duration = Duration::from_millis(1500);

/// Observations the live detector keeps and sends again every [`RESEND_INTERVAL`]: a solver that
/// was down (killed, restarting) when one was published gets it on the next round, and a solver
/// that has it recognises it (its log) and does not offer it twice. At-least-once delivery with
/// deduplication, since a live publisher cannot know whether a subscriber that vanished had read.
pub const RESEND_RECENT: usize = 8;

/// How often the live detector sends its recent observations again.
pub const RESEND_INTERVAL: Duration = Duration::from_secs(2);

/// Longest a driver blocks in its sensor before it looks at the stop flag and the watchdog.
pub const SENSOR_POLL: Duration = Duration::from_millis(100);

/// A scan whose next packet has not come for this long is complete: the LiDAR driver publishes it
/// instead of waiting for the next scan's first packet (a sensor configured with gaps, a cable
/// pulled mid-scan).
pub const LIDAR_SILENCE_FLUSH: Duration = Duration::from_millis(250);

/// The housekeeping period of the detector and the solver when systemd asks for no faster
/// watchdog: idle flushes, late-joiner status, the boot check's timeout.
pub const HOUSEKEEPING_TICK: Duration = Duration::from_millis(250);

/// How often the frame-directory source lists its directory for new frames.
pub const FRAME_DIR_RESCAN: Duration = Duration::from_millis(10);

/// Initial slice size of the frame publisher (a 1280×800 grey frame); larger frames grow it.
const INITIAL_FRAME_BYTES: usize = 1280 * 800;

/// The observation log of a boot check inside the state directory: separate from the daemon's,
/// so a check starts from fresh observations and never mixes into a calibration session.
pub const BOOT_CHECK_LOG_FILE_NAME: &str = "boot_check_observations.log";

/// The record of the last boot check inside the state directory (every outcome).
pub const BOOT_CHECK_FILE_NAME: &str = "boot_check.json";

/// The record of the last successful verification inside the state directory.
pub const VERIFIED_FILE_NAME: &str = "verified.json";

/// When the boot check in progress started, inside the state directory
/// ([`BootCheckClock`]): a solver restarted during the check resumes its deadline instead of
/// starting a new `timeout_s`. `planecal run --boot-check` writes it fresh; the solver removes it
/// when the check concludes.
pub const BOOT_CHECK_CLOCK_FILE_NAME: &str = "boot_check_started.json";

/// Schema of [`BOOT_CHECK_CLOCK_FILE_NAME`].
pub const BOOT_CHECK_CLOCK_SCHEMA: &str = "planecal.boot_check_started/1";

/// The start of a boot check, on a clock that every process of this boot shares and that no
/// clock setting moves: `CLOCK_BOOTTIME` (a vehicle computer's wall clock often jumps at start,
/// when NTP or GNSS time arrives). Only meaningful within the boot `boot_id` names.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct BootCheckClock {
    /// Always [`BOOT_CHECK_CLOCK_SCHEMA`].
    pub schema: String,
    /// `/proc/sys/kernel/random/boot_id` of the boot the check runs in.
    pub boot_id: String,
    /// `CLOCK_BOOTTIME` at the start, ns.
    pub started_boottime_ns: u64,
    /// The wall-clock time of the start, RFC 3339 UTC (for people; not used).
    pub started_utc: String,
}

/// `CLOCK_BOOTTIME`, ns.
fn boottime_ns() -> Result<u64, DaemonError> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: ts is a valid out pointer; CLOCK_BOOTTIME exists on every Linux planecal runs on.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_BOOTTIME, &mut ts) };
    if rc != 0 {
        return Err(DaemonError::Io {
            path: PathBuf::from("CLOCK_BOOTTIME"),
            op: "reading the boot-time clock",
            error: std::io::Error::last_os_error(),
        });
    }
    let secs = u64::try_from(ts.tv_sec).unwrap_or(0);
    let nanos = u64::try_from(ts.tv_nsec).unwrap_or(0);
    Ok(secs.saturating_mul(1_000_000_000).saturating_add(nanos))
}

/// This boot's id (empty when the kernel does not say: then a clock file is never resumed
/// across a reboot by mistake, since an empty id matches only another empty one, and
/// `CLOCK_BOOTTIME` restarts at 0, making a stale start lie in the future, which is refused).
fn boot_id() -> String {
    std::fs::read_to_string("/proc/sys/kernel/random/boot_id")
        .map(|s| s.trim().to_owned())
        .unwrap_or_default()
}

/// Starts a new boot check's clock in `state` (`planecal run --boot-check`, before the solver
/// starts): a new check has a whole `timeout_s`.
pub fn start_boot_check_clock(state: &Path) -> Result<BootCheckClock, DaemonError> {
    std::fs::create_dir_all(state).map_err(|error| DaemonError::Io {
        path: state.to_path_buf(),
        op: "creating the state directory",
        error,
    })?;
    let clock = BootCheckClock {
        schema: BOOT_CHECK_CLOCK_SCHEMA.into(),
        boot_id: boot_id(),
        started_boottime_ns: boottime_ns()?,
        started_utc: rfc3339_utc(SystemTime::now()),
    };
    let json = serde_json::to_string_pretty(&clock).unwrap_or_default() + "\n";
    write_atomic(&state.join(BOOT_CHECK_CLOCK_FILE_NAME), json.as_bytes())?;
    Ok(clock)
}

/// How long the boot check in progress has run: from its clock file in `state` when that is of
/// this boot and not in the future; otherwise (a solver started by hand, a file of another boot,
/// an unreadable one) the check starts now and the file is written.
pub fn boot_check_clock(state: &Path) -> Result<Duration, DaemonError> {
    let path = state.join(BOOT_CHECK_CLOCK_FILE_NAME);
    let now = boottime_ns()?;
    let resumed = std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| serde_json::from_str::<BootCheckClock>(&t).ok())
        .filter(|c| c.schema == BOOT_CHECK_CLOCK_SCHEMA && c.boot_id == boot_id())
        .and_then(|c| now.checked_sub(c.started_boottime_ns));
    match resumed {
        Some(ns) => {
            let ran = Duration::from_nanos(ns);
            tracing::info!(already_ran = ?ran, "boot check resumed: its deadline counts from its start");
            Ok(ran)
        }
        None => {
            start_boot_check_clock(state)?;
            Ok(Duration::ZERO)
        }
    }
}

/// Removes the clock of a concluded boot check (a failure is logged: a leftover file is
/// replaced by the next `planecal run --boot-check`).
fn end_boot_check_clock(state: &Path) {
    let path = state.join(BOOT_CHECK_CLOCK_FILE_NAME);
    if let Err(e) = std::fs::remove_file(&path)
        && e.kind() != std::io::ErrorKind::NotFound
    {
        tracing::warn!(path = %path.display(), error = %e, "removing the boot check's clock");
    }
}

/// Schema of [`BOOT_CHECK_FILE_NAME`] and [`VERIFIED_FILE_NAME`].
pub const BOOT_CHECK_SCHEMA: &str = "planecal.boot_check/1";

/// The iceoryx2 settings of a live instance.
pub fn ipc_config(config: &Config) -> IpcConfig {
    IpcConfig::new(&config.ipc.instance)
        .with_root(&config.ipc.root_dir)
        .with_delivery(Delivery::Live)
}

/// The inputs the detector and the solver need (intrinsics, board, LiDAR metadata), from the
/// configuration, in the shape the replay processes take. `capture` is empty (there is none);
/// `frames_dir` is the frame directory of a `frames` camera, else empty.
///
/// `keep_running` is asked while waiting for the LiDAR driver's copy of a fetched metadata (a
/// stop request ends the wait with [`DaemonError::Stopped`]).
pub fn inputs(
    config: &Config,
    config_path: &Path,
    keep_running: &dyn Fn() -> bool,
) -> Result<Recording, DaemonError> {
    let metadata = metadata_file(config, config_path, keep_running)?;
    let intrinsics = crate::camera::intrinsics::load_intrinsics(&config.camera.intrinsics)
        .map_err(|e| DaemonError::Input(e.into()))?;
    let board = crate::board::Board::from_file(&config.board.file)
        .map_err(|e| DaemonError::Input(e.into()))?;
    let info = ouster::SensorInfo::from_path(&metadata).map_err(|source| {
        DaemonError::Input(crate::pipeline::PipelineError::Metadata {
            path: metadata.clone(),
            source,
        })
    })?;
    Ok(Recording {
        dir: config.state.dir.clone(),
        capture: PathBuf::new(),
        metadata,
        intrinsics_path: config.camera.intrinsics.clone(),
        frames_dir: config.camera.frames_dir.clone(),
        intrinsics,
        board,
        board_file: Some(config.board.file.clone()),
        info,
    })
}

/// The copy of a `sensor_host`'s metadata the LiDAR driver leaves for the detector and the
/// solver: `<ipc root>/planecal_<instance>_sensor_metadata.json`. In the IPC root because every
/// live process can read it and the LiDAR driver can write it (the detector's and the solver's
/// units have no network, the LiDAR driver's has no state directory); `/run` is emptied at boot,
/// so a copy never outlives the sensor power cycle it was fetched in.
pub fn fetched_metadata_path(config: &Config) -> PathBuf {
    config
        .ipc
        .root_dir
        .join(format!("{}sensor_metadata.json", config.ipc.prefix()))
}

/// The solver's copy of the metadata a result was computed with, inside the state directory
/// (the IPC root's copy is volatile; a result's provenance names a file that stays).
pub const STATE_METADATA_FILE_NAME: &str = "lidar.json";

/// How long past the fetch deadline the detector and the solver wait for the LiDAR driver's copy
/// of the metadata (the driver starts, fetches, writes).
pub const FETCHED_METADATA_GRACE: Duration = Duration::from_secs(10);

/// How often the detector and the solver look for the LiDAR driver's copy of the metadata.
const FETCHED_METADATA_POLL: Duration = Duration::from_millis(100);

/// Fetches the metadata of `[lidar] sensor_host` (retrying a sensor that is not up yet, until
/// `metadata_fetch_timeout_s`): the text as the sensor sent it, already checked to parse. An
/// error names the host and what failed.
pub fn fetch_sensor_metadata(
    config: &Config,
    host: &str,
) -> Result<(String, ouster::SensorInfo), DaemonError> {
    let deadline = config.lidar.metadata_fetch_timeout();
    tracing::info!(
        host,
        ?deadline,
        "fetching the LiDAR metadata from the sensor"
    );
    let (text, info) = ouster::http::fetch_metadata(host, deadline)?;
    tracing::info!(
        host,
        serial = info.serial,
        firmware = %info.firmware,
        bytes = text.len(),
        "LiDAR metadata fetched"
    );
    Ok((text, info))
}

/// The LiDAR driver's metadata: the file of `lidar.metadata`, or, with `lidar.sensor_host`, the
/// sensor's, fetched and written to [`fetched_metadata_path`] for the other processes.
pub fn driver_metadata_file(config: &Config, config_path: &Path) -> Result<PathBuf, DaemonError> {
    match config.lidar.metadata_source() {
        Some(MetadataSource::Sensor(host)) => {
            let (text, _) = fetch_sensor_metadata(config, host)?;
            let path = fetched_metadata_path(config);
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(|error| DaemonError::Io {
                    path: dir.to_path_buf(),
                    op: "creating the IPC root for the fetched metadata",
                    error,
                })?;
            }
            write_atomic(&path, text.as_bytes())?;
            Ok(path)
        }
        _ => metadata_file(config, config_path, &|| true),
    }
}

/// The metadata file of `[lidar]` for the detector and the solver: `lidar.metadata`, or with
/// `lidar.sensor_host` the LiDAR driver's copy ([`fetched_metadata_path`]), waited for until the
/// fetch deadline (plus [`FETCHED_METADATA_GRACE`]) since these processes have no network.
pub fn metadata_file(
    config: &Config,
    config_path: &Path,
    keep_running: &dyn Fn() -> bool,
) -> Result<PathBuf, DaemonError> {
    match config.lidar.metadata_source() {
        Some(MetadataSource::File(p)) => Ok(p.to_path_buf()),
        Some(MetadataSource::Sensor(host)) => {
            let path = fetched_metadata_path(config);
            let wait = config.lidar.metadata_fetch_timeout() + FETCHED_METADATA_GRACE;
            let start = Instant::now();
            while !path.is_file() {
                if !keep_running() {
                    return Err(DaemonError::Stopped);
                }
                if start.elapsed() >= wait {
                    return Err(DaemonError::Config {
                        path: config_path.to_path_buf(),
                        field: "lidar.sensor_host",
                        detail: format!(
                            "the LiDAR driver has not fetched the metadata of {host} within                              {wait:?} (no {}; is `planecal lidar` running, and is the sensor up?)",
                            path.display()
                        ),
                    });
                }
                std::thread::sleep(FETCHED_METADATA_POLL);
            }
            Ok(path)
        }
        None => Err(DaemonError::Config {
            path: config_path.to_path_buf(),
            field: "lidar.metadata",
            detail: "no LiDAR metadata named".into(),
        }),
    }
}

/// The solver keeps the metadata it computes with in the state directory (a fetched copy lives in
/// the volatile IPC root): copies `rec.metadata` to `<state>/lidar.json` when it came from the
/// sensor, and points `rec.metadata` at the copy.
fn keep_fetched_metadata(config: &Config, rec: &mut Recording) -> Result<(), DaemonError> {
    if !matches!(
        config.lidar.metadata_source(),
        Some(MetadataSource::Sensor(_))
    ) {
        return Ok(());
    }
    let text = std::fs::read(&rec.metadata).map_err(|error| DaemonError::Io {
        path: rec.metadata.clone(),
        op: "reading the fetched metadata",
        error,
    })?;
    let kept = config.state.dir.join(STATE_METADATA_FILE_NAME);
    write_atomic(&kept, &text)?;
    rec.metadata = kept;
    Ok(())
}

/// systemd liveness of one process: READY once, WATCHDOG at the manager's period, STOPPING.
/// Without `$NOTIFY_SOCKET` every call is a no-op.
#[derive(Debug)]
pub struct Liveness {
    notifier: Option<Notifier>,
    period: Option<Duration>,
    last: Instant,
}

impl Liveness {
    /// From the environment (a bad `$NOTIFY_SOCKET` is logged and notification disabled).
    pub fn from_env() -> Self {
        let notifier = Notifier::from_env().unwrap_or_else(|e| {
            tracing::warn!(error = %e, "systemd notification disabled");
            None
        });
        let period = notifier.as_ref().and_then(Notifier::watchdog_interval);
        Self {
            notifier,
            period,
            last: Instant::now(),
        }
    }

    /// The housekeeping period: [`HOUSEKEEPING_TICK`], or the watchdog's if shorter.
    pub fn tick_period(&self) -> Duration {
        self.period
            .map_or(HOUSEKEEPING_TICK, |p| p.min(HOUSEKEEPING_TICK))
    }

    /// `READY=1` with a status line.
    pub fn ready(&self, status: &str) {
        if let Some(n) = &self.notifier
            && let Err(e) = n.ready(status)
        {
            tracing::warn!(error = %e, "systemd notification");
        }
    }

    /// `STATUS=…`.
    pub fn status(&self, status: &str) {
        if let Some(n) = &self.notifier {
            let _ = n.status(status);
        }
    }

    /// `WATCHDOG=1` when due.
    pub fn tick(&mut self) {
        if let (Some(n), Some(p)) = (&self.notifier, self.period)
            && self.last.elapsed() >= p
        {
            let _ = n.watchdog();
            self.last = Instant::now();
        }
    }

    /// `STOPPING=1`.
    pub fn stopping(&self) {
        if let Some(n) = &self.notifier {
            let _ = n.stopping();
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Camera

/// A live frame source over a directory that another program writes frames into
/// (`[camera] source = "frames"`): every new `<t_ns>.png|.jpg|.pgm` file, in time order, with the
/// file name as capture time. Files present at open and files older than the last one delivered
/// are not delivered (they are not live). Writers must rename a finished file into place.
#[derive(Debug)]
pub struct FrameDirSource {
    dir: PathBuf,
    last_t_ns: Option<u64>,
    pending: VecDeque<::camera::replay::FrameFile>,
    counters: SourceCounters,
    sequence: u64,
}

impl FrameDirSource {
    /// Watches `dir` (which must exist) from now on.
    pub fn open(dir: &Path) -> Result<Self, SourceError> {
        let listing = ::camera::replay::list_frames(dir)?;
        let last_t_ns = listing.frames.last().map(|f| f.t_ns);
        if let Some(t) = last_t_ns {
            tracing::info!(dir = %dir.display(), frames = listing.frames.len(), "frames already in the directory are not published");
            let _ = t;
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            last_t_ns,
            pending: VecDeque::new(),
            counters: SourceCounters::default(),
            sequence: 0,
        })
    }

    fn rescan(&mut self) -> Result<(), SourceError> {
        let listing = ::camera::replay::list_frames(&self.dir)?;
        let newest_pending = self.pending.back().map(|f| f.t_ns).or(self.last_t_ns);
        for f in listing.frames {
            if newest_pending.is_none_or(|t| f.t_ns > t) {
                self.pending.push_back(f);
            }
        }
        Ok(())
    }
}

impl FrameSource for FrameDirSource {
    fn next_frame(&mut self, timeout: Duration) -> Result<NextFrame, SourceError> {
        let start = Instant::now();
        while self.pending.is_empty() {
            self.rescan()?;
            if !self.pending.is_empty() {
                break;
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Ok(NextFrame::TimedOut);
            }
            std::thread::sleep(left.min(FRAME_DIR_RESCAN));
        }
        let Some(file) = self.pending.pop_front() else {
            return Ok(NextFrame::TimedOut);
        };
        self.last_t_ns = Some(file.t_ns);
        let decoded = std::fs::read(&file.path)
            .map_err(::camera::still::StillError::from)
            .and_then(|data| ::camera::still::decode_still(file.format, &data, false));
        let img = match decoded {
            Ok(img) => img,
            Err(source) => {
                self.counters.decode_errors += 1;
                return Err(SourceError::File {
                    path: file.path,
                    source,
                });
            }
        };
        self.counters.frames += 1;
        let sequence = self.sequence;
        self.sequence += 1;
        Ok(NextFrame::Frame(Frame {
            t_ns: file.t_ns,
            sequence,
            width: img.width,
            height: img.height,
            grey: img.grey,
            rgb: img.rgb,
            native_format: PixelFormat::Image,
            timestamp_origin: TimestampOrigin::Recorded,
        }))
    }

    fn counters(&self) -> SourceCounters {
        self.counters
    }

    fn describe(&self) -> String {
        format!("frame directory {}", self.dir.display())
    }
}

/// Opens the V4L2 camera of `[camera]`.
pub fn open_v4l2(config: &Config, config_path: &Path) -> Result<::camera::V4l2Source, DaemonError> {
    let c = &config.camera;
    let mut formats = Vec::new();
    for (k, f) in c.formats.iter().enumerate() {
        formats.push(f.parse::<PixelFormat>().map_err(|e| DaemonError::Config {
            path: config_path.to_path_buf(),
            field: "camera.formats",
            detail: format!("[{k}] {f:?}: {e}"),
        })?);
    }
    let v4l2 = ::camera::V4l2Config {
        mode: ::camera::negotiate::ModeRequest {
            formats,
            size: c.size_px(),
            fps: c.fps,
        },
        options: ::camera::source::FrameOptions {
            keep_colour: c.keep_colour,
        },
        ..::camera::V4l2Config::new(::camera::device::DeviceSelector::parse(&c.device))
    };
    Ok(::camera::V4l2Source::open(v4l2)?)
}

/// The live camera driver: frames from the configured source, published until SIGTERM. A V4L2
/// camera that goes away is reopened with bounded back-off by the source (its log says each
/// attempt); when it does not come back the process fails and its supervisor restarts it.
pub fn run_camera(config: &Config, config_path: &Path) -> Result<(), DaemonError> {
    let ipc = Ipc::open(&ipc_config(config), Role::Camera)?;
    let mut source: Box<dyn FrameSource> = match config.camera.source {
        CameraSourceKind::V4l2 => Box::new(open_v4l2(config, config_path)?),
        CameraSourceKind::Frames => Box::new(FrameDirSource::open(&config.camera.frames_dir)?),
    };
    let mut publisher = ipc.camera_publisher(INITIAL_FRAME_BYTES)?;
    let mut live = Liveness::from_env();
    let what = source.describe();
    tracing::info!(source = %what, "camera live");
    live.ready(&format!("publishing frames from {what}"));
    let mut published = 0u64;
    let mut frame_errors = 0u64;
    while ipc.keep_running() {
        live.tick();
        match source.next_frame(SENSOR_POLL) {
            Ok(NextFrame::Frame(f)) => {
                super::camera::publish_frame(&mut publisher, &f)?;
                published += 1;
            }
            Ok(NextFrame::TimedOut) => {}
            Ok(NextFrame::EndOfStream) => {
                return Err(DaemonError::Protocol {
                    what: "camera",
                    detail: format!("{what} ended"),
                });
            }
            // One bad frame is not the end of the camera.
            Err(e @ (SourceError::Convert { .. } | SourceError::File { .. })) => {
                frame_errors += 1;
                if frame_errors.is_power_of_two() {
                    tracing::warn!(error = %e, frame_errors, "skipping camera frame");
                }
            }
            Err(e) => return Err(e.into()),
        }
    }
    live.stopping();
    tracing::info!(published, frame_errors, counters = ?source.counters(), "camera stopped");
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// LiDAR

/// The live LiDAR driver: Ouster UDP packets from `[lidar]`, assembled into scans and published
/// until SIGTERM.
pub fn run_lidar(config: &Config, config_path: &Path) -> Result<(), DaemonError> {
    let ipc = Ipc::open(&ipc_config(config), Role::Lidar)?;
    let metadata = driver_metadata_file(config, config_path)?;
    let info = ouster::SensorInfo::from_path(&metadata).map_err(|source| {
        DaemonError::Input(crate::pipeline::PipelineError::Metadata {
            path: metadata.clone(),
            source,
        })
    })?;
    let mut batcher = ouster::ScanBatcher::new(&info).map_err(|e| {
        DaemonError::Input(crate::pipeline::PipelineError::Profile {
            path: metadata.clone(),
            message: e.to_string(),
        })
    })?;
    let l = &config.lidar;
    let requested = usize::try_from(l.recv_buffer_bytes).unwrap_or(usize::MAX);
    let mut rx = UdpReceiver::bind(UdpConfig {
        sensor_ip: l.sensor_address,
        recv_buffer_bytes: requested,
        ..UdpConfig::new(l.bind_socket_addr())
    })?;
    if rx.recv_buffer_bytes() < requested {
        tracing::warn!(
            requested,
            granted = rx.recv_buffer_bytes(),
            "the kernel granted a smaller receive buffer (raise net.core.rmem_max)"
        );
    }
    let mut scan = batcher.new_scan();
    let initial = {
        use crate::ipc::SliceHeader as _;
        super::lidar::scan_header(&scan, 0, 0)?.payload_len()?
    };
    let mut publisher = ipc.lidar_publisher(initial)?;
    let mut live = Liveness::from_env();
    let addr = rx.local_addr();
    tracing::info!(%addr, serial = info.serial, "lidar live");
    live.ready(&format!("listening for Ouster packets on {addr}"));
    let (serial, init_id) = (info.serial, info.init_id);
    let mut last_packet = Instant::now();
    let mut partial = false;
    let (mut published, mut rejected) = (0u64, 0u64);
    while ipc.keep_running() {
        live.tick();
        if let Some(d) = rx.recv(SENSOR_POLL)? {
            let kind = classify(&info, Some(batcher.format()), d.dst.port(), d.payload.len());
            if kind != DatagramKind::Lidar {
                continue;
            }
            last_packet = Instant::now();
            match batcher.push(d.payload, d.host_time_ns, &mut scan) {
                Ok(true) => {
                    publish_scan(&mut publisher, &scan, serial, init_id)?;
                    published += 1;
                    partial = true;
                }
                Ok(false) => partial = true,
                Err(e) => {
                    rejected += 1;
                    if rejected.is_power_of_two() {
                        tracing::warn!(error = %e, rejected, "lidar packet rejected");
                    }
                }
            }
        }
        if partial && last_packet.elapsed() >= LIDAR_SILENCE_FLUSH {
            while batcher.flush(&mut scan) {
                publish_scan(&mut publisher, &scan, serial, init_id)?;
                published += 1;
            }
            partial = false;
        }
    }
    live.stopping();
    tracing::info!(published, rejected, counters = ?rx.counters(), "lidar stopped");
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Detector

/// The live detector: frames and scans in, observations out, until SIGTERM. Subscribes at once
/// (a live sensor does not wait for it) and does not wait for the solver (a restarted solver
/// restores its log and takes what comes next).
pub fn run_detector(
    config: &Config,
    config_path: &Path,
    prior: Option<crate::pipeline::prior::ExtrinsicPrior>,
) -> Result<(), DaemonError> {
    let ipc = Ipc::open(&ipc_config(config), Role::Detector)?;
    let rec = inputs(config, config_path, &|| ipc.keep_running())?;
    let mut core = DetectorCore::new(&rec, Merger::live(LIVE_MERGE_WAIT))?;
    if let Some(p) = prior {
        core.set_prior(p, &rec.board);
    }
    // A crashed predecessor's recent stage outputs: the hold in progress is formed again.
    let journal_path = super::journal::journal_path(&config.ipc.root_dir, &config.ipc.prefix());
    let (journal, restored) = super::journal::Journal::open(&journal_path, super::now_ns());
    if !restored.is_empty() {
        tracing::info!(
            entries = restored.len(),
            "resuming from the detector journal of a crashed predecessor"
        );
    }
    core.resume_from_journal(journal, restored);
    let mut publisher = ipc.observation_publisher::<DetectorMessage>()?;
    let camera = ipc.camera_subscriber()?;
    let lidar = ipc.lidar_subscriber()?;
    let waiter = ipc.waiter()?;
    let mut live = Liveness::from_env();
    live.ready("detecting the board");
    // The restart timeline of a killed detector (kill, start, ports up, first inputs) is read
    // from these lifecycle lines.
    tracing::info!("detector subscribed to the sensors");
    let mut first_frame_logged = false;
    let mut first_scan_logged = false;
    let mut failure: Option<DaemonError> = None;
    let mut last_input = Instant::now();
    let mut idle_flushed = true;
    let mut published = 0u64;
    let mut recent: VecDeque<crate::solve::Observation> = VecDeque::new();
    let mut last_resend = Instant::now();
    let tick = live.tick_period();
    let end = waiter.run(&[&camera, &lidar], Some(tick), |_| {
        live.tick();
        let mut step = || -> Result<(), DaemonError> {
            loop {
                let mut progress = false;
                if let Some(sample) = camera.receive()? {
                    progress = true;
                    let h = *sample.header();
                    if h.flags & FLAG_END_OF_STREAM == 0 {
                        if !first_frame_logged {
                            first_frame_logged = true;
                            tracing::info!(
                                capture_time_ns = h.capture_time_ns,
                                "first camera frame"
                            );
                        }
                        let (grey, _) = sample.planes()?;
                        core.frame(
                            h.capture_time_ns,
                            h.width as usize,
                            h.height as usize,
                            h.grey_stride as usize,
                            grey,
                        );
                    }
                }
                if let Some(sample) = lidar.receive()? {
                    progress = true;
                    let h = *sample.header();
                    if h.flags & FLAG_END_OF_STREAM == 0 {
                        if !first_scan_logged {
                            first_scan_logged = true;
                            tracing::info!(frame_id = h.frame_id, "first lidar scan");
                        }
                        let view = sample.scan()?;
                        core.scan(&h, &view)?;
                    }
                }
                if !progress {
                    break;
                }
                last_input = Instant::now();
                idle_flushed = false;
                for o in core.drain() {
                    publisher.publish(&DetectorMessage::Observation(Box::new(o.clone())))?;
                    published += 1;
                    remember(&mut recent, o);
                }
            }
            if !idle_flushed && last_input.elapsed() >= IDLE_FLUSH {
                for o in core.flush_idle() {
                    publisher.publish(&DetectorMessage::Observation(Box::new(o.clone())))?;
                    published += 1;
                    remember(&mut recent, o);
                }
                idle_flushed = true;
                tracing::debug!("sensors idle: hold in progress flushed");
            }
            if last_resend.elapsed() >= RESEND_INTERVAL {
                last_resend = Instant::now();
                if publisher.subscriber_count() > 0 {
                    for o in &recent {
                        publisher.publish(&DetectorMessage::Observation(Box::new(o.clone())))?;
                    }
                }
            }
            Ok(())
        };
        match step() {
            Ok(()) => Flow::Continue,
            Err(e) => {
                failure = Some(e);
                Flow::Stop
            }
        }
    })?;
    live.stopping();
    if let Some(e) = failure {
        return Err(e);
    }
    let _ = end == RunEnd::StopRequested;
    tracing::info!(summary = ?core.summary(), published, "detector stopped");
    Ok(())
}

fn remember(recent: &mut VecDeque<crate::solve::Observation>, o: crate::solve::Observation) {
    if recent.len() == RESEND_RECENT {
        recent.pop_front();
    }
    recent.push_back(o);
}

// ---------------------------------------------------------------------------------------------
// Solver and boot check

/// How a live solver run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveSolverReport {
    /// Exit status: 0 result / verified / recalibrated, 2 gave up, 1 error.
    pub exit: u8,
    /// One line for the technician.
    pub message: String,
}

/// The record written to [`BOOT_CHECK_FILE_NAME`] (every outcome) and [`VERIFIED_FILE_NAME`]
/// (verification only).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct BootCheckRecord {
    /// Always [`BOOT_CHECK_SCHEMA`].
    pub schema: String,
    /// "verified", "recalibrated", "calibrated" (nothing was stored), "drift_unconfirmed" or
    /// "gave_up".
    pub outcome: String,
    /// When the check concluded, RFC 3339 UTC.
    pub finished_utc: String,
    /// One line: what happened.
    pub message: String,
    /// `created_utc` of the stored extrinsic that was tested, if any.
    pub stored_created_utc: Option<String>,
    /// Observations accepted during the check.
    pub observations: u32,
    /// The test statistic, when a test was made.
    pub chi2: Option<f64>,
    /// Its threshold (χ²₆ quantile at 1 − level).
    pub chi2_threshold: Option<f64>,
    /// The significance level.
    pub significance_level: f64,
    /// Translation drift of the new estimate from the stored one, mm.
    pub drift_mm: Option<f64>,
    /// Rotation drift, degrees.
    pub drift_deg: Option<f64>,
}

/// Writes `bytes` as `path` atomically (temp file, fsync, rename, fsync the directory).
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DaemonError> {
    let io = |op: &'static str| {
        let path = path.to_path_buf();
        move |error| DaemonError::Io { path, op, error }
    };
    let dir = path.parent().unwrap_or(Path::new("."));
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        path.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        std::process::id()
    ));
    let mut f = std::fs::File::create(&tmp).map_err(io("creating a temp file"))?;
    f.write_all(bytes).map_err(io("writing"))?;
    f.sync_all().map_err(io("syncing"))?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(io("renaming into place"))?;
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io("syncing the directory"))?;
    Ok(())
}

/// The σ targets and stop rule of `[solver]`.
pub fn coverage_config(config: &Config) -> CoverageConfig {
    CoverageConfig {
        targets: Targets {
            sigma_rotation_rad: config.solver.sigma_rotation_rad(),
            sigma_translation_m: config.solver.sigma_translation_m,
        },
        ..CoverageConfig::default()
    }
}

/// Where a live result came from: the configuration's sensors and the observations.
fn live_provenance(rec: &Recording, log: &Path, mode: Mode) -> Result<Provenance, DaemonError> {
    let mut files = vec![rec.metadata.clone(), rec.intrinsics_path.clone()];
    files.extend(rec.board_file.clone());
    files.push(log.to_path_buf());
    Ok(Provenance {
        lidar_serial: rec.info.serial.to_string(),
        lidar_firmware: rec.info.firmware.clone(),
        camera: rec
            .intrinsics
            .camera_name
            .clone()
            .unwrap_or_else(|| "camera".into()),
        software: Provenance::this_software(),
        input: input_digest(&files)?,
        mode,
    })
}

fn extrinsic_of(
    s: &Solution,
    rec: &Recording,
    log: &Path,
    mode: Mode,
) -> Result<Extrinsic, DaemonError> {
    Ok(Extrinsic::new(
        &s.camera_from_lidar,
        &s.covariance,
        u32::try_from(s.observations).unwrap_or(u32::MAX),
        Residuals {
            camera_rms_px: s.camera_rms_px,
            lidar_rms_m: s.lidar_rms_m,
        },
        SystemTime::now(),
        live_provenance(rec, log, mode)?,
    ))
}

fn summary_of(path: &Path, ex: &Extrinsic, drift: Option<[f64; 2]>) -> ResultSummary {
    ResultSummary {
        path: path.display().to_string(),
        sigma_rotation_deg: ex.sigma_rotation_deg,
        sigma_translation_mm: ex.sigma_translation_mm,
        observations: ex.observations,
        drift_mm_deg: drift,
    }
}

/// Said after the path of a result that a restarted solver found already written.
pub const ALREADY_WRITTEN: &str = "(written from these same observations before a restart)";

/// The stored result at `path` when it is `new` written before: the same inputs (the digest
/// covers the metadata, intrinsics, board and the observation log byte for byte), the same mode
/// and the same number of observations. An unreadable stored result is not (it gets replaced).
fn already_written(path: &Path, new: &Extrinsic) -> Option<Extrinsic> {
    if !path.exists() {
        return None;
    }
    let old = read_extrinsic(path).ok()?;
    let same = old.provenance.input == new.provenance.input
        && old.provenance.mode == new.provenance.mode
        && old.observations == new.observations;
    same.then_some(old)
}

/// What the solver loop concluded.
struct Concluded {
    exit: u8,
    phase: Phase,
    message: String,
    result: Option<ResultSummary>,
}

/// The state of a live solver or boot check.
struct LiveSolver<'a> {
    config: &'a Config,
    rec: &'a Recording,
    log_path: PathBuf,
    boot_check: bool,
    stored: Option<Extrinsic>,
    /// How long the boot check had already run when this process started (a restarted solver
    /// resumes the check's deadline, [`boot_check_clock`]).
    already_ran: Duration,
    started: Instant,
}

impl LiveSolver<'_> {
    /// Time since the boot check started, across restarts of this process.
    fn running_for(&self) -> Duration {
        self.already_ran + self.started.elapsed()
    }
}

impl LiveSolver<'_> {
    fn extrinsic_path(&self) -> PathBuf {
        self.config.state.extrinsic_path()
    }

    fn record(
        &self,
        outcome: &str,
        message: &str,
        observations: usize,
        test: Option<&boot::DriftTest>,
    ) -> Result<(), DaemonError> {
        let r = BootCheckRecord {
            schema: BOOT_CHECK_SCHEMA.into(),
            outcome: outcome.into(),
            finished_utc: rfc3339_utc(SystemTime::now()),
            message: message.into(),
            stored_created_utc: self.stored.as_ref().map(|s| s.created_utc.clone()),
            observations: u32::try_from(observations).unwrap_or(u32::MAX),
            chi2: test.map(|t| t.chi2),
            chi2_threshold: test.map(|t| t.threshold),
            significance_level: self.config.boot_check.drift_significance_level,
            drift_mm: test.map(|t| t.drift_mm_deg()[0]),
            drift_deg: test.map(|t| t.drift_mm_deg()[1]),
        };
        let json = serde_json::to_string_pretty(&r).unwrap_or_default() + "\n";
        let dir = &self.config.state.dir;
        write_atomic(&dir.join(BOOT_CHECK_FILE_NAME), json.as_bytes())?;
        if outcome == "verified" {
            write_atomic(&dir.join(VERIFIED_FILE_NAME), json.as_bytes())?;
        }
        Ok(())
    }

    /// Writes a solution as the new result. `force`: the stored one was shown to have drifted.
    /// `Ok(Ok((summary, true)))`: the stored result already is this one (not written again).
    fn write(
        &self,
        s: &Solution,
        force: bool,
        drift: Option<[f64; 2]>,
    ) -> Result<Result<(ResultSummary, bool), String>, DaemonError> {
        let mode = if self.boot_check {
            Mode::BootCheck
        } else {
            Mode::Live
        };
        let ex = extrinsic_of(s, self.rec, &self.log_path, mode)?;
        let path = self.extrinsic_path();
        // A restarted solver restores the log it had when it wrote its result and concludes
        // again at once: the stored result is then this very result (same inputs byte for byte,
        // the log included), and writing it again would push a duplicate into history/.
        if let Some(old) = already_written(&path, &ex) {
            tracing::info!(path = %path.display(), created = %old.created_utc, "result already written from these observations (restored after a restart); not written again");
            return Ok(Ok((summary_of(&path, &old, drift), true)));
        }
        match write_extrinsic(&path, &ex, WritePolicy { force })? {
            WriteOutcome::Written {
                previous_in_history,
            } => {
                if let Some(p) = previous_in_history {
                    tracing::info!(previous = %p.display(), "previous result kept in history");
                }
                Ok(Ok((summary_of(&path, &ex, drift), false)))
            }
            WriteOutcome::KeptExisting { reason } => Ok(Err(format!(
                "kept the existing {}: {reason}",
                path.display()
            ))),
        }
    }

    /// Tries to conclude after an accepted observation (`at_timeout` false) or at the boot
    /// check's timeout (true). `None`: keep collecting.
    fn conclude(
        &self,
        core: &SolverCore,
        at_timeout: bool,
    ) -> Result<Option<Concluded>, DaemonError> {
        let accepted = core.stage().accepted();
        let min_obs = if self.boot_check {
            self.config.boot_check.min_observations as usize
        } else {
            self.config.solver.min_observations as usize
        };
        let enough = accepted >= min_obs.max(1);
        let ready = matches!(core.stage().coverage().stop(), StopStatus::Ready);
        let now = at_timeout || (enough && ready);
        if !now {
            return Ok(None);
        }
        let gave_up = |message: String| -> Result<Option<Concluded>, DaemonError> {
            if self.boot_check {
                self.record("gave_up", &message, accepted, None)?;
            }
            Ok(Some(Concluded {
                exit: EXIT_NOT_REACHED,
                phase: Phase::GaveUp,
                message,
                result: None,
            }))
        };
        if at_timeout && !enough {
            let timeout = self.config.boot_check.timeout_s;
            return gave_up(if core.stage().accepted() == 0 {
                format!(
                    "no board in view within {timeout} s ({} observations seen, none accepted); the stored calibration is untouched",
                    core.status("", Phase::GaveUp, String::new())
                        .observations_seen
                )
            } else {
                format!(
                    "only {accepted} of {min_obs} board poses within {timeout} s; the stored calibration is untouched"
                )
            });
        }
        let outcome = core.stage().finish();
        let (solution, meets_targets, refusal) = match &outcome {
            SolverOutcome::Solved(s) => (Some(s), true, None),
            SolverOutcome::Refused(r) => (r.solution.as_ref(), false, Some(r.reason.clone())),
        };
        let Some(stored) = self.stored.as_ref().filter(|_| self.boot_check) else {
            // Calibrating (live, or a boot check with nothing stored).
            return match (solution, meets_targets) {
                (Some(s), true) => match self.write(s, false, None)? {
                    Ok((summary, again)) => {
                        let wrote = if again {
                            format!("kept {} {ALREADY_WRITTEN}", summary.path)
                        } else {
                            format!("wrote {}", summary.path)
                        };
                        let message = if self.boot_check {
                            format!("no stored calibration: calibrated, {wrote}")
                        } else {
                            wrote
                        };
                        if self.boot_check {
                            self.record("calibrated", &message, accepted, None)?;
                        }
                        Ok(Some(Concluded {
                            exit: EXIT_OK,
                            phase: Phase::Solved,
                            message,
                            result: Some(summary),
                        }))
                    }
                    Err(kept) => Ok(Some(Concluded {
                        exit: EXIT_NOT_REACHED,
                        phase: Phase::Refused,
                        message: kept,
                        result: None,
                    })),
                },
                _ if at_timeout => gave_up(format!(
                    "no result within {} s: {}",
                    self.config.boot_check.timeout_s,
                    refusal.unwrap_or_default()
                )),
                _ => Ok(None),
            };
        };
        // At the timeout, a set short of the targets still gives an estimate to test with.
        let fallback;
        let solution = match solution {
            Some(s) => Some(s),
            None if at_timeout => {
                fallback = solve_accepted(core, self.rec);
                fallback.as_ref()
            }
            None => None,
        };
        let Some(s) = solution else {
            return if at_timeout {
                gave_up(format!(
                    "no new estimate within {} s: {}; the stored calibration is untouched",
                    self.config.boot_check.timeout_s,
                    refusal.unwrap_or_default()
                ))
            } else {
                Ok(None)
            };
        };
        let stored_est = Estimate {
            camera_from_lidar: stored
                .camera_from_lidar()
                .ok_or_else(|| DaemonError::Protocol {
                    what: "stored extrinsic",
                    detail: "T_camera_lidar is not a rigid transform".into(),
                })?,
            covariance: stored.covariance_matrix(),
        };
        let new_est = Estimate {
            camera_from_lidar: s.camera_from_lidar,
            covariance: s.covariance,
        };
        let level = self.config.boot_check.drift_significance_level;
        let test =
            boot::drift_test(&stored_est, &new_est, level).map_err(|e| DaemonError::Protocol {
                what: "boot check",
                detail: e.to_string(),
            })?;
        let [mm, deg] = test.drift_mm_deg();
        match boot::decide(test, meets_targets) {
            Verdict::Verified(t) => {
                let message = format!(
                    "verified: the stored calibration agrees with {accepted} new board poses (χ² {:.2} ≤ {:.2} at level {level}; difference {mm:.1} mm, {deg:.3}°)",
                    t.chi2, t.threshold
                );
                self.record("verified", &message, accepted, Some(&t))?;
                Ok(Some(Concluded {
                    exit: EXIT_OK,
                    phase: Phase::Verified,
                    message,
                    result: None,
                }))
            }
            Verdict::Recalibrate(t) => {
                tracing::warn!(
                    drift_mm = mm,
                    drift_deg = deg,
                    chi2 = t.chi2,
                    threshold = t.threshold,
                    "calibration drift"
                );
                match self.write(s, true, Some([mm, deg]))? {
                    Ok((summary, _)) => {
                        let message = format!(
                            "drift: {mm:.1} mm, {deg:.3}° (χ² {:.1} > {:.2} at level {level}); recalibrated, wrote {} (the old one is in history/)",
                            t.chi2, t.threshold, summary.path
                        );
                        self.record("recalibrated", &message, accepted, Some(&t))?;
                        Ok(Some(Concluded {
                            exit: EXIT_OK,
                            phase: Phase::Recalibrated,
                            message,
                            result: Some(summary),
                        }))
                    }
                    Err(kept) => gave_up(kept),
                }
            }
            Verdict::DriftUnconfirmed(t) => {
                if !at_timeout {
                    return Ok(None);
                }
                let message = format!(
                    "drift suspected: {mm:.1} mm, {deg:.3}° (χ² {:.1} > {:.2}), but the new estimate misses the σ targets ({}); the stored calibration is untouched",
                    t.chi2,
                    t.threshold,
                    refusal.unwrap_or_default()
                );
                self.record("drift_unconfirmed", &message, accepted, Some(&t))?;
                Ok(Some(Concluded {
                    exit: EXIT_NOT_REACHED,
                    phase: Phase::GaveUp,
                    message,
                    result: None,
                }))
            }
        }
    }
}

/// The ML estimate of the accepted set whatever the stop rule says (`None` when the set does not
/// determine the pose): what a boot check that timed out short of the targets tests with.
fn solve_accepted(core: &SolverCore, rec: &Recording) -> Option<Solution> {
    let observations: Vec<crate::solve::Observation> = core
        .stage()
        .coverage()
        .accepted()
        .into_iter()
        .cloned()
        .collect();
    let start = crate::solve::closed_form::closed_form(&observations).ok()?;
    let ml = crate::solve::ml::solve_ml(
        &rec.intrinsics.model,
        &rec.board,
        &observations,
        &start,
        &crate::solve::ml::MlConfig::default(),
    )
    .map_err(|e| tracing::info!(error = %e, "no estimate from the poses so far"))
    .ok()?;
    Some(Solution {
        camera_from_lidar: ml.camera_from_lidar,
        covariance: ml.covariance,
        camera_rms_px: ml.camera_rms_px,
        lidar_rms_m: ml.lidar_rms_m,
        observations: observations.len(),
        noise_consistent: ml.noise_consistent(),
        hold_disagreement: Some(ml.hold_disagreement),
    })
}

/// Reads the stored extrinsic for a boot check: `None` when there is none.
pub fn stored_extrinsic(path: &Path) -> Result<Option<Extrinsic>, DaemonError> {
    if !path.exists() {
        return Ok(None);
    }
    Ok(Some(read_extrinsic(path)?))
}

/// The live solver (`boot_check` false): collects until the stop rule is met, writes the result
/// to `[state] dir` (never over a more certain one), then keeps serving its status until SIGTERM.
///
/// The boot check (`boot_check` true): reads the stored extrinsic and its covariance, collects
/// fresh observations (its own log) until the stop rule is met with at least
/// `[boot_check] min_observations`, or `timeout_s` passes; then tests the new estimate against the
/// stored one ([`boot`]) and records "verified", writes the new estimate (drift; history kept), or
/// gives up with the stored calibration untouched. Returns its exit status.
pub fn run_solver(
    config: &Config,
    config_path: &Path,
    boot_check: bool,
) -> Result<LiveSolverReport, DaemonError> {
    let ipc = Ipc::open(&ipc_config(config), Role::Solver)?;
    let mut rec = inputs(config, config_path, &|| ipc.keep_running())?;
    let state = &config.state.dir;
    std::fs::create_dir_all(state).map_err(|error| DaemonError::Io {
        path: state.clone(),
        op: "creating the state directory",
        error,
    })?;
    keep_fetched_metadata(config, &mut rec)?;
    let rec = rec;
    let log_path = if boot_check {
        state.join(BOOT_CHECK_LOG_FILE_NAME)
    } else {
        config.state.observation_log_path()
    };
    let stored = if boot_check {
        let s = stored_extrinsic(&config.state.extrinsic_path())?;
        if s.is_none() {
            tracing::warn!(
                path = %config.state.extrinsic_path().display(),
                "no stored calibration: the boot check calibrates normally"
            );
        }
        s
    } else {
        None
    };
    let mut core = SolverCore::open_with(&rec, SolveMode::Ml, &log_path, coverage_config(config))?;
    let subscriber = ipc.observation_subscriber::<DetectorMessage>()?;
    let mut status_pub = ipc.status_publisher::<Status>()?;
    let instance = config.ipc.instance.clone();
    let solver = LiveSolver {
        config,
        rec: &rec,
        log_path: log_path.clone(),
        boot_check,
        stored,
        already_ran: if boot_check {
            boot_check_clock(state)?
        } else {
            Duration::ZERO
        },
        started: Instant::now(),
    };
    let collecting = if boot_check {
        Phase::BootChecking
    } else {
        Phase::Collecting
    };
    let status_of = |core: &SolverCore, phase: &Phase, message: String| {
        let mut st = core.status(&instance, phase.clone(), message);
        if matches!(phase, Phase::BootChecking) {
            st.next_pose = core.stage().coverage().guidance(&rec.intrinsics.model);
        }
        st
    };
    let first = if solver.boot_check {
        match &solver.stored {
            Some(s) => format!("boot check of the calibration of {}", s.created_utc),
            None => "boot check: no stored calibration, calibrating".into(),
        }
    } else {
        format!("restored {} observations from the log", core.restored())
    };
    status_pub.publish(&status_of(&core, &collecting, first.clone()))?;
    let mut live = Liveness::from_env();
    live.ready(&first);
    let waiter = ipc.waiter()?;
    let mut failure: Option<DaemonError> = None;
    let mut concluded: Option<Concluded> = None;
    // A result restored from the log (a restarted solver) may already meet the rule.
    if let Some(c) = solver.conclude(&core, false)? {
        status_pub.publish(&status_with(
            status_of(&core, &c.phase, c.message.clone()),
            &c,
        ))?;
        concluded = Some(c);
    }
    let timeout = config.boot_check.timeout();
    let status_interval = config.status.update_interval().min(live.tick_period());
    let mut last_status = Instant::now();
    let keep_serving = !boot_check;
    if concluded.is_none() || keep_serving {
        waiter.run(&[&subscriber], Some(status_interval), |w| {
            live.tick();
            let mut step = || -> Result<Flow, DaemonError> {
                if w == Woken::Tick {
                    if last_status.elapsed() >= config.status.update_interval() {
                        status_pub.serve_late_joiners()?;
                        last_status = Instant::now();
                    }
                    if boot_check && concluded.is_none() && solver.running_for() >= timeout {
                        let c = solver.conclude(&core, true)?.unwrap_or(Concluded {
                            exit: EXIT_NOT_REACHED,
                            phase: Phase::GaveUp,
                            message: "timed out".into(),
                            result: None,
                        });
                        status_pub.publish(&status_with(
                            status_of(&core, &c.phase, c.message.clone()),
                            &c,
                        ))?;
                        concluded = Some(c);
                        return Ok(Flow::Stop);
                    }
                    return Ok(Flow::Continue);
                }
                while let Some(m) = subscriber.receive()? {
                    let DetectorMessage::Observation(o) = m.value else {
                        continue;
                    };
                    if concluded.is_some() {
                        // Solved: what comes later does not change the written result.
                        tracing::debug!("observation after the result; not used");
                        continue;
                    }
                    let Some(d) = core.offer(*o)? else {
                        continue;
                    };
                    let msg = match &d {
                        Decision::Accepted { .. } => "observation accepted".to_owned(),
                        Decision::Quarantined(q) => format!("observation quarantined: {q}"),
                    };
                    status_pub.publish(&status_of(&core, &collecting, msg))?;
                    if matches!(d, Decision::Accepted { .. })
                        && let Some(c) = solver.conclude(&core, false)?
                    {
                        status_pub.publish(&status_with(
                            status_of(&core, &c.phase, c.message.clone()),
                            &c,
                        ))?;
                        live.status(&c.message);
                        let stop = !keep_serving;
                        concluded = Some(c);
                        if stop {
                            return Ok(Flow::Stop);
                        }
                    }
                }
                Ok(Flow::Continue)
            };
            match step() {
                Ok(f) => f,
                Err(e) => {
                    failure = Some(e);
                    Flow::Stop
                }
            }
        })?;
    }
    live.stopping();
    if let Some(e) = failure {
        return Err(e);
    }
    if boot_check && concluded.is_some() {
        // The check is over: the next one (a later boot, or by hand) starts its own clock.
        end_boot_check_clock(state);
    }
    match concluded {
        Some(c) => {
            tracing::info!(exit = c.exit, message = %c.message, "solver done");
            Ok(LiveSolverReport {
                exit: c.exit,
                message: c.message,
            })
        }
        None if boot_check => Err(stopped_or(&ipc, "solver")),
        // A daemon stopped by SIGTERM before a result: a normal stop, not a failure.
        None => Ok(LiveSolverReport {
            exit: EXIT_OK,
            message: format!(
                "stopped before a result ({} board poses accepted)",
                core.stage().accepted()
            ),
        }),
    }
}

fn status_with(mut st: Status, c: &Concluded) -> Status {
    st.result = c.result.clone();
    st
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_pgm(dir: &Path, t: u64, value: u8) {
        let mut bytes = b"P5\n4 2\n255\n".to_vec();
        bytes.extend_from_slice(&[value; 8]);
        let tmp = dir.join(".incoming");
        std::fs::write(&tmp, bytes).unwrap();
        std::fs::rename(&tmp, dir.join(format!("{t}.pgm"))).unwrap();
    }

    fn next(src: &mut FrameDirSource) -> Option<(u64, u8)> {
        match src.next_frame(Duration::from_millis(30)).unwrap() {
            NextFrame::Frame(f) => Some((f.t_ns, f.grey[0])),
            NextFrame::TimedOut => None,
            NextFrame::EndOfStream => panic!("a live source does not end"),
        }
    }

    /// Frames present at open are not live; new ones come in time order with the name as
    /// capture time; a frame older than one already delivered is not delivered late.
    #[test]
    fn frame_directory_delivers_new_frames_in_order() {
        let dir = tempfile::tempdir().unwrap();
        write_pgm(dir.path(), 100, 1);
        let mut src = FrameDirSource::open(dir.path()).unwrap();
        assert_eq!(next(&mut src), None);
        write_pgm(dir.path(), 300, 3);
        write_pgm(dir.path(), 200, 2);
        assert_eq!(next(&mut src), Some((200, 2)));
        assert_eq!(next(&mut src), Some((300, 3)));
        assert_eq!(next(&mut src), None);
        write_pgm(dir.path(), 250, 9);
        write_pgm(dir.path(), 400, 4);
        assert_eq!(next(&mut src), Some((400, 4)));
        assert_eq!(next(&mut src), None);
        assert_eq!(src.counters().frames, 3);
        // A file that does not decode is an error for that frame; the next one follows.
        std::fs::write(dir.path().join("500.pgm"), b"not a pgm").unwrap();
        assert!(src.next_frame(Duration::from_millis(30)).is_err());
        write_pgm(dir.path(), 600, 6);
        assert_eq!(next(&mut src), Some((600, 6)));
    }

    #[test]
    fn pop_any_releases_everything_in_time_order() {
        use crate::solve::pairing::{CameraDetection, LidarBoardScan, PacketTime};
        let mut m = Merger::live(Duration::from_secs(10));
        let p = |t| PacketTime {
            sensor_ns: t,
            host_ns: t,
        };
        for t in [100, 300] {
            m.push_frame(CameraDetection {
                host_time_ns: t,
                board: None,
            });
        }
        m.push_scan(super::super::detector::TimedScan {
            arrival_host_ns: 200,
            scan: LidarBoardScan {
                first_packet: p(200),
                last_packet: p(200),
                board: None,
            },
            packets: vec![p(200)],
        });
        let mut order = Vec::new();
        while let Some(x) = m.pop_any() {
            order.push(match x {
                super::super::detector::Merged::Frame(f) => f.host_time_ns,
                super::super::detector::Merged::Scan(s) => s.arrival_host_ns,
            });
        }
        assert_eq!(order, [100, 200, 300]);
    }
}
