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

/// A pixel format name that is not one the driver converts.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown pixel format {0:?}; expected one of GREY, YUYV, UYVY, NV12, RGB3 (RGB24), BGR3 (BGR24), MJPG (MJPEG)"
)]
pub struct UnknownPixelFormat(pub String);

impl std::str::FromStr for PixelFormat {
    type Err = UnknownPixelFormat;

    /// Parses a config value: the V4L2 fourcc (`"YUYV"`, `"MJPG"`, `"RGB3"`) or a common name
    /// (`"MJPEG"`, `"RGB24"`, `"BGR24"`, `"GRAY"`), case-insensitive.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let upper = s.trim().to_ascii_uppercase();
        let by_name = match upper.as_str() {
            "MJPEG" => Some(PixelFormat::Mjpeg),
            "RGB24" => Some(PixelFormat::Rgb24),
            "BGR24" => Some(PixelFormat::Bgr24),
            "GRAY" | "GREY8" | "Y8" => Some(PixelFormat::Grey),
            _ => None,
        };
        let by_fourcc = || {
            let bytes: [u8; 4] = upper.as_bytes().try_into().ok()?;
            PixelFormat::from_fourcc(FourCc(bytes))
        };
        by_name
            .or_else(by_fourcc)
            .ok_or_else(|| UnknownPixelFormat(s.to_string()))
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
#[derive(Clone, PartialEq, Eq)]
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

impl fmt::Debug for Frame {
    /// Summarises the planes (a frame's Debug would otherwise print megabytes).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Frame")
            .field("t_ns", &self.t_ns)
            .field("sequence", &self.sequence)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("grey_bytes", &self.grey.len())
            .field("rgb_bytes", &self.rgb.as_ref().map(Vec::len))
            .field("native_format", &self.native_format)
            .field("timestamp_origin", &self.timestamp_origin)
            .finish()
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fourcc_round_trips_and_config_names_parse() {
        for f in PixelFormat::V4L2_DEFAULT_PREFERENCE {
            let code = f.fourcc().unwrap();
            assert_eq!(PixelFormat::from_fourcc(code), Some(f));
            assert_eq!(FourCc::from_u32(code.to_u32()), code);
            assert_eq!(f.to_string().parse::<PixelFormat>(), Ok(f));
        }
        // v4l2_fourcc('Y','U','Y','V') as the kernel headers define it.
        assert_eq!(FourCc::new(b"YUYV").to_u32(), 0x5659_5559);
        assert_eq!("mjpeg".parse(), Ok(PixelFormat::Mjpeg));
        assert_eq!(" rgb24 ".parse(), Ok(PixelFormat::Rgb24));
        assert_eq!("JPEG".parse(), Ok(PixelFormat::Mjpeg));
        let err = "H264".parse::<PixelFormat>().unwrap_err().to_string();
        assert!(err.contains("H264") && err.contains("YUYV"), "{err}");
        assert_eq!(format!("{}", FourCc([b'Y', 0, 1, b' '])), "Y?? ");
    }

    #[test]
    fn frame_debug_does_not_dump_pixels() {
        let f = Frame {
            t_ns: 1,
            sequence: 2,
            width: 100,
            height: 100,
            grey: vec![7; 10_000],
            rgb: None,
            native_format: PixelFormat::Grey,
            timestamp_origin: TimestampOrigin::Recorded,
        };
        let s = format!("{f:?}");
        assert!(s.len() < 300 && s.contains("grey_bytes: 10000"), "{s}");
        assert_eq!(f.grey_at(99, 99), Some(7));
        assert_eq!(f.grey_at(100, 0), None);
    }
}
