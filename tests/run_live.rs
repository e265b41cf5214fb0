//! `planecal run` on "live" sensors: a simulated recording (640×400 camera, 32-beam LiDAR) played
//! at its recorded pace — its packets over UDP loopback to the LiDAR process, its frames into the
//! camera process's frame directory — and the extrinsic the run writes is compared with the
//! simulator's truth (within 3σ of its own covariance on every axis). Also: a killed role is
//! restarted and the run still solves; bad configurations are refused before anything starts,
//! naming the file and the field.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod run_support;

use planecal::output::extrinsic::read_extrinsic;
use run_support::*;
use std::time::Duration;

/// A recording whose poses reach the σ targets (`calibrate` solves it).
const SEED: u64 = 5;
const HOLDS: usize = 8;

/// How long a run may take after the last sample to write its result (reached only when broken).
const RESULT_DEADLINE: Duration = Duration::from_secs(30);

#[test]
fn live_run_solves_and_matches_the_truth() {
    let sim = simulate_recording(SEED, HOLDS);
    let _one = serial();
    let s = setup(&sim.rec, "live", 60.0);
    let child = spawn_run(&s, false);
    play(&sim.rec, &s, true);
    let path = s.state.join("extrinsic.json");
    let written = wait_for_file(&path, RESULT_DEADLINE);
    terminate(&child);
    let (code, stdout, stderr) = finish(child, Duration::from_secs(20));
    assert!(written, "no result; stdout:\n{stdout}\nstderr:\n{stderr}");
    assert_eq!(code, Some(0), "stdout:\n{stdout}\nstderr:\n{stderr}");
    let ex = read_extrinsic(&path).unwrap();
    assert_eq!(
        ex.provenance.mode,
        planecal::output::extrinsic::Mode::Live,
        "{ex:?}"
    );
    within_sigmas(
        &ex.camera_from_lidar().unwrap(),
        &ex.covariance_matrix(),
        &sim.truth,
        3.0,
    )
    .unwrap_or_else(|e| panic!("{e}\nstdout:\n{stdout}\nstderr:\n{stderr}"));
    // Every accepted observation is in the session's log.
    assert!(s.state.join("observations.log").exists());

    // A restarted solver restores that log, meets the stop rule again at once and finds the
    // stored result to be this very one: it writes nothing, so history/ gets no duplicate and
    // extrinsic.json stays byte for byte.
    let history = || {
        std::fs::read_dir(s.state.join("history"))
            .map(|d| d.count())
            .unwrap_or(0)
    };
    let (bytes, entries) = (std::fs::read(&path).unwrap(), history());
    let (message, stderr) = restart_solver(&s);
    assert!(
        message.contains(planecal::daemon::live::ALREADY_WRITTEN),
        "stdout: {message}\nstderr:\n{stderr}"
    );
    assert_eq!(history(), entries, "a duplicate went to history/");
    assert_eq!(
        std::fs::read(&path).unwrap(),
        bytes,
        "extrinsic.json rewritten"
    );
}

