//! The recording as the replay processes load it ([`Recording`], shared with
//! [`crate::pipeline::calibrate`]), and a pre-flight check the supervisor runs before it starts
//! any process, so a bad recording is an error naming the file and nothing is written.

use crate::pipeline::PipelineError;
pub use crate::pipeline::recording::Recording;
use ::camera::source::{FrameSource, NextFrame};
use ouster::capture::CaptureReader;
use ouster::scan::{DatagramKind, classify};
use std::time::Duration;

/// What the pre-flight check read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Preflight {
    /// Camera frame files.
    pub frames: usize,
    /// LiDAR scans assembled.
    pub scans: usize,
    /// Earliest host time in the recording (first frame or packet), ns.
    pub first_time_ns: u64,
}

/// Reads the whole capture and the first decodable frame, so that every input error surfaces
/// before a process starts. A capture that ends mid-record is refused (the daemon replays a
/// recording to validate it; `calibrate` uses the prefix with a warning).
pub fn preflight(rec: &Recording) -> Result<Preflight, super::DaemonError> {
    let mut batcher = rec.batcher()?;
    let capture_err = |source| PipelineError::Capture {
        path: rec.capture.clone(),
        source,
    };
    let mut reader = CaptureReader::open(&rec.capture).map_err(capture_err)?;
    let mut scan = batcher.new_scan();
    let mut scans = 0usize;
    let mut first_time_ns = u64::MAX;
    while let Some(d) = reader.next().map_err(capture_err)? {
        let kind = classify(
            &rec.info,
            Some(batcher.format()),
            d.dst.port(),
            d.payload.len(),
        );
        if kind != DatagramKind::Lidar {
            continue;
        }
        first_time_ns = first_time_ns.min(d.host_time_ns);
        if let Ok(true) = batcher.push(d.payload, d.host_time_ns, &mut scan) {
            scans += 1;
        }
    }
    while batcher.flush(&mut scan) {
        scans += 1;
    }
    if reader.counters().truncated {
        return Err(super::DaemonError::TruncatedCapture {
            path: rec.capture.clone(),
        });
    }
    if scans == 0 {
        return Err(super::DaemonError::Input(PipelineError::NoScans {
            capture: rec.capture.clone(),
            metadata: rec.metadata.clone(),
        }));
    }
    let mut source = rec.frames()?;
    let frames = source.frame_files().len();
    if frames == 0 {
        return Err(super::DaemonError::Input(PipelineError::NoFrames {
            path: rec.frames_dir.clone(),
        }));
    }
    let mut first_error = None;
    let mut decoded = false;
    loop {
        match source.next_frame(Duration::ZERO) {
            Ok(NextFrame::Frame(f)) => {
                first_time_ns = first_time_ns.min(f.t_ns);
                decoded = true;
                break;
            }
            Ok(_) => break,
            Err(e) => {
                first_error.get_or_insert_with(|| e.to_string());
            }
        }
    }
    if !decoded {
        return Err(super::DaemonError::Input(
            PipelineError::UndecodableFrames {
                path: rec.frames_dir.clone(),
                count: frames,
                first: first_error.unwrap_or_default(),
            },
        ));
    }
    Ok(Preflight {
        frames,
        scans,
        first_time_ns,
    })
}
