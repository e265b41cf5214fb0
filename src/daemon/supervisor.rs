//! The supervisor of `planecal replay` (and `planecal demo`): checks the recording, starts the
//! four processes (this same binary), forwards SIGTERM/SIGINT to them, restarts after a crash, and
//! exits with the solver's status.
//!
//! # Restart after a crash
//!
//! When a child dies from a signal (kill -9, a crash), the remaining drivers and the detector are
//! stopped, a dead solver is restarted (it restores its observation log), and the detector and
//! the drivers start again from the beginning of the recording. The detector is deterministic, so
//! it sends the same observations again; the solver recognises those already in its log and does
//! not offer them twice. The result is therefore the one an uninterrupted run gives, and no
//! accepted observation is lost.
//!
//! # Signals
//!
//! SIGCHLD, SIGTERM and SIGINT are blocked and taken with `sigtimedwait`, so no signal is lost
//! between checks; the children get them unblocked. Each child is started with
//! `PR_SET_PDEATHSIG = SIGKILL`: if the supervisor dies, so do they.

use super::notify::Notifier;
use super::recording::{Recording, preflight};
use super::{DaemonError, EXIT_INPUT_ERROR, EXIT_NOT_REACHED, EXIT_OK, IpcArgs};
use crate::pipeline::solver::SolveMode;
use std::collections::BTreeMap;
use std::ffi::OsString;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Restarts after crashes before the supervisor gives up.
pub const MAX_RESTARTS: u32 = 3;

/// How long a child gets after SIGTERM before SIGKILL.
pub const STOP_GRACE: Duration = Duration::from_secs(5);

/// How long the other children get to leave on their own after the solver finished.
pub const DRAIN_GRACE: Duration = Duration::from_secs(15);

/// Settings of a replay.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// The recording directory.
    pub recording: PathBuf,
    /// Output directory.
    pub out: PathBuf,
    /// Estimator.
    pub mode: SolveMode,
    /// Board when the recording has none.
    pub board: Option<PathBuf>,
    /// Publish at the recorded times instead of as fast as possible.
    pub realtime: bool,
    /// Replace a result even if the new one has a larger uncertainty.
    pub force: bool,
    /// A known extrinsic (extrinsic.json) the detector predicts the board in each scan from.
    pub prior: Option<PathBuf>,
    /// iceoryx2 instance name (default: one derived from the pid).
    pub instance: Option<String>,
    /// iceoryx2 root (default: [`default_ipc_root`]).
    pub ipc_root: Option<PathBuf>,
    /// The binary to start the children from (default: this executable).
    pub exe: Option<PathBuf>,
}

/// How a replay ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplayOutcome {
    /// Exit status: 0 result, 2 not reached, 1 error.
    pub exit: u8,
    /// One line on why.
    pub message: String,
    /// Crash restarts performed.
    pub restarts: u32,
}

/// The roles in start order: each waits for its downstream peer, which is started first.
const ROLES: [&str; 4] = ["solver", "detector", "lidar", "camera"];

/// An iceoryx2 root a normal user can create: `$XDG_RUNTIME_DIR/planecal` when the runtime
/// directory exists, else `planecal-<uid>` in the temp directory.
pub fn default_ipc_root() -> PathBuf {
    if let Some(d) = std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from)
        && d.is_absolute()
        && d.is_dir()
    {
        return d.join("planecal");
    }
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    std::env::temp_dir().join(format!("planecal-{uid}"))
}

struct Children {
    exe: PathBuf,
    ipc: IpcArgs,
    /// Replay: the IPC settings go on every child's command line (live children read them from
    /// the configuration).
    pass_ipc_args: bool,
    role_args: BTreeMap<&'static str, Vec<OsString>>,
    running: BTreeMap<i32, &'static str>,
}

