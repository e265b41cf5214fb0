//! Camera driver: V4L2 capture, pixel-format conversion to 8-bit grey, frame-directory replay and a
//! synthetic source behind one source trait. Knows the camera and nothing of IPC.
//!
//! Data flow: a [`FrameSource`] ([`V4l2Source`], [`ReplaySource`], [`SyntheticSource`]) yields
//! [`Frame`]s: capture time on the host realtime clock (ns since the unix epoch), an 8-bit grey
//! plane and optionally RGB8. The pieces a live camera needs are pure and tested without one:
//! mode negotiation ([`negotiate`]), conversion into caller-provided buffers ([`convert`],
//! [`jpeg`]), timestamp mapping ([`timestamp`]), device matching and error classification
//! ([`device`]) and the reconnect policy ([`retry`]); [`v4l2`] is the thin ioctl layer over them.
//!
//! Decoders: `zune-jpeg` for JPEG/MJPEG (pure Rust, fuzzed, SIMD, decodes straight to Y when only
//! grey is wanted and into a caller buffer) and `png` (image-rs) for PNG; PGM is parsed here. The
//! `image` crate would bring both plus a dozen codecs and its own buffer types for no gain, and
//! would hide the choice of output colour space that lets MJPEG decode to grey directly.

#![warn(missing_docs)]

pub mod bench;
pub mod convert;
pub mod device;
pub mod frame;
pub mod jpeg;
pub mod negotiate;
pub mod pgm;
pub mod replay;
pub mod retry;
pub mod source;
pub mod still;
pub mod synthetic;
pub mod timestamp;
pub mod v4l2;

#[cfg(test)]
mod test_support;

pub use frame::{FourCc, Frame, FrameHeader, PixelFormat, TimestampOrigin};
pub use replay::ReplaySource;
pub use source::{
    FrameOptions, FrameSource, NextFrame, NextFrameInto, SourceCounters, SourceError,
};
pub use synthetic::SyntheticSource;
pub use v4l2::{V4l2Config, V4l2Source};
