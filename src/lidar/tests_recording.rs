//! The extractor on whole simulated recordings (`planecal simulate`'s scenes: the room, an open
//! field with no walls, other boards), decoded from their pcap as `planecal inspect scan` reads
//! them and scored per scan against the simulator's per-pixel truth.

use super::adapter::Adapter;
use super::extract::{BoardDetection, ExtractConfig, Extractor};
use super::sim::Surface;
use super::tracker::Tracker;
use crate::board::Board;
use crate::sim::recording::{Settings, Simulated, simulate};
use ouster::capture::CaptureReader;
use ouster::meta::SensorInfo;
use ouster::scan::{DatagramKind, ScanBatcher, classify};
use ouster::xyz::XyzLut;

const META_32: &str = include_str!("../../config/ouster/os1-32_v2.1.1_1024x10.json");
const META_64: &str = include_str!("../../config/ouster/os1-64_v2.1.2_1024x10.json");
const META_128: &str = include_str!("../../config/ouster/os1-128_v2.4.0_1024x10.json");

/// The metadata `planecal simulate --beams <n>` uses.
fn meta(beams: u32) -> &'static str {
    match beams {
        32 => META_32,
        128 => META_128,
        _ => META_64,
    }
}

/// The OpenCV sample board (config/boards/opencv_sample_9x6_25mm.toml): 10 × 7 squares of 25 mm,
/// no margin (250 × 175 mm).
pub(super) fn opencv_9x6() -> Board {
    Board {
        inner_corners: [9, 6],
        square_m: 0.025,
        outline_m: None,
    }
}

/// The settings of `planecal simulate --seed <seed>` with `clutter`, camera frames cut to the
/// fewest the simulator writes (they do not change the LiDAR scans), the per-scan truth kept.
pub(super) fn settings(seed: u64, clutter: bool) -> Settings {
    Settings {
        seed,
        clutter,
        fps: 0.01,
        move_fps: 0.0,
        keep_scan_truth: true,
        ..Settings::default()
    }
}

/// One scan of a recording, with its truth and what the extractor (alone, and through the
/// tracker as `inspect scan` runs it) made of it.
#[derive(Debug, Clone)]
pub(super) struct ScanResult {
    pub frame_id: u32,
    pub hold: Option<usize>,
    /// Distinct beams with a board return, and the board's returns.
    pub board_beams: usize,
    pub board_returns: usize,
    /// (purity, cover, confidence) of the extractor's board, if any.
    pub single: Option<(f64, f64, f64)>,
    /// The same through the tracker.
    pub tracked: Option<(f64, f64, f64)>,
}

/// Scores `d` against the per-pixel truth: (fraction of its inliers on the board, fraction of
/// the board's returns it holds, confidence).
fn score(d: &BoardDetection, surface: &[Surface], board_returns: usize) -> (f64, f64, f64) {
    let on = d
        .inliers
        .iter()
        .filter(|&&p| surface.get(p as usize) == Some(&Surface::Board))
        .count();
    (
        on as f64 / d.inliers.len().max(1) as f64,
        on as f64 / board_returns.max(1) as f64,
        d.quality.confidence,
    )
}