/// `planecal solver --config` on the state of a finished session, as the supervisor restarts it:
/// runs until its log line says the restored result was decided, then SIGTERM. Returns its stdout
/// (the report line) and stderr.
fn restart_solver(s: &Setup) -> (String, String) {
    use std::io::BufRead as _;
    let mut child = std::process::Command::new(EXE)
        .args(["solver", "--config"])
        .arg(&s.config)
        .env("PLANECAL_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if line.contains("not written again") || line.contains("previous result kept") {
                let _ = tx.send(());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    let decided = rx.recv_timeout(RESULT_DEADLINE).is_ok();
    terminate(&child);
    let (code, stdout, _) = finish(child, Duration::from_secs(20));
    let stderr = reader.join().unwrap();
    assert!(decided, "the restarted solver decided nothing:\n{stderr}");
    assert_eq!(code, Some(0), "{stderr}");
    (stdout, stderr)
}

/// kill -9 of the detector in the middle of a hold and, later, of the solver during a live
/// session: the supervisor restarts each (new pids), the solver restores its log, and the session
/// still writes a result within 3σ of the truth. The holds missing from the log are printed (on
/// this recording `calibrate` itself misses holds 1, 2, 8 and 12: the camera detector finds no
/// board there); `tests/run_live_kills.rs` checks against `calibrate` that a kill loses nothing.
#[test]
fn killed_roles_are_restarted_and_the_run_still_solves() {
    let sim = simulate_recording(KILL_SEED, KILL_HOLDS);
    let _one = serial();
    let s = setup(&sim.rec, "kill", 60.0);
    let child = spawn_run(&s, false);
    let (hold_start, hold_end) = sim.holds[KILL_HOLD];
    let (tx, rx) = std::sync::mpsc::channel::<u64>();
    let killer = {
        let run_pid = child.id();
        let solver_at_ns = sim.holds[KILL_HOLD + 4].0;
        std::thread::spawn(move || {
            let offset = rx.recv().unwrap();
            let mut killed = Vec::new();
            let detector_at_ns = hold_start + KILL_INTO_HOLD.as_nanos() as u64;
            for (at, role) in [(detector_at_ns, "detector"), (solver_at_ns, "solver")] {
                let due = at + offset;
                let now = now_ns();
                if due > now {
                    std::thread::sleep(Duration::from_nanos(due - now));
                }
                let fake = FakeChild(run_pid);
                killed.push((role, fake.kill(role), now_ns()));
            }
            killed
        })
    };
    let offset = play_notify(&sim.rec, &s, true, None, |o| tx.send(o).unwrap());
    let killed = killer.join().unwrap();
    let path = s.state.join("extrinsic.json");
    let written = wait_for_file(&path, RESULT_DEADLINE);
    let now = FakeChild(child.id()).roles();
    terminate(&child);
    let (code, stdout, stderr) = finish(child, Duration::from_secs(20));
    assert!(written, "no result; stdout:\n{stdout}\nstderr:\n{stderr}");
    assert_eq!(code, Some(0), "stdout:\n{stdout}\nstderr:\n{stderr}");
    for (role, old, _) in &killed {
        let new = now.iter().find(|(r, _)| r == role).map(|(_, p)| *p);
        assert!(
            new.is_some_and(|p| p != *old),
            "{role} (pid {old}) not restarted: {now:?}\nstderr:\n{stderr}"
        );
    }
    // The hold the detector was killed in (kill at host time t) is in the log all the same,
    // from frames after the kill.
    let killed_at = killed[0].2 - offset;
    assert!(
        killed_at >= hold_start && killed_at < hold_end,
        "the detector was not killed inside hold {KILL_HOLD}: {killed_at} vs [{hold_start}, {hold_end})"
    );
    let log_path = s.state.join("observations.log");
    let log = planecal::output::obslog::ObsLog::scan(&std::fs::read(&log_path).unwrap(), &log_path)
        .unwrap();
    let times: Vec<u64> = log
        .records
        .iter()
        .map(|r| match r {
            planecal::output::obslog::Record::Accepted(o) => o.host_time_ns,
            planecal::output::obslog::Record::Quarantined { observation, .. } => {
                observation.host_time_ns
            }
        } - offset)
        .collect();
    let in_log = |(a, b): (u64, u64)| times.iter().any(|t| *t >= a && *t < b);
    let lost: Vec<usize> = (0..sim.holds.len())
        .filter(|k| !in_log(sim.holds[*k]))
        .collect();
    let first_after = (KILL_HOLD..sim.holds.len()).find(|k| in_log(sim.holds[*k]));
    eprintln!(
        "detector killed {:.2} s into hold {KILL_HOLD} ({:.2} s long); holds not in the log: {lost:?}; first hold in the log from the kill on: {first_after:?}",
        (killed_at - hold_start) as f64 * 1e-9,
        (hold_end - hold_start) as f64 * 1e-9
    );
    let ex = read_extrinsic(&path).unwrap();
    within_sigmas(
        &ex.camera_from_lidar().unwrap(),
        &ex.covariance_matrix(),
        &sim.truth,
        3.0,
    )
    .unwrap_or_else(|e| panic!("{e}\nstdout:\n{stdout}\nstderr:\n{stderr}"));
}

/// The hold the detector is killed in, and how far into it. The restarted detector is subscribed
/// about 0.1 s after the kill and has its first frame 0.15 s after it (`run_live_kills.rs` prints
/// the timeline); last session's "the killed hold and the next two are lost" were holds 1 and 2,
/// which `calibrate` does not observe on this recording either.
const KILL_HOLD: usize = 2;
const KILL_INTO_HOLD: Duration = Duration::from_millis(100);

/// A recording with more holds than the targets need (`calibrate` solves it), for the kill test.
const KILL_SEED: u64 = 1;
const KILL_HOLDS: usize = 14;

/// The supervisor by pid (the killer thread cannot share the `Child`).
struct FakeChild(u32);

impl FakeChild {
    fn roles(&self) -> Vec<(String, i32)> {
        let pid = self.0;
        let list =
            std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children")).unwrap_or_default();
        list.split_whitespace()
            .filter_map(|p| {
                let p: i32 = p.parse().ok()?;
                let cmd = std::fs::read(format!("/proc/{p}/cmdline")).ok()?;
                let role = cmd.split(|b| *b == 0).nth(1)?;
                Some((String::from_utf8_lossy(role).into_owned(), p))
            })
            .collect()
    }

    fn kill(&self, role: &str) -> i32 {
        let (_, pid) = self
            .roles()
            .into_iter()
            .find(|(r, _)| r == role)
            .unwrap_or_else(|| panic!("no {role} child"));
        // SAFETY: kill has no memory preconditions; pid is a child of our child.
        unsafe { libc::kill(pid, libc::SIGKILL) };
        pid
    }
}

/// A configuration that cannot run is refused before any process starts, in one line naming the
/// file and the field (or the input file), exit 1, and nothing is written to the state directory.
#[test]
fn bad_configurations_are_refused_naming_the_file_and_field() {
    let sim = simulate_recording(3, 1);
    let s = setup(&sim.rec, "bad", 5.0);
    let text = std::fs::read_to_string(&s.config).unwrap();
    let frames = s.frames.display().to_string();
    let cases = [
        (
            text.replace(&frames, "/nonexistent/frames"),
            vec!["camera.frames_dir", "/nonexistent/frames"],
        ),
        (
            text.replace(
                "source = \"frames\"",
                "source = \"v4l2\"\ndevice = \"/dev/video-absent\"",
            ),
            vec!["camera.device", "/dev/video-absent"],
        ),
        (
            text.replace("/lidar.json", "/missing.json"),
            vec!["missing.json"],
        ),
        (
            text.replace("source = \"frames\"", "source = \"usb\""),
            vec!["camera.source"],
        ),
    ];
    for (i, (bad, want)) in cases.iter().enumerate() {
        let path = s.dir.path().join(format!("bad{i}.toml"));
        std::fs::write(&path, bad).unwrap();
        let out = std::process::Command::new(EXE)
            .arg("run")
            .arg("--config")
            .arg(&path)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "case {i}: {err}");
        assert!(
            err.contains(&path.display().to_string()) || want.iter().any(|w| w.ends_with(".json")),
            "case {i}: {err}"
        );
        for w in want {
            assert!(err.contains(w), "case {i}: {err} lacks {w}");
        }
        assert_eq!(err.trim().lines().count(), 1, "case {i}: one line: {err}");
        assert!(!s.state.join("extrinsic.json").exists());
    }
}

