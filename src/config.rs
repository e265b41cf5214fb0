//! The daemon's configuration, `planecal.toml` (the shipped default is `config/planecal.toml`,
//! installed as [`DEFAULT_CONFIG_PATH`]).
//!
//! Plain data: the four roles and the supervisors read the sections they need and convert them to
//! their own settings types; nothing here knows those modules. Every field has a default (a
//! missing field or section takes it); an unknown field is an error, so a typo never falls back
//! to a default silently. Numbers carry their unit in their name (`timeout_s`, `sigma_rotation_deg`).
//! Angles are in degrees and rates in hertz in the file because people write them; accessors give
//! SI values (`sigma_rotation_rad()`).
//!
//! Relative paths in the file resolve against the directory of the file (made absolute without
//! touching the file system), never against the working directory: a daemon's working directory
//! is `/`, a test's is anywhere.
//!
//! Errors name the file, the field as a dotted path (`camera.formats[1]`) and what was expected.

use serde::{Deserialize, Serialize};
use std::net::{IpAddr, Ipv4Addr};
use std::path::{Path, PathBuf};

/// Where the systemd units and `planecal run` look for the configuration by default.
pub const DEFAULT_CONFIG_PATH: &str = "/etc/planecal/planecal.toml";

/// iceoryx2 root directory of a production instance (created by systemd: tmpfiles and
/// `RuntimeDirectory=planecal`).
pub const DEFAULT_IPC_ROOT_DIR: &str = "/run/planecal";

/// State directory of a production instance (systemd `StateDirectory=planecal`).
pub const DEFAULT_STATE_DIR: &str = "/var/lib/planecal";

/// The result inside the state directory.
pub const EXTRINSIC_FILE_NAME: &str = "extrinsic.json";

/// Previous results inside the state directory.
pub const HISTORY_DIR_NAME: &str = "history";

/// The solver's log of accepted observations inside the state directory.
pub const OBSERVATION_LOG_FILE_NAME: &str = "observations.log";

/// Longest instance name. The same rule as `src/ipc` (the name becomes part of shared-memory object
/// names, whose length is limited); checked here so a bad name is reported against the file.
pub const MAX_INSTANCE_NAME_LEN: usize = 32;

/// The LiDAR metadata file when the config names neither a file nor a sensor host (relative: beside
/// the config file).
pub const DEFAULT_METADATA_FILE: &str = "lidar.json";

/// Longest unix-socket path: `sun_path` is 108 bytes including the terminating NUL.
pub const UNIX_SOCKET_PATH_MAX_BYTES: usize = 107;

/// Longest name iceoryx2 0.10 gives an event socket inside its root, after the prefix: the
/// listener id (a `u128` in decimal, up to 39 digits) and the suffix `.event`.
pub const ICEORYX2_EVENT_SOCKET_NAME_MAX_BYTES: usize = 39 + ".event".len();

/// Ouster's default UDP port for lidar packets (`udp_port_lidar`).
pub const DEFAULT_LIDAR_UDP_PORT: u16 = 7502;

/// How long the live LiDAR driver keeps asking a `sensor_host` for its metadata by default: an
/// Ouster takes some tens of seconds from power-on to serve its HTTP API, and the vehicle
/// computer may come up first. Below systemd's default start timeout (90 s) with room for the
/// detector and the solver, which wait for the driver's copy before they report READY.
pub const DEFAULT_METADATA_FETCH_TIMEOUT_S: f64 = 60.0;

/// Default socket receive buffer: 32 MiB absorbs a 0.8 s stall at a 128-beam sensor's 42 MB/s.
pub const DEFAULT_RECV_BUFFER_BYTES: u64 = 32 << 20;

/// Smallest receive buffer accepted: one largest UDP datagram.
pub const MIN_RECV_BUFFER_BYTES: u64 = 1 << 16;

/// Largest receive buffer accepted; more is a typo (the kernel would cap it at `rmem_max` anyway).
pub const MAX_RECV_BUFFER_BYTES: u64 = 1 << 30;

/// Largest image side accepted, pixels.
pub const MAX_IMAGE_SIDE_PX: u32 = 16_384;

/// Largest frame rate accepted, frames per second.
pub const MAX_FPS: f64 = 1000.0;

/// Fewest board poses that constrain all six degrees of freedom (three non-parallel planes).
pub const MIN_POSES_FOR_SIX_DOF: u32 = 3;

/// Largest number of board poses a solve or check may be asked to wait for.
pub const MAX_OBSERVATIONS: u32 = 1000;

/// Longest boot check accepted, seconds; longer delays the daemon's start too much to be meant.
pub const MAX_BOOT_CHECK_TIMEOUT_S: f64 = 3600.0;

/// Why a configuration was refused. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("reading config file {}: {source}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not valid TOML, or a value has the wrong type, or a field is unknown.
    #[error("config file {}{}: {}{}", .path.display(), location_suffix(.location), field_prefix(.field), .message)]
    Parse {
        /// The file.
        path: PathBuf,
        /// The field as a dotted path (`camera.fps`), when the error is about one.
        field: Option<String>,
        /// Line and column (1-based) in the file, when known.
        location: Option<(usize, usize)>,
        /// What the parser expected.
        message: String,
    },
    /// A value parsed but is out of range or inconsistent with another.
    #[error("config file {}: field `{field}`: expected {expected}", .path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The field as a dotted path.
        field: String,
        /// What would have been accepted.
        expected: String,
    },
}

