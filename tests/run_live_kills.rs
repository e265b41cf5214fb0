//! kill -9 of each role of a live `planecal run` in the middle of a hold (the drivers stream in
//! real time and never wait for the detector: the simulated recording's packets over UDP loopback,
//! its frames into the camera's frame directory, as in `run_live.rs`): the holds of the
//! simulator's truth that reach the solver's observation log are those `calibrate` observes on the
//! same recording, except at most the hold a camera or LiDAR driver was killed in (the frames or
//! scans of it that went by while the driver was down, 0.5 s and more, are gone, live). A detector
//! kill loses nothing: the restarted detector resumes from its journal (`daemon::journal`) and
//! forms the hold in progress from its start, whatever the moment of the kill. A solver kill
//! loses nothing (the detector resends its recent observations, the restarted solver restores its
//! log). The hold after every kill is observed. Each role's restart timeline (kill seen, started,
//! IPC open, subscribed, first frame, first scan, first observation) is printed from the logs.
//!
//! The reference is `calibrate`, not every hold of the truth: on these recordings the camera
//! detector does not find some boards at all (seed 1's holds 1 and 2, say, offline as live).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod common;
mod run_support;

use planecal::output::obslog::{ObsLog, Record};
use run_support::*;
use std::time::Duration;

/// What one live session saw.
struct Session {
    /// Holds (indices into the truth's) with an observation in the log.
    observed: Vec<usize>,
    /// Recording-time moments of the kills sent: (role, t).
    killed: Vec<(&'static str, u64)>,
    /// Host time minus recording time, ns.
    offset: u64,
    stderr: String,
}

/// Plays `sim` live into `planecal run` (a solver that never concludes, so every observation is
/// logged) and kills each `(role, recording time)` of `kills`.
fn session(sim: &Sim, tag: &str, kills: Vec<(&'static str, u64)>) -> Session {
    let s = setup(&sim.rec, tag, 60.0);
    // Never solve: the log then holds every observation of the session.
    let mut text = std::fs::read_to_string(&s.config).unwrap();
    text.push_str("\n[solver]\nmin_observations = 1000\n");
    std::fs::write(&s.config, text).unwrap();
    let child = spawn_run_logged(&s, false, "info");
    let run_pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel::<u64>();
    let killer = std::thread::spawn(move || {
        let offset = rx.recv().unwrap();
        let mut killed = Vec::new();
        for (role, at) in kills {
            let due = at + offset;
            let now = now_ns();
            if due > now {
                std::thread::sleep(Duration::from_nanos(due - now));
            }
            if let Some(pid) = common::child_pid(run_pid, role) {
                // SAFETY: kill has no memory preconditions; pid is a child of our child.
                unsafe { libc::kill(pid, libc::SIGKILL) };
                killed.push((role, now_ns() - offset));
                eprintln!("killed {role} (pid {pid})");
            }
        }
        killed
    });
    let offset = play_notify(&sim.rec, &s, true, None, |o| tx.send(o).unwrap());
    let killed = killer.join().unwrap();
    // The last hold's observation comes after the idle flush.
    std::thread::sleep(planecal::daemon::live::IDLE_FLUSH + Duration::from_secs(2));
    terminate(&child);
    let (_, _, stderr) = finish(child, Duration::from_secs(20));
    let stderr = strip_ansi(&stderr);
    if let Some(dir) = std::env::var_os("PLANECAL_TEST_STDERR_DIR") {
        std::fs::write(
            std::path::Path::new(&dir).join(format!("{tag}.log")),
            &stderr,
        )
        .unwrap();
    }
    let log_path = s.state.join("observations.log");
    let bytes = std::fs::read(&log_path).unwrap_or_default();
    let log = ObsLog::scan(&bytes, &log_path).unwrap();
    let times: Vec<u64> = log
        .records
        .iter()
        .map(|r| match r {
            Record::Accepted(o) => o.host_time_ns,
            Record::Quarantined { observation, .. } => observation.host_time_ns,
        })
        .map(|t| t - offset)
        .collect();
    let quarantined: Vec<String> = log
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Quarantined { reason, .. } => Some(reason.clone()),
            Record::Accepted(_) => None,
        })
        .collect();
    eprintln!(
        "log: {} records, quarantined {quarantined:?}",
        log.records.len()
    );
    let observed = (0..sim.holds.len())
        .filter(|k| {
            let (a, b) = sim.holds[*k];
            times.iter().any(|t| *t >= a && *t < b)
        })
        .collect();
    Session {
        observed,
        killed,
        offset,
        stderr,
    }
}

/// `text` without its ANSI colour sequences (the log's fields are coloured).
fn strip_ansi(text: &str) -> String {
    let mut out = String::new();
    let mut esc = false;
    for c in text.chars() {
        match (esc, c) {
            (false, '\u{1b}') => esc = true,
            (true, 'm') => esc = false,
            (true, _) => {}
            (false, c) => out.push(c),
        }
    }
    out
}

/// The holds `calibrate` observes on the recording (one process, every frame and scan).
fn reference_holds(sim: &Sim) -> Vec<usize> {
    let report = planecal::pipeline::calibrate(&sim.rec, &Default::default()).unwrap();
    (0..sim.holds.len())
        .filter(|k| {
            let (a, b) = sim.holds[*k];
            report
                .observations
                .iter()
                .any(|o| o.host_time_ns >= a && o.host_time_ns < b)
        })
        .collect()
}

/// The hold of the truth that recording time `t` falls in.
fn hold_at(sim: &Sim, t: u64) -> Option<usize> {
    sim.holds.iter().position(|(a, b)| t >= *a && t < *b)
}