impl Children {
    fn spawn(&mut self, role: &'static str) -> Result<(), DaemonError> {
        let mut cmd = Command::new(&self.exe);
        cmd.arg(role);
        if self.pass_ipc_args {
            cmd.args(self.ipc.to_args());
        }
        if let Some(a) = self.role_args.get(role) {
            cmd.args(a);
        }
        // Only the supervisor speaks to systemd (NotifyAccess=main): a child that sent READY or
        // WATCHDOG would be refused, and its liveness is the supervisor's to judge.
        cmd.env_remove("NOTIFY_SOCKET")
            .env_remove("WATCHDOG_USEC")
            .env_remove("WATCHDOG_PID");
        // SAFETY: only async-signal-safe calls between fork and exec: prctl, sigprocmask.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL, 0, 0, 0) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                let set = signal_set();
                if libc::sigprocmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut()) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd.spawn().map_err(|error| DaemonError::Io {
            path: self.exe.clone(),
            op: "starting a child process",
            error,
        })?;
        let pid = i32::try_from(child.id()).unwrap_or(i32::MAX);
        tracing::info!(role, pid, "started");
        self.running.insert(pid, role);
        // The child is reaped with waitpid below, not through the handle.
        drop(child);
        Ok(())
    }

    fn pid_of(&self, role: &str) -> Option<i32> {
        self.running
            .iter()
            .find(|(_, r)| **r == role)
            .map(|(p, _)| *p)
    }

    /// Signals `roles` and reaps them, escalating to SIGKILL after `grace`.
    fn stop(&mut self, roles: &[&str], sig: i32, grace: Duration) {
        let pids: Vec<i32> = roles.iter().filter_map(|r| self.pid_of(r)).collect();
        for &p in &pids {
            // SAFETY: kill has no memory preconditions; p is our own unreaped child.
            unsafe { libc::kill(p, sig) };
        }
        let start = Instant::now();
        let mut left: Vec<i32> = pids;
        while !left.is_empty() {
            left.retain(|&p| {
                let mut status = 0;
                // SAFETY: status is a valid out pointer.
                let r = unsafe { libc::waitpid(p, &mut status, libc::WNOHANG) };
                if r == p || r < 0 {
                    self.running.remove(&p);
                    false
                } else {
                    true
                }
            });
            if left.is_empty() {
                break;
            }
            if start.elapsed() > grace {
                for &p in &left {
                    // SAFETY: as above.
                    unsafe { libc::kill(p, libc::SIGKILL) };
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn stop_all(&mut self, sig: i32) {
        let roles: Vec<&'static str> = self.running.values().copied().collect();
        self.stop(&roles, sig, STOP_GRACE);
    }
}

fn signal_set() -> libc::sigset_t {
    // SAFETY: sigset_t is plain data; sigemptyset initialises it.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGCHLD);
        libc::sigaddset(&mut set, libc::SIGTERM);
        libc::sigaddset(&mut set, libc::SIGINT);
        set
    }
}

/// Waits for SIGCHLD/SIGTERM/SIGINT up to `timeout`; the signal number, or `None` on timeout.
fn wait_signal(set: &libc::sigset_t, timeout: Duration) -> Option<i32> {
    let ts = libc::timespec {
        tv_sec: libc::time_t::try_from(timeout.as_secs()).unwrap_or(libc::time_t::MAX),
        tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
    };
    // SAFETY: set and ts are valid; info may be null.
    let r = unsafe { libc::sigtimedwait(set, std::ptr::null_mut(), &ts) };
    (r > 0).then_some(r)
}

/// Runs a replay of `options.recording` through the four processes.
pub fn replay(options: &ReplayOptions) -> Result<ReplayOutcome, DaemonError> {
    let rec = Recording::open(&options.recording, options.board.as_deref())?;
    let pre = preflight(&rec)?;
    tracing::info!(frames = pre.frames, scans = pre.scans, "recording checked");
    let exe = match &options.exe {
        Some(e) => e.clone(),
        None => std::env::current_exe().map_err(|error| DaemonError::Io {
            path: PathBuf::from("/proc/self/exe"),
            op: "locating this executable",
            error,
        })?,
    };
    let ipc_root = options.ipc_root.clone().unwrap_or_else(default_ipc_root);
    let ipc_root = std::path::absolute(&ipc_root).map_err(|error| DaemonError::Io {
        path: ipc_root.clone(),
        op: "resolving the IPC root",
        error,
    })?;
    let own_instance = options.instance.is_none();
    let instance = options
        .instance
        .clone()
        .unwrap_or_else(|| format!("replay{}", std::process::id()));
    let out = std::path::absolute(&options.out).map_err(|error| DaemonError::Io {
        path: options.out.clone(),
        op: "resolving the output directory",
        error,
    })?;
    set_aside_old_log(&out)?;
    let recording = std::path::absolute(&options.recording).map_err(|error| DaemonError::Io {
        path: options.recording.clone(),
        op: "resolving the recording",
        error,
    })?;
    let mut common: Vec<OsString> = vec!["--recording".into(), recording.clone().into()];
    if let Some(b) = &options.board {
        common.push("--board".into());
        common.push(std::path::absolute(b).unwrap_or_else(|_| b.clone()).into());
    }
    let mut driver = common.clone();
    if options.realtime {
        // Recording time of the first sample maps to one second from now: both drivers are
        // running by then.
        let wall = super::now_ns().saturating_add(1_000_000_000);
        driver.push("--pace-origin".into());
        driver.push(format!("{}:{wall}", pre.first_time_ns).into());
    }
    let mut solver = common.clone();
    solver.push("--out".into());
    solver.push(out.clone().into());
    solver.push("--mode".into());
    solver.push(
        match options.mode {
            SolveMode::Ml => "ml",
            SolveMode::Plane => "plane",
        }
        .into(),
    );
    if options.force {
        solver.push("--force".into());
    }
    let mut detector = common;
    if let Some(p) = &options.prior {
        // Checked here, so that a bad file is the replay's input error and not a detector that
        // quietly searches without it.
        crate::pipeline::prior::ExtrinsicPrior::read(p)?;
        detector.push("--prior".into());
        detector.push(std::path::absolute(p).unwrap_or_else(|_| p.clone()).into());
    }
    let mut role_args = BTreeMap::new();
    role_args.insert("solver", solver);
    role_args.insert("detector", detector);
    role_args.insert("lidar", driver.clone());
    role_args.insert("camera", driver);
    let mut children = Children {
        exe,
        ipc: IpcArgs {
            instance,
            ipc_root,
            lossless: true,
        },
        pass_ipc_args: true,
        role_args,
        running: BTreeMap::new(),
    };

    let set = signal_set();
    // SAFETY: set is initialised; blocking signals of this thread only.
    unsafe { libc::sigprocmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) };
    let result = supervise(&mut children, &set);
    if result.is_err() {
        children.stop_all(libc::SIGTERM);
    }
    // SAFETY: as above.
    unsafe { libc::sigprocmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut()) };
    if own_instance && children.running.is_empty() {
        remove_shm_of(&children.ipc.instance);
    }
    result
}

