//! The LiDAR stage: one assembled Ouster scan → a [`LidarBoardScan`] (the board's returns and
//! plane, if the extractor finds it) plus every packet's (sensor, host) time pair for the clock.
//!
//! The adapter from the driver's staggered `LidarScan` to the extractor's destaggered
//! [`ScanView`] is private here until the shared one (`src/lidar/adapter.rs`) lands; it follows
//! the SDK's `destagger`: pixel (r, c) of the staggered image goes to column
//! `(c + pixel_shift_by_row[r]) mod width`, and `xyz = range · direction + offset` per pixel.

use crate::board::Board;
use crate::lidar::{ExtractConfig, Extractor, LidarError, ScanView};
use crate::solve::pairing::{LidarBoardScan, PacketTime, ScanBoard};
use crate::solve::{LidarPoint, PlaneFit};
use nalgebra::Vector3;
use ouster::{LidarScan, SensorInfo, XyzLut};

/// Millimetres to metres.
const MM_TO_M: f64 = 1e-3;

/// Why the stage could not be built or a scan not searched.
#[derive(Debug, thiserror::Error)]
pub enum LidarStageError {
    /// The metadata's table and the scans disagree in size.
    #[error("scan is {height}×{width}, the metadata says {meta_height}×{meta_width}")]
    ShapeMismatch {
        /// Scan rows.
        height: usize,
        /// Scan columns.
        width: usize,
        /// Metadata rows.
        meta_height: usize,
        /// Metadata columns.
        meta_width: usize,
    },
    /// The extractor refused the view.
    #[error("extractor: {0}")]
    Extract(#[from] LidarError),
}

/// Scan in, board scan and packet times out. Holds the destaggered beam table and the buffers it
/// reuses from scan to scan.
#[derive(Debug)]
pub struct LidarStage {
    extractor: Extractor,
    sigma_range_m: f64,
    width: usize,
    height: usize,
    shifts: Vec<i32>,
    columns_per_packet: usize,
    beam_dir: Vec<[f32; 3]>,
    beam_origin_m: Vec<[f32; 3]>,
    // Per-scan buffers.
    range_mm: Vec<u32>,
    range_m: Vec<f32>,
    xyz_m: Vec<[f32; 3]>,
}

/// Destaggers three staggered f32 planes into one destaggered array of triples.
fn destagger_triples(planes: [&[f32]; 3], width: usize, shifts: &[i32]) -> Vec<[f32; 3]> {
    let mut out: [Vec<f32>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    for (plane, o) in planes.iter().zip(out.iter_mut()) {
        LidarScan::destagger(plane, width, shifts, o);
    }
    let [x, y, z] = out;
    x.into_iter()
        .zip(y)
        .zip(z)
        .map(|((x, y), z)| [x, y, z])
        .collect()
}

impl LidarStage {
    /// A stage for the sensor `info` (its beam table and pixel shifts), looking for `board`.
    /// `columns_per_packet` is the packet format's.
    pub fn new(
        info: &SensorInfo,
        board: &Board,
        config: ExtractConfig,
        columns_per_packet: usize,
    ) -> Self {
        let lut = XyzLut::new(info);
        let shifts = info.pixel_shift_by_row.clone();
        LidarStage {
            sigma_range_m: config.range_sigma_m,
            extractor: Extractor::new(board, config),
            width: lut.width,
            height: lut.height,
            beam_dir: destagger_triples(lut.directions_f32(), lut.width, &shifts),
            beam_origin_m: destagger_triples(lut.offsets_f32(), lut.width, &shifts),
            shifts,
            columns_per_packet: columns_per_packet.max(1),
            range_mm: Vec::new(),
            range_m: Vec::new(),
            xyz_m: Vec::new(),
        }
    }

    /// The (sensor, host) time of every packet of `scan`: the sensor time of a packet is its last
    /// valid column's (the one measured just before it left).
    pub fn packet_times(&self, scan: &LidarScan) -> Vec<PacketTime> {
        scan.packet_host_time_ns
            .iter()
            .enumerate()
            .filter(|(_, h)| **h != 0)
            .filter_map(|(slot, &host_ns)| {
                let start = slot.checked_mul(self.columns_per_packet)?;
                let cols = scan
                    .timestamps_ns
                    .get(start..start.saturating_add(self.columns_per_packet))?;
                let sensor_ns = cols.iter().rev().copied().find(|&t| t != 0)?;
                Some(PacketTime { sensor_ns, host_ns })
            })
            .collect()
    }

    /// Searches `scan` for the board. `Ok(None)`: the scan has no packet with a valid column.
    pub fn process(
        &mut self,
        scan: &LidarScan,
    ) -> Result<Option<(LidarBoardScan, Vec<PacketTime>)>, LidarStageError> {
        if scan.width != self.width || scan.height != self.height {
            return Err(LidarStageError::ShapeMismatch {
                height: scan.height,
                width: scan.width,
                meta_height: self.height,
                meta_width: self.width,
            });
        }
        let packets = self.packet_times(scan);
        let (Some(&first_packet), Some(&last_packet)) = (packets.first(), packets.last()) else {
            return Ok(None);
        };
        LidarScan::destagger(&scan.range, self.width, &self.shifts, &mut self.range_mm);
        self.range_m.clear();
        self.range_m.extend(
            self.range_mm
                .iter()
                .map(|&r| (f64::from(r) * MM_TO_M) as f32),
        );
        self.xyz_m.clear();
        self.xyz_m.extend(
            self.range_m
                .iter()
                .zip(self.beam_dir.iter().zip(&self.beam_origin_m))
                .map(|(&r, (d, o))| [o[0] + r * d[0], o[1] + r * d[1], o[2] + r * d[2]]),
        );
        let view = ScanView {
            height: self.height,
            width: self.width,
            range_m: &self.range_m,
            xyz_m: &self.xyz_m,
            beam_dir: &self.beam_dir,
            beam_origin_m: &self.beam_origin_m,
            reflectivity: None,
            column_time_ns: &scan.timestamps_ns,
        };
        let found = self.extractor.extract(&view, None)?;
        let board = found.map(|det| {
            let points = self.points(&det.inliers);
            let edge_points = self.points(&det.edge_pixels);
            let mut column_sensor_ns: Vec<u64> = det
                .inliers
                .iter()
                .filter_map(|&i| self.column_time(scan, i as usize))
                .collect();
            column_sensor_ns.sort_unstable();
            column_sensor_ns.dedup();
            ScanBoard {
                column_sensor_ns,
                points,
                edge_points,
                plane: PlaneFit {
                    normal: det.fit.plane.normal,
                    d_m: det.fit.plane.d,
                    covariance: det.fit.covariance,
                    rms_m: det.fit.rms_range_m,
                },
                sigma_range_m: self.sigma_range_m,
            }
        });
        Ok(Some((
            LidarBoardScan {
                first_packet,
                last_packet,
                board,
            },
            packets,
        )))
    }

    /// The sensor time of destaggered pixel `i`: its column came from measurement id
    /// `(c − shift) mod width` (0 = no valid column).
    fn column_time(&self, scan: &LidarScan, i: usize) -> Option<u64> {
        let w = self.width;
        let (row, col) = (i.checked_div(w)?, i.checked_rem(w)?);
        let shift = i64::from(self.shifts.get(row).copied().unwrap_or(0));
        let wi = w as i64;
        let id = ((col as i64 - shift) % wi + wi) % wi;
        let t = *scan.timestamps_ns.get(usize::try_from(id).ok()?)?;
        (t != 0).then_some(t)
    }

    /// The destaggered pixels `indices` as LiDAR points (pixels without a return are skipped).
    fn points(&self, indices: &[u32]) -> Vec<LidarPoint> {
        indices
            .iter()
            .filter_map(|&i| {
                let i = i as usize;
                let r = f64::from(*self.range_m.get(i)?);
                if r <= 0.0 {
                    return None;
                }
                let d = self.beam_dir.get(i)?;
                let o = self.beam_origin_m.get(i)?;
                let dir = Vector3::new(f64::from(d[0]), f64::from(d[1]), f64::from(d[2]));
                let origin = Vector3::new(f64::from(o[0]), f64::from(o[1]), f64::from(o[2]));
                Some(LidarPoint {
                    p_in_lidar: origin + dir * r,
                    beam_origin_in_lidar: origin,
                    beam_direction_in_lidar: dir,
                    range_m: r,
                })
            })
            .collect()
    }
}
