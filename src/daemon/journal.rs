//! The live detector's journal: what its camera and LiDAR stages produced in the last
//! [`JOURNAL_SPAN`], kept in a file of the IPC root so that a detector restarted after a crash
//! (kill -9, an abort) rebuilds the hold in progress instead of losing it.
//!
//! Live, the frames and scans that went by while a detector was down are gone; without this the
//! restarted detector also lost the frames of the hold in progress from before the crash, and
//! with them the hold (a kill in the middle of a hold's camera window left too short a run).
//! The journal holds each frame's detection and each scan's board extraction (small: the image is
//! not kept), in the order the stages produced them (a scan's when the merger released it to the
//! LiDAR stage, `super::detector`: a scan still waiting there at the crash is lost with the
//! restart's gap); the restarted detector feeds the recent ones
//! to its merger before the live stream, so its tracker sees the hold from its start, with only
//! the restart's gap (a tenth of a second, within the tracker's gap allowance) missing.
//!
//! The LiDAR stage's tracker remembers the plates it has seen (a box face that has stood still
//! since it was first seen is not the board, `crate::lidar::tracker`): each scan's record is
//! followed by the tracker's plates, and the restarted detector's tracker starts from the last
//! ones, so that it does not take again for a board what its predecessor had found static.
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
use crate::lidar::tracker::Plate;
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
    /// The LiDAR tracker's plates as last journaled before this journal was opened.
    restored_plates: Vec<Plate>,
}

impl Journal {
    /// Opens the journal at `path`: the entries it holds from the last [`JOURNAL_SPAN`] before
    /// `now_ns` (host clock), in the order they were written, and a journal that keeps them and
    /// appends. A missing, unreadable or partly torn file gives what it validly holds (maybe
    /// nothing); a file that cannot be written gives a journal that is off (logged).
    pub fn open(path: &Path, now_ns: u64) -> (Self, Vec<Merged>) {
        let bytes = std::fs::read(path).unwrap_or_default();
        let contents = read_journal(&bytes, now_ns);
        if contents.torn {
            tracing::warn!(path = %path.display(), "detector journal ends in a torn record (a crash mid-write); read up to it");
        }
        if contents.rejected > 0 {
            tracing::warn!(path = %path.display(), rejected = contents.rejected, "detector journal entries with implausible content (non-finite numbers, mismatched lengths) skipped");
        }
        let mut j = Journal {
            path: path.to_path_buf(),
            file: None,
            recent: contents.recent,
            restored_plates: contents.plates,
        };
        j.rewrite();
        (j, contents.restored)
    }

    /// Appends a frame's detection.
    pub fn record_frame(&mut self, d: &CameraDetection) {
        self.append(&Entry::Frame(FrameRec::from(d)));
    }

    /// Appends a scan's board extraction.
    pub fn record_scan(&mut self, s: &TimedScan) {
        self.append(&Entry::Scan(ScanRec::from(s)));
    }

    /// Appends the LiDAR tracker's plates after the scan that arrived at `arrival_host_ns`.
    pub fn record_plates(&mut self, arrival_host_ns: u64, plates: &[Plate]) {
        self.append(&Entry::Plates(PlatesRec {
            arrival_host_ns,
            plates: plates.iter().map(PlateRec::from).collect(),
        }));
    }