fn location_suffix(location: &Option<(usize, usize)>) -> String {
    location
        .map(|(line, column)| format!(":{line}:{column}"))
        .unwrap_or_default()
}

fn field_prefix(field: &Option<String>) -> String {
    field
        .as_ref()
        .map(|f| format!("field `{f}`: "))
        .unwrap_or_default()
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// iceoryx2 instance and root.
    pub ipc: IpcSection,
    /// Results and persistent state.
    pub state: StateSection,
    /// The live camera.
    pub camera: CameraSection,
    /// The live LiDAR.
    pub lidar: LidarSection,
    /// The calibration board.
    pub board: BoardSection,
    /// Pairing and stillness.
    pub detector: DetectorSection,
    /// Stop rule and estimator.
    pub solver: SolverSection,
    /// The boot-time check.
    pub boot_check: BootCheckSection,
    /// Status publishing.
    pub status: StatusSection,
}

/// `[ipc]`: which iceoryx2 world the processes meet in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IpcSection {
    /// Instance name; every resource is named `planecal_<instance>_…`.
    pub instance: String,
    /// iceoryx2 root directory (node and service files, event sockets). Absolute after loading.
    pub root_dir: PathBuf,
}

impl Default for IpcSection {
    fn default() -> Self {
        Self {
            instance: "main".to_owned(),
            root_dir: PathBuf::from(DEFAULT_IPC_ROOT_DIR),
        }
    }
}

impl IpcSection {
    /// The prefix of every iceoryx2 resource of the instance.
    pub fn prefix(&self) -> String {
        format!("planecal_{}_", self.instance)
    }
}

/// `[state]`: where results and state live.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StateSection {
    /// The state directory. Absolute after loading.
    pub dir: PathBuf,
}

impl Default for StateSection {
    fn default() -> Self {
        Self {
            dir: PathBuf::from(DEFAULT_STATE_DIR),
        }
    }
}

impl StateSection {
    /// `<dir>/extrinsic.json`.
    pub fn extrinsic_path(&self) -> PathBuf {
        self.dir.join(EXTRINSIC_FILE_NAME)
    }

    /// `<dir>/history`.
    pub fn history_dir(&self) -> PathBuf {
        self.dir.join(HISTORY_DIR_NAME)
    }

    /// `<dir>/observations.log`.
    pub fn observation_log_path(&self) -> PathBuf {
        self.dir.join(OBSERVATION_LOG_FILE_NAME)
    }
}

/// `[camera]`: the live V4L2 camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraSection {
    /// A device path (starts with `/`) or the device's V4L2 name. Never resolved against the
    /// config directory: a name is not a path.
    pub device: String,
    /// Pixel formats by preference (V4L2 fourccs or common names); empty = the driver's default.
    pub formats: Vec<String>,
    /// Width to ask for, pixels; with `height_px`, or neither (largest offered).
    pub width_px: Option<u32>,
    /// Height to ask for, pixels.
    pub height_px: Option<u32>,
    /// Frame rate to ask for; `None` = the fastest offered.
    pub fps: Option<f64>,
    /// Intrinsics file (ROS camera_info YAML). Absolute after loading.
    pub intrinsics: PathBuf,
    /// Keep an RGB copy of each frame.
    pub keep_colour: bool,
    /// Where frames come from: the V4L2 device (`"v4l2"`) or a frame directory that another
    /// program fills (`"frames"`).
    pub source: CameraSourceKind,
    /// With `source = "frames"`: the directory watched for new `<t_ns>.png|.jpg|.pgm` files (t_ns =
    /// capture time on the host clock). Absolute after loading.
    pub frames_dir: PathBuf,
}

/// Where the camera driver takes its frames from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraSourceKind {
    /// The V4L2 device `camera.device`.
    #[default]
    V4l2,
    /// New frame files appearing in `camera.frames_dir` (a camera without a V4L2 driver whose
    /// vendor tool writes frames to a directory; a simulated camera in tests).
    Frames,
}

impl Default for CameraSection {
    fn default() -> Self {
        Self {
            device: "/dev/video0".to_owned(),
            formats: ["GREY", "YUYV", "UYVY", "NV12", "MJPG"]
                .map(str::to_owned)
                .to_vec(),
            width_px: None,
            height_px: None,
            fps: None,
            intrinsics: PathBuf::from("camera.yaml"),
            keep_colour: false,
            source: CameraSourceKind::V4l2,
            frames_dir: PathBuf::new(),
        }
    }
}

impl CameraSection {
    /// Whether `device` is a path rather than a V4L2 device name.
    pub fn device_is_path(&self) -> bool {
        self.device.starts_with('/')
    }

    /// The requested size, when both sides are given.
    pub fn size_px(&self) -> Option<(u32, u32)> {
        self.width_px.zip(self.height_px)
    }
}

/// `[lidar]`: the live Ouster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LidarSection {
    /// Metadata file; exactly one of this and `sensor_host`. Absolute after loading. A file that
    /// gives neither gets [`DEFAULT_METADATA_FILE`]. (Field-level default: missing means `None`
    /// here, not the struct default, so that naming only `sensor_host` is enough.)
    #[serde(default)]
    pub metadata: Option<PathBuf>,
    /// Host name or IP address of the sensor to fetch the metadata from (`GET
    /// /api/v1/sensor/metadata`, firmware ≥ 2.2), optionally with `:port` (default 80).
    pub sensor_host: Option<String>,
    /// With `sensor_host`: how long to keep trying the sensor (it may still be booting) before
    /// giving up, seconds.
    pub metadata_fetch_timeout_s: f64,
    /// Local address to bind.
    pub bind_address: IpAddr,
    /// Local UDP port of the lidar packets.
    pub udp_port: u16,
    /// Accept packets from this source address only; `None` accepts any.
    pub sensor_address: Option<IpAddr>,
    /// Socket receive buffer to ask for, bytes.
    pub recv_buffer_bytes: u64,
}

