//! The live detector's journal: what its camera and LiDAR stages produced in the last
//! [`JOURNAL_SPAN`], kept in a file of the IPC root so that a detector restarted after a crash
//! (kill -9, an abort) rebuilds the hold in progress instead of losing it.
//!
//! Live, the frames and scans that went by while a detector was down are gone; without this the
//! restarted detector also lost the frames of the hold in progress from before the crash, and
//! with them the hold (a kill in the middle of a hold's camera window left too short a run).
//! The journal holds each frame's detection and each scan's board extraction (small: the image is
//! not kept), in the order the stages produced them; the restarted detector feeds the recent ones
//! to its merger before the live stream, so its tracker sees the hold from its start, with only
//! the restart's gap (a tenth of a second, within the tracker's gap allowance) missing.
//!
//! What the restarted detector then publishes again (a hold it had already published, whole or
//! in part) the solver recognises: an identical observation is in its log and not offered twice,
//! and a partial one of the same pose is a near duplicate, quarantined with that reason.
//!
//! The file lives in the IPC root (a tmpfs: the detector's unit may write there, and it must
//! survive the process, not the boot). Records are `[len u32 LE][crc32c u32 LE][postcard]`; a
//! crash in the middle of an append leaves a torn last record, which fails its checksum and ends
//! the read. The journal is best effort: a write that fails is logged once and the journal turned
//! off; the detector never stops for it.

use super::detector::{Merged, TimedScan};
use crate::camera::pnp::{AlternativePose, BoardPose, PlaneInCamera};
use crate::solve::pairing::{CameraDetection, FrameBoard, LidarBoardScan, PacketTime, ScanBoard};
use crate::solve::{Corner, LidarPoint, PlaneFit};
use crc::{CRC_32_ISCSI, Crc};
use nalgebra::{Isometry3, Matrix4, Matrix6, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// How far back the journal reaches: the longest hold the tracker forms
/// ([`crate::solve::hold::HoldConfig::max_hold_ns`], 4 s), the gap it bridges inside one (0.6 s)
/// and the live merger's wait ([`super::live::LIVE_MERGE_WAIT`], 1 s), rounded up.
pub const JOURNAL_SPAN: Duration = Duration::from_secs(6);

/// The file is rewritten with only the last [`JOURNAL_SPAN`] once its oldest entry is this many
/// spans old (amortises the rewrite: each entry is written about twice).
const REWRITE_AFTER_SPANS: u64 = 2;

/// Bytes of a record's header: length and checksum.
const RECORD_HEADER_BYTES: usize = 8;

/// A record longer than this is not one (a corrupt length): a scan's board returns are at most
/// some tens of thousands of points of 80 bytes.
const MAX_RECORD_BYTES: usize = 64 << 20;

const CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);

/// The journal's file name inside the IPC root, after the instance prefix (`planecal_<instance>_`).
pub const JOURNAL_FILE_SUFFIX: &str = "detector_journal";

/// The journal of an instance: `<ipc root>/planecal_<instance>_detector_journal`.
pub fn journal_path(ipc_root: &Path, prefix: &str) -> PathBuf {
    ipc_root.join(format!("{prefix}{JOURNAL_FILE_SUFFIX}"))
}

/// Removes an instance's journal (a new session starts from nothing). A missing file is fine;
/// another failure is logged.
pub fn remove_journal(path: &Path) {
    if let Err(e) = std::fs::remove_file(path)
        && e.kind() != std::io::ErrorKind::NotFound
    {
        tracing::warn!(path = %path.display(), error = %e, "removing the detector's journal");
    }
}

/// An open journal, appending.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: Option<std::fs::File>,
    /// The records in the file, with their entry's host time, oldest first.
    recent: VecDeque<(u64, Vec<u8>)>,
}

impl Journal {
    /// Opens the journal at `path`: the entries it holds from the last [`JOURNAL_SPAN`] before
    /// `now_ns` (host clock), in the order they were written, and a journal that keeps them and
    /// appends. A missing, unreadable or partly torn file gives what it validly holds (maybe
    /// nothing); a file that cannot be written gives a journal that is off (logged).
    pub fn open(path: &Path, now_ns: u64) -> (Self, Vec<Merged>) {
        let bytes = std::fs::read(path).unwrap_or_default();
        let from_ns = now_ns.saturating_sub(span_ns());
        let mut restored = Vec::new();
        let mut recent = VecDeque::new();
        let mut torn = false;
        let mut rest = bytes.as_slice();
        while !rest.is_empty() {
            let Some((payload, after)) = split_record(rest) else {
                torn = true;
                break;
            };
            rest = after;
            let Ok(entry) = postcard::from_bytes::<Entry>(payload) else {
                torn = true;
                break;
            };
            let t = entry.time_ns();
            if t >= from_ns && t <= now_ns.saturating_add(span_ns()) {
                recent.push_back((t, payload.to_vec()));
                restored.push(entry.into_merged());
            }
        }
        if torn {
            tracing::warn!(path = %path.display(), "detector journal ends in a torn record (a crash mid-write); read up to it");
        }
        let mut j = Journal {
            path: path.to_path_buf(),
            file: None,
            recent,
        };
        j.rewrite();
        (j, restored)
    }