/// Writes the recording into a temporary directory, decodes it and runs the extractor on every
/// scan. `each` sees every scan's view and destaggered surface truth (for diagnostics).
pub(super) fn run_recording(
    settings: &Settings,
    beams: u32,
    board: &Board,
    mut each: impl FnMut(&ScanResult, &super::scan::ScanView, &[Surface], &mut Extractor),
) -> Vec<ScanResult> {
    let tmp = tempfile::tempdir().unwrap();
    let sim: Simulated = simulate(settings, meta(beams), "shipped metadata", board, tmp.path())
        .unwrap_or_else(|e| panic!("simulate: {e}"));
    let info = SensorInfo::from_path(&tmp.path().join("lidar.json")).unwrap();
    let mut batcher = ScanBatcher::new(&info).unwrap();
    let lut = XyzLut::new(&info);
    let mut adapter = Adapter::new(&info, &lut).unwrap();
    let mut reader = CaptureReader::open(tmp.path().join("lidar.pcap")).unwrap();
    let mut scan = batcher.new_scan();
    let mut single = Extractor::new(board, ExtractConfig::default());
    let mut tracker = Tracker::new(Extractor::new(board, ExtractConfig::default()));
    let mut out = Vec::new();
    let mut scans = Vec::new();
    while let Some(d) = reader.next().unwrap() {
        if classify(&info, Some(batcher.format()), d.dst.port(), d.payload.len())
            != DatagramKind::Lidar
        {
            continue;
        }
        if batcher.push(d.payload, d.host_time_ns, &mut scan).unwrap() {
            scans.push(scan.clone());
        }
    }
    while batcher.flush(&mut scan) {
        scans.push(scan.clone());
    }
    for s in &scans {
        let Some(truth) = sim.scans.iter().find(|t| t.frame_id == s.frame_id) else {
            continue;
        };
        adapter.adapt(s).unwrap();
        let view = adapter.scan().view();
        let (w, h) = (view.width, view.height);
        let mut surface = vec![Surface::Nothing; w * h];
        let mut rows = vec![false; h];
        let mut board_returns = 0;
        for r in 0..h {
            for c in 0..w {
                let m = adapter.measurement_id(r, c).unwrap();
                let sf = truth.surface[r * w + m];
                // A return the sensor gave (dropouts are not board returns).
                let sf = if view.range_m[r * w + c] > 0.0 {
                    sf
                } else {
                    Surface::Nothing
                };
                surface[r * w + c] = sf;
                if sf == Surface::Board {
                    rows[r] = true;
                    board_returns += 1;
                }
            }
        }
        let d1 = single.extract(&view, None).unwrap();
        let d2 = tracker.update(&view).unwrap();
        let res = ScanResult {
            frame_id: s.frame_id,
            hold: truth.hold,
            board_beams: rows.iter().filter(|&&b| b).count(),
            board_returns,
            single: d1.as_ref().map(|d| score(d, &surface, board_returns)),
            tracked: d2
                .as_ref()
                .map(|t| score(&t.detection, &surface, board_returns)),
        };
        each(&res, &view, &surface, &mut single);
        out.push(res);
    }
    out
}

/// Counts over a recording's scans.
#[derive(Debug, Default, Clone, Copy)]
pub(super) struct RecTally {
    /// Hold scans with ≥ 30 beams on the board, and of those found (≥ 80 % of the inliers on
    /// the board, ≥ 50 % of its returns).
    pub eligible: usize,
    pub found: usize,
    /// Hold scans with any board return (≥ 20), and of those found.
    pub held: usize,
    pub held_found: usize,
    /// Of those, a reported board mostly on the board (≥ 80 % of its inliers) whatever share
    /// of the board's returns it holds (a small board's hands' surroundings take much of it).
    pub held_on_board: usize,
    /// Scans with no board return whose reported board is not the board.
    pub false_free: usize,
    /// Scans with board returns whose reported board is mostly not on it.
    pub false_other: usize,
    /// Move scans with a board reported on the board.
    pub moves_found: usize,
    pub moves: usize,
}

pub(super) fn tally(results: &[ScanResult], tracked: bool) -> RecTally {
    let mut t = RecTally::default();
    for r in results {
        let d = if tracked { r.tracked } else { r.single };
        let on = d.is_some_and(|(p, c, _)| p >= 0.8 && c >= 0.5);
        let off = d.is_some_and(|(p, _, _)| p < 0.5);
        if r.hold.is_some() {
            if r.board_beams >= 30 {
                t.eligible += 1;
                t.found += on as usize;
            }
            if r.board_returns >= 20 {
                t.held += 1;
                t.held_found += on as usize;
                t.held_on_board += d.is_some_and(|(p, _, _)| p >= 0.8) as usize;
            }
        } else {
            t.moves += 1;
            t.moves_found += on as usize;
        }
        if off {
            if r.board_returns == 0 {
                t.false_free += 1;
            } else {
                t.false_other += 1;
            }
        }
    }
    t
}