impl Default for LidarSection {
    fn default() -> Self {
        Self {
            metadata: Some(PathBuf::from(DEFAULT_METADATA_FILE)),
            sensor_host: None,
            metadata_fetch_timeout_s: DEFAULT_METADATA_FETCH_TIMEOUT_S,
            bind_address: IpAddr::V4(Ipv4Addr::UNSPECIFIED),
            udp_port: DEFAULT_LIDAR_UDP_PORT,
            sensor_address: None,
            recv_buffer_bytes: DEFAULT_RECV_BUFFER_BYTES,
        }
    }
}

/// Where the LiDAR's metadata comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MetadataSource<'a> {
    /// A file (absolute path).
    File(&'a Path),
    /// Fetched over HTTP from the sensor at this host.
    Sensor(&'a str),
}

impl LidarSection {
    /// The metadata source. Validation guarantees exactly one is set; should both be (a config
    /// built in code and not validated), the file wins.
    pub fn metadata_source(&self) -> Option<MetadataSource<'_>> {
        match (&self.metadata, &self.sensor_host) {
            (Some(p), _) => Some(MetadataSource::File(p)),
            (None, Some(h)) => Some(MetadataSource::Sensor(h)),
            (None, None) => None,
        }
    }

    /// [`Self::metadata_fetch_timeout_s`] as a duration.
    pub fn metadata_fetch_timeout(&self) -> std::time::Duration {
        std::time::Duration::try_from_secs_f64(self.metadata_fetch_timeout_s).unwrap_or(
            std::time::Duration::from_secs_f64(DEFAULT_METADATA_FETCH_TIMEOUT_S),
        )
    }

    /// The address and port to bind.
    pub fn bind_socket_addr(&self) -> std::net::SocketAddr {
        std::net::SocketAddr::new(self.bind_address, self.udp_port)
    }
}

/// `[board]`: which board is held up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoardSection {
    /// The board definition (board.toml). Absolute after loading.
    pub file: PathBuf,
}

impl Default for BoardSection {
    fn default() -> Self {
        Self {
            file: PathBuf::from("boards/a3_9x6_40mm.toml"),
        }
    }
}

/// `[detector]`: pairing frames with scans, and when the board counts as still.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectorSection {
    /// Largest time between a frame and the scan it is paired with, seconds.
    pub max_pair_gap_s: f64,
    /// Largest speed of the board centre to count as still, metres per second.
    pub still_max_speed_m_per_s: f64,
    /// Largest turn rate of the board to count as still, degrees per second.
    pub still_max_rotation_deg_per_s: f64,
    /// How long the board must be still, seconds.
    pub still_min_duration_s: f64,
}

impl Default for DetectorSection {
    fn default() -> Self {
        Self {
            max_pair_gap_s: 0.05,
            still_max_speed_m_per_s: 0.02,
            still_max_rotation_deg_per_s: 2.0,
            still_min_duration_s: 0.3,
        }
    }
}

impl DetectorSection {
    /// `max_pair_gap_s` in nanoseconds (the clock of frames and scans), rounded.
    pub fn max_pair_gap_ns(&self) -> u64 {
        // Validated to (0, 1] s, so the product fits and is non-negative.
        (self.max_pair_gap_s * 1e9).round() as u64
    }

    /// `still_max_rotation_deg_per_s` in radians per second.
    pub fn still_max_rotation_rad_per_s(&self) -> f64 {
        self.still_max_rotation_deg_per_s.to_radians()
    }
}

/// The robust loss of the solver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RobustLossKind {
    /// Plain least squares.
    None,
    /// Huber: quadratic within the scale, linear beyond.
    Huber,
    /// Cauchy: logarithmic beyond the scale.
    Cauchy,
}

/// `[solver]`: the stop rule and the estimator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverSection {
    /// 1σ target per rotation axis, degrees.
    pub sigma_rotation_deg: f64,
    /// 1σ target per translation axis, metres.
    pub sigma_translation_m: f64,
    /// Fewest accepted board poses before a solve.
    pub min_observations: u32,
    /// Robust loss.
    pub robust_loss: RobustLossKind,
    /// Scale of the robust loss, in units of the residual's σ (ignored for `none`).
    pub robust_loss_scale_sigmas: f64,
}

impl Default for SolverSection {
    fn default() -> Self {
        Self {
            sigma_rotation_deg: 0.1,
            sigma_translation_m: 0.003,
            min_observations: 5,
            robust_loss: RobustLossKind::Huber,
            robust_loss_scale_sigmas: 1.345,
        }
    }
}

impl SolverSection {
    /// `sigma_rotation_deg` in radians.
    pub fn sigma_rotation_rad(&self) -> f64 {
        self.sigma_rotation_deg.to_radians()
    }
}

/// `[boot_check]`: the boot-time check of the stored calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BootCheckSection {
    /// Give up after this long without enough observations, seconds.
    pub timeout_s: f64,
    /// Board poses to collect before testing.
    pub min_observations: u32,
    /// Significance level of the drift test (false-alarm probability).
    pub drift_significance_level: f64,
}

