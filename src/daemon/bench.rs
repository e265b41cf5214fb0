//! What `planecal bench pipeline` measures the four processes with: per-message latency records
//! written by the detector (when [`DETECTOR_STATS_ENV`] names a file), CPU time of a process from
//! `/proc/<pid>/stat`, the processes of a replay found through `/proc`, order statistics, and the
//! bench recording (its settings, and its frames stored as PGM).
//!
//! # Latency
//!
//! The detector records, for every frame and scan, the *reference* time of the sample on the
//! recording's clock (a frame's capture time; a scan's last packet's host time) and the host time it
//! finished with it (its stage result is queued for the hold tracker); for every observation the
//! reference time of the input whose processing completed it and the host time it was published.
//! In a paced replay the driver publishes a sample when its reference time is due
//! (`wall_t0 + reference − recording_t0`, [`super::Pace`]), so `done − due` is the end-to-end
//! latency from "the sensor's data was there" to "the detector is done with it", including the
//! driver's wake-up and copy, the IPC hop and the time the sample waited in the detector's queue.
//! (A scan is due when the first packet of the *next* scan arrives, as a live driver only then
//! knows the scan is complete: ~1.6 ms after its last packet at 1024×10 over the whole rotation.)
//!
//! Recording costs one clock read per message and a push into a vector; the file is written once,
//! when the detector is done. Nothing it records feeds back into the computation.

use crate::sim::recording::Settings;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Environment variable naming the file the detector writes its latency records to (CSV, see
/// [`LatencyLog`]). Unset: nothing is recorded.
pub const DETECTOR_STATS_ENV: &str = "PLANECAL_DETECTOR_STATS";

/// Header line of the latency file.
const STATS_HEADER: &str = "kind,reference_ns,received_ns,done_ns";

/// What a benchmark measurement can fail with.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A file could not be read or written.
    #[error("{}: {op}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error.
        error: std::io::Error,
    },
    /// A file's content was not what was expected.
    #[error("{}: line {line}: {detail}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line (0: the file as a whole).
        line: usize,
        /// What was expected.
        detail: String,
    },
    /// A frame of the recording could not be decoded.
    #[error("{}: {detail}", path.display())]
    Frame {
        /// The frame file.
        path: PathBuf,
        /// The decoder's message.
        detail: String,
    },
}

fn io_err<'a>(path: &'a Path, op: &'static str) -> impl FnOnce(std::io::Error) -> BenchError + 'a {
    move |error| BenchError::Io {
        path: path.to_path_buf(),
        op,
        error,
    }
}

/// What a latency record is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum StatKind {
    /// A camera frame (through the camera stage).
    Frame,
    /// A LiDAR scan (through the LiDAR stage).
    Scan,
    /// An observation (published to the solver).
    Observation,
}

impl StatKind {
    /// All kinds, in table order.
    pub const ALL: [StatKind; 3] = [StatKind::Frame, StatKind::Scan, StatKind::Observation];

    /// Its name in the file.
    pub fn name(self) -> &'static str {
        match self {
            StatKind::Frame => "frame",
            StatKind::Scan => "scan",
            StatKind::Observation => "observation",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }
}

/// One latency record of the detector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LatencyRecord {
    /// What it is about.
    pub kind: StatKind,
    /// The sample's time on the recording's clock, ns (see the module docs).
    pub reference_ns: u64,
    /// Host time the detector took it from its queue, ns since the unix epoch.
    pub received_ns: u64,
    /// Host time the detector was done with it, ns since the unix epoch.
    pub done_ns: u64,
}

/// The detector's latency records, kept in memory and written once at the end.
#[derive(Debug, Default)]
pub struct LatencyLog {
    path: Option<PathBuf>,
    records: Vec<LatencyRecord>,
}

impl LatencyLog {
    /// Records into the file named by [`DETECTOR_STATS_ENV`], or nothing when it is unset.
    pub fn from_env() -> Self {
        Self {
            path: std::env::var_os(DETECTOR_STATS_ENV).map(PathBuf::from),
            records: Vec::new(),
        }
    }