    /// Appends a frame's detection.
    pub fn record_frame(&mut self, d: &CameraDetection) {
        self.append(&Entry::Frame(FrameRec::from(d)));
    }

    /// Appends a scan's board extraction.
    pub fn record_scan(&mut self, s: &TimedScan) {
        self.append(&Entry::Scan(ScanRec::from(s)));
    }

    fn append(&mut self, entry: &Entry) {
        if self.file.is_none() {
            return;
        }
        let payload = match postcard::to_allocvec(entry) {
            Ok(p) => p,
            Err(e) => {
                tracing::warn!(error = %e, "detector journal: encoding failed; journal off");
                self.file = None;
                return;
            }
        };
        let t = entry.time_ns();
        let record = frame_record(&payload);
        let written = self.file.as_mut().map(|f| f.write_all(&record));
        if let Some(Err(e)) = written {
            self.off(&e);
            return;
        }
        self.recent.push_back((t, payload));
        let newest = self.recent.iter().map(|(t, _)| *t).max().unwrap_or(t);
        let stale = self
            .recent
            .front()
            .is_some_and(|(t0, _)| newest.saturating_sub(*t0) > REWRITE_AFTER_SPANS * span_ns());
        if stale {
            let from = newest.saturating_sub(span_ns());
            self.recent.retain(|(t, _)| *t >= from);
            self.rewrite();
        }
    }

    /// Writes the file anew with the entries of `recent` (temporary file, rename), and reopens
    /// it for appending.
    fn rewrite(&mut self) {
        let tmp = self
            .path
            .with_extension(format!("tmp{}", std::process::id()));
        let result = (|| -> std::io::Result<std::fs::File> {
            let mut f = std::fs::File::create(&tmp)?;
            let mut buf = Vec::new();
            for (_, payload) in &self.recent {
                buf.extend_from_slice(&frame_record(payload));
            }
            f.write_all(&buf)?;
            drop(f);
            std::fs::rename(&tmp, &self.path)?;
            std::fs::OpenOptions::new().append(true).open(&self.path)
        })();
        match result {
            Ok(f) => self.file = Some(f),
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                self.off(&e);
            }
        }
    }

    fn off(&mut self, e: &std::io::Error) {
        tracing::warn!(path = %self.path.display(), error = %e, "detector journal not writable; a restarted detector will lose the hold in progress");
        self.file = None;
    }

    /// Whether the journal is being written.
    pub fn is_on(&self) -> bool {
        self.file.is_some()
    }
}

fn span_ns() -> u64 {
    u64::try_from(JOURNAL_SPAN.as_nanos()).unwrap_or(u64::MAX)
}

fn frame_record(payload: &[u8]) -> Vec<u8> {
    let len = u32::try_from(payload.len()).unwrap_or(u32::MAX);
    let mut r = Vec::with_capacity(RECORD_HEADER_BYTES + payload.len());
    r.extend_from_slice(&len.to_le_bytes());
    r.extend_from_slice(&CRC32C.checksum(payload).to_le_bytes());
    r.extend_from_slice(payload);
    r
}

/// The payload of the first record of `b` and what follows it; `None` when it is torn or corrupt.
fn split_record(b: &[u8]) -> Option<(&[u8], &[u8])> {
    let (header, rest) = b.split_at_checked(RECORD_HEADER_BYTES)?;
    let (len, crc) = header.split_at_checked(4)?;
    let len = usize::try_from(u32::from_le_bytes(len.try_into().ok()?)).ok()?;
    let crc = u32::from_le_bytes(crc.try_into().ok()?);
    if len > MAX_RECORD_BYTES {
        return None;
    }
    let (payload, after) = rest.split_at_checked(len)?;
    (CRC32C.checksum(payload) == crc).then_some((payload, after))
}