    /// The LiDAR tracker's plates the journal held when opened (the last record of them within
    /// the span), for the restarted detector's tracker; empty if none.
    pub fn restored_plates(&self) -> &[Plate] {
        &self.restored_plates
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

/// What a journal's bytes validly hold ([`read_journal`]).
#[derive(Debug, Default)]
pub struct JournalContents {
    /// The entries of the last [`JOURNAL_SPAN`] before the reading time, in the order written.
    pub restored: Vec<Merged>,
    /// Whether the bytes end in a torn or corrupt record (a crash mid-append): read up to it.
    pub torn: bool,
    /// Checksummed entries whose content is implausible (non-finite numbers, a normal that is not
    /// unit, lengths that disagree): skipped, since the stages never write such an entry.
    pub rejected: usize,
    /// The LiDAR tracker's plates of the last such record within the span (empty if none).
    pub plates: Vec<Plate>,
    /// The restored entries' payloads with their host times, kept when the file is rewritten.
    recent: VecDeque<(u64, Vec<u8>)>,
}

/// Reads a journal file's bytes as of host time `now_ns`: every well-framed, checksummed and
/// plausible entry from the last [`JOURNAL_SPAN`] (and none from further than a span in the
/// future: a clock stepped back), up to the first torn or corrupt record. The file is the
/// daemon's own, but it is read back as input: arbitrary bytes give what they validly hold, never
/// a panic, and no allocation beyond [`MAX_RECORD_BYTES`] per record.
pub fn read_journal(bytes: &[u8], now_ns: u64) -> JournalContents {
    let from_ns = now_ns.saturating_sub(span_ns());
    let to_ns = now_ns.saturating_add(span_ns());
    let mut out = JournalContents::default();
    let mut rest = bytes;
    while !rest.is_empty() {
        let Some((payload, after)) = split_record(rest) else {
            out.torn = true;
            break;
        };
        rest = after;
        let Ok(entry) = postcard::from_bytes::<Entry>(payload) else {
            out.torn = true;
            break;
        };
        let t = entry.time_ns();
        if t < from_ns || t > to_ns {
            continue;
        }
        if !entry.is_plausible() {
            out.rejected += 1;
            continue;
        }
        out.recent.push_back((t, payload.to_vec()));
        match entry {
            Entry::Plates(p) => out.plates = p.plates.into_iter().map(Plate::from).collect(),
            e => out.restored.extend(e.into_merged()),
        }
    }
    out
}

/// How far from 1 a unit vector's norm may be in an entry (f64 round trip is exact; this allows
/// for a normal normalised in single steps).
const UNIT_NORM_TOLERANCE: f64 = 1e-6;

fn finite<'a>(values: impl IntoIterator<Item = &'a f64>) -> bool {
    values.into_iter().all(|v| v.is_finite())
}

fn is_unit(v: &Vector3<f64>) -> bool {
    finite(v.iter()) && (v.norm() - 1.0).abs() <= UNIT_NORM_TOLERANCE
}

fn is_pose(p: &Isometry3<f64>) -> bool {
    finite(p.translation.vector.iter())
        && finite(p.rotation.coords.iter())
        && (p.rotation.coords.norm() - 1.0).abs() <= UNIT_NORM_TOLERANCE
}

fn is_return(p: &LidarPoint) -> bool {
    finite(p.p_in_lidar.iter())
        && finite(p.beam_origin_in_lidar.iter())
        && is_unit(&p.beam_direction_in_lidar)
        && p.range_m.is_finite()
        && p.range_m >= 0.0
}

fn is_plane(p: &PlaneFit) -> bool {
    is_unit(&p.normal)
        && p.d_m.is_finite()
        && finite(p.covariance.iter())
        && p.rms_m.is_finite()
        && p.rms_m >= 0.0
}

impl BoardRec {
    fn is_plausible(&self) -> bool {
        !self.corners.is_empty()
            && self.residuals_px.len() == self.corners.len()
            && self.corners.iter().all(|c| finite(c.pixel.iter()))
            && self.residuals_px.iter().all(|r| finite(r.iter()))
            && is_pose(&self.camera_from_board)
            && finite(self.covariance.iter())
            && finite(self.plane_covariance.iter())
            && is_unit(&self.plane_normal)
            && finite(&[
                self.plane_d_m,
                self.sigma_px,
                self.sigma_px_estimated,
                self.reprojection_rms_px,
                self.cost_px2,
            ])
            && self.sigma_px > 0.0
            && self
                .alternative
                .as_ref()
                .is_none_or(|(pose, cost)| is_pose(pose) && cost.is_finite())
    }
}

impl ScanBoardRec {
    fn is_plausible(&self) -> bool {
        !self.points.is_empty()
            && self.points.iter().all(is_return)
            && self.edge_points.iter().all(is_return)
            && is_plane(&self.plane)
            && self.sigma_range_m.is_finite()
            && self.sigma_range_m > 0.0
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
    // Last: the variants before it keep their tags.
    Plates(PlatesRec),
}

impl Entry {
    fn time_ns(&self) -> u64 {
        match self {
            Entry::Frame(f) => f.host_time_ns,
            Entry::Scan(s) => s.arrival_host_ns,
            Entry::Plates(p) => p.arrival_host_ns,
        }
    }