    /// Records into `path`.
    pub fn to_file(path: &Path) -> Self {
        Self {
            path: Some(path.to_path_buf()),
            records: Vec::new(),
        }
    }

    /// Whether records are kept.
    pub fn enabled(&self) -> bool {
        self.path.is_some()
    }

    /// Keeps one record, done now (a no-op when disabled).
    pub fn record(&mut self, kind: StatKind, reference_ns: u64, received_ns: u64) {
        if self.enabled() {
            self.records.push(LatencyRecord {
                kind,
                reference_ns,
                received_ns,
                done_ns: super::now_ns(),
            });
        }
    }

    /// Keeps one record done at `done_ns` (a scan searched after it waited in the merger).
    pub fn record_done(
        &mut self,
        kind: StatKind,
        reference_ns: u64,
        received_ns: u64,
        done_ns: u64,
    ) {
        if self.enabled() {
            self.records.push(LatencyRecord {
                kind,
                reference_ns,
                received_ns,
                done_ns,
            });
        }
    }

    /// The records so far.
    pub fn records(&self) -> &[LatencyRecord] {
        &self.records
    }

    /// Writes the records (a no-op when disabled).
    pub fn write(&self) -> Result<(), BenchError> {
        let Some(path) = &self.path else {
            return Ok(());
        };
        let mut text = String::with_capacity(64 * (self.records.len() + 1));
        text.push_str(STATS_HEADER);
        text.push('\n');
        for r in &self.records {
            text.push_str(&format!(
                "{},{},{},{}\n",
                r.kind.name(),
                r.reference_ns,
                r.received_ns,
                r.done_ns
            ));
        }
        let mut f = std::fs::File::create(path).map_err(io_err(path, "creating"))?;
        f.write_all(text.as_bytes())
            .map_err(io_err(path, "writing"))?;
        Ok(())
    }
}

/// Reads a file written by [`LatencyLog::write`].
pub fn read_latency_log(path: &Path) -> Result<Vec<LatencyRecord>, BenchError> {
    let text = std::fs::read_to_string(path).map_err(io_err(path, "reading"))?;
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h == STATS_HEADER => {}
        _ => {
            return Err(BenchError::Parse {
                path: path.to_path_buf(),
                line: 1,
                detail: format!("expected the header '{STATS_HEADER}'"),
            });
        }
    }
    let mut out = Vec::new();
    for (i, line) in lines {
        let bad = |detail: String| BenchError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            detail,
        };
        let fields: Vec<&str> = line.split(',').collect();
        let [kind, a, b, c] = fields.as_slice() else {
            return Err(bad(format!("expected 4 fields, found {}", fields.len())));
        };
        let kind = StatKind::parse(kind)
            .ok_or_else(|| bad(format!("kind '{kind}' is not frame, scan or observation")))?;
        let num = |s: &str, what: &str| {
            s.parse::<u64>()
                .map_err(|_| bad(format!("{what} '{s}' is not a whole number of ns")))
        };
        out.push(LatencyRecord {
            kind,
            reference_ns: num(a, "reference_ns")?,
            received_ns: num(b, "received_ns")?,
            done_ns: num(c, "done_ns")?,
        });
    }
    Ok(out)
}

/// Median, 95th percentile and largest of a set of values (nearest rank).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    /// Values.
    pub count: usize,
    /// Median.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
    /// Largest.
    pub max: f64,
}

impl Spread {
    /// The spread of `values` (NaNs ignored); `None` when there is none.
    pub fn of(values: impl IntoIterator<Item = f64>) -> Option<Self> {
        let mut v: Vec<f64> = values.into_iter().filter(|x| !x.is_nan()).collect();
        v.sort_unstable_by(f64::total_cmp);
        let n = v.len();
        let rank = |q: f64| {
            // Nearest rank, 1-based: ceil(q·n), in 1..=n for n ≥ 1.
            let r = ((q * n as f64).ceil() as usize).clamp(1, n.max(1));
            v.get(r - 1).copied()
        };
        Some(Self {
            count: n,
            median: rank(0.5)?,
            p95: rank(0.95)?,
            max: *v.last()?,
        })
    }
}