/// Seconds since the epoch of a log line's RFC 3339 timestamp (`2026-12-15T08:10:42.635664Z`).
fn log_time_s(line: &str) -> Option<f64> {
    let ts = line.split_whitespace().next()?;
    let (date, time) = ts.strip_suffix('Z')?.split_once('T')?;
    let mut d = date.split('-').map(|x| x.parse::<i64>().ok());
    let (y, m, day) = (d.next()??, d.next()??, d.next()??);
    let mut t = time.split(':');
    let (h, min, sec) = (
        t.next()?.parse::<f64>().ok()?,
        t.next()?.parse::<f64>().ok()?,
        t.next()?.parse::<f64>().ok()?,
    );
    // Days from the civil date (Howard Hinnant's algorithm).
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Some(days as f64 * 86_400.0 + h * 3600.0 + min * 60.0 + sec)
}

/// The restart timeline of `role` after its kill at host time `killed_s`: each lifecycle line's
/// delay after the kill, from the first of each kind that follows it.
fn timeline(stderr: &str, role: &str, killed_s: f64) -> String {
    let marks: Vec<(&str, String)> = vec![
        ("exit seen", format!("restarting it role=\"{role}\"")),
        ("started", format!("started role=\"{role}\"")),
        ("ipc open", format!("role=\"planecal-{role}\"")),
        ("subscribed", format!("{role} subscribed")),
        ("serving", format!("{role} live")),
        ("first frame", "first camera frame".into()),
        ("first scan", "first lidar scan".into()),
        (
            "first observation",
            "planecal::daemon::solver: observation".into(),
        ),
    ];
    let mut parts = Vec::new();
    for (name, needle) in marks {
        let t = stderr
            .lines()
            .filter(|l| l.contains(&needle))
            .filter_map(log_time_s)
            .find(|t| *t >= killed_s);
        if let Some(t) = t {
            parts.push(format!("{name} +{:.0} ms", (t - killed_s) * 1e3));
        }
    }
    parts.join(", ")
}

/// Kills at `(role, hold, seconds into the hold)`; checks the observed holds against `calibrate`'s
/// and prints what each kill cost and each restart's timeline.
fn kills_lose_at_most_their_hold(seed: u64, holds: usize, plan: &[(&'static str, usize, f64)]) {
    let sim = simulate_recording(seed, holds);
    let reference = reference_holds(&sim);
    let _one = serial();
    let kills = plan
        .iter()
        .map(|(role, k, into_s)| (*role, sim.holds[*k].0 + (into_s * 1e9) as u64))
        .collect();
    let r = session(&sim, &format!("k{seed}"), kills);
    assert_eq!(
        r.killed.len(),
        plan.len(),
        "not every kill was sent: {:?}\n{}",
        r.killed,
        r.stderr
    );
    let epoch_s = |t: u64| t as f64 * 1e-9;
    let mut may_lose = Vec::new();
    for ((role, at), (_, k, _)) in r.killed.iter().zip(plan) {
        let hold = hold_at(&sim, *at);
        assert_eq!(
            hold,
            Some(*k),
            "{role} was killed at {at}, outside hold {k} {:?}",
            sim.holds[*k]
        );
        // A detector or solver kill loses nothing (the detector's journal, the solver's log);
        // a driver's at most the hold it hit (what went by while it was down is gone).
        if *role == "camera" || *role == "lidar" {
            may_lose.push(*k);
        }
        let killed_host_s = epoch_s(*at + r.offset);
        eprintln!(
            "seed {seed}: {role} killed {:.2} s into hold {k}: {}",
            epoch_s(*at - sim.holds[*k].0),
            timeline(&r.stderr, role, killed_host_s)
        );
    }
    let lost: Vec<usize> = reference
        .iter()
        .copied()
        .filter(|k| !r.observed.contains(k))
        .collect();
    eprintln!(
        "seed {seed}: calibrate observes holds {reference:?}; live with kills {:?}; lost {lost:?}",
        r.observed
    );
    for k in &lost {
        assert!(
            may_lose.contains(k),
            "seed {seed}: hold {k} lost, though no driver was killed in it (kills {plan:?}; observed {:?} vs calibrate's {reference:?})\n{}",
            r.observed,
            r.stderr
        );
    }
    // Every role killed was restarted (a new process whose logs follow the kill).
    for (role, _, _) in plan {
        let starts = r
            .stderr
            .matches(&format!("started role=\"{role}\""))
            .count();
        assert!(starts >= 2, "{role} not restarted:\n{}", r.stderr);
    }
}

/// Seed 2, where `calibrate` observes all 8 holds: each role killed once, in consecutive holds,
/// the detector in the middle of the camera's window (the worst moment: half the hold's frames
/// gone) and again early in a later hold.
#[test]
fn each_role_killed_mid_hold_loses_at_most_that_hold() {
    kills_lose_at_most_their_hold(
        2,
        8,
        &[
            ("detector", 1, 0.9),
            ("solver", 2, 0.9),
            ("lidar", 3, 0.3),
            ("camera", 4, 0.4),
            ("detector", 5, 0.2),
        ],
    );
}

/// Seed 5 (`calibrate` misses hold 1): the detector killed at other moments of holds, the solver
/// right at a hold's end.
#[test]
fn detector_killed_at_other_moments_loses_at_most_that_hold() {
    kills_lose_at_most_their_hold(
        5,
        8,
        &[
            ("detector", 2, 0.5),
            ("solver", 3, 1.1),
            ("detector", 4, 1.1),
            ("detector", 6, 0.05),
        ],
    );
}