    /// Whether the content is what a stage writes (see [`JournalContents::rejected`]).
    fn is_plausible(&self) -> bool {
        match self {
            Entry::Frame(f) => f.board.as_ref().is_none_or(BoardRec::is_plausible),
            Entry::Scan(s) => s.board.as_ref().is_none_or(ScanBoardRec::is_plausible),
            Entry::Plates(p) => p.plates.iter().all(|r| Plate::from(*r).is_plausible()),
        }
    }

    /// The stage output an entry holds (`None` for the tracker's plates).
    fn into_merged(self) -> Option<Merged> {
        match self {
            Entry::Frame(f) => Some(Merged::Frame(f.into())),
            Entry::Scan(s) => Some(Merged::Scan(s.into())),
            Entry::Plates(_) => None,
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct PlatesRec {
    arrival_host_ns: u64,
    plates: Vec<PlateRec>,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct PlateRec {
    normal: Vector3<f64>,
    d_m: f64,
    centre_m: Vector3<f64>,
    since_ns: u64,
    last_ns: u64,
    arrived: bool,
}

impl From<&Plate> for PlateRec {
    fn from(p: &Plate) -> Self {
        PlateRec {
            normal: p.plane.normal,
            d_m: p.plane.d,
            centre_m: p.centre_m,
            since_ns: p.since_ns,
            last_ns: p.last_ns,
            arrived: p.arrived,
        }
    }
}

impl From<PlateRec> for Plate {
    fn from(r: PlateRec) -> Self {
        Plate {
            plane: crate::lidar::Plane {
                normal: r.normal,
                d: r.d_m,
            },
            centre_m: r.centre_m,
            since_ns: r.since_ns,
            last_ns: r.last_ns,
            arrived: r.arrived,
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

    /// The LiDAR tracker's plates come back as last journaled (not as a stage output), and an
    /// implausible plate record is skipped.
    #[test]
    fn reopened_journal_gives_back_the_last_plates() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("j");
        let mut rng = SynthRng::new(11);
        let t = 1_800_000_000_000_000_000u64;
        let plate = |k: u64, arrived: bool| Plate {
            plane: crate::lidar::Plane {
                normal: Vector3::new(0.1 * k as f64, 0.2, 1.0).normalize(),
                d: 1.5 + k as f64,
            },
            centre_m: Vector3::new(1.0, 0.1 * k as f64, -0.2),
            since_ns: t - k * 1_000_000_000,
            last_ns: t + k,
            arrived,
        };
        let (mut j, _) = Journal::open(&path, t);
        assert!(j.restored_plates().is_empty());
        let s = scan(&mut rng, t, true);
        j.record_scan(&s);
        j.record_plates(t, &[plate(1, false)]);
        j.record_scan(&scan(&mut rng, t + 100_000_000, true));
        let last = [plate(2, true), plate(3, false)];
        j.record_plates(t + 100_000_000, &last);
        drop(j);
        let (j, restored) = Journal::open(&path, t + 1_000_000_000);
        assert_eq!(restored.len(), 2);
        assert_eq!(j.restored_plates(), &last);
        // A non-unit normal is not a plate: that record is skipped, the one before it stands.
        let (mut j, _) = Journal::open(&path, t + 1_000_000_000);
        let mut bad = plate(4, true);
        bad.plane.normal *= 2.0;
        j.record_plates(t + 200_000_000, &[bad]);
        drop(j);
        let (j, _) = Journal::open(&path, t + 1_000_000_000);
        assert_eq!(j.restored_plates(), &last);
    }

    /// A journal whose directory is gone is off, and recording into it is harmless.
    #[test]
    fn unwritable_journal_is_off() {
        let (mut j, restored) = Journal::open(Path::new("/nonexistent/dir/j"), 1);
        assert!(restored.is_empty());
        assert!(!j.is_on());
        j.record_frame(&frame(&mut SynthRng::new(1), 1, true));
    }

    /// Frames and scans (with and without a board) alternating, `n` of them, 0.1 s apart.
    fn entries(rng: &mut SynthRng, t0: u64, n: u64) -> Vec<Merged> {
        (0..n)
            .map(|k| {
                let t = t0 + k * 100_000_000;
                let board = k % 4 != 3;
                if k % 2 == 0 {
                    Merged::Frame(frame(rng, t, board))
                } else {
                    Merged::Scan(scan(rng, t, board))
                }
            })
            .collect()
    }

    fn entry_of(m: &Merged) -> Entry {
        match m {
            Merged::Frame(f) => Entry::Frame(FrameRec::from(f)),
            Merged::Scan(s) => Entry::Scan(ScanRec::from(s)),
        }
    }

    fn record_of(m: &Merged) -> Vec<u8> {
        frame_record(&postcard::to_allocvec(&entry_of(m)).unwrap())
    }

    /// A checksummed entry whose content no stage writes is skipped; the others come back.
    #[test]
    fn implausible_entries_are_skipped_and_the_rest_kept() {
        let mut rng = SynthRng::new(11);
        let t0 = 1_800_000_000_000_000_000u64;
        let good = entries(&mut rng, t0, 4);
        type Spoil = fn(&mut Entry);
        let spoils: [(&str, Spoil); 6] = [
            ("NaN pixel", |e| {
                if let Entry::Frame(FrameRec { board: Some(b), .. }) = e {
                    b.corners[0].pixel.x = f64::NAN;
                }
            }),
            ("residuals of fewer corners", |e| {
                if let Entry::Frame(FrameRec { board: Some(b), .. }) = e {
                    b.residuals_px.pop();
                }
            }),
            ("a rotation that is not one", |e| {
                if let Entry::Frame(FrameRec { board: Some(b), .. }) = e {
                    b.camera_from_board.rotation = nalgebra::UnitQuaternion::new_unchecked(
                        nalgebra::Quaternion::new(2.0, 0.0, 0.0, 0.0),
                    );
                }
            }),
            ("infinite range", |e| {
                if let Entry::Scan(ScanRec { board: Some(b), .. }) = e {
                    b.points[3].range_m = f64::INFINITY;
                }
            }),
            ("a normal that is not unit", |e| {
                if let Entry::Scan(ScanRec { board: Some(b), .. }) = e {
                    b.plane.normal *= 2.0;
                }
            }),
            ("no returns", |e| {
                if let Entry::Scan(ScanRec { board: Some(b), .. }) = e {
                    b.points.clear();
                }
            }),
        ];
        for (what, spoil) in spoils {
            let mut bytes = Vec::new();
            // good[0], good[1] as written; one spoiled copy of the frame or scan with a board;
            // good[2], good[3].
            for m in &good[..2] {
                bytes.extend(record_of(m));
            }
            let mut bad = entry_of(
                if what.contains("range") || what.contains("normal") || what.contains("returns") {
                    &good[1]
                } else {
                    &good[0]
                },
            );
            spoil(&mut bad);
            bytes.extend(frame_record(&postcard::to_allocvec(&bad).unwrap()));
            for m in &good[2..] {
                bytes.extend(record_of(m));
            }
            let got = read_journal(&bytes, t0 + 1_000_000_000);
            assert_eq!((got.rejected, got.torn), (1, false), "{what}");
            assert_eq!(got.restored.len(), 4, "{what}");
            for (a, b) in got.restored.iter().zip(&good) {
                assert!(same(a, b), "{what}");
            }
        }
    }

    /// Arbitrary damage to a journal (flipped bytes, cuts, spliced copies; half the cases
    /// re-checksummed so the decoding of garbage content is reached): never a panic; what comes
    /// back is plausible; every record wholly before the first damaged byte comes back exactly;
    /// and the hold tracker takes what comes back.
    #[test]
    fn damaged_journals_give_their_intact_prefix_and_only_plausible_entries() {
        let board = crate::board::Board::from_toml_str(
            include_str!("../../config/boards/a3_9x6_40mm.toml"),
            "a3_9x6_40mm.toml",
        )
        .unwrap();
        let t0 = 1_800_000_000_000_000_000u64;
        let now = t0 + 3_000_000_000;
        for seed in 0..200u64 {
            let mut rng = SynthRng::new(seed);
            let good = entries(&mut rng, t0, 12);
            let records: Vec<Vec<u8>> = good.iter().map(record_of).collect();
            let mut bytes: Vec<u8> = records.concat();
            let first_damage;
            let pick =
                |rng: &mut SynthRng, n: usize| (rng.uniform() * n as f64) as usize % n.max(1);
            match seed % 4 {
                0 => {
                    // Flipped bytes.
                    let at = pick(&mut rng, bytes.len());
                    first_damage = at;
                    for _ in 0..1 + pick(&mut rng, 8) {
                        let k = at + pick(&mut rng, bytes.len() - at);
                        bytes[k] ^= 1 << pick(&mut rng, 8);
                    }
                }
                1 => {
                    // A cut (a torn tail).
                    let at = pick(&mut rng, bytes.len());
                    first_damage = at;
                    bytes.truncate(at);
                }
                _ => {
                    // Garbage content behind valid framing: a record's payload with bytes
                    // changed, or a slice of another record as payload, re-checksummed.
                    let r = pick(&mut rng, records.len());
                    let before: usize = records[..r].iter().map(Vec::len).sum();
                    first_damage = before;
                    let mut payload = records[r][RECORD_HEADER_BYTES..].to_vec();
                    if seed % 4 == 2 {
                        for _ in 0..1 + pick(&mut rng, 6) {
                            let k = pick(&mut rng, payload.len());
                            payload[k] = (rng.uniform() * 256.0) as u8;
                        }
                    } else {
                        let other = &records[pick(&mut rng, records.len())];
                        let a = pick(&mut rng, other.len());
                        payload = other[a..].to_vec();
                    }
                    let mut out = records[..r].concat();
                    out.extend(frame_record(&payload));
                    for rec in &records[r + 1..] {
                        out.extend(rec);
                    }
                    bytes = out;
                }
            }
            let got = read_journal(&bytes, now);
            let intact = records
                .iter()
                .scan(0usize, |end, r| {
                    *end += r.len();
                    Some(*end)
                })
                .take_while(|end| *end <= first_damage)
                .count();
            assert!(got.restored.len() >= intact, "seed {seed}");
            for (a, b) in got.restored.iter().zip(&good[..intact]) {
                assert!(same(a, b), "seed {seed}");
            }
            for m in &got.restored {
                assert!(entry_of(m).is_plausible(), "seed {seed}");
            }
            let mut tracker = crate::solve::hold::HoldTracker::new(
                &board,
                crate::solve::hold::HoldConfig::default(),
            );
            for m in got.restored {
                match m {
                    Merged::Frame(d) => {
                        tracker.push_camera(d);
                    }
                    Merged::Scan(s) => {
                        for p in &s.packets {
                            tracker.observe_packet(*p);
                        }
                        tracker.push_scan(s.scan);
                    }
                }
            }
            tracker.finish();
        }
    }
}
