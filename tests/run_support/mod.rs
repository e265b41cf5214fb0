//! Shared by `tests/run_live.rs` and `tests/boot_check.rs`: a simulated recording played "live" to
//! `planecal run` — its LiDAR packets sent over UDP loopback at the recorded pace to the LiDAR
//! process's socket, its frames copied into the frame directory of the camera process
//! (`[camera] source = "frames"`) at their recorded times, both shifted onto the host clock of now
//! by one common offset (so the two streams keep the recording's relative timing, as two real
//! sensors on one host clock would).
#![allow(
    dead_code,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use nalgebra::Isometry3;
use ouster::capture::{CaptureReader, OwnedDatagram};
use planecal::board::Board;
use planecal::sim::recording::{Settings, simulate};
use std::net::{Ipv4Addr, SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

pub const EXE: &str = env!("CARGO_BIN_EXE_planecal");
const META_32: &str = include_str!("../../config/ouster/os1-32_v2.1.1_1024x10.json");
/// Host time of the first sample after the play starts: the run's processes are up by then.
pub const LEAD_IN: Duration = Duration::from_millis(2500);

pub fn board() -> Board {
    Board::from_toml_str(
        include_str!("../../config/boards/a3_9x6_40mm.toml"),
        "a3_9x6_40mm.toml",
    )
    .unwrap()
}

/// The recording settings of the daemon tests (replay_daemon.rs uses the same).
pub fn settings(seed: u64, holds: usize) -> Settings {
    Settings {
        seed,
        holds,
        fps: 10.0,
        size: [640, 400],
        person: false,
        clutter: false,
        lidar_window_s: Some(0.3),
        range_sigma_m: 0.01,
        image_noise: 2.0,
        ..Settings::default()
    }
}

/// One live-paced pipeline at a time per test binary: side by side on a shared 2-core machine they
/// would compete for the CPU the detector needs in time, and a live detector drops what it cannot
/// take.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// A simulated recording and its true extrinsic.
pub struct Sim {
    pub dir: tempfile::TempDir,
    pub rec: PathBuf,
    pub truth: Isometry3<f64>,
    /// Each hold's [start, end) in recording host time, ns.
    pub holds: Vec<(u64, u64)>,
}

pub fn simulate_recording(seed: u64, holds: usize) -> Sim {
    simulate_recording_with(seed, holds, |_| {})
}

/// [`simulate_recording`] with its settings changed by `edit` (a decoy, say).
#[allow(dead_code)]
pub fn simulate_recording_with(seed: u64, holds: usize, edit: impl FnOnce(&mut Settings)) -> Sim {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let mut settings = settings(seed, holds);
    edit(&mut settings);
    let sim = simulate(&settings, META_32, "os1-32", &board(), &rec).unwrap();
    if let Some(keep) = std::env::var_os("PLANECAL_TEST_KEEP") {
        // Debugging: a copy of the recording to run by hand.
        let to = std::path::Path::new(&keep).join(format!("rec{seed}_{holds}"));
        let _ = std::process::Command::new("cp")
            .arg("-r")
            .arg(&rec)
            .arg(&to)
            .status();
        eprintln!("recording kept at {}", to.display());
    }
    let holds = sim.truth["holds"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| {
            (
                h["start_ns"].as_u64().unwrap(),
                h["end_ns"].as_u64().unwrap(),
            )
        })
        .collect();
    Sim {
        dir,
        rec,
        truth: sim.camera_from_lidar,
        holds,
    }
}

pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// One `planecal run` setup: its configuration, state and frame directories, iceoryx2 root.
pub struct Setup {
    pub dir: tempfile::TempDir,
    /// iceoryx2 root: not under /tmp (the config refuses it), and short (socket path limit).
    pub root: tempfile::TempDir,
    pub instance: String,
    pub config: PathBuf,
    pub state: PathBuf,
    pub frames: PathBuf,
    pub port: u16,
}

impl Drop for Setup {
    fn drop(&mut self) {
        let prefix = format!("planecal_{}_", self.instance);
        if let Ok(dir) = std::fs::read_dir("/dev/shm") {
            for e in dir.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

fn free_udp_port() -> u16 {
    UdpSocket::bind((Ipv4Addr::LOCALHOST, 0))
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A configuration for the recording `rec` (its intrinsics, metadata and board), with the camera
/// reading frames from a new directory and the LiDAR listening on a free loopback port.
pub fn setup(rec: &Path, tag: &str, boot_timeout_s: f64) -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let root = tempfile::Builder::new()
        .prefix("pcr")
        .tempdir_in("/dev/shm")
        .unwrap();
    let instance = format!("t{}{tag}", std::process::id());
    let state = dir.path().join("state");
    let frames = dir.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let port = free_udp_port();
    let config = dir.path().join("planecal.toml");
    let text = format!(
        r#"[ipc]
instance = "{instance}"
root_dir = "{root}"

[state]
dir = "{state}"

[camera]
source = "frames"
frames_dir = "{frames}"
intrinsics = "{rec}/camera.yaml"

[lidar]
metadata = "{rec}/lidar.json"
bind_address = "127.0.0.1"
udp_port = {port}
recv_buffer_bytes = 8388608

[board]
file = "{rec}/board.toml"

[boot_check]
timeout_s = {boot_timeout_s}
min_observations = 3
drift_significance_level = 0.01
"#,
        root = root.path().display(),
        state = state.display(),
        frames = frames.display(),
        rec = rec.display(),
    );
    std::fs::write(&config, text).unwrap();
    Setup {
        dir,
        root,
        instance,
        config,
        state,
        frames,
        port,
    }
}

/// Starts `planecal run` on the setup.
pub fn spawn_run(s: &Setup, boot_check: bool) -> Child {
    let log = std::env::var("PLANECAL_TEST_LOG").unwrap_or_else(|_| "warn".into());
    spawn_run_logged(s, boot_check, &log)
}

/// [`spawn_run`] with the processes' log filter (`PLANECAL_LOG`) given.
pub fn spawn_run_logged(s: &Setup, boot_check: bool, log: &str) -> Child {
    let mut c = Command::new(EXE);
    c.arg("run").arg("--config").arg(&s.config);
    if boot_check {
        c.arg("--boot-check");
    }
    c.env("PLANECAL_LOG", log)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

enum Event {
    Packet(OwnedDatagram),
    Frame(u64, PathBuf),
}

/// Plays `rec` live into `s`: LiDAR packets over UDP, frames into the frame directory (unless
/// `frames` is false), at the recorded pace, shifted so the first sample is due `LEAD_IN` from now.
/// Returns the host-time offset added to the recording's times.
pub fn play(rec: &Path, s: &Setup, frames: bool) -> u64 {
    play_limited(rec, s, frames, None)
}

/// [`play`], stopping after `limit` of recording time when given.
pub fn play_limited(rec: &Path, s: &Setup, frames: bool, limit: Option<Duration>) -> u64 {
    play_notify(rec, s, frames, limit, |_| {})
}

/// [`play_limited`], telling `on_offset` the host-time offset before the first sample is sent
/// (a thread that acts at given recording times needs it).
pub fn play_notify(
    rec: &Path,
    s: &Setup,
    frames: bool,
    limit: Option<Duration>,
    on_offset: impl FnOnce(u64),
) -> u64 {
    let mut events: Vec<(u64, Event)> = Vec::new();
    let mut reader = CaptureReader::open(rec.join("lidar.pcap")).unwrap();
    while let Some(d) = reader.next().unwrap() {
        let d = d.to_owned_datagram();
        events.push((d.host_time_ns, Event::Packet(d)));
    }
    if frames {
        let listing = camera::replay::list_frames(&rec.join("camera")).unwrap();
        for f in listing.frames {
            events.push((f.t_ns, Event::Frame(f.t_ns, f.path)));
        }
    }
    events.sort_by_key(|(t, _)| *t);
    let first = events.first().map(|(t, _)| *t).unwrap();
    let offset = now_ns() + LEAD_IN.as_nanos() as u64 - first;
    on_offset(offset);
    let socket = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
    let to = SocketAddr::from((Ipv4Addr::LOCALHOST, s.port));
    for (t, e) in events {
        if limit.is_some_and(|l| t - first > l.as_nanos() as u64) {
            break;
        }
        let due = t + offset;
        let now = now_ns();
        if due > now {
            std::thread::sleep(Duration::from_nanos(due - now));
        }
        match e {
            Event::Packet(d) => {
                socket.send_to(&d.payload, to).unwrap();
            }
            Event::Frame(t, path) => {
                let ext = path.extension().unwrap().to_string_lossy().into_owned();
                let tmp = s.frames.join(format!(".incoming.{ext}"));
                std::fs::copy(&path, &tmp).unwrap();
                std::fs::rename(&tmp, s.frames.join(format!("{}.{ext}", t + offset))).unwrap();
            }
        }
    }
    offset
}

/// Waits until `path` exists or `timeout` passes.
pub fn wait_for_file(path: &Path, timeout: Duration) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if path.exists() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    path.exists()
}

/// SIGTERM to a child.
pub fn terminate(child: &Child) {
    // SAFETY: kill has no memory preconditions; the pid is our own unreaped child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
}

/// Waits for a child to exit (killing it after `timeout`) and returns its status and output.
pub fn finish(mut child: Child, timeout: Duration) -> (Option<i32>, String, String) {
    let start = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            break child.wait().unwrap();
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let out = child.wait_with_output().unwrap();
    (
        status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// |δ_i| ≤ k·σ_i on each of the six axes, δ = log(T_est · T_truth⁻¹).
pub fn within_sigmas(
    est: &Isometry3<f64>,
    cov: &nalgebra::Matrix6<f64>,
    truth: &Isometry3<f64>,
    k: f64,
) -> Result<(), String> {
    let d = planecal::geometry::left_delta(truth, est);
    for i in 0..6 {
        let s = cov[(i, i)].sqrt();
        if d[i].is_nan() || d[i].abs() > k * s {
            return Err(format!(
                "axis {i}: error {:.3e} > {k}σ = {:.3e} (δ {d:?})",
                d[i],
                k * s
            ));
        }
    }
    Ok(())
}
