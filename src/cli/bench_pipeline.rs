//! `planecal bench pipeline [--seconds N] [--keep DIR] [--recording DIR]`: the four processes on
//! a 1280×800 @ 30 fps camera + 128×1024 @ 10 Hz LiDAR recording replayed at the recorded pace
//! (`planecal replay --realtime`), as on a vehicle.
//!
//! Printed, each against its target and as a ratio measured in the same run:
//! - CPU per process (camera, lidar, detector, solver, supervisor) in % of one core over the
//!   streaming window (the first sample due → the last), from `/proc/<pid>/stat` utime+stime at
//!   its start and end, and the total against the 25 % target; the solver's final solve after the
//!   stream is shown apart (a one-off, not a load);
//! - end-to-end latency per frame, scan and observation (the sample due → the detector done with
//!   it, [`crate::daemon::bench`]) as median / p95 / max, against the frame period;
//! - the IPC hop of a 6 MB frame (publish → receive in another node, through the real iceoryx2
//!   service) against a memcpy of 6 MB, and against the 0.2 ms target;
//! - the PNG decode the bench recording avoids by storing its frames as PGM (a live V4L2 driver
//!   converts YUYV/GREY rows and decodes nothing), as % of one core at the recording's frame rate.
//!
//! The simulated recording takes minutes to render on a small machine; `--keep DIR` keeps it, and
//! a later run with the same `--keep DIR` (and `--seconds`) replays it again at once.

// The report on stdout is this subcommand's output.
#![allow(clippy::print_stdout)]

use crate::board::Board;
use crate::daemon::bench::{
    DETECTOR_STATS_ENV, LatencyRecord, Spread, StatKind, bench_settings, children_of,
    clock_ticks_per_s, cpu_ticks, frames_to_pgm, pace_origin, read_latency_log,
};
use crate::ipc::{Delivery, IpcConfig, bench_hop};
use anyhow::{Context, bail};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The shipped 128-beam metadata the bench LiDAR uses.
const META_128: &str = include_str!("../../config/ouster/os1-128_v2.4.0_1024x10.json");

/// Target: all processes together, % of one core.
const TARGET_TOTAL_CPU_PERCENT: f64 = 25.0;
/// Target: the IPC hop of a 6 MB frame, ms.
const TARGET_HOP_MS: f64 = 0.2;
/// 3072 × 2048 × 1 byte: the 6 MB frame of the hop target.
const HOP_FRAME_BYTES: usize = 3072 * 2048;
/// How often the processes' CPU time is sampled (the last sample of a process is its total).
const SAMPLE_INTERVAL: Duration = Duration::from_millis(100);
/// How long the replay may take beyond the recording before the bench gives up.
const REPLAY_SLACK: Duration = Duration::from_secs(120);
/// Frames of a given recording decoded to measure what its PNG/JPEG decoding costs.
const DECODE_SAMPLE_FRAMES: usize = 30;
/// Seed of the bench scene.
const BENCH_SEED: u64 = 7;

/// Arguments of `planecal bench pipeline`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Length of the simulated recording, s (holds of 1.2–2 s with 1 s moves between them).
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    /// Keep the work directory (recording, result, logs, latency records) here; a recording
    /// already there from an earlier run is replayed again instead of simulated.
    #[arg(long)]
    pub keep: Option<PathBuf>,
    /// Replay this recording instead of simulating one (its frames are used as they are; the
    /// decode cost of PNG/JPEG frames is then part of the camera driver's CPU).
    #[arg(long)]
    pub recording: Option<PathBuf>,
    /// Frames of the IPC hop measurement.
    #[arg(long, default_value_t = 300)]
    pub hop_frames: usize,
}

/// CPU ticks of one process at the window's start and end, and the last seen.
#[derive(Debug, Default, Clone, Copy)]
struct Ticks {
    start: Option<u64>,
    end: Option<u64>,
    last: u64,
}