/// Each role started as its systemd unit starts it (`--config`, `$NOTIFY_SOCKET`,
/// `$WATCHDOG_USEC`) sends `READY=1` once it serves, `WATCHDOG=1` from its main loop at half the
/// watchdog period even with no data flowing, and `STOPPING=1` on SIGTERM, then exits 0.
#[test]
fn roles_notify_ready_watchdog_and_stopping() {
    use std::os::unix::net::UnixDatagram;
    let sim = simulate_recording(3, 1);
    let s = setup(&sim.rec, "ntf", 5.0);
    let mut procs = Vec::new();
    for role in ["solver", "detector", "lidar", "camera"] {
        let sock_path = s.dir.path().join(format!("{role}.notify"));
        let sock = UnixDatagram::bind(&sock_path).unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
        let child = std::process::Command::new(EXE)
            .arg(role)
            .arg("--config")
            .arg(&s.config)
            .env("NOTIFY_SOCKET", &sock_path)
            .env("WATCHDOG_USEC", "400000")
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        procs.push((role, child, sock));
    }
    let recv_until = |sock: &UnixDatagram, what: &str, deadline: Duration| -> Vec<String> {
        let start = std::time::Instant::now();
        let mut got = Vec::new();
        let mut buf = [0u8; 512];
        while start.elapsed() < deadline {
            if let Ok(n) = sock.recv(&mut buf) {
                let m = String::from_utf8_lossy(&buf[..n]).into_owned();
                let done = m.contains(what);
                got.push(m);
                if done {
                    break;
                }
            }
        }
        got
    };
    for (role, _, sock) in &procs {
        let got = recv_until(sock, "READY=1", Duration::from_secs(20));
        assert!(
            got.iter().any(|m| m.starts_with("READY=1")),
            "{role}: {got:?}"
        );
        // Two pings at 0.2 s within a second, without any sensor data.
        let got = recv_until(sock, "\u{0}", Duration::from_secs(1));
        let pings = got.iter().filter(|m| *m == "WATCHDOG=1").count();
        assert!(pings >= 2, "{role}: {got:?}");
    }
    for (_, child, _) in &procs {
        terminate(child);
    }
    for (role, child, sock) in procs {
        let got = recv_until(&sock, "STOPPING=1", Duration::from_secs(10));
        assert!(got.iter().any(|m| m == "STOPPING=1"), "{role}: {got:?}");
        let (code, _, err) = finish(child, Duration::from_secs(10));
        assert_eq!(code, Some(0), "{role}: {err}");
    }
}