// The stages' output types carry no serde (they are the pipeline's, not a file format): these
// mirror them field for field.

// One per record, encoded or decoded and dropped at once: boxing would only add an allocation.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Serialize, Deserialize)]
enum Entry {
    Frame(FrameRec),
    Scan(ScanRec),
}

impl Entry {
    fn time_ns(&self) -> u64 {
        match self {
            Entry::Frame(f) => f.host_time_ns,
            Entry::Scan(s) => s.arrival_host_ns,
        }
    }

    fn into_merged(self) -> Merged {
        match self {
            Entry::Frame(f) => Merged::Frame(f.into()),
            Entry::Scan(s) => Merged::Scan(s.into()),
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct FrameRec {
    host_time_ns: u64,
    board: Option<BoardRec>,
}

#[derive(Debug, Serialize, Deserialize)]
struct BoardRec {
    corners: Vec<Corner>,
    camera_from_board: Isometry3<f64>,
    covariance: Matrix6<f64>,
    sigma_px: f64,
    sigma_px_estimated: f64,
    reprojection_rms_px: f64,
    plane_normal: Vector3<f64>,
    plane_d_m: f64,
    plane_covariance: Matrix4<f64>,
    residuals_px: Vec<Vector2<f64>>,
    iterations: usize,
    alternative: Option<(Isometry3<f64>, f64)>,
    cost_px2: f64,
}

impl From<&CameraDetection> for FrameRec {
    fn from(d: &CameraDetection) -> Self {
        FrameRec {
            host_time_ns: d.host_time_ns,
            board: d.board.as_ref().map(|b| {
                let p = &b.pose;
                BoardRec {
                    corners: b.corners.clone(),
                    camera_from_board: p.camera_from_board,
                    covariance: p.covariance,
                    sigma_px: p.sigma_px,
                    sigma_px_estimated: p.sigma_px_estimated,
                    reprojection_rms_px: p.reprojection_rms_px,
                    plane_normal: p.plane_in_camera.normal,
                    plane_d_m: p.plane_in_camera.d_m,
                    plane_covariance: p.plane_covariance,
                    residuals_px: p.residuals_px.clone(),
                    iterations: p.iterations,
                    alternative: p
                        .alternative
                        .as_ref()
                        .map(|a| (a.camera_from_board, a.cost_px2)),
                    cost_px2: p.cost_px2,
                }
            }),
        }
    }
}

impl From<FrameRec> for CameraDetection {
    fn from(f: FrameRec) -> Self {
        CameraDetection {
            host_time_ns: f.host_time_ns,
            board: f.board.map(|b| FrameBoard {
                corners: b.corners,
                pose: BoardPose {
                    camera_from_board: b.camera_from_board,
                    covariance: b.covariance,
                    sigma_px: b.sigma_px,
                    sigma_px_estimated: b.sigma_px_estimated,
                    reprojection_rms_px: b.reprojection_rms_px,
                    plane_in_camera: PlaneInCamera {
                        normal: b.plane_normal,
                        d_m: b.plane_d_m,
                    },
                    plane_covariance: b.plane_covariance,
                    residuals_px: b.residuals_px,
                    iterations: b.iterations,
                    alternative: b.alternative.map(|(camera_from_board, cost_px2)| {
                        AlternativePose {
                            camera_from_board,
                            cost_px2,
                        }
                    }),
                    cost_px2: b.cost_px2,
                },
            }),
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct ScanRec {
    arrival_host_ns: u64,
    first_packet: (u64, u64),
    last_packet: (u64, u64),
    board: Option<ScanBoardRec>,
    packets: Vec<(u64, u64)>,
}

#[derive(Debug, Serialize, Deserialize)]
struct ScanBoardRec {
    column_sensor_ns: Vec<u64>,
    points: Vec<LidarPoint>,
    edge_points: Vec<LidarPoint>,
    plane: PlaneFit,
    sigma_range_m: f64,
}

fn packet_rec(p: &PacketTime) -> (u64, u64) {
    (p.sensor_ns, p.host_ns)
}

fn packet_of((sensor_ns, host_ns): (u64, u64)) -> PacketTime {
    PacketTime { sensor_ns, host_ns }
}

impl From<&TimedScan> for ScanRec {
    fn from(s: &TimedScan) -> Self {
        ScanRec {
            arrival_host_ns: s.arrival_host_ns,
            first_packet: packet_rec(&s.scan.first_packet),
            last_packet: packet_rec(&s.scan.last_packet),
            board: s.scan.board.as_ref().map(|b| ScanBoardRec {
                column_sensor_ns: b.column_sensor_ns.clone(),
                points: b.points.clone(),
                edge_points: b.edge_points.clone(),
                plane: b.plane,
                sigma_range_m: b.sigma_range_m,
            }),
            packets: s.packets.iter().map(packet_rec).collect(),
        }
    }
}

impl From<ScanRec> for TimedScan {
    fn from(s: ScanRec) -> Self {
        TimedScan {
            arrival_host_ns: s.arrival_host_ns,
            scan: LidarBoardScan {
                first_packet: packet_of(s.first_packet),
                last_packet: packet_of(s.last_packet),
                board: s.board.map(|b| ScanBoard {
                    column_sensor_ns: b.column_sensor_ns,
                    points: b.points,
                    edge_points: b.edge_points,
                    plane: b.plane,
                    sigma_range_m: b.sigma_range_m,
                }),
            },
            packets: s.packets.into_iter().map(packet_of).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::synth::SynthRng;

    fn frame(rng: &mut SynthRng, t: u64, board: bool) -> CameraDetection {
        let mut v = || rng.range(-1.0, 1.0);
        CameraDetection {
            host_time_ns: t,
            board: board.then(|| FrameBoard {
                corners: (0..5)
                    .map(|i| Corner {
                        index: [i, i + 1],
                        pixel: Vector2::new(v() * 300.0, v() * 200.0),
                    })
                    .collect(),
                pose: BoardPose {
                    camera_from_board: Isometry3::new(
                        Vector3::new(v(), v(), 2.0 + v()),
                        Vector3::new(v(), v(), v()),
                    ),
                    covariance: Matrix6::from_fn(|i, j| (i * 6 + j) as f64 * 1e-7 + v() * 1e-9),
                    sigma_px: 0.1 + v().abs(),
                    sigma_px_estimated: v(),
                    reprojection_rms_px: v().abs(),
                    plane_in_camera: PlaneInCamera {
                        normal: Vector3::new(v(), v(), 1.0).normalize(),
                        d_m: 2.0 + v(),
                    },
                    plane_covariance: Matrix4::from_fn(|i, j| (i + j) as f64 * v() * 1e-6),
                    residuals_px: (0..5).map(|_| Vector2::new(v(), v())).collect(),
                    iterations: 7,
                    alternative: t.is_multiple_of(2).then(|| AlternativePose {
                        camera_from_board: Isometry3::new(
                            Vector3::new(v(), v(), 2.0),
                            Vector3::new(v(), v(), v()),
                        ),
                        cost_px2: v().abs() + 3.0,
                    }),
                    cost_px2: v().abs(),
                },
            }),
        }
    }

    fn scan(rng: &mut SynthRng, t: u64, board: bool) -> TimedScan {
        let mut v = || rng.range(-1.0, 1.0);
        let p = |s: u64, h: u64| PacketTime {
            sensor_ns: s,
            host_ns: h,
        };
        let point = |v: &mut dyn FnMut() -> f64| LidarPoint {
            p_in_lidar: Vector3::new(v(), v(), 3.0 + v()),
            beam_origin_in_lidar: Vector3::new(v() * 0.01, v() * 0.01, 0.0),
            beam_direction_in_lidar: Vector3::new(v(), v(), 1.0).normalize(),
            range_m: 3.0 + v(),
        };
        TimedScan {
            arrival_host_ns: t,
            scan: LidarBoardScan {
                first_packet: p(t - 7_000_000_000, t - 100_000_000),
                last_packet: p(t - 6_900_000_000, t),
                board: board.then(|| ScanBoard {
                    column_sensor_ns: (0..9).map(|k| t - 7_000_000_000 + k * 97_000).collect(),
                    points: (0..40).map(|_| point(&mut v)).collect(),
                    edge_points: (0..6).map(|_| point(&mut v)).collect(),
                    plane: PlaneFit {
                        normal: Vector3::new(v(), v(), 1.0).normalize(),
                        d_m: 3.0 + v(),
                        covariance: Matrix4::from_fn(|i, j| (i * j) as f64 * v() * 1e-7),
                        rms_m: v().abs() * 0.01,
                    },
                    sigma_range_m: 0.01 + v().abs() * 1e-3,
                }),
            },
            packets: (0..16)
                .map(|k| {
                    p(
                        t - 7_000_000_000 + k * 6_000_000,
                        t - 100_000_000 + k * 6_000_000,
                    )
                })
                .collect(),
        }
    }

    fn same(a: &Merged, b: &Merged) -> bool {
        match (a, b) {
            (Merged::Frame(x), Merged::Frame(y)) => x == y,
            (Merged::Scan(x), Merged::Scan(y)) => {
                x.arrival_host_ns == y.arrival_host_ns && x.scan == y.scan && x.packets == y.packets
            }
            _ => false,
        }
    }

    /// What a journal was given comes back from a reopened one bit for bit, in order, over many
    /// random entries; entries older than the span before "now" do not.
    #[test]
    fn reopened_journal_gives_back_the_recent_entries_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("j");
        for seed in 0..20u64 {
            remove_journal(&path);
            let mut rng = SynthRng::new(seed);
            let (mut j, restored) = Journal::open(&path, 1_000);
            assert!(restored.is_empty() && j.is_on());
            let t0 = 1_800_000_000_000_000_000u64;
            let mut written = Vec::new();
            let mut t = t0;
            for k in 0..(30 + seed as usize) {
                t += (rng.range(0.0, 0.6) * 1e9) as u64;
                let board = rng.uniform() < 0.7;
                let item = if k % 3 == 0 {
                    let s = scan(&mut rng, t, board);
                    j.record_scan(&s);
                    Merged::Scan(s)
                } else {
                    let f = frame(&mut rng, t, board);
                    j.record_frame(&f);
                    Merged::Frame(f)
                };
                written.push((t, item));
            }
            drop(j);
            let now = t + 1_000_000_000;
            let (_, restored) = Journal::open(&path, now);
            let want: Vec<&Merged> = written
                .iter()
                .filter(|(t, _)| *t >= now - span_ns())
                .map(|(_, m)| m)
                .collect();
            assert!(
                !want.is_empty() && want.len() < written.len(),
                "seed {seed}"
            );
            assert_eq!(restored.len(), want.len(), "seed {seed}");
            for (a, b) in restored.iter().zip(want) {
                assert!(same(a, b), "seed {seed}: {a:?} != {b:?}");
            }
            // Reopening again gives the same (the reopen rewrote the file with what it kept).
            let (_, again) = Journal::open(&path, now);
            assert_eq!(again.len(), restored.len(), "seed {seed}");
        }
    }

    /// A record torn by a crash mid-append ends the read: everything before it comes back.
    #[test]
    fn torn_last_record_is_dropped_and_the_rest_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("j");
        let mut rng = SynthRng::new(7);
        let t = 1_800_000_000_000_000_000u64;
        let (mut j, _) = Journal::open(&path, t);
        for k in 0..4 {
            j.record_frame(&frame(&mut rng, t + k * 100_000_000, true));
        }
        drop(j);
        let full = std::fs::read(&path).unwrap();
        for cut in [1usize, 5, 9, 40] {
            std::fs::write(&path, &full[..full.len() - cut]).unwrap();
            let (_, restored) = Journal::open(&path, t + 1_000_000_000);
            assert_eq!(restored.len(), 3, "cut {cut}");
        }
        // A flipped byte in the middle: the records before it.
        let mut bad = full.clone();
        let mid = full.len() / 2;
        bad[mid] ^= 0x40;
        std::fs::write(&path, &bad).unwrap();
        let (_, restored) = Journal::open(&path, t + 1_000_000_000);
        assert!(restored.len() < 4);
    }

    /// The file does not grow without bound: it is rewritten with the last span.
    #[test]
    fn journal_file_stays_within_two_spans() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("j");
        let mut rng = SynthRng::new(3);
        let t0 = 1_800_000_000_000_000_000u64;
        let (mut j, _) = Journal::open(&path, t0);
        let step = 100_000_000u64;
        let per_span = (span_ns() / step) as usize;
        let mut max_records = 0;
        for k in 0..(10 * per_span as u64) {
            j.record_frame(&frame(&mut rng, t0 + k * step, true));
            max_records = max_records.max(j.recent.len());
        }
        assert!(
            max_records <= (REWRITE_AFTER_SPANS as usize) * per_span + 2,
            "{max_records}"
        );
        let (_, restored) = Journal::open(&path, t0 + 10 * per_span as u64 * step);
        assert!(restored.len() <= per_span + 1, "{}", restored.len());
    }

    /// A journal whose directory is gone is off, and recording into it is harmless.
    #[test]
    fn unwritable_journal_is_off() {
        let (mut j, restored) = Journal::open(Path::new("/nonexistent/dir/j"), 1);
        assert!(restored.is_empty());
        assert!(!j.is_on());
        j.record_frame(&frame(&mut SynthRng::new(1), 1, true));
    }
}
