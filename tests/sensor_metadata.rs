//! `[lidar] sensor_host`: the live processes and `planecal record` fetch the sensor's metadata
//! over HTTP from a local server (std `TcpListener`) serving a real sensor's metadata file from
//! `shared/data/ouster/metadata`.
//!
//! - `planecal lidar --config` with the sensor down at first and up later: the driver waits, then
//!   leaves the metadata byte for byte in the IPC root; `planecal solver --config` (no network of
//!   its own) takes that copy and keeps it in the state directory.
//! - a sensor that answers 404 (`planecal record`, `planecal run`) or garbage (`planecal lidar`):
//!   the command fails, naming the host and what failed, and creates nothing.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod common;

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const EXE: &str = env!("CARGO_BIN_EXE_planecal");

/// A firmware 2.5 sensor's metadata as `GET /api/v1/sensor/metadata` returns it (nested layout).
const META: &str = "ouster/metadata/2_5_0_os-992146000760-128.json";

/// Reached only when something is broken.
const DEADLINE: Duration = Duration::from_secs(30);

fn metadata() -> Vec<u8> {
    std::fs::read(common::shared_data().join(META)).unwrap()
}

fn read_request(s: &mut TcpStream) -> String {
    let mut buf = Vec::new();
    let mut b = [0u8; 1024];
    while !buf.windows(4).any(|w| w == b"\r\n\r\n") {
        let n = s.read(&mut b).unwrap_or(0);
        if n == 0 {
            break;
        }
        buf.extend_from_slice(&b[..n]);
    }
    String::from_utf8_lossy(&buf).into_owned()
}

/// Answers every connection with `reply` until `count` were served.
fn serve(
    listener: TcpListener,
    reply: Vec<u8>,
    count: usize,
) -> (JoinHandle<()>, Arc<Mutex<Vec<String>>>) {
    let seen = Arc::new(Mutex::new(Vec::new()));
    let log = Arc::clone(&seen);
    let h = std::thread::spawn(move || {
        for _ in 0..count {
            let Ok((mut s, _)) = listener.accept() else {
                return;
            };
            log.lock().unwrap().push(read_request(&mut s));
            let _ = s.write_all(&reply);
            let _ = s.shutdown(Shutdown::Write);
        }
    });
    (h, seen)
}

fn response(status: &str, body: &[u8]) -> Vec<u8> {
    let mut r = format!(
        "HTTP/1.1 {status}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    r.extend_from_slice(body);
    r
}

fn listener() -> (TcpListener, String) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let host = format!("127.0.0.1:{}", l.local_addr().unwrap().port());
    (l, host)
}

struct Setup {
    dir: tempfile::TempDir,
    root: tempfile::TempDir,
    instance: String,
    config: PathBuf,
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

impl Setup {
    fn state(&self) -> PathBuf {
        self.dir.path().join("state")
    }

    fn fetched(&self) -> PathBuf {
        self.root
            .path()
            .join(format!("planecal_{}_sensor_metadata.json", self.instance))
    }
}

/// A live configuration whose `[lidar]` names the sensor `host`.
fn setup(tag: &str, host: &str, fetch_timeout_s: f64) -> Setup {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let root = tempfile::Builder::new()
        .prefix("pcm")
        .tempdir_in("/dev/shm")
        .unwrap();
    let instance = format!("m{}{tag}", std::process::id());
    let frames = dir.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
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
intrinsics = "{repo}/config/camera.example.yaml"

[lidar]
sensor_host = "{host}"
metadata_fetch_timeout_s = {fetch_timeout_s}
bind_address = "127.0.0.1"
udp_port = {port}
recv_buffer_bytes = 8388608

[board]
file = "{repo}/config/boards/a3_9x6_40mm.toml"
"#,
        root = root.path().display(),
        state = dir.path().join("state").display(),
        frames = frames.display(),
        repo = repo.display(),
    );
    std::fs::write(&config, text).unwrap();
    Setup {
        dir,
        root,
        instance,
        config,
    }
}