/// iceoryx2 leaves a small management segment per prefix in /dev/shm after the last node of an
/// instance is gone; an instance named after this process is never reused, so remove it.
fn remove_shm_of(instance: &str) {
    let prefix = format!("planecal_{instance}_");
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

fn supervise(children: &mut Children, set: &libc::sigset_t) -> Result<ReplayOutcome, DaemonError> {
    let notifier = Notifier::from_env().unwrap_or_else(|e| {
        tracing::warn!(error = %e, "systemd notification disabled");
        None
    });
    for role in ROLES {
        children.spawn(role)?;
    }
    if let Some(n) = &notifier {
        let _ = n.ready("replaying");
    }
    let tick = notifier
        .as_ref()
        .and_then(Notifier::watchdog_interval)
        .unwrap_or(Duration::from_secs(3600));
    let mut restarts = 0u32;
    let outcome = loop {
        let sig = wait_signal(set, tick);
        if let Some(n) = &notifier {
            let _ = n.watchdog();
        }
        if matches!(sig, Some(s) if s == libc::SIGTERM || s == libc::SIGINT) {
            if let Some(n) = &notifier {
                let _ = n.stopping();
            }
            children.stop_all(libc::SIGTERM);
            break ReplayOutcome {
                exit: EXIT_INPUT_ERROR,
                message: "stopped by a signal before the end of the recording".into(),
                restarts,
            };
        }
        // Reap every child that exited.
        let mut exited = Vec::new();
        loop {
            let mut status = 0;
            // SAFETY: status is a valid out pointer.
            let pid = unsafe { libc::waitpid(-1, &mut status, libc::WNOHANG) };
            if pid <= 0 {
                break;
            }
            if let Some(role) = children.running.remove(&pid) {
                exited.push((role, std::process::ExitStatus::from_raw(status)));
            }
        }
        let mut decided = None;
        let mut crashed = Vec::new();
        for (role, status) in exited {
            tracing::info!(role, ?status, "exited");
            match (role, status.code(), status.signal()) {
                ("solver", Some(c), _)
                    if c == i32::from(EXIT_OK) || c == i32::from(EXIT_NOT_REACHED) =>
                {
                    decided = Some(u8::try_from(c).unwrap_or(EXIT_INPUT_ERROR));
                }
                (_, Some(0), _) => {}
                (_, Some(c), _) => {
                    children.stop_all(libc::SIGTERM);
                    return Ok(ReplayOutcome {
                        exit: EXIT_INPUT_ERROR,
                        message: format!(
                            "the {role} process failed (exit status {c}); see its message above"
                        ),
                        restarts,
                    });
                }
                (_, None, sig) => {
                    tracing::warn!(role, signal = ?sig, "child crashed");
                    crashed.push(role);
                }
            }
        }
        if let Some(exit) = decided {
            // The others leave on their own once the solver has gone.
            let start = Instant::now();
            while !children.running.is_empty() && start.elapsed() < DRAIN_GRACE {
                let _ = wait_signal(set, Duration::from_millis(200));
                loop {
                    let mut status = 0;
                    // SAFETY: as above.
                    let pid = unsafe { libc::waitpid(-1, &mut status, libc::WNOHANG) };
                    if pid <= 0 {
                        break;
                    }
                    children.running.remove(&pid);
                }
            }
            children.stop_all(libc::SIGTERM);
            break ReplayOutcome {
                exit,
                message: if exit == EXIT_OK {
                    "result written".into()
                } else {
                    "no result: coverage not reached (see the solver's message above)".into()
                },
                restarts,
            };
        }
        if !crashed.is_empty() {
            restarts += 1;
            if restarts > MAX_RESTARTS {
                children.stop_all(libc::SIGTERM);
                return Ok(ReplayOutcome {
                    exit: EXIT_INPUT_ERROR,
                    message: format!(
                        "gave up after {MAX_RESTARTS} restarts ({} crashed)",
                        crashed.join(", ")
                    ),
                    restarts,
                });
            }
            // The upstream side starts over from the beginning of the recording.
            children.stop(&["camera", "lidar", "detector"], libc::SIGKILL, STOP_GRACE);
            // Remove the dead processes' ports before anyone starts again: a driver that saw a
            // dead detector's subscriber still registered would publish its first samples into
            // that subscriber's queue, and they would be lost.
            clean_dead_nodes(&children.ipc);
            for role in ROLES {
                if children.pid_of(role).is_none() {
                    children.spawn(role)?;
                }
            }
            tracing::warn!(restarts, "restarted after a crash");
        }
    };
    Ok(outcome)
}

/// Removes the iceoryx2 resources of the instance's dead processes, retrying briefly while a
/// cleanup fails (a process that is still being torn down). A process killed while it created a
/// service leaves it "being created", which `Ipc::open` removes only once older than
/// [`crate::ipc::STALE_CREATION_AGE`]: wait that long rather than restart into `HangsInCreation`.
fn clean_dead_nodes(ipc: &IpcArgs) {
    const ATTEMPTS: u32 = 20;
    let pending_deadline =
        std::time::Instant::now() + crate::ipc::STALE_CREATION_AGE + Duration::from_secs(1);
    let mut attempt = 0;
    loop {
        // An open fails too when the control service itself is the one being created.
        let pending = match crate::ipc::Ipc::open(&ipc.config(), crate::ipc::Role::Supervisor) {
            Ok(i) => {
                let r = i.cleanup_report();
                drop(i);
                if r.failed == 0 && !r.has_pending() {
                    return;
                }
                tracing::info!(
                    attempt,
                    failed = r.failed,
                    being_created = r.half_created_pending,
                    orphaned = r.orphaned_pending,
                    "stale resources left; retrying"
                );
                r.has_pending()
            }
            Err(e) => {
                tracing::warn!(error = %e, "cleaning the resources of dead processes");
                true
            }
        };
        attempt += 1;
        if attempt >= ATTEMPTS && (!pending || std::time::Instant::now() > pending_deadline) {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    tracing::warn!("resources of dead processes remain; a restarted driver may lose samples");
}

/// A replay starts a fresh observation log: an old one in the output directory (an earlier run,
/// possibly of another recording) is renamed, never deleted.
fn set_aside_old_log(out: &Path) -> Result<(), DaemonError> {
    let log = out.join(super::solver::OBSERVATION_LOG);
    if log.exists() {
        let aside = out.join(format!(
            "{}.{}.old",
            super::solver::OBSERVATION_LOG,
            super::now_ns()
        ));
        std::fs::rename(&log, &aside).map_err(|error| DaemonError::Io {
            path: log.clone(),
            op: "moving an earlier run's observation log aside",
            error,
        })?;
        tracing::info!(old = %aside.display(), "earlier observation log moved aside");
    }
    Ok(())
}

/// Settings of `planecal run`.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The configuration file.
    pub config: PathBuf,
    /// Boot-time check instead of a calibration session.
    pub boot_check: bool,
    /// The binary to start the children from (default: this executable).
    pub exe: Option<PathBuf>,
}

/// Crash restarts of one role allowed within [`RESTART_WINDOW`] before `planecal run` gives up (a
/// role that fails at once on every start, e.g. a camera that is not plugged in).
pub const MAX_RESTARTS_PER_WINDOW: u32 = 5;

/// The window of [`MAX_RESTARTS_PER_WINDOW`].
pub const RESTART_WINDOW: Duration = Duration::from_secs(60);

/// Delay before a failed driver is started again (a device re-enumerating, a port being freed).
pub const RESTART_DELAY: Duration = Duration::from_millis(500);

/// Delay before a failed detector or solver is started again: they hold no device, and every
/// moment the detector is down loses live frames (a hold in progress is formed again only from
/// the frames after its restart).
pub const RESTART_DELAY_COMPUTE: Duration = Duration::from_millis(50);

/// The restart delay of `role`.
fn restart_delay(role: &str) -> Duration {
    match role {
        "detector" | "solver" => RESTART_DELAY_COMPUTE,
        _ => RESTART_DELAY,
    }
}

/// Checks a live configuration before any process starts: the camera device or frame directory
/// is there, the intrinsics, board and LiDAR metadata read, the state directory is writable. Every
/// error names the file and the field.
pub fn preflight_live(config: &crate::config::Config, path: &Path) -> Result<(), DaemonError> {
    use crate::config::CameraSourceKind;
    let field_err = |field: &'static str, detail: String| DaemonError::Config {
        path: path.to_path_buf(),
        field,
        detail,
    };
    let c = &config.camera;
    match c.source {
        CameraSourceKind::V4l2 => {
            if c.device_is_path() && !Path::new(&c.device).exists() {
                return Err(field_err(
                    "camera.device",
                    format!("{} does not exist (is the camera plugged in?)", c.device),
                ));
            }
        }
        CameraSourceKind::Frames => {
            if !c.frames_dir.is_dir() {
                return Err(field_err(
                    "camera.frames_dir",
                    format!("{} is not a directory", c.frames_dir.display()),
                ));
            }
        }
    }
    // A sensor's metadata is fetched now: an unreachable sensor, a firmware without the endpoint
    // or a bad answer fails here, before anything starts, naming the host (the LiDAR driver
    // fetches again when it starts and rewrites the same copy).
    if let Some(crate::config::MetadataSource::Sensor(_)) = config.lidar.metadata_source() {
        super::live::driver_metadata_file(config, path)?;
    }
    // Intrinsics, board and metadata, each error naming its file.
    super::live::inputs(config, path, &|| true)?;
    let state = &config.state.dir;
    std::fs::create_dir_all(state).map_err(|e| {
        field_err(
            "state.dir",
            format!("{}: cannot create: {e}", state.display()),
        )
    })?;
    let probe = state.join(format!(".planecal-write-test-{}", std::process::id()));
    std::fs::write(&probe, b"")
        .and_then(|()| std::fs::remove_file(&probe))
        .map_err(|e| {
            field_err(
                "state.dir",
                format!("{}: not writable: {e}", state.display()),
            )
        })?;
    Ok(())
}

/// `planecal run`: checks the configuration, starts the four live processes (this same binary,
/// `--config FILE`), forwards SIGTERM/SIGINT, restarts a role that crashed or failed (at most
/// [`MAX_RESTARTS_PER_WINDOW`] per role per [`RESTART_WINDOW`]). A session runs until SIGTERM
/// (exit 0); a boot check ends with the solver's verdict (0 verified or recalibrated, 2 gave up).
pub fn run_live(options: &RunOptions) -> Result<ReplayOutcome, DaemonError> {
    let config = crate::config::Config::from_file(&options.config)?;
    preflight_live(&config, &options.config)?;
    let config_path = std::path::absolute(&options.config).map_err(|error| DaemonError::Io {
        path: options.config.clone(),
        op: "resolving the configuration path",
        error,
    })?;
    let exe = match &options.exe {
        Some(e) => e.clone(),
        None => std::env::current_exe().map_err(|error| DaemonError::Io {
            path: PathBuf::from("/proc/self/exe"),
            op: "locating this executable",
            error,
        })?,
    };
    // A session starts from fresh observations: the previous session's log (another day, maybe
    // another mounting) is moved aside, never deleted. A boot check has its own log; it also ends
    // the previous session's, since the daemon's units start after it.
    set_aside_old_log(&config.state.dir)?;
    // Nor does it resume the last session's hold in progress.
    super::journal::remove_journal(&super::journal::journal_path(
        &config.ipc.root_dir,
        &config.ipc.prefix(),
    ));
    if options.boot_check {
        set_aside(&config.state.dir, super::live::BOOT_CHECK_LOG_FILE_NAME)?;
        // A new check, with fresh observations and a whole timeout; a solver restarted during it
        // resumes both (its log, this clock).
        super::live::start_boot_check_clock(&config.state.dir)?;
    }
    let common: Vec<OsString> = vec!["--config".into(), config_path.into()];
    let mut solver = common.clone();
    if options.boot_check {
        solver.push("--boot-check".into());
    }
    let mut detector = common.clone();
    // The boot check's stored result predicts where the board is in each scan (a board-sized
    // box face beside it is then not taken for it, nor a board already still in view dropped).
    let stored = config.state.extrinsic_path();
    if options.boot_check && stored.exists() {
        detector.push("--prior".into());
        detector.push(stored.into());
    }
    let mut role_args = BTreeMap::new();
    role_args.insert("solver", solver);
    role_args.insert("detector", detector);
    role_args.insert("lidar", common.clone());
    role_args.insert("camera", common);
    let mut children = Children {
        exe,
        ipc: IpcArgs {
            instance: config.ipc.instance.clone(),
            ipc_root: config.ipc.root_dir.clone(),
            lossless: false,
        },
        pass_ipc_args: false,
        role_args,
        running: BTreeMap::new(),
    };
    let set = signal_set();
    // SAFETY: set is initialised; blocking signals of this thread only.
    unsafe { libc::sigprocmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) };
    let result = supervise_live(&mut children, &set, options.boot_check, &config.state.dir);
    children.stop_all(libc::SIGTERM);
    // SAFETY: as above.
    unsafe { libc::sigprocmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut()) };
    result
}