/// Clock ticks per second of the `/proc` time fields.
pub fn clock_ticks_per_s() -> u64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    u64::try_from(t).ok().filter(|&t| t > 0).unwrap_or(100)
}

/// CPU time (user + system, all threads) a process has used so far, in clock ticks
/// ([`clock_ticks_per_s`]), from `/proc/<pid>/stat`; `None` when the process is gone.
pub fn cpu_ticks(pid: i32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    parse_cpu_ticks(&stat)
}

/// utime + stime of a `/proc/<pid>/stat` line.
fn parse_cpu_ticks(stat: &str) -> Option<u64> {
    // The command name is parenthesised and may contain spaces and ')': fields are counted from
    // the last ')'. After it: state(3) ppid(4) … utime(14) stime(15), so utime is the 12th.
    let (_, rest) = stat.rsplit_once(')')?;
    let mut f = rest.split_whitespace().skip(11);
    let utime: u64 = f.next()?.parse().ok()?;
    let stime: u64 = f.next()?.parse().ok()?;
    Some(utime + stime)
}

/// A child process of a replay and its role (its first argument: `camera`, `lidar`, …).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChildProcess {
    /// Process id.
    pub pid: i32,
    /// First argument.
    pub role: String,
    /// All arguments after the program.
    pub args: Vec<String>,
}

/// The living children of `parent`, from `/proc`.
pub fn children_of(parent: i32) -> Vec<ChildProcess> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for e in dir.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        let ppid = stat
            .rsplit_once(')')
            .and_then(|(_, r)| r.split_whitespace().nth(1))
            .and_then(|p| p.parse::<i32>().ok());
        if ppid != Some(parent) {
            continue;
        }
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .skip(1)
            .filter(|a| !a.is_empty())
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        out.push(ChildProcess {
            pid,
            role: args.first().cloned().unwrap_or_default(),
            args,
        });
    }
    out.sort_by_key(|c| c.pid);
    out
}

/// The `--pace-origin <recording_ns>:<wall_ns>` of a replay driver's arguments.
pub fn pace_origin(args: &[String]) -> Option<(u64, u64)> {
    let i = args.iter().position(|a| a == "--pace-origin")?;
    let (a, b) = args.get(i + 1)?.split_once(':')?;
    Some((a.parse().ok()?, b.parse().ok()?))
}

/// The bench recording: `seconds` of a 1280×800 camera at 30 fps over the whole recording and
/// every 10 Hz scan of the whole rotation, with a person holding the board and clutter, as a
/// vehicle sees it. Holds take 1.2–2 s plus a 1 s move, so `seconds / 2.6` holds.
pub fn bench_settings(seconds: f64, seed: u64) -> Settings {
    const HOLD_AND_MOVE_S: f64 = 2.6;
    let holds = ((seconds / HOLD_AND_MOVE_S).round() as usize).max(3);
    Settings {
        seed,
        holds,
        fps: 30.0,
        move_fps: 30.0,
        camera_window_s: None,
        size: [1280, 800],
        lidar_window_s: None,
        lidar_half_window_deg: None,
        ..Settings::default()
    }
}

/// What converting a recording's frames to PGM cost (the PNG decode a replay would otherwise do
/// on every frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecodeCost {
    /// Frames converted.
    pub frames: usize,
    /// Mean time to decode one PNG/JPEG frame (thread CPU time when available, else wall).
    pub mean_decode: Duration,
}

/// Thread CPU time, ns (`/proc/thread-self/schedstat`); `None` where unavailable.
pub fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// What decoding up to `max_frames` of the PNG/JPEG frames of `frames_dir` costs, leaving them as
/// they are (`frames: 0` when all are PGM).
pub fn decode_cost(frames_dir: &Path, max_frames: usize) -> Result<DecodeCost, BenchError> {
    convert(frames_dir, max_frames, false)
}

/// Replaces every PNG/JPEG frame of `frames_dir` by the same pixels as an 8-bit PGM and returns
/// what decoding them cost. A live V4L2 driver converts YUYV/GREY rows (no decoding), so a
/// replay meant to measure the pipeline should not decode compressed stills on every frame; the
/// decode cost is measured here and reported beside the pipeline's.
pub fn frames_to_pgm(frames_dir: &Path) -> Result<DecodeCost, BenchError> {
    convert(frames_dir, usize::MAX, true)
}