impl Default for BootCheckSection {
    fn default() -> Self {
        Self {
            timeout_s: 120.0,
            min_observations: 3,
            drift_significance_level: 0.01,
        }
    }
}

impl BootCheckSection {
    /// `timeout_s` as a duration.
    pub fn timeout(&self) -> std::time::Duration {
        // Validated finite and in (0, 3600], so the conversion cannot fail.
        std::time::Duration::from_secs_f64(self.timeout_s)
    }
}

/// `[status]`: how often the solver publishes its status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StatusSection {
    /// Status messages per second.
    pub update_rate_hz: f64,
}

impl Default for StatusSection {
    fn default() -> Self {
        Self {
            update_rate_hz: 2.0,
        }
    }
}

impl StatusSection {
    /// Time between status messages.
    pub fn update_interval(&self) -> std::time::Duration {
        // Validated finite and in (0, 100] Hz.
        std::time::Duration::from_secs_f64(1.0 / self.update_rate_hz)
    }
}

impl Config {
    /// Reads, parses, resolves and validates a config file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses, resolves and validates the text of a config file. `path` names the file in errors
    /// and its directory is the base of relative paths.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let mut config = parse(text, path)?;
        if config.lidar.metadata.is_none() && config.lidar.sensor_host.is_none() {
            config.lidar.metadata = Some(PathBuf::from(DEFAULT_METADATA_FILE));
        }
        // `absolute` does not touch the file system (the file may be text from elsewhere) and
        // fails only for an empty path or when the working directory is unreadable.
        let absolute_file = std::path::absolute(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let base = absolute_file.parent().unwrap_or(Path::new("/"));
        config.resolve_paths(base);
        config.validate(path)?;
        Ok(config)
    }

    /// Makes every relative path absolute against `base` (the config file's directory).
    pub fn resolve_paths(&mut self, base: &Path) {
        // An empty path stays empty, for validation to report against its field.
        let resolve = |p: &mut PathBuf| {
            if p.is_relative() && !p.as_os_str().is_empty() {
                *p = base.join(&*p);
            }
        };
        resolve(&mut self.ipc.root_dir);
        resolve(&mut self.state.dir);
        resolve(&mut self.camera.intrinsics);
        resolve(&mut self.camera.frames_dir);
        if let Some(m) = self.lidar.metadata.as_mut() {
            resolve(m);
        }
        resolve(&mut self.board.file);
    }