/// Runs the benchmark.
pub fn run(args: &Args) -> anyhow::Result<()> {
    if !(args.seconds.is_finite() && args.seconds >= 5.0) {
        bail!("--seconds {}: expected at least 5 s", args.seconds);
    }
    let work = match &args.keep {
        Some(d) => {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            WorkDir {
                path: std::path::absolute(d).unwrap_or_else(|_| d.clone()),
                remove: false,
            }
        }
        None => WorkDir::create()?,
    };
    let (rec, decode) = prepare_recording(args, work.path())?;
    let frames = ::camera::replay::list_frames(&rec.join("camera"))
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("listing {}", rec.join("camera").display()))?
        .frames;
    let (Some(first), Some(last)) = (frames.first(), frames.last()) else {
        bail!("{}: no frames", rec.join("camera").display());
    };
    let fps = (frames.len().saturating_sub(1)) as f64
        / ((last.t_ns.saturating_sub(first.t_ns)) as f64 * 1e-9).max(1e-9);
    let last_frame_ns = last.t_ns;

    // The replay, paced, as its own process tree (the supervisor and its four children).
    let out = work.path().join("out");
    let _ = std::fs::remove_dir_all(&out);
    let stats_path = work.path().join("detector_latency.csv");
    let _ = std::fs::remove_file(&stats_path);
    let instance = format!("bench{}", std::process::id());
    let log_path = work.path().join("replay.log");
    let log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let exe = std::env::current_exe().context("locating this executable")?;
    let started = Instant::now();
    let mut child = Command::new(&exe)
        .arg("replay")
        .arg(&rec)
        .arg("--out")
        .arg(&out)
        .arg("--realtime")
        .arg("--instance")
        .arg(&instance)
        .arg("--ipc-root")
        .arg(work.path().join("ipc"))
        .env(DETECTOR_STATS_ENV, &stats_path)
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting {} replay", exe.display()))?;
    let supervisor = i32::try_from(child.id()).context("process id")?;
    let mut ticks: BTreeMap<(String, i32), Ticks> = BTreeMap::new();
    let mut origin: Option<(u64, u64)> = None;
    let mut window: Option<(u64, u64)> = None;
    let status = loop {
        if let Some(s) = child.try_wait().context("waiting for the replay")? {
            break s;
        }
        let mut procs: Vec<(String, i32)> = children_of(supervisor)
            .into_iter()
            .map(|c| {
                if origin.is_none() && c.role == "camera" {
                    origin = pace_origin(&c.args);
                }
                (c.role, c.pid)
            })
            .collect();
        procs.push(("supervisor".into(), supervisor));
        if window.is_none()
            && let Some((rec0, wall0)) = origin
        {
            window = Some((
                wall0,
                wall0.saturating_add(last_frame_ns.saturating_sub(rec0)),
            ));
        }
        let now = crate::daemon::now_ns();
        for p in procs {
            let Some(t) = cpu_ticks(p.1) else { continue };
            let e = ticks.entry(p).or_default();
            e.last = t;
            if let Some((w0, w1)) = window {
                if now >= w0 && e.start.is_none() {
                    e.start = Some(t);
                }
                if now >= w1 && e.end.is_none() {
                    e.end = Some(t);
                }
            }
        }
        // Sleep to the next sample, or exactly to a window edge when one comes first.
        let mut nap = SAMPLE_INTERVAL;
        if let Some((w0, w1)) = window {
            for edge in [w0, w1] {
                if edge > now {
                    nap = nap.min(Duration::from_nanos(edge - now));
                }
            }
        }
        if started.elapsed()
            > Duration::from_nanos(last_frame_ns.saturating_sub(first.t_ns)) + REPLAY_SLACK
        {
            let _ = child.kill();
            bail!("the replay did not finish; see {}", log_path.display());
        }
        std::thread::sleep(nap);
    };
    let replay_wall = started.elapsed();
    let Some((w0, w1)) = window else {
        bail!(
            "the replay ended before its drivers started (exit {status}); see {}",
            log_path.display()
        );
    };
    let (rec0, _) = origin.unwrap_or((first.t_ns, w0));
    let window_s = (w1.saturating_sub(w0)) as f64 * 1e-9;

    // The hop, after the replay so that neither disturbs the other.
    let hop_config = IpcConfig::new(&format!("{instance}hop"))
        .with_root(work.path().join("ipc"))
        .with_delivery(Delivery::Live);
    let hop = bench_hop(&hop_config, HOP_FRAME_BYTES, args.hop_frames.max(10))
        .context("measuring the IPC hop")?;
    remove_shm_of(&instance);
    remove_shm_of(&format!("{instance}hop"));

    let records = match read_latency_log(&stats_path) {
        Ok(r) => r,
        Err(e) => {
            println!("no latency records: {e}");
            Vec::new()
        }
    };

    // ---- the report ----
    let tck = clock_ticks_per_s() as f64;
    let frame_period_ms = 1e3 / fps.max(1e-9);
    println!(
        "planecal bench pipeline: {} ({} frames, {:.1} fps, {:.1} s), replayed at the recorded pace",
        rec.display(),
        frames.len(),
        fps,
        window_s
    );
    println!(
        "replay exit status {} after {:.1} s (see {})",
        status.code().map_or("signal".to_owned(), |c| c.to_string()),
        replay_wall.as_secs_f64(),
        log_path.display()
    );
    println!();
    println!("CPU over the streaming window ({window_s:.1} s), % of one core:");
    println!(
        "  {:<12} {:>7} {:>10} {:>12}",
        "process", "window", "lifetime s", "after window s"
    );
    let mut total = 0.0;
    let mut complete = true;
    for ((role, pid), t) in &ticks {
        let pct = match (t.start, t.end) {
            (Some(a), Some(b)) => {
                let p = (b.saturating_sub(a)) as f64 / tck / window_s.max(1e-9) * 100.0;
                total += p;
                format!("{p:7.1}")
            }
            _ => {
                complete = false;
                "      -".to_owned()
            }
        };
        let after = t.end.map_or(0, |e| t.last.saturating_sub(e));
        println!(
            "  {:<12} {pct} {:>10.2} {:>12.2}   (pid {pid})",
            role,
            t.last as f64 / tck,
            after as f64 / tck
        );
    }
    println!(
        "  {:<12} {:7.1}   target ≤ {TARGET_TOTAL_CPU_PERCENT:.0} %: ratio {:.2}{}",
        "total",
        total,
        total / TARGET_TOTAL_CPU_PERCENT,
        if complete {
            ""
        } else {
            " (a process was not seen over the whole window)"
        }
    );
    println!(
        "  (lifetime: CPU s over the process's life, incl. start-up and the final solve; a restarted process appears twice)"
    );
    if let Some(d) = decode {
        let pct = d.mean_decode.as_secs_f64() * fps * 100.0;
        let ms = d.mean_decode.as_secs_f64() * 1e3;
        if args.recording.is_some() {
            println!(
                "  the recording's frames are PNG/JPEG: decoding takes {ms:.2} ms per frame = {pct:.1} % of a core at {fps:.0} fps, included in the camera driver's CPU above (measured on {} frames; a V4L2 driver decodes nothing)",
                d.frames
            );
        } else {
            println!(
                "  frames stored as PGM: PNG decoding would add {ms:.2} ms per frame = {pct:.1} % of a core at {fps:.0} fps (measured on {} frames; a V4L2 driver decodes nothing)",
                d.frames
            );
        }
    }
    println!();
    println!(
        "end-to-end latency, the sample due → the detector done with it, ms (frame period {frame_period_ms:.1} ms):"
    );
    println!(
        "  {:<12} {:>6} {:>8} {:>8} {:>8} {:>11} {:>16} {:>10}",
        "", "count", "median", "p95", "max", "p95/period", "in detector p95", "busy %"
    );
    for kind in StatKind::ALL {
        let of_kind: Vec<&LatencyRecord> = records.iter().filter(|r| r.kind == kind).collect();
        let due = |r: &LatencyRecord| w0 as f64 + (r.reference_ns as f64 - rec0 as f64);
        let e2e = Spread::of(of_kind.iter().map(|r| (r.done_ns as f64 - due(r)) * 1e-6));
        let inside = Spread::of(
            of_kind
                .iter()
                .map(|r| (r.done_ns.saturating_sub(r.received_ns)) as f64 * 1e-6),
        );
        // Wall time the detector spent on this kind over the window: where its CPU goes (it
        // includes time the detector was preempted on a loaded machine).
        let busy_ms: f64 = of_kind
            .iter()
            .map(|r| (r.done_ns.saturating_sub(r.received_ns)) as f64 * 1e-6)
            .sum();
        let busy = busy_ms / (window_s.max(1e-9) * 1e3) * 100.0;
        match (e2e, inside) {
            (Some(s), Some(i)) => println!(
                "  {:<12} {:>6} {:>8.2} {:>8.2} {:>8.2} {:>11.2} {:>16.2} {:>10.1}",
                kind.name(),
                s.count,
                s.median,
                s.p95,
                s.max,
                s.p95 / frame_period_ms,
                i.p95,
                busy
            ),
            _ => println!("  {:<12} {:>6}", kind.name(), 0),
        }
    }
    println!(
        "  (observation: the input that completed the hold due → published to the solver; 'in detector': taken from the queue → done; busy: wall time in the detector / window)"
    );
    println!();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!(
        "IPC hop of a {:.1} MB frame, {}/{} received, ms: median {:.4}, p99 {:.4}, max {:.4}",
        hop.frame_bytes as f64 / 1e6,
        hop.received,
        hop.sent,
        ms(hop.hop.median),
        ms(hop.hop.p99),
        ms(hop.hop.max)
    );
    println!(
        "  memcpy of the same frame, ms: median {:.4}, p99 {:.4}; hop/memcpy {:.3}; target ≤ {TARGET_HOP_MS} ms: ratio {:.2}",
        ms(hop.memcpy.median),
        ms(hop.memcpy.p99),
        hop.ratio_to_memcpy(),
        ms(hop.hop.median) / TARGET_HOP_MS
    );
    if !work.remove {
        println!("work directory kept: {}", work.path().display());
    }
    Ok(())
}

