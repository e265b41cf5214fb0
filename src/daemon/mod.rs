//! The four daemon processes — camera driver, LiDAR driver, detector, solver — and the supervisor
//! that starts them (`planecal replay`, `planecal demo`).
//!
//! Each process is the same binary with a subcommand (`planecal camera|lidar|detector|solver`),
//! connected over [`crate::ipc`]. The detector and the solver run exactly the stages of
//! [`crate::pipeline::calibrate`] (the camera and LiDAR stages, the hold tracker, the solver stage),
//! so a replay through the four processes gives the observations and the extrinsic `calibrate`
//! gives:
//!
//! - the LiDAR driver sends each assembled scan as the packets delivered it (staggered planes and
//!   the packets' host times, [`crate::ipc::LidarScanHeader`]), and the detector rebuilds the
//!   decoder's scan from it before the LiDAR stage;
//! - the detector merges the two streams by host time the way `calibrate` orders them
//!   ([`detector::Merger`]): a scan at the host time its last packet arrived, a frame at its capture
//!   time, each handed to the tracker once the other stream has passed its time or ended;
//! - in replay every stream ends with a message flagged [`crate::ipc::FLAG_END_OF_STREAM`]
//!   (sensors) or a [`DetectorMessage::EndOfStream`] (detector → solver), so the detector flushes
//!   its tracker and the solver decides and exits with `calibrate`'s exit status.
//!
//! Replay uses lossless delivery: a driver waits for the detector to subscribe before its first
//! sample and then for room in its queue, so nothing is dropped however slow the detector is.

pub mod bench;
pub mod boot;
pub mod camera;
pub mod detector;
pub mod journal;
pub mod lidar;
pub mod live;
pub mod notify;
pub mod recording;
pub mod solver;
pub mod supervisor;

use crate::ipc::{Delivery, Ipc, IpcConfig, IpcError, WireMessage};
use crate::solve::Observation;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Duration;

/// Exit status: a result was written.
pub const EXIT_OK: u8 = 0;
/// Exit status: an input could not be read, or a process failed.
pub const EXIT_INPUT_ERROR: u8 = 1;
/// Exit status: the inputs were read but coverage (or the solution's uncertainty) did not reach
/// the targets.
pub const EXIT_NOT_REACHED: u8 = 2;

/// How often a process that waits for a peer (a subscriber to appear or leave) looks again. The
/// wait blocks in the [`crate::ipc::Waiter`] between looks; it is not a data path.
pub const PEER_CHECK_INTERVAL: Duration = Duration::from_millis(20);

/// How long a process waits for its downstream peer to subscribe before giving up.
pub const PEER_WAIT_TIMEOUT: Duration = Duration::from_secs(60);