    /// Checks ranges and consistency; `path` names the file in the error. Reports the first
    /// problem found, in file order.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let invalid = |field: &str, expected: &str| ConfigError::Invalid {
            path: path.to_path_buf(),
            field: field.to_owned(),
            expected: expected.to_owned(),
        };

        // [ipc]
        let i = &self.ipc;
        let instance_ok = !i.instance.is_empty()
            && i.instance.len() <= MAX_INSTANCE_NAME_LEN
            && i.instance
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        if !instance_ok {
            return Err(invalid(
                "ipc.instance",
                "1–32 characters of A–Z a–z 0–9 _ - (it becomes part of shared-memory names)",
            ));
        }
        if i.root_dir.to_str().is_none() {
            return Err(invalid(
                "ipc.root_dir",
                "a UTF-8 path (iceoryx2 requires it)",
            ));
        }
        if !i.root_dir.is_absolute() {
            return Err(invalid("ipc.root_dir", "an absolute directory path"));
        }
        // iceoryx2's event sockets are `<root>/<prefix><listener id>.event`; a longer path than a
        // unix socket allows fails only when the first listener is created, far from the cause.
        let socket_path_bytes = i.root_dir.as_os_str().len()
            + 1
            + i.prefix().len()
            + ICEORYX2_EVENT_SOCKET_NAME_MAX_BYTES;
        if socket_path_bytes > UNIX_SOCKET_PATH_MAX_BYTES {
            let budget = UNIX_SOCKET_PATH_MAX_BYTES
                .saturating_sub(1 + i.prefix().len() + ICEORYX2_EVENT_SOCKET_NAME_MAX_BYTES);
            return Err(invalid(
                "ipc.root_dir",
                &format!(
                    "a directory path of at most {budget} bytes with instance {:?} (iceoryx2 \
                     names its event sockets <root_dir>/{}<listener id>.event, and a unix \
                     socket path is limited to {UNIX_SOCKET_PATH_MAX_BYTES} bytes)",
                    i.instance,
                    i.prefix()
                ),
            ));
        }
        if i.root_dir.starts_with("/tmp") {
            return Err(invalid(
                "ipc.root_dir",
                "a directory outside /tmp (the systemd units give each process a private /tmp, \
                 which would split the processes into separate iceoryx2 worlds; use /run/planecal)",
            ));
        }

        // [state]
        if self.state.dir.as_os_str().is_empty() {
            return Err(invalid("state.dir", "a directory path"));
        }

        // [camera]
        let c = &self.camera;
        if c.device.trim().is_empty() {
            return Err(invalid(
                "camera.device",
                "a device path (/dev/video0) or a V4L2 device name",
            ));
        }
        for (k, f) in c.formats.iter().enumerate() {
            let shape_ok =
                (1..=8).contains(&f.len()) && f.bytes().all(|b| b.is_ascii_alphanumeric());
            if !shape_ok {
                return Err(invalid(
                    &format!("camera.formats[{k}]"),
                    "a V4L2 fourcc such as \"YUYV\" or \"MJPG\" (1–8 letters or digits)",
                ));
            }
            if c.formats.iter().take(k).any(|g| g.eq_ignore_ascii_case(f)) {
                return Err(invalid(
                    &format!("camera.formats[{k}]"),
                    "each format once (it is a preference list)",
                ));
            }
        }
        match (c.width_px, c.height_px) {
            (Some(_), None) => {
                return Err(invalid(
                    "camera.height_px",
                    "a height together with camera.width_px (or neither)",
                ));
            }
            (None, Some(_)) => {
                return Err(invalid(
                    "camera.width_px",
                    "a width together with camera.height_px (or neither)",
                ));
            }
            _ => {}
        }
        let side_ok = |v: Option<u32>| v.is_none_or(|v| (1..=MAX_IMAGE_SIDE_PX).contains(&v));
        if !side_ok(c.width_px) {
            return Err(invalid("camera.width_px", "pixels in 1..=16384"));
        }
        if !side_ok(c.height_px) {
            return Err(invalid("camera.height_px", "pixels in 1..=16384"));
        }
        if let Some(fps) = c.fps
            && !(fps.is_finite() && fps > 0.0 && fps <= MAX_FPS)
        {
            return Err(invalid("camera.fps", "frames per second, 0 < fps ≤ 1000"));
        }
        if c.intrinsics.as_os_str().is_empty() {
            return Err(invalid("camera.intrinsics", "the path of a camera.yaml"));
        }
        if c.source == CameraSourceKind::Frames && c.frames_dir.as_os_str().is_empty() {
            return Err(invalid(
                "camera.frames_dir",
                "the directory to watch for frame files (with camera.source = \"frames\")",
            ));
        }

        // [lidar]
        let l = &self.lidar;
        match (&l.metadata, &l.sensor_host) {
            (Some(_), Some(_)) | (None, None) => {
                return Err(invalid(
                    "lidar.metadata",
                    "exactly one of lidar.metadata (a metadata file) and lidar.sensor_host \
                     (fetch the metadata from the sensor)",
                ));
            }
            (None, Some(h)) => {
                let host_ok = !h.is_empty()
                    && h.len() <= 253
                    && h.bytes()
                        .all(|b| b.is_ascii_alphanumeric() || b"-.:[]".contains(&b));
                if !host_ok {
                    return Err(invalid(
                        "lidar.sensor_host",
                        "a host name or IP address, optionally with :port, without scheme or \
                         path (\"os-122201000123.local\", \"169.254.10.20\")",
                    ));
                }
            }
            (Some(m), None) => {
                if m.as_os_str().is_empty() {
                    return Err(invalid(
                        "lidar.metadata",
                        "the path of the sensor's metadata file (lidar.json)",
                    ));
                }
            }
        }
        if l.udp_port == 0 {
            return Err(invalid(
                "lidar.udp_port",
                "the UDP port the sensor sends to, 1..=65535 (Ouster's default 7502)",
            ));
        }
        if let Some(a) = l.sensor_address
            && (a.is_unspecified() || a.is_multicast())
        {
            return Err(invalid(
                "lidar.sensor_address",
                "the sensor's unicast source address (leave it out to accept any sender)",
            ));
        }
        if !(l.metadata_fetch_timeout_s.is_finite()
            && l.metadata_fetch_timeout_s > 0.0
            && l.metadata_fetch_timeout_s <= 3600.0)
        {
            return Err(invalid(
                "lidar.metadata_fetch_timeout_s",
                "seconds in (0, 3600] (default 60)",
            ));
        }
        if !(MIN_RECV_BUFFER_BYTES..=MAX_RECV_BUFFER_BYTES).contains(&l.recv_buffer_bytes) {
            return Err(invalid(
                "lidar.recv_buffer_bytes",
                "bytes in 65536..=1073741824 (default 33554432)",
            ));
        }

        // [board]
        if self.board.file.as_os_str().is_empty() {
            return Err(invalid("board.file", "the path of a board.toml"));
        }

        // [detector]
        let d = &self.detector;
        let positive = |v: f64, max: f64| v.is_finite() && v > 0.0 && v <= max;
        if !positive(d.max_pair_gap_s, 1.0) {
            return Err(invalid("detector.max_pair_gap_s", "seconds, 0 < gap ≤ 1"));
        }
        if !positive(d.still_max_speed_m_per_s, 1.0) {
            return Err(invalid(
                "detector.still_max_speed_m_per_s",
                "metres per second, 0 < speed ≤ 1",
            ));
        }
        if !positive(d.still_max_rotation_deg_per_s, 90.0) {
            return Err(invalid(
                "detector.still_max_rotation_deg_per_s",
                "degrees per second, 0 < rate ≤ 90",
            ));
        }
        if !(d.still_min_duration_s.is_finite() && (0.0..=10.0).contains(&d.still_min_duration_s)) {
            return Err(invalid(
                "detector.still_min_duration_s",
                "seconds, 0 ≤ duration ≤ 10",
            ));
        }

        // [solver]
        let s = &self.solver;
        if !positive(s.sigma_rotation_deg, 10.0) {
            return Err(invalid(
                "solver.sigma_rotation_deg",
                "degrees, 0 < σ ≤ 10 (default 0.1)",
            ));
        }
        if !positive(s.sigma_translation_m, 0.5) {
            return Err(invalid(
                "solver.sigma_translation_m",
                "metres, 0 < σ ≤ 0.5 (default 0.003)",
            ));
        }
        if !(MIN_POSES_FOR_SIX_DOF..=MAX_OBSERVATIONS).contains(&s.min_observations) {
            return Err(invalid(
                "solver.min_observations",
                "board poses in 3..=1000 (three non-parallel planes are the fewest that fix six \
                 degrees of freedom)",
            ));
        }
        if !positive(s.robust_loss_scale_sigmas, 100.0) {
            return Err(invalid(
                "solver.robust_loss_scale_sigmas",
                "a scale in σ, 0 < scale ≤ 100 (Huber's usual 1.345)",
            ));
        }

        // [boot_check]
        let b = &self.boot_check;
        if !positive(b.timeout_s, MAX_BOOT_CHECK_TIMEOUT_S) {
            return Err(invalid(
                "boot_check.timeout_s",
                "seconds, 0 < timeout ≤ 3600",
            ));
        }
        if !(1..=MAX_OBSERVATIONS).contains(&b.min_observations) {
            return Err(invalid(
                "boot_check.min_observations",
                "board poses in 1..=1000",
            ));
        }
        if !(b.drift_significance_level.is_finite()
            && b.drift_significance_level > 0.0
            && b.drift_significance_level < 0.5)
        {
            return Err(invalid(
                "boot_check.drift_significance_level",
                "a probability, 0 < level < 0.5 (default 0.01)",
            ));
        }

        // [status]
        if !positive(self.status.update_rate_hz, 100.0) {
            return Err(invalid("status.update_rate_hz", "hertz, 0 < rate ≤ 100"));
        }
        Ok(())
    }
}

