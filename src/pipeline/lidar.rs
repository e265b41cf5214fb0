//! The LiDAR stage: one assembled Ouster scan → a [`LidarBoardScan`] (the board's returns and
//! plane, if the extractor finds it) plus every packet's (sensor, host) time pair for the clock.
//!
//! The driver's staggered `LidarScan` becomes the extractor's destaggered view through the shared
//! [`Adapter`] (`src/lidar/adapter.rs`), the same one `planecal inspect scan` uses. The board is
//! found by the [`Tracker`] (the extractor's candidates, ranked by what moved in front of the
//! background, and a plate that has stood where it is since it was first seen left out after
//! [`crate::lidar::tracker::STATIC_AFTER_S`]), so a stage's result depends on the scans before
//! it: `calibrate` and the detector give it the same scans in the same (capture) order.
//!
//! With a known extrinsic the caller passes the board predicted from the camera's pose
//! ([`crate::pipeline::prior::Predictor`]): a candidate inside it is the board. Both callers search
//! a scan where the merged stream of frames and scans releases it, so the camera detections
//! before it are the same offline and in the detector.

use crate::board::Board;
use crate::lidar::adapter::{Adapter, AdapterError};
use crate::lidar::{BoardPrior, ExtractConfig, Extractor, LidarError, Tracker};
use crate::solve::pairing::{LidarBoardScan, PacketTime, ScanBoard};
use crate::solve::{LidarPoint, PlaneFit};
use nalgebra::Vector3;
use ouster::{LidarScan, SensorInfo, XyzLut};

/// Why the stage could not be built or a scan not searched.
#[derive(Debug, thiserror::Error)]
pub enum LidarStageError {
    /// The metadata's table and the scans disagree (shape, channels).
    #[error("scan adapter: {0}")]
    Adapt(#[from] AdapterError),
    /// The extractor refused the view.
    #[error("extractor: {0}")]
    Extract(#[from] LidarError),
}

/// Scan in, board scan and packet times out. Holds the adapter (destaggered beam table and the
/// buffers it reuses from scan to scan) and the tracker.
#[derive(Debug)]
pub struct LidarStage {
    tracker: Tracker,
    adapter: Adapter,
    columns_per_packet: usize,
}

impl LidarStage {
    /// A stage for the sensor `info` (its beam table and pixel shifts), looking for `board`.
    /// `columns_per_packet` is the packet format's.
    pub fn new(
        info: &SensorInfo,
        board: &Board,
        config: ExtractConfig,
        columns_per_packet: usize,
    ) -> Result<Self, LidarStageError> {
        let lut = XyzLut::new(info);
        Ok(LidarStage {
            tracker: Tracker::new(Extractor::new(board, config)),
            adapter: Adapter::new(info, &lut)?,
            columns_per_packet: columns_per_packet.max(1),
        })
    }

    /// The tracker's plate memory (for the detector's journal).
    pub fn plates(&self) -> &[crate::lidar::tracker::Plate] {
        self.tracker.plates()
    }

    /// Restores the tracker's plate memory (a restarted detector's, from its journal).
    pub fn restore_plates(&mut self, plates: &[crate::lidar::tracker::Plate]) {
        self.tracker.restore_plates(plates);
    }

    /// The extractor's configuration.
    pub fn config(&self) -> &ExtractConfig {
        self.tracker.config()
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

    /// Searches `scan` for the board (the scans before it are the tracker's history), preferring
    /// a candidate inside `prior`. `Ok(None)`: the scan has no packet with a valid column.
    pub fn process(
        &mut self,
        scan: &LidarScan,
        prior: Option<&BoardPrior>,
    ) -> Result<Option<(LidarBoardScan, Vec<PacketTime>)>, LidarStageError> {
        let packets = self.packet_times(scan);
        let (Some(&first_packet), Some(&last_packet)) = (packets.first(), packets.last()) else {
            return Ok(None);
        };
        let view = self.adapter.adapt(scan)?;
        let found = self.tracker.update_with_prior(&view, prior)?;
        // The noise the extractor assumed for this scan: the configured one, or the scan's own
        // where its returns show clearly more. The hold's plane covariance, the per-scan tremor
        // and the solver's plane-RMS gate are all in units of it; with the configured 1 cm on
        // 3 cm data every hold failed that gate (`planecal bench accuracy --recordings 20
        // --range-sigma-m 0.03`: 0 of 20 solved, no observation accepted).
        let sigma_range_m = self.tracker.config().range_sigma_m;
        if let Some(t) = &found {
            tracing::debug!(
                frame_id = scan.frame_id,
                centroid_m = ?t.detection.centroid_m,
                confidence = t.detection.quality.confidence,
                moved = t.moved_fraction,
                still_s = t.still_s,
                arrived = t.arrived,
                in_prior = t.in_prior,
                "lidar board"
            );
        }
        let board = found.map(|tracked| {
            let det = tracked.detection;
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
                sigma_range_m,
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

    /// The sensor time of destaggered pixel `i` (its staggered column's), `None` for a column
    /// that did not arrive.
    fn column_time(&self, scan: &LidarScan, i: usize) -> Option<u64> {
        let w = self.adapter.scan().width;
        let (row, col) = (i.checked_div(w)?, i.checked_rem(w)?);
        let id = self.adapter.measurement_id(row, col)?;
        let t = *scan.timestamps_ns.get(id)?;
        (t != 0).then_some(t)
    }

    /// The destaggered pixels `indices` as LiDAR points (pixels without a return are skipped).
    fn points(&self, indices: &[u32]) -> Vec<LidarPoint> {
        let view = self.adapter.scan();
        indices
            .iter()
            .filter_map(|&i| {
                let i = i as usize;
                let r = f64::from(*view.range_m.get(i)?);
                if r <= 0.0 {
                    return None;
                }
                let d = view.beam_dir.get(i)?;
                let o = view.beam_origin_m.get(i)?;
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