fn supervise_live(
    children: &mut Children,
    set: &libc::sigset_t,
    boot_check: bool,
    state_dir: &Path,
) -> Result<ReplayOutcome, DaemonError> {
    let notifier = Notifier::from_env().unwrap_or_else(|e| {
        tracing::warn!(error = %e, "systemd notification disabled");
        None
    });
    for role in ROLES {
        children.spawn(role)?;
    }
    if let Some(n) = &notifier {
        let _ = n.ready(if boot_check {
            "boot check: collecting board poses"
        } else {
            "collecting board poses"
        });
    }
    let tick = notifier
        .as_ref()
        .and_then(Notifier::watchdog_interval)
        .unwrap_or(Duration::from_secs(1))
        .min(Duration::from_secs(1));
    let mut restarts = 0u32;
    let mut recent: BTreeMap<&'static str, Vec<Instant>> = BTreeMap::new();
    // Roles to start again, and when.
    let mut due: Vec<(&'static str, Instant)> = Vec::new();
    loop {
        // Wake for the earliest restart that is due, not only at the next tick.
        let wait = due
            .iter()
            .map(|(_, t)| t.saturating_duration_since(Instant::now()))
            .min()
            .map_or(tick, |d| d.min(tick));
        let sig = wait_signal(set, wait);
        if let Some(n) = &notifier {
            let _ = n.watchdog();
        }
        if matches!(sig, Some(s) if s == libc::SIGTERM || s == libc::SIGINT) {
            if let Some(n) = &notifier {
                let _ = n.stopping();
            }
            children.stop_all(libc::SIGTERM);
            return Ok(ReplayOutcome {
                exit: if boot_check {
                    EXIT_INPUT_ERROR
                } else {
                    EXIT_OK
                },
                message: if boot_check {
                    "boot check stopped by a signal before a verdict; the stored calibration is untouched".into()
                } else {
                    "stopped".into()
                },
                restarts,
            });
        }
        loop {
            let mut status = 0;
            // SAFETY: status is a valid out pointer.
            let pid = unsafe { libc::waitpid(-1, &mut status, libc::WNOHANG) };
            if pid <= 0 {
                break;
            }
            let Some(role) = children.running.remove(&pid) else {
                continue;
            };
            let status = std::process::ExitStatus::from_raw(status);
            if boot_check
                && role == "solver"
                && let Some(c) = status.code()
                && (c == i32::from(EXIT_OK) || c == i32::from(EXIT_NOT_REACHED))
            {
                let exit = u8::try_from(c).unwrap_or(EXIT_INPUT_ERROR);
                // The solver's verdict, for `systemctl status` and the exit message.
                let message =
                    std::fs::read_to_string(state_dir.join(super::live::BOOT_CHECK_FILE_NAME))
                        .ok()
                        .and_then(|t| serde_json::from_str::<super::live::BootCheckRecord>(&t).ok())
                        .map(|r| r.message)
                        .unwrap_or_else(|| {
                            if exit == EXIT_OK {
                                "boot check done".into()
                            } else {
                                "boot check gave up; the stored calibration is untouched".into()
                            }
                        });
                if let Some(n) = &notifier {
                    let _ = n.status(&message);
                }
                children.stop_all(libc::SIGTERM);
                return Ok(ReplayOutcome {
                    exit,
                    message,
                    restarts,
                });
            }
            tracing::warn!(role, ?status, "child exited; restarting it");
            let times = recent.entry(role).or_default();
            times.retain(|t| t.elapsed() < RESTART_WINDOW);
            times.push(Instant::now());
            if times.len() > MAX_RESTARTS_PER_WINDOW as usize {
                children.stop_all(libc::SIGTERM);
                return Ok(ReplayOutcome {
                    exit: EXIT_INPUT_ERROR,
                    message: format!(
                        "the {role} process failed {} times within {RESTART_WINDOW:?} (last: {status}); see its messages above",
                        times.len()
                    ),
                    restarts,
                });
            }
            due.push((role, Instant::now() + restart_delay(role)));
        }
        if !due.is_empty() {
            let now = Instant::now();
            let (start, wait): (Vec<_>, Vec<_>) = due.drain(..).partition(|(_, t)| *t <= now);
            due = wait;
            if !start.is_empty() {
                // Remove the dead processes' ports before they start again.
                clean_dead_nodes(&children.ipc);
                for (role, _) in start {
                    children.spawn(role)?;
                    restarts += 1;
                    tracing::warn!(role, restarts, "restarted");
                }
            }
        }
    }
}

/// Moves `<dir>/<name>` aside (renamed with a time suffix), if it exists.
fn set_aside(dir: &Path, name: &str) -> Result<(), DaemonError> {
    let log = dir.join(name);
    if log.exists() {
        let aside = dir.join(format!("{name}.{}.old", super::now_ns()));
        std::fs::rename(&log, &aside).map_err(|error| DaemonError::Io {
            path: log.clone(),
            op: "moving an earlier log aside",
            error,
        })?;
        tracing::info!(old = %aside.display(), "earlier log moved aside");
    }
    Ok(())
}