/// The recording to replay and, for a simulated one, what its frames' PNG decode cost.
fn prepare_recording(
    args: &Args,
    work: &Path,
) -> anyhow::Result<(PathBuf, Option<crate::daemon::bench::DecodeCost>)> {
    if let Some(r) = &args.recording {
        let cost = crate::daemon::bench::decode_cost(&r.join("camera"), DECODE_SAMPLE_FRAMES)
            .context("measuring the frames' decode cost")?;
        let r = std::path::absolute(r).unwrap_or_else(|_| r.clone());
        return Ok((r, (cost.frames > 0).then_some(cost)));
    }
    let rec = work.join(format!("recording-{:.0}s", args.seconds));
    let cost_file = rec.join("pgm_decode_cost.txt");
    if rec.join("lidar.json").is_file()
        && let Ok(text) = std::fs::read_to_string(&cost_file)
        && let Some((n, ns)) = text.trim().split_once(' ')
        && let (Ok(frames), Ok(ns)) = (n.parse::<usize>(), ns.parse::<u64>())
    {
        println!(
            "replaying the recording kept from an earlier run: {}",
            rec.display()
        );
        return Ok((
            rec,
            Some(crate::daemon::bench::DecodeCost {
                frames,
                mean_decode: Duration::from_nanos(ns),
            }),
        ));
    }
    let _ = std::fs::remove_dir_all(&rec);
    let board = Board::from_toml_str(
        include_str!("../../config/boards/a3_9x6_40mm.toml"),
        "config/boards/a3_9x6_40mm.toml",
    )
    .context("reading the default board")?;
    let t0 = Instant::now();
    let settings = bench_settings(args.seconds, BENCH_SEED);
    let sim = crate::sim::recording::simulate(
        &settings,
        META_128,
        "config/ouster/os1-128_v2.4.0_1024x10.json",
        &board,
        &rec,
    )
    .with_context(|| format!("simulating into {}", rec.display()))?;
    let t1 = Instant::now();
    let cost = frames_to_pgm(&rec.join("camera")).context("storing the frames as PGM")?;
    // Written last: its presence marks a complete recording for the next run.
    std::fs::write(
        &cost_file,
        format!("{} {}\n", cost.frames, cost.mean_decode.as_nanos()),
    )
    .with_context(|| format!("writing {}", cost_file.display()))?;
    println!(
        "simulated {} holds, {} frames in {:.0} s, frames stored as PGM in {:.0} s: {}",
        settings.holds,
        sim.frames,
        (t1 - t0).as_secs_f64(),
        t1.elapsed().as_secs_f64(),
        rec.display()
    );
    Ok((rec, Some(cost)))
}

/// iceoryx2 leaves a small management segment per prefix in /dev/shm; the bench's instances are
/// never reused.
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

/// The work directory: a fresh one in the temp dir removed at the end, or `--keep`'s.
struct WorkDir {
    path: PathBuf,
    remove: bool,
}

impl WorkDir {
    fn create() -> anyhow::Result<Self> {
        let path = std::env::temp_dir().join(format!(
            "planecal-bench-{}-{}",
            std::process::id(),
            crate::daemon::now_ns()
        ));
        std::fs::create_dir(&path)
            .with_context(|| format!("creating the work directory {}", path.display()))?;
        Ok(Self { path, remove: true })
    }

    fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for WorkDir {
    fn drop(&mut self) {
        if self.remove
            && let Err(e) = std::fs::remove_dir_all(&self.path)
        {
            tracing::warn!(path = %self.path.display(), error = %e, "could not remove the work directory");
        }
    }
}