fn spawn(role: &str, s: &Setup) -> Child {
    Command::new(EXE)
        .arg(role)
        .arg("--config")
        .arg(&s.config)
        .env("PLANECAL_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn wait_for(path: &Path, child: &mut Child) -> bool {
    let start = Instant::now();
    while start.elapsed() < DEADLINE {
        if path.exists() {
            return true;
        }
        if child.try_wait().unwrap().is_some() {
            return path.exists();
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    false
}

/// SIGTERM, then the exit status and output.
fn stop(child: Child) -> (Option<i32>, String) {
    // SAFETY: kill has no memory preconditions; the pid is our own unreaped child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = wait_output(child);
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn wait_output(mut child: Child) -> Output {
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > DEADLINE {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.wait_with_output().unwrap()
}

/// The sensor is down when the driver starts and up 1.5 s later: the driver retries, fetches,
/// and leaves the metadata byte for byte in the IPC root; the solver keeps it in its state
/// directory.
#[test]
fn the_lidar_driver_waits_for_the_sensor_and_shares_its_metadata() {
    let (l, host) = listener();
    let addr = l.local_addr().unwrap();
    drop(l);
    let s = setup("up", &host, 20.0);
    let body = metadata();
    let mut lidar = spawn("lidar", &s);
    std::thread::sleep(Duration::from_millis(1500));
    let (server, seen) = serve(
        TcpListener::bind(addr).unwrap(),
        response("200 OK", &body),
        1,
    );
    let fetched = wait_for(&s.fetched(), &mut lidar);
    server.join().unwrap();
    assert!(fetched, "no {}", s.fetched().display());
    assert_eq!(std::fs::read(s.fetched()).unwrap(), body);
    let req = seen.lock().unwrap()[0].clone();
    assert!(
        req.starts_with("GET /api/v1/sensor/metadata HTTP/1.1\r\n"),
        "{req}"
    );
    let mut solver = spawn("solver", &s);
    let kept = s.state().join("lidar.json");
    let copied = wait_for(&kept, &mut solver);
    let (solver_code, solver_err) = stop(solver);
    let (code, stderr) = stop(lidar);
    assert!(copied, "solver: {solver_err}");
    assert_eq!(std::fs::read(&kept).unwrap(), body);
    assert_eq!(solver_code, Some(0), "{solver_err}");
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains("retrying"), "{stderr}");
}

/// A firmware without the endpoint: `planecal record` fails before touching a device, naming the
/// host and the status, and leaves no recording; `planecal run` fails in its checks, before any
/// process starts.
#[test]
fn a_sensor_without_the_endpoint_is_refused_naming_it() {
    let (l, host) = listener();
    let (server, seen) = serve(l, response("404 Not Found", b"no such page"), 2);
    let s = setup("nf", &host, 20.0);
    let out_dir = s.dir.path().join("rec");
    let out = Command::new(EXE)
        .args(["record", "--duration", "1", "--out"])
        .arg(&out_dir)
        .arg("--config")
        .arg(&s.config)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&host) && stderr.contains("404") && stderr.contains("firmware"),
        "{stderr}"
    );
    assert!(
        !out_dir.exists() || std::fs::read_dir(&out_dir).unwrap().next().is_none(),
        "a recording was started"
    );
    let out = Command::new(EXE)
        .args(["run", "--config"])
        .arg(&s.config)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains(&host) && stderr.contains("404"), "{stderr}");
    server.join().unwrap();
    assert_eq!(
        seen.lock().unwrap().len(),
        2,
        "one request each, no retries"
    );
    assert!(!s.fetched().exists());
}

/// A sensor that answers something that is not metadata: the driver exits 1 naming the host and
/// what is wrong, and shares nothing.
#[test]
fn garbage_from_the_sensor_is_refused_naming_it() {
    let (l, host) = listener();
    let (server, _) = serve(l, response("200 OK", b"<html>router login</html>"), 1);
    let s = setup("gb", &host, 20.0);
    let out = wait_output(spawn("lidar", &s));
    server.join().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&host) && stderr.contains("not valid JSON"),
        "{stderr}"
    );
    assert!(!s.fetched().exists());
}
