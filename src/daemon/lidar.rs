//! The LiDAR driver process in replay: the capture's LiDAR packets assembled into scans exactly as
//! `calibrate` assembles them, each published as it completes (staggered planes plus the packets'
//! host times, see [`crate::ipc::LidarScanHeader`]), then an end-of-stream message.

use super::camera::{DriverSummary, stopped_or};
use super::recording::Recording;
use super::{DaemonError, PEER_WAIT_TIMEOUT, Pace, wait_for};
use crate::ipc::{
    FLAG_END_OF_STREAM, Ipc, IpcConfig, IpcError, LidarPublisher, LidarScanHeader, Role,
    SliceHeader,
};
use crate::pipeline::PipelineError;
use ouster::LidarScan;
use ouster::capture::CaptureReader;
use ouster::scan::{DatagramKind, classify};
use std::time::Duration;

/// The header and slice length of `scan`.
pub fn scan_header(
    scan: &LidarScan,
    serial: u64,
    init_id: u32,
) -> Result<LidarScanHeader, IpcError> {
    let u32_of = |v: usize, what: &str| {
        u32::try_from(v).map_err(|_| IpcError::Malformed {
            service: LidarScanHeader::SERVICE,
            detail: format!("{what} {v} does not fit the header"),
        })
    };
    Ok(LidarScanHeader {
        host_receive_time_ns: scan
            .packet_host_time_ns
            .iter()
            .copied()
            .filter(|&t| t != 0)
            .min()
            .unwrap_or(0),
        sensor_serial: serial,
        init_id,
        frame_id: scan.frame_id,
        height: u32_of(scan.height, "height")?,
        width: u32_of(scan.width, "width")?,
        valid_columns: u32_of(scan.valid_columns(), "valid columns")?,
        packets: u32_of(scan.packet_host_time_ns.len(), "packet slots")?,
        flags: 0,
        reserved: 0,
    })
}

/// Publishes one assembled scan (copying its planes into the loaned slice).
pub fn publish_scan(
    publisher: &mut LidarPublisher,
    scan: &LidarScan,
    serial: u64,
    init_id: u32,
) -> Result<(), DaemonError> {
    let header = scan_header(scan, serial, init_id)?;
    let len = header.payload_len()?;
    publisher.publish_with(len, |h, bytes| {
        *h = header;
        let v = h.view_mut(bytes)?;
        let copy_err = |what: &str, got: usize, want: usize| IpcError::Malformed {
            service: LidarScanHeader::SERVICE,
            detail: format!(
                "scan {}: {what} has {got} entries, expected {want}",
                scan.frame_id
            ),
        };
        macro_rules! copy {
            ($dst:expr, $src:expr, $what:literal) => {
                if $dst.len() != $src.len() {
                    return Err(copy_err($what, $src.len(), $dst.len()));
                }
                $dst.copy_from_slice(&$src);
            };
        }
        copy!(v.column_timestamps_ns, scan.timestamps_ns, "timestamps");
        copy!(
            v.packet_host_time_ns,
            scan.packet_host_time_ns,
            "packet times"
        );
        copy!(v.range_mm, scan.range, "range");
        copy!(v.column_status, scan.status, "status");
        copy!(v.reflectivity, scan.reflectivity, "reflectivity");
        Ok::<(), IpcError>(())
    })?;
    Ok(())
}

/// Sends the end-of-stream message (an empty scan with one packet slot, flagged as the last).
pub fn publish_end(publisher: &mut LidarPublisher) -> Result<(), DaemonError> {
    let header = LidarScanHeader {
        packets: 1,
        flags: FLAG_END_OF_STREAM,
        ..LidarScanHeader::default()
    };
    publisher.publish_with(header.payload_len()?, |h, bytes| {
        *h = header;
        bytes.fill(0);
        Ok::<(), IpcError>(())
    })?;
    Ok(())
}

/// Replays the capture of `rec` until its end, then waits until the detector has left.
pub fn run_replay(
    config: &IpcConfig,
    rec: &Recording,
    pace: Pace,
) -> Result<DriverSummary, DaemonError> {
    let ipc = Ipc::open(config, Role::Lidar)?;
    let mut batcher = rec.batcher()?;
    let capture_err = |source| {
        DaemonError::Input(PipelineError::Capture {
            path: rec.capture.clone(),
            source,
        })
    };
    let mut reader = CaptureReader::open(&rec.capture).map_err(capture_err)?;
    let mut scan = batcher.new_scan();
    let initial = scan_header(&scan, 0, 0)?.payload_len()?;
    let mut publisher = ipc.lidar_publisher(initial)?;
    if !wait_for(&ipc, PEER_WAIT_TIMEOUT, || publisher.subscriber_count() > 0)? {
        return Err(stopped_or(&ipc, "lidar"));
    }
    let (serial, init_id) = (rec.info.serial, rec.info.init_id);
    let mut summary = DriverSummary::default();
    loop {
        if !ipc.keep_running() {
            return Err(DaemonError::Stopped);
        }
        let Some(d) = reader.next().map_err(capture_err)? else {
            break;
        };
        let kind = classify(
            &rec.info,
            Some(batcher.format()),
            d.dst.port(),
            d.payload.len(),
        );
        if kind != DatagramKind::Lidar {
            continue;
        }
        let host_ns = d.host_time_ns;
        match batcher.push(d.payload, host_ns, &mut scan) {
            Ok(true) => {
                // A scan completes when the first packet of the next arrives: it is due then.
                pace.wait_until_due(host_ns, &ipc);
                publish_scan(&mut publisher, &scan, serial, init_id)?;
                summary.published += 1;
            }
            Ok(false) => {}
            Err(e) => {
                tracing::debug!(error = %e, "lidar packet rejected");
                summary.skipped += 1;
            }
        }
    }
    while batcher.flush(&mut scan) {
        publish_scan(&mut publisher, &scan, serial, init_id)?;
        summary.published += 1;
    }
    publish_end(&mut publisher)?;
    wait_for(&ipc, Duration::MAX, || publisher.subscriber_count() == 0)?;
    tracing::info!(
        published = summary.published,
        skipped = summary.skipped,
        "lidar replay done"
    );
    Ok(summary)
}