/// TOML → [`Config`], with the failing field's dotted path and the position in the file.
fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
    let error = |field: Option<String>, e: &toml::de::Error| ConfigError::Parse {
        path: path.to_path_buf(),
        field,
        location: e.span().map(|s| line_column(text, s.start)),
        message: e.message().trim_end().to_owned(),
    };
    let deserializer = toml::de::Deserializer::parse(text).map_err(|e| error(None, &e))?;
    serde_path_to_error::deserialize(deserializer).map_err(|e| {
        let field = e.path().to_string();
        // "." is the root: an error about the file as a whole (e.g. an unknown section).
        let field = (field != ".").then_some(field);
        error(field, e.inner())
    })
}

/// 1-based line and column (in characters) of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = text.get(..offset).unwrap_or(text);
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let column = before.get(line_start..).map_or(0, |s| s.chars().count()) + 1;
    (line, column)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped_path() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/planecal.toml")
    }

    fn load(text: &str) -> Result<Config, ConfigError> {
        Config::from_toml_str(text, Path::new("/etc/planecal/planecal.toml"))
    }

    #[test]
    fn shipped_config_parses_validates_and_equals_the_defaults() {
        let path = shipped_path();
        let config = Config::from_file(&path).unwrap();
        // The file documents the defaults: every value in it is the one the code would take.
        let mut defaults = Config::default();
        defaults.resolve_paths(path.parent().unwrap());
        assert_eq!(config, defaults);
        assert_eq!(config.ipc.root_dir, Path::new("/run/planecal"));
        assert_eq!(config.ipc.prefix(), "planecal_main_");
        assert_eq!(
            config.state.extrinsic_path(),
            Path::new("/var/lib/planecal/extrinsic.json")
        );
        assert_eq!(
            config.board.file,
            Path::new(env!("CARGO_MANIFEST_DIR")).join("config/boards/a3_9x6_40mm.toml")
        );
        assert!(
            config.board.file.is_file(),
            "{}",
            config.board.file.display()
        );
        assert!((config.solver.sigma_rotation_rad() - 0.1_f64.to_radians()).abs() < 1e-15);
        assert_eq!(config.detector.max_pair_gap_ns(), 50_000_000);
        assert_eq!(
            config.status.update_interval(),
            std::time::Duration::from_millis(500)
        );
    }

    #[test]
    fn empty_file_is_the_defaults() {
        let c = load("").unwrap();
        assert_eq!(c.camera.device, "/dev/video0");
        assert_eq!(c.lidar.udp_port, 7502);
        assert_eq!(
            c.lidar.metadata_source(),
            Some(MetadataSource::File(Path::new("/etc/planecal/lidar.json")))
        );
        assert_eq!(c.boot_check.timeout(), std::time::Duration::from_secs(120));
    }

    #[test]
    fn relative_paths_resolve_against_the_file_not_the_working_directory() {
        let text = r#"
[ipc]
root_dir = "run"
[state]
dir = "../state"
[camera]
intrinsics = "cam/front.yaml"
[lidar]
metadata = "/abs/lidar.json"
[board]
file = "b.toml"
"#;
        let c = Config::from_toml_str(text, Path::new("/srv/cfg/planecal.toml")).unwrap();
        assert_eq!(c.ipc.root_dir, Path::new("/srv/cfg/run"));
        assert_eq!(c.state.dir, Path::new("/srv/cfg/../state"));
        assert_eq!(c.camera.intrinsics, Path::new("/srv/cfg/cam/front.yaml"));
        assert_eq!(
            c.lidar.metadata.as_deref(),
            Some(Path::new("/abs/lidar.json"))
        );
        assert_eq!(c.board.file, Path::new("/srv/cfg/b.toml"));
        // A relative config path is made absolute from the working directory first. (Without the
        // relative iceoryx2 root: resolved against a checkout under /tmp it would rightly be
        // refused, and where the checkout lives is not this test's business.)
        let text = text.replace("[ipc]\nroot_dir = \"run\"\n", "");
        assert!(!text.contains("root_dir"));
        let c = Config::from_toml_str(&text, Path::new("planecal.toml")).unwrap();
        let cwd = std::env::current_dir().unwrap();
        assert_eq!(c.board.file, cwd.join("b.toml"));
        // A device name is not a path.
        let c = load("[camera]\ndevice = \"HD USB Camera\"\n").unwrap();
        assert_eq!(c.camera.device, "HD USB Camera");
        assert!(!c.camera.device_is_path());
    }

    #[test]
    fn sensor_host_replaces_the_metadata_file() {
        let c = load("[lidar]\nsensor_host = \"169.254.10.20\"\n").unwrap();
        assert_eq!(
            c.lidar.metadata_source(),
            Some(MetadataSource::Sensor("169.254.10.20"))
        );
        // Both given is refused.
        let both = "[lidar]\nsensor_host = \"os-1.local\"\nmetadata = \"m.json\"\n";
        let err = load(both).unwrap_err().to_string();
        assert!(
            err.contains("lidar.metadata") && err.contains("exactly one"),
            "{err}"
        );
        // So is neither, in a config built in code.
        let mut c = Config::default();
        c.lidar.metadata = None;
        let err = c.validate(Path::new("x.toml")).unwrap_err().to_string();
        assert!(
            err.contains("x.toml") && err.contains("exactly one"),
            "{err}"
        );
        let err = load("[lidar]\nmetadata = \"\"\n").unwrap_err().to_string();
        assert!(
            err.contains("`lidar.metadata`") && err.contains("lidar.json"),
            "{err}"
        );
    }

    /// Each malformed input, the field its error must name, and a word of what was expected.
    #[test]
    fn malformed_configs_name_file_field_and_expectation() {
        let cases: &[(&str, &str, &str)] = &[
            // Parse level: type errors and unknown fields, with the dotted path.
            ("[camera]\nfps = \"fast\"\n", "camera.fps", "f64"),
            (
                "[camera]\nformats = [\"YUYV\", 7]\n",
                "camera.formats[1]",
                "string",
            ),
            (
                "[camera]\nframerate = 30\n",
                "camera.framerate",
                "unknown field `framerate`",
            ),
            ("[lidar]\nudp_port = 70000\n", "lidar.udp_port", "u16"),
            (
                "[lidar]\nbind_address = \"0.0.0\"\n",
                "lidar.bind_address",
                "IP address",
            ),
            (
                "[solver]\nrobust_loss = \"tukey\"\n",
                "solver.robust_loss",
                "huber",
            ),
            (
                "[solver]\nmin_observations = -1\n",
                "solver.min_observations",
                "u32",
            ),
            (
                "[camerra]\ndevice = \"/dev/video0\"\n",
                "camerra",
                "unknown field `camerra`",
            ),
            // Validation level.
            (
                "[ipc]\ninstance = \"a b\"\n",
                "ipc.instance",
                "1–32 characters",
            ),
            (
                "[ipc]\ninstance = \"\"\n",
                "ipc.instance",
                "1–32 characters",
            ),
            (
                "[ipc]\nroot_dir = \"/run/planecal/a/very/long/path/to/a/root/dir/xyz\"\n",
                "ipc.root_dir",
                "at most 47 bytes",
            ),
            (
                "[ipc]\nroot_dir = \"/tmp/iceoryx2\"\n",
                "ipc.root_dir",
                "outside /tmp",
            ),
            ("[camera]\ndevice = \" \"\n", "camera.device", "device path"),
            (
                "[camera]\nformats = [\"YU YV\"]\n",
                "camera.formats[0]",
                "fourcc",
            ),
            (
                "[camera]\nformats = [\"YUYV\", \"yuyv\"]\n",
                "camera.formats[1]",
                "once",
            ),
            (
                "[camera]\nwidth_px = 1920\n",
                "camera.height_px",
                "together",
            ),
            (
                "[camera]\nheight_px = 1200\n",
                "camera.width_px",
                "together",
            ),
            (
                "[camera]\nwidth_px = 0\nheight_px = 10\n",
                "camera.width_px",
                "1..=16384",
            ),
            ("[camera]\nfps = 0.0\n", "camera.fps", "0 < fps"),
            ("[camera]\nfps = nan\n", "camera.fps", "0 < fps"),
            (
                "[camera]\nintrinsics = \"\"\n",
                "camera.intrinsics",
                "camera.yaml",
            ),
            (
                "[lidar]\nsensor_host = \"http://os-1/\"\n",
                "lidar.sensor_host",
                "without scheme",
            ),
            ("[lidar]\nudp_port = 0\n", "lidar.udp_port", "1..=65535"),
            (
                "[lidar]\nsensor_address = \"0.0.0.0\"\n",
                "lidar.sensor_address",
                "unicast",
            ),
            (
                "[lidar]\nsensor_address = \"239.1.1.1\"\n",
                "lidar.sensor_address",
                "unicast",
            ),
            (
                "[lidar]\nmetadata_fetch_timeout_s = 0\n",
                "lidar.metadata_fetch_timeout_s",
                "seconds",
            ),
            (
                "[lidar]\nrecv_buffer_bytes = 100\n",
                "lidar.recv_buffer_bytes",
                "65536",
            ),
            ("[board]\nfile = \"\"\n", "board.file", "board.toml"),
            (
                "[detector]\nmax_pair_gap_s = -0.1\n",
                "detector.max_pair_gap_s",
                "seconds",
            ),
            (
                "[detector]\nmax_pair_gap_s = inf\n",
                "detector.max_pair_gap_s",
                "seconds",
            ),
            (
                "[detector]\nstill_max_speed_m_per_s = 0\n",
                "detector.still_max_speed_m_per_s",
                "metres per second",
            ),
            (
                "[detector]\nstill_max_rotation_deg_per_s = 180.0\n",
                "detector.still_max_rotation_deg_per_s",
                "degrees per second",
            ),
            (
                "[detector]\nstill_min_duration_s = -1.0\n",
                "detector.still_min_duration_s",
                "seconds",
            ),
            (
                "[solver]\nsigma_rotation_deg = 0.0\n",
                "solver.sigma_rotation_deg",
                "degrees",
            ),
            (
                "[solver]\nsigma_translation_m = 3.0\n",
                "solver.sigma_translation_m",
                "metres",
            ),
            (
                "[solver]\nmin_observations = 2\n",
                "solver.min_observations",
                "3..=1000",
            ),
            (
                "[solver]\nrobust_loss_scale_sigmas = -1.0\n",
                "solver.robust_loss_scale_sigmas",
                "scale",
            ),
            (
                "[boot_check]\ntimeout_s = 0.0\n",
                "boot_check.timeout_s",
                "seconds",
            ),
            (
                "[boot_check]\ntimeout_s = 1e9\n",
                "boot_check.timeout_s",
                "3600",
            ),
            (
                "[boot_check]\nmin_observations = 0\n",
                "boot_check.min_observations",
                "1..=1000",
            ),
            (
                "[boot_check]\ndrift_significance_level = 0.5\n",
                "boot_check.drift_significance_level",
                "probability",
            ),
            (
                "[status]\nupdate_rate_hz = 0.0\n",
                "status.update_rate_hz",
                "hertz",
            ),
        ];
        for (text, field, expected) in cases {
            let err = load(text).unwrap_err();
            let msg = err.to_string();
            assert!(
                msg.contains("/etc/planecal/planecal.toml"),
                "{text:?}: no file in {msg}"
            );
            if !field.is_empty() {
                assert!(
                    msg.contains(&format!("`{field}`")),
                    "{text:?}: no field in {msg}"
                );
            }
            assert!(msg.contains(expected), "{text:?}: no {expected:?} in {msg}");
        }
    }

    #[test]
    fn syntax_errors_give_the_line_and_column() {
        let err = load("[camera]\nkeep_colour = true\nfps = = 3\n").unwrap_err();
        match &err {
            ConfigError::Parse {
                field, location, ..
            } => {
                assert_eq!(*field, None);
                let (line, _) = location.unwrap();
                assert_eq!(line, 3, "{err}");
            }
            other => panic!("expected a parse error, got {other:?}"),
        }
        assert!(
            err.to_string()
                .starts_with("config file /etc/planecal/planecal.toml:3:")
        );
        // A type error points at the value.
        let err = load("[camera]\n\nfps = \"x\"\n").unwrap_err();
        match err {
            ConfigError::Parse { location, .. } => assert_eq!(location, Some((3, 7))),
            other => panic!("expected a parse error, got {other:?}"),
        }
    }

    #[test]
    fn the_longest_instance_name_fits_the_default_root() {
        let name = "x".repeat(MAX_INSTANCE_NAME_LEN);
        let c = load(&format!("[ipc]\ninstance = \"{name}\"\n")).unwrap();
        let worst_socket = format!(
            "{}/{}{}.event",
            c.ipc.root_dir.display(),
            c.ipc.prefix(),
            u128::MAX
        );
        assert!(
            worst_socket.len() <= UNIX_SOCKET_PATH_MAX_BYTES,
            "{worst_socket}"
        );
        // The longest root that still fits with that name, and one byte more.
        let budget = UNIX_SOCKET_PATH_MAX_BYTES - (worst_socket.len() - "/run/planecal".len());
        let root = format!("/{}", "r".repeat(budget - 1));
        load(&format!(
            "[ipc]\ninstance = \"{name}\"\nroot_dir = \"{root}\"\n"
        ))
        .unwrap();
        let err = load(&format!(
            "[ipc]\ninstance = \"{name}\"\nroot_dir = \"{root}r\"\n"
        ))
        .unwrap_err();
        assert!(err.to_string().contains("`ipc.root_dir`"), "{err}");
    }

    #[test]
    fn missing_file_is_an_io_error_naming_it() {
        let err = Config::from_file(Path::new("/nonexistent/planecal.toml")).unwrap_err();
        assert!(matches!(err, ConfigError::Io { .. }));
        assert!(err.to_string().contains("/nonexistent/planecal.toml"));
    }

    #[test]
    fn line_column_counts_characters() {
        let text = "ab\nçd = 1\n";
        assert_eq!(line_column(text, 0), (1, 1));
        assert_eq!(line_column(text, 3), (2, 1));
        // 'ç' is two bytes: byte 5 is 'd', the second character of line 2.
        assert_eq!(line_column(text, 5), (2, 2));
        assert_eq!(line_column(text, 1000), (3, 1));
    }
}