/// Per-scan table of a recording (run with `--ignored --nocapture`): `SEED` (default 5),
/// `BEAMS` (64), `CLUTTER=1` (the room; default the open field), `BOARD=opencv` (the OpenCV
/// 9 × 6 sample board; default A3).
#[test]
#[ignore]
fn recording_table() {
    let env = |k: &str, d: u64| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(d)
    };
    let board = match std::env::var("BOARD").as_deref() {
        Ok("opencv") => opencv_9x6(),
        Ok("a4") => super::sim::a4_board(),
        _ => super::sim::a3_board(),
    };
    let s = settings(env("SEED", 5), std::env::var_os("CLUTTER").is_some());
    // FRAME=<id>: the regions of that scan and what became of them (with debug tracing).
    let frame: Option<u32> = std::env::var("FRAME").ok().and_then(|v| v.parse().ok());
    let res = run_recording(
        &s,
        env("BEAMS", 64) as u32,
        &board,
        |r, view, surface, ex| {
            eprintln!(
                "frame {:4} hold {:?} beams {:3} returns {:4} single {:?} tracked {:?}",
                r.frame_id, r.hold, r.board_beams, r.board_returns, r.single, r.tracked
            );
            if frame != Some(r.frame_id) {
                return;
            }
            let sub = tracing_subscriber::fmt()
                .with_max_level(tracing::Level::DEBUG)
                .with_ansi(false)
                .without_time()
                .with_test_writer()
                .finish();
            let regions = tracing::subscriber::with_default(sub, || ex.explain(view).unwrap());
            for (px, q) in regions {
                let mut c = [0usize; 6];
                for &p in &px {
                    c[surface[p as usize] as usize] += 1;
                }
                if c[Surface::Board as usize] > 0 || q.is_ok() {
                    eprintln!("  region {} px (seed {}) on {c:?}: {q:?}", px.len(), px[0]);
                    if c[Surface::Board as usize] * 3 > px.len() {
                        picture(view.width, surface, &px);
                    }
                }
            }
        },
    );
    eprintln!("single: {:?}", tally(&res, false));
    eprintln!("tracked: {:?}", tally(&res, true));
}

/// The pixels `px` over the board's bounding box (board b, person p, ground g, wall w, clutter
/// c; upper case in `px`, '.' no return), for diagnostics.
fn picture(w: usize, surface: &[Surface], px: &[u32]) {
    let on: Vec<usize> = (0..surface.len())
        .filter(|&i| surface[i] == Surface::Board)
        .collect();
    let h = surface.len() / w;
    let (r0, r1) = (
        on.iter().map(|i| i / w).min().unwrap_or(0),
        on.iter().map(|i| i / w).max().unwrap_or(0),
    );
    let (c0, c1) = (
        on.iter().map(|i| i % w).min().unwrap_or(0),
        on.iter().map(|i| i % w).max().unwrap_or(0),
    );
    let set: std::collections::HashSet<u32> = px.iter().copied().collect();
    for r in r0.saturating_sub(4)..(r1 + 5).min(h) {
        let line: String = (c0.saturating_sub(10)..(c1 + 11).min(w))
            .map(|c| {
                let i = r * w + c;
                let ch = match surface[i] {
                    Surface::Nothing => '.',
                    Surface::Board => 'b',
                    Surface::Person => 'p',
                    Surface::Ground => 'g',
                    Surface::Wall => 'w',
                    Surface::Clutter => 'c',
                };
                if set.contains(&(i as u32)) {
                    ch.to_ascii_uppercase()
                } else {
                    ch
                }
            })
            .collect();
        eprintln!("    {line}");
    }
}
