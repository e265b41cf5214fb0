//! The frame every source delivers, and the pixel formats the driver understands.

use std::fmt;

/// A V4L2 four-character code (`v4l2_fourcc(a, b, c, d)`, little-endian packed).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct FourCc(pub [u8; 4]);

impl FourCc {
    /// The fourcc from its four characters, e.g. `FourCc::new(b"YUYV")`.
    pub const fn new(code: &[u8; 4]) -> Self {
        Self(*code)
    }

    /// The packed `u32` as V4L2 stores it (first character in the lowest byte).
    pub const fn to_u32(self) -> u32 {
        u32::from_le_bytes(self.0)
    }

    /// The fourcc from the packed `u32` V4L2 stores.
    pub const fn from_u32(code: u32) -> Self {
        Self(code.to_le_bytes())
    }
}

impl fmt::Display for FourCc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for &b in &self.0 {
            let c = if b.is_ascii_graphic() || b == b' ' {
                b as char
            } else {
                '?'
            };
            write!(f, "{c}")?;
        }
        Ok(())
    }
}

impl fmt::Debug for FourCc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "FourCc({self})")
    }
}

/// The pixel formats the driver can turn into 8-bit grey.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// Packed 4:2:2, byte order Y0 U Y1 V (`YUYV`).
    Yuyv,
    /// Packed 4:2:2, byte order U Y0 V Y1 (`UYVY`), common on GMSL cameras.
    Uyvy,
    /// Motion JPEG: each buffer is one JPEG image, often without its Huffman tables (`MJPG`).
    Mjpeg,
    /// 8-bit grey (`GREY`).
    Grey,
    /// Semi-planar 4:2:0: a full Y plane then an interleaved half-size CbCr plane (`NV12`).
    Nv12,
    /// Packed 8-bit R, G, B (`RGB3`).
    Rgb24,
    /// Packed 8-bit B, G, R (`BGR3`).
    Bgr24,
    /// Not a camera format: a decoded still image (PNG/PGM/JPEG file) in replay or synthetic sources.
    Image,
}

impl PixelFormat {
    /// Every format a V4L2 device can deliver that the driver converts, in the default preference
    /// order: uncompressed before compressed (no decode cost, no compression artefacts on the
    /// corners), grey first (nothing to convert).
    pub const V4L2_DEFAULT_PREFERENCE: [PixelFormat; 7] = [
        PixelFormat::Grey,
        PixelFormat::Yuyv,
        PixelFormat::Uyvy,
        PixelFormat::Nv12,
        PixelFormat::Rgb24,
        PixelFormat::Bgr24,
        PixelFormat::Mjpeg,
    ];

    /// The V4L2 fourcc of this format; `None` for [`PixelFormat::Image`].
    pub const fn fourcc(self) -> Option<FourCc> {
        match self {
            PixelFormat::Yuyv => Some(FourCc::new(b"YUYV")),
            PixelFormat::Uyvy => Some(FourCc::new(b"UYVY")),
            PixelFormat::Mjpeg => Some(FourCc::new(b"MJPG")),
            PixelFormat::Grey => Some(FourCc::new(b"GREY")),
            PixelFormat::Nv12 => Some(FourCc::new(b"NV12")),
            PixelFormat::Rgb24 => Some(FourCc::new(b"RGB3")),
            PixelFormat::Bgr24 => Some(FourCc::new(b"BGR3")),
            PixelFormat::Image => None,
        }
    }

    /// The format for a V4L2 fourcc, if the driver converts it. `JPEG` is treated as MJPEG (some
    /// drivers advertise the same stream under that code).
    pub fn from_fourcc(code: FourCc) -> Option<Self> {
        match &code.0 {
            b"YUYV" => Some(PixelFormat::Yuyv),
            b"UYVY" => Some(PixelFormat::Uyvy),
            b"MJPG" | b"JPEG" => Some(PixelFormat::Mjpeg),
            b"GREY" => Some(PixelFormat::Grey),
            b"NV12" => Some(PixelFormat::Nv12),
            b"RGB3" => Some(PixelFormat::Rgb24),
            b"BGR3" => Some(PixelFormat::Bgr24),
            _ => None,
        }
    }

    /// Whether the format carries colour (so an RGB copy of the frame can be kept).
    pub const fn has_colour(self) -> bool {
        !matches!(self, PixelFormat::Grey)
    }
}

impl fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.fourcc() {
            Some(code) => write!(f, "{code}"),
            None => write!(f, "image"),
        }
    }
}

/// Where a frame's `t_ns` came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TimestampOrigin {
    /// The driver's buffer timestamp (CLOCK_MONOTONIC), mapped onto the host realtime clock.
    DriverMonotonic,
    /// The host realtime clock at dequeue, because the driver's timestamp was missing, zero, of an
    /// unknown clock or not monotonic.
    Dequeue,
    /// The file name (replay) or the list given to a synthetic source.
    Recorded,
}

/// One camera frame: its capture time, an 8-bit grey plane and optionally its colour.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Capture time: nanoseconds since the unix epoch on the host realtime clock.
    pub t_ns: u64,
    /// Sequence number: the driver's (V4L2 `sequence`, extended to 64 bits) or the frame's index.
    pub sequence: u64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// 8-bit grey, tightly packed, row stride = `width`; `width * height` bytes.
    pub grey: Vec<u8>,
    /// Packed RGB8, row stride = `3 * width`, when the source has colour and was asked to keep it.
    pub rgb: Option<Vec<u8>>,
    /// The pixel format the source delivered.
    pub native_format: PixelFormat,
    /// Where `t_ns` came from.
    pub timestamp_origin: TimestampOrigin,
}

impl Frame {
    /// The grey value at column `x`, row `y`, if inside the image.
    pub fn grey_at(&self, x: u32, y: u32) -> Option<u8> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = (y as usize) * (self.width as usize) + x as usize;
        self.grey.get(i).copied()
    }
}

/// A frame's description without its pixel planes: what [`crate::FrameSource::next_frame_into`]
/// returns after writing the planes into the caller's buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHeader {
    /// Capture time: nanoseconds since the unix epoch on the host realtime clock.
    pub t_ns: u64,
    /// Sequence number.
    pub sequence: u64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Whether the RGB buffer was written (the source has colour and one was given).
    pub has_rgb: bool,
    /// The pixel format the source delivered.
    pub native_format: PixelFormat,
    /// Where `t_ns` came from.
    pub timestamp_origin: TimestampOrigin,
}

impl Frame {
    /// The frame's description without its planes.
    pub fn header(&self) -> FrameHeader {
        FrameHeader {
            t_ns: self.t_ns,
            sequence: self.sequence,
            width: self.width,
            height: self.height,
            has_rgb: self.rgb.is_some(),
            native_format: self.native_format,
            timestamp_origin: self.timestamp_origin,
        }
    }
}