/// What a daemon process can fail with.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// IPC failed (the instance, a service, a delivery).
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// A recording input could not be read (names the file).
    #[error(transparent)]
    Input(#[from] crate::pipeline::PipelineError),
    /// The observation log failed.
    #[error(transparent)]
    ObsLog(#[from] crate::output::obslog::ObsLogError),
    /// Writing the result failed.
    #[error(transparent)]
    Extrinsic(#[from] crate::output::extrinsic::ExtrinsicError),
    /// The extrinsic given as the LiDAR search's prior cannot be used.
    #[error("prior: {0}")]
    Prior(#[from] crate::pipeline::prior::PriorError),
    /// A peer process did not appear in time.
    #[error(
        "{what}: no {peer} subscribed within {timeout:?} (is it running with the same instance and root?)"
    )]
    NoPeer {
        /// Who waited.
        what: &'static str,
        /// Whom for.
        peer: &'static str,
        /// How long.
        timeout: Duration,
    },
    /// A sample from a peer did not fit this process's expectations (a driver for another sensor,
    /// a scan of another shape).
    #[error("{what}: {detail}")]
    Protocol {
        /// Which stream.
        what: &'static str,
        /// What was wrong.
        detail: String,
    },
    /// A file or directory could not be created or written.
    #[error("{}: {op}: {error}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error.
        error: std::io::Error,
    },
    /// The capture ends inside a record (a copy cut short, a crash while recording).
    #[error("{}: the capture ends inside a record (truncated); replay needs a complete recording", path.display())]
    TruncatedCapture {
        /// The capture.
        path: PathBuf,
    },
    /// The configuration names something that cannot be used (names the file and the field).
    #[error("config file {}: field `{field}`: {detail}", path.display())]
    Config {
        /// The config file.
        path: PathBuf,
        /// The field, dotted.
        field: &'static str,
        /// What is wrong and what to do.
        detail: String,
    },
    /// The configuration could not be read.
    #[error(transparent)]
    ConfigFile(#[from] crate::config::ConfigError),
    /// The live camera failed (and did not come back).
    #[error(transparent)]
    Camera(#[from] ::camera::source::SourceError),
    /// The LiDAR's metadata could not be fetched from the sensor (names the host).
    #[error("lidar.sensor_host: {0}")]
    SensorMetadata(#[from] ouster::http::FetchError),
    /// The LiDAR's UDP socket failed.
    #[error("lidar: {0}")]
    Udp(#[from] ouster::udp::UdpError),
    /// A stop was requested (SIGTERM or the control event) before the work was done.
    #[error("stopped before the end of the stream")]
    Stopped,
}

/// How a replay driver times its samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pace {
    /// As fast as the detector takes them (lossless back-pressure).
    Fast,
    /// At the recorded times: recording time `recording_t0_ns` is published at host time
    /// `wall_t0_ns` (both ns since the unix epoch), so the two drivers stay in step.
    Recorded {
        /// A recording time.
        recording_t0_ns: u64,
        /// The host time it maps to.
        wall_t0_ns: u64,
    },
}

impl Pace {
    /// Sleeps until the sample recorded at `t_ns` is due (no-op when fast), waking early on a
    /// stop request.
    pub fn wait_until_due(&self, t_ns: u64, ipc: &Ipc) {
        let Pace::Recorded {
            recording_t0_ns,
            wall_t0_ns,
        } = *self
        else {
            return;
        };
        let due = wall_t0_ns.saturating_add(t_ns.saturating_sub(recording_t0_ns));
        // Sleeps in slices so a SIGTERM is noticed within one slice.
        const SLICE: Duration = Duration::from_millis(100);
        while ipc.keep_running() {
            let now = now_ns();
            if now >= due {
                return;
            }
            std::thread::sleep(Duration::from_nanos(due - now).min(SLICE));
        }
    }
}

/// What the detector sends the solver on the observation service: observations and, at the end of
/// a replayed stream, a summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum DetectorMessage {
    /// One board hold seen by both sensors (boxed: the summary variant is small; the wire form
    /// is the same).
    Observation(Box<Observation>),
    /// The input streams ended (replay): nothing follows.
    EndOfStream(DetectorSummary),
}

impl WireMessage for DetectorMessage {
    // Follows the Observation's version, so a change of either is refused by the other side.
    const SCHEMA_VERSION: u32 = 1000 + <Observation as WireMessage>::SCHEMA_VERSION;
}

/// Counts of one detector run, as `calibrate` reports them.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DetectorSummary {
    /// Camera frames received.
    pub frames: u64,
    /// Frames with the board and a pose.
    pub frames_with_board: u64,
    /// Frames that could not be processed.
    pub frames_skipped: u64,
    /// LiDAR scans received.
    pub scans: u64,
    /// Scans with the board.
    pub scans_with_board: u64,
    /// Holds the tracker saw.
    pub holds: u64,
    /// Observations published.
    pub observations: u64,
}

/// The IPC settings every child process gets on its command line.
#[derive(Debug, Clone, clap::Args)]
pub struct IpcArgs {
    /// iceoryx2 instance name (resource prefix `planecal_<instance>_`).
    #[arg(long)]
    pub instance: String,
    /// iceoryx2 root directory (absolute).
    #[arg(long)]
    pub ipc_root: PathBuf,
    /// Lossless delivery (replay): publishers wait for room instead of dropping.
    #[arg(long)]
    pub lossless: bool,
}

impl IpcArgs {
    /// The instance configuration.
    pub fn config(&self) -> IpcConfig {
        IpcConfig::new(&self.instance)
            .with_root(&self.ipc_root)
            .with_delivery(if self.lossless {
                Delivery::Lossless
            } else {
                Delivery::Live
            })
    }

    /// The arguments that reproduce these settings.
    pub fn to_args(&self) -> Vec<std::ffi::OsString> {
        let mut v: Vec<std::ffi::OsString> = vec![
            "--instance".into(),
            self.instance.clone().into(),
            "--ipc-root".into(),
            self.ipc_root.clone().into(),
        ];
        if self.lossless {
            v.push("--lossless".into());
        }
        v
    }
}

/// Blocks (in the waiter, woken every [`PEER_CHECK_INTERVAL`]) until `ready()` holds, a stop is
/// requested, or `timeout` passes. Returns whether `ready()` held.
pub(crate) fn wait_for(
    ipc: &Ipc,
    timeout: Duration,
    mut ready: impl FnMut() -> bool,
) -> Result<bool, DaemonError> {
    if ready() {
        return Ok(true);
    }
    let waiter = ipc.waiter()?;
    let start = std::time::Instant::now();
    let mut ok = false;
    waiter.run(&[], Some(PEER_CHECK_INTERVAL), |_| {
        if ready() {
            ok = true;
            crate::ipc::Flow::Stop
        } else if start.elapsed() > timeout {
            crate::ipc::Flow::Stop
        } else {
            crate::ipc::Flow::Continue
        }
    })?;
    Ok(ok)
}

/// Host time now, ns since the unix epoch.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}
