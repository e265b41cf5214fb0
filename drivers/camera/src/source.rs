//! The one trait every frame source implements: live V4L2, directory replay, synthetic.

use std::path::PathBuf;
use std::time::Duration;

use crate::frame::{Frame, FrameHeader};

/// What a source returned.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NextFrame {
    /// A frame.
    Frame(Frame),
    /// No frame arrived within the timeout (live sources only); call again.
    TimedOut,
    /// The source has no more frames (replay, synthetic); every later call says so too.
    EndOfStream,
}

/// What [`FrameSource::next_frame_into`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NextFrameInto {
    /// A frame was written into the caller's buffers.
    Frame(FrameHeader),
    /// No frame arrived within the timeout; call again.
    TimedOut,
    /// No more frames.
    EndOfStream,
}

/// Counters every source keeps, for status and diagnostics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SourceCounters {
    /// Frames delivered.
    pub frames: u64,
    /// Frames the driver dropped (gaps in the V4L2 sequence) or buffers flagged as corrupt.
    pub dropped: u64,
    /// Buffers or files that failed to decode (each also returned as an error).
    pub decode_errors: u64,
    /// Replay: files in the frame directory whose name is not `<t_ns>.png|.jpg|.jpeg|.pgm`.
    pub skipped_files: u64,
    /// Frames stamped from the dequeue time because the driver's timestamp was unusable.
    pub timestamp_fallbacks: u64,
    /// Successful reconnects after the device went away.
    pub reconnects: u64,
}

/// Why a source could not deliver.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// No such device node, or no device with that name.
    #[error("camera {device}: no such device ({detail})")]
    DeviceNotFound {
        /// Path or name asked for.
        device: String,
        /// What was looked at.
        detail: String,
    },
    /// The device is in use by another process (EBUSY on S_FMT / REQBUFS / STREAMON).
    #[error("camera {device}: device busy (another process is capturing from it)")]
    DeviceBusy {
        /// Path of the device.
        device: String,
    },
    /// No permission to open the device node.
    #[error("camera {device}: permission denied (is the user in the 'video' group?)")]
    PermissionDenied {
        /// Path of the device.
        device: String,
    },
    /// The device is not a video capture device.
    #[error("camera {device}: not a video capture device ({detail})")]
    NotCapture {
        /// Path of the device.
        device: String,
        /// What it is.
        detail: String,
    },
    /// No advertised mode fits the request.
    #[error("camera {device}: {source}")]
    Negotiate {
        /// Path of the device.
        device: String,
        /// The negotiation failure, listing what the device offers.
        source: crate::negotiate::NegotiateError,
    },
    /// The driver accepted a different format than asked (VIDIOC_S_FMT adjusts silently).
    #[error("camera {device}: asked for {asked}, the driver set {got}")]
    FormatRejected {
        /// Path of the device.
        device: String,
        /// What was requested.
        asked: String,
        /// What the driver set.
        got: String,
    },
    /// The device went away and did not come back within the retry policy.
    #[error(
        "camera {device}: disconnected and not back after {attempts} reconnect attempts: {last_error}"
    )]
    Disconnected {
        /// Path or name of the device.
        device: String,
        /// Attempts made.
        attempts: u32,
        /// The last error seen.
        last_error: String,
    },
    /// Another I/O error from the device.
    #[error("camera {device}: {op}: {source}")]
    Io {
        /// Path of the device.
        device: String,
        /// The operation (ioctl) that failed.
        op: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// A captured buffer did not convert (truncated, corrupt MJPEG); the next call continues.
    #[error("camera {device}: frame {sequence}: {source}")]
    Convert {
        /// Path or name of the device.
        device: String,
        /// The frame's sequence number.
        sequence: u64,
        /// What was wrong.
        source: crate::convert::ConvertError,
    },
    /// Replay: the frame directory could not be read.
    #[error("frame directory {path}: {source}")]
    Directory {
        /// The directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Replay: one frame file could not be read or decoded; the next call continues with the next
    /// file, so the caller decides whether to skip it or stop.
    #[error("frame file {path}: {source}")]
    File {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        source: crate::still::StillError,
    },
    /// The caller's buffer for [`FrameSource::next_frame_into`] is not the frame's size.
    #[error(
        "frame {sequence} is {width}x{height}: the {plane} buffer holds {len} bytes, it needs {needed}"
    )]
    BufferSize {
        /// The frame's sequence number.
        sequence: u64,
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
        /// "grey" or "rgb".
        plane: &'static str,
        /// Bytes in the caller's buffer.
        len: usize,
        /// Bytes needed.
        needed: usize,
    },
    /// Synthetic: the generator produced an image of the wrong size.
    #[error("synthetic frame {index}: {detail}")]
    Synthetic {
        /// Index of the frame.
        index: u64,
        /// What was wrong.
        detail: String,
    },
}

/// A source of camera frames: live, replay or synthetic.
pub trait FrameSource {
    /// The next frame. Live sources block up to `timeout` and return [`NextFrame::TimedOut`]
    /// when nothing arrived; replay and synthetic sources return immediately and end with
    /// [`NextFrame::EndOfStream`]. An error about one frame (a corrupt file or buffer) does not end
    /// the stream: the next call continues.
    fn next_frame(&mut self, timeout: Duration) -> Result<NextFrame, SourceError>;

    /// Like [`FrameSource::next_frame`], but writes the grey plane into `grey` and, when given
    /// and the frame has colour, RGB8 into `rgb`: the path for a publisher that hands in a
    /// shared-memory sample. The buffers must be the frame's size ([`FrameSource::frame_size`]
    /// tells it ahead for live sources); otherwise [`SourceError::BufferSize`] and the frame is
    /// lost. The live source converts straight into `grey`; the default copies once.
    fn next_frame_into(
        &mut self,
        timeout: Duration,
        grey: &mut [u8],
        rgb: Option<&mut [u8]>,
    ) -> Result<NextFrameInto, SourceError> {
        match self.next_frame(timeout)? {
            NextFrame::Frame(f) => {
                copy_plane(&f, "grey", &f.grey, grey)?;
                let mut header = f.header();
                match (rgb, &f.rgb) {
                    (Some(dst), Some(src)) => copy_plane(&f, "rgb", src, dst)?,
                    _ => header.has_rgb = false,
                }
                Ok(NextFrameInto::Frame(header))
            }
            NextFrame::TimedOut => Ok(NextFrameInto::TimedOut),
            NextFrame::EndOfStream => Ok(NextFrameInto::EndOfStream),
        }
    }

    /// The (width, height) every frame will have, when the source knows it ahead (a live camera's
    /// negotiated mode); `None` when frames may differ (replay, image lists).
    fn frame_size(&self) -> Option<(u32, u32)> {
        None
    }

    /// The counters so far.
    fn counters(&self) -> SourceCounters;

    /// A short description for logs ("/dev/video0 (HD Pro Webcam C920) YUYV 1280x720 @30fps").
    fn describe(&self) -> String;
}

/// Per-source options shared by all sources.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameOptions {
    /// Keep an RGB8 copy of each frame when the source has colour. Off by default: a 1920×1200
    /// RGB copy is 6.9 MB per frame.
    pub keep_colour: bool,
}

fn copy_plane(
    f: &Frame,
    plane: &'static str,
    src: &[u8],
    dst: &mut [u8],
) -> Result<(), SourceError> {
    if src.len() != dst.len() {
        return Err(SourceError::BufferSize {
            sequence: f.sequence,
            width: f.width,
            height: f.height,
            plane,
            len: dst.len(),
            needed: src.len(),
        });
    }
    dst.copy_from_slice(src);
    Ok(())
}