fn convert(frames_dir: &Path, max_frames: usize, write: bool) -> Result<DecodeCost, BenchError> {
    let listing = ::camera::replay::list_frames(frames_dir).map_err(|e| BenchError::Frame {
        path: frames_dir.to_path_buf(),
        detail: e.to_string(),
    })?;
    let mut total = Duration::ZERO;
    let mut frames = 0usize;
    for f in listing.frames {
        if f.format == ::camera::still::StillFormat::Pgm {
            continue;
        }
        if frames >= max_frames {
            break;
        }
        let data = std::fs::read(&f.path).map_err(io_err(&f.path, "reading"))?;
        let (cpu0, t0) = (thread_cpu_ns(), Instant::now());
        let img = ::camera::still::decode_still(f.format, &data, false).map_err(|e| {
            BenchError::Frame {
                path: f.path.clone(),
                detail: e.to_string(),
            }
        })?;
        total += match (cpu0, thread_cpu_ns()) {
            (Some(a), Some(b)) => Duration::from_nanos(b.saturating_sub(a)),
            _ => t0.elapsed(),
        };
        frames += 1;
        if !write {
            continue;
        }
        let pgm = frames_dir.join(format!("{}.pgm", f.t_ns));
        std::fs::write(
            &pgm,
            ::camera::pgm::write_pgm(img.width, img.height, &img.grey),
        )
        .map_err(io_err(&pgm, "writing"))?;
        std::fs::remove_file(&f.path).map_err(io_err(&f.path, "removing"))?;
    }
    Ok(DecodeCost {
        frames,
        mean_decode: total / u32::try_from(frames.max(1)).unwrap_or(u32::MAX),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_log_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("stats.csv");
        let mut log = LatencyLog::to_file(&path);
        log.record(StatKind::Frame, 5, 7);
        log.record(StatKind::Scan, 11, 13);
        log.record(StatKind::Observation, 17, 19);
        log.write().unwrap();
        let back = read_latency_log(&path).unwrap();
        assert_eq!(back, log.records());
        assert!(back.iter().all(|r| r.done_ns >= r.received_ns));
        // A torn line names the file and the line.
        std::fs::write(&path, format!("{STATS_HEADER}\nframe,1,2\n")).unwrap();
        let e = read_latency_log(&path).unwrap_err().to_string();
        assert!(e.contains("stats.csv") && e.contains("line 2"), "{e}");
    }

    #[test]
    fn disabled_log_keeps_nothing() {
        let mut log = LatencyLog::default();
        log.record(StatKind::Frame, 1, 2);
        assert!(log.records().is_empty());
        log.write().unwrap();
    }

    #[test]
    fn spread_is_nearest_rank() {
        let s = Spread::of((1..=100).rev().map(f64::from)).unwrap();
        assert_eq!((s.count, s.median, s.p95, s.max), (100, 50.0, 95.0, 100.0));
        assert!(Spread::of(std::iter::empty()).is_none());
        let one = Spread::of([3.0]).unwrap();
        assert_eq!((one.median, one.p95, one.max), (3.0, 3.0, 3.0));
    }

    #[test]
    fn cpu_ticks_of_a_stat_line() {
        // A command name with a space and a parenthesis, as the kernel writes it.
        let line = "1234 (a b) c) S 1 1234 1234 0 -1 4194560 100 0 0 0 250 37 0 0 20 0 1 0 5 0 0";
        assert_eq!(parse_cpu_ticks(line), Some(287));
        assert!(cpu_ticks(std::process::id() as i32).is_some());
        assert_eq!(parse_cpu_ticks("garbage"), None);
    }

    #[test]
    fn pace_origin_from_arguments() {
        let args: Vec<String> = ["camera", "--pace-origin", "12:34", "--x"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        assert_eq!(pace_origin(&args), Some((12, 34)));
        assert_eq!(pace_origin(&args[..2]), None);
    }
}
