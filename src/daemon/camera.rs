//! The camera driver process in replay: every frame of the recording's frame directory, in order,
//! as 8-bit grey into a loaned shared-memory slice, then an end-of-stream message. Frames that do
//! not decode are skipped with a warning, as `calibrate` skips them.

use super::{DaemonError, PEER_WAIT_TIMEOUT, Pace, wait_for};
use crate::ipc::{CameraFrameHeader, FLAG_END_OF_STREAM, Ipc, IpcConfig, IpcError, Role};
use std::path::Path;
use std::time::Duration;

/// Initial slice size of the frame publisher (a 1280×800 grey frame); larger frames grow it.
const INITIAL_FRAME_BYTES: usize = 1280 * 800;

/// What a replay driver sent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DriverSummary {
    /// Samples published.
    pub published: u64,
    /// Inputs skipped (undecodable frames, rejected packets).
    pub skipped: u64,
}

/// Replays the frames of `frames_dir` until the end, then waits until the detector has left (the
/// samples live in this process's segment until they are read).
pub fn run_replay(
    config: &IpcConfig,
    frames_dir: &Path,
    pace: Pace,
) -> Result<DriverSummary, DaemonError> {
    let ipc = Ipc::open(config, Role::Camera)?;
    let mut source =
        ::camera::replay::ReplaySource::open(frames_dir, ::camera::source::FrameOptions::default())
            .map_err(|e| {
                DaemonError::Input(crate::pipeline::PipelineError::Frames {
                    path: frames_dir.to_path_buf(),
                    message: e.to_string(),
                })
            })?;
    let mut publisher = ipc.camera_publisher(INITIAL_FRAME_BYTES)?;
    if !wait_for(&ipc, PEER_WAIT_TIMEOUT, || publisher.subscriber_count() > 0)? {
        return Err(stopped_or(&ipc, "camera"));
    }
    let mut summary = DriverSummary::default();
    while ipc.keep_running() {
        // Borrowed from the source's reused buffers: one copy, into the loaned sample.
        let frame = match source.next_frame_ref() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => {
                tracing::warn!(error = %e, "skipping camera frame");
                summary.skipped += 1;
                continue;
            }
        };
        pace.wait_until_due(frame.t_ns, &ipc);
        publish_grey(
            &mut publisher,
            FrameMeta {
                t_ns: frame.t_ns,
                sequence: frame.sequence,
                width: frame.width,
                height: frame.height,
            },
            frame.grey,
        )?;
        summary.published += 1;
    }
    if !ipc.keep_running() {
        return Err(DaemonError::Stopped);
    }
    publish_end(&mut publisher)?;
    // Keep the segment alive until the detector has read everything and left.
    wait_for(&ipc, Duration::MAX, || publisher.subscriber_count() == 0)?;
    tracing::info!(
        published = summary.published,
        skipped = summary.skipped,
        "camera replay done"
    );
    Ok(summary)
}

/// Sends the end-of-stream message (a 1×1 placeholder frame flagged as the last).
pub fn publish_end(publisher: &mut crate::ipc::CameraPublisher) -> Result<(), DaemonError> {
    publisher.publish_with(1, |h, bytes| {
        *h = CameraFrameHeader {
            width: 1,
            height: 1,
            grey_stride: 1,
            flags: FLAG_END_OF_STREAM,
            ..CameraFrameHeader::default()
        };
        bytes.fill(0);
        Ok::<(), IpcError>(())
    })?;
    Ok(())
}

/// The error for a peer wait that ended without the peer: a stop request or a timeout.
pub(crate) fn stopped_or(ipc: &Ipc, what: &'static str) -> DaemonError {
    if ipc.stop_flag().is_set() {
        DaemonError::Stopped
    } else {
        DaemonError::NoPeer {
            what,
            peer: "subscriber",
            timeout: PEER_WAIT_TIMEOUT,
        }
    }
}

/// Publishes one frame's grey plane.
pub fn publish_frame(
    publisher: &mut crate::ipc::CameraPublisher,
    frame: &::camera::Frame,
) -> Result<(), DaemonError> {
    publish_grey(
        publisher,
        FrameMeta {
            t_ns: frame.t_ns,
            sequence: frame.sequence,
            width: frame.width,
            height: frame.height,
        },
        &frame.grey,
    )
}

/// What the header of a published frame says about it.
#[derive(Debug, Clone, Copy)]
pub struct FrameMeta {
    /// Capture time, ns.
    pub t_ns: u64,
    /// Sequence number.
    pub sequence: u64,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
}

/// Publishes a grey plane (`width` bytes a row, tightly packed).
pub fn publish_grey(
    publisher: &mut crate::ipc::CameraPublisher,
    meta: FrameMeta,
    grey_in: &[u8],
) -> Result<(), DaemonError> {
    let header = CameraFrameHeader {
        capture_time_ns: meta.t_ns,
        sequence: meta.sequence,
        width: meta.width,
        height: meta.height,
        grey_stride: meta.width,
        ..CameraFrameHeader::default()
    };
    publisher.publish_with(grey_in.len(), |h, bytes| {
        *h = header;
        let (grey, _) = h.split_mut(bytes)?;
        if grey.len() != grey_in.len() {
            return Err(IpcError::Malformed {
                service: "planecal/CameraFrame",
                detail: format!(
                    "frame {} has {} grey bytes for {}×{}",
                    meta.t_ns,
                    grey_in.len(),
                    meta.width,
                    meta.height
                ),
            });
        }
        grey.copy_from_slice(grey_in);
        Ok::<(), IpcError>(())
    })?;
    Ok(())
}
