//! Still images (replay frames, in-memory synthetic images): PNG, JPEG and PGM to grey, and RGB
//! when asked.
//!
//! PNG via the `png` crate (image-rs, pure Rust): grey, grey+alpha, RGB, RGBA, palette and
//! 1/2/4/16-bit depths are normalised to 8-bit (`Transformations::normalize_to_color8`: palette
//! and low depths expanded, 16-bit reduced to its high byte); alpha is dropped (frames are opaque
//! camera images). JPEG via zune-jpeg ([`crate::jpeg`]); PGM by [`crate::pgm`]. Colour is reduced
//! to grey with BT.601 luma ([`crate::convert::luma_bt601`]).

use std::io::Cursor;

use crate::convert::luma_bt601;
use crate::jpeg::{self, JpegError};
use crate::pgm::{self, PgmError};

/// Most bytes the PNG decoder may allocate: a 1920×1208 16-bit RGBA frame is 18.6 MB; 256 MiB
/// leaves room for 8K while stopping a corrupt header from exhausting memory.
pub const MAX_PNG_DECODE_BYTES: usize = 256 << 20;

/// The still-image file types, by extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StillFormat {
    /// `.png`
    Png,
    /// `.jpg` / `.jpeg`
    Jpeg,
    /// `.pgm`
    Pgm,
}

impl StillFormat {
    /// From a file extension (case-insensitive); `None` for anything else.
    pub fn from_extension(ext: &str) -> Option<Self> {
        match ext.to_ascii_lowercase().as_str() {
            "png" => Some(StillFormat::Png),
            "jpg" | "jpeg" => Some(StillFormat::Jpeg),
            "pgm" => Some(StillFormat::Pgm),
            _ => None,
        }
    }
}

/// Why a still image could not be decoded.
#[derive(Debug, thiserror::Error)]
pub enum StillError {
    /// The file could not be read.
    #[error("read failed: {0}")]
    Io(#[from] std::io::Error),
    /// PNG decoding failed.
    #[error("PNG: {0}")]
    Png(String),
    /// JPEG decoding failed.
    #[error("JPEG: {0}")]
    Jpeg(#[from] JpegError),
    /// PGM parsing failed.
    #[error("PGM: {0}")]
    Pgm(#[from] PgmError),
    /// The image has a zero dimension.
    #[error("empty image {width}x{height}")]
    Empty {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
}

/// A decoded still image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StillImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// 8-bit grey, row-major, tightly packed.
    pub grey: Vec<u8>,
    /// Packed RGB8 when asked for and the file has colour (a grey file gives `None`).
    pub rgb: Option<Vec<u8>>,
}

/// Decodes a still image of the given format.
pub fn decode_still(
    format: StillFormat,
    data: &[u8],
    keep_colour: bool,
) -> Result<StillImage, StillError> {
    let img = match format {
        StillFormat::Pgm => {
            let p = pgm::parse_pgm(data)?;
            StillImage {
                width: p.width,
                height: p.height,
                grey: p.grey,
                rgb: None,
            }
        }
        StillFormat::Jpeg => decode_jpeg(data, keep_colour)?,
        StillFormat::Png => decode_png(data, keep_colour)?,
    };
    if img.width == 0 || img.height == 0 {
        return Err(StillError::Empty {
            width: img.width,
            height: img.height,
        });
    }
    Ok(img)
}

fn decode_jpeg(data: &[u8], keep_colour: bool) -> Result<StillImage, StillError> {
    let to_u32 = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
    if keep_colour && is_colour_jpeg(data) {
        let (w, h, grey, rgb) = jpeg::decode_grey_rgb(data)?;
        Ok(StillImage {
            width: to_u32(w),
            height: to_u32(h),
            grey,
            rgb: Some(rgb),
        })
    } else {
        let (w, h, grey) = jpeg::decode_grey(data)?;
        Ok(StillImage {
            width: to_u32(w),
            height: to_u32(h),
            grey,
            rgb: None,
        })
    }
}

/// Whether the JPEG's frame header declares more than one component.
fn is_colour_jpeg(data: &[u8]) -> bool {
    // SOFn segments: FFC0..FFCF except C4 (DHT), C8 (JPG), CC (DAC); the component count is at
    // offset 9 from the marker.
    let mut pos = 2usize;
    while let (Some(&0xFF), Some(&marker)) = (data.get(pos), data.get(pos + 1)) {
        if marker == 0xFF {
            pos += 1;
            continue;
        }
        if matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC) {
            return data.get(pos + 9).is_some_and(|&n| n > 1);
        }
        if marker == 0xDA {
            return false;
        }
        let Some(len) = data
            .get(pos + 2..pos + 4)
            .and_then(|b| <&[u8; 2]>::try_from(b).ok())
            .map(|&b| usize::from(u16::from_be_bytes(b)))
        else {
            return false;
        };
        pos += 2 + len;
    }
    false
}

fn decode_png(data: &[u8], keep_colour: bool) -> Result<StillImage, StillError> {
    let png_err = |e: png::DecodingError| StillError::Png(e.to_string());
    let mut decoder = png::Decoder::new_with_limits(
        Cursor::new(data),
        png::Limits {
            bytes: MAX_PNG_DECODE_BYTES,
        },
    );
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info().map_err(png_err)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| StillError::Png("image too large to hold in memory".into()))?;
    if size > MAX_PNG_DECODE_BYTES {
        return Err(StillError::Png(format!(
            "decoded image of {size} bytes exceeds {MAX_PNG_DECODE_BYTES}"
        )));
    }
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(png_err)?;
    let (w, h) = (info.width as usize, info.height as usize);
    let channels = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => {
            return Err(StillError::Png("palette not expanded".into()));
        }
    };
    if info.bit_depth != png::BitDepth::Eight || info.line_size < w * channels {
        return Err(StillError::Png(format!(
            "unexpected output {:?} {:?}",
            info.color_type, info.bit_depth
        )));
    }
    let rows = buf.chunks(info.line_size.max(1)).take(h);
    let mut grey = Vec::with_capacity(w * h);
    let mut rgb = (keep_colour && channels >= 3).then(|| Vec::with_capacity(3 * w * h));
    for row in rows {
        let row = row
            .get(..w * channels)
            .ok_or_else(|| StillError::Png("short row".into()))?;
        for px in row.chunks_exact(channels) {
            match px {
                [g] | [g, _] => grey.push(*g),
                [r, g, b] | [r, g, b, _] => {
                    grey.push(luma_bt601(*r, *g, *b));
                    if let Some(rgb) = rgb.as_mut() {
                        rgb.extend_from_slice(&[*r, *g, *b]);
                    }
                }
                _ => {}
            }
        }
    }
    if grey.len() != w * h {
        return Err(StillError::Png(format!(
            "decoded {} pixels, header says {w}x{h}",
            grey.len()
        )));
    }
    Ok(StillImage {
        width: info.width,
        height: info.height,
        grey,
        rgb,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{encode_test_jpeg, shared_data};
    use proptest::prelude::*;

    fn encode_png(
        w: u32,
        h: u32,
        color: png::ColorType,
        depth: png::BitDepth,
        data: &[u8],
        palette: Option<Vec<u8>>,
    ) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, w, h);
            enc.set_color(color);
            enc.set_depth(depth);
            if let Some(p) = palette {
                enc.set_palette(p);
            }
            let mut writer = enc.write_header().unwrap();
            writer.write_image_data(data).unwrap();
        }
        out
    }

    #[test]
    fn png_colour_types_and_depths() {
        use png::{BitDepth as D, ColorType as C};
        // One 2x1 image per colour type with known grey values.
        let grey = decode_still(
            StillFormat::Png,
            &encode_png(2, 1, C::Grayscale, D::Eight, &[10, 200], None),
            true,
        )
        .unwrap();
        assert_eq!((grey.grey.clone(), grey.rgb), (vec![10, 200], None));
        let ga = decode_still(
            StillFormat::Png,
            &encode_png(2, 1, C::GrayscaleAlpha, D::Eight, &[10, 0, 200, 255], None),
            false,
        )
        .unwrap();
        assert_eq!(ga.grey, [10, 200]);
        let rgb = decode_still(
            StillFormat::Png,
            &encode_png(2, 1, C::Rgb, D::Eight, &[255, 0, 0, 0, 0, 255], None),
            true,
        )
        .unwrap();
        assert_eq!(rgb.grey, [76, 29]);
        assert_eq!(rgb.rgb.unwrap(), [255, 0, 0, 0, 0, 255]);
        let rgba = decode_still(
            StillFormat::Png,
            &encode_png(
                2,
                1,
                C::Rgba,
                D::Eight,
                &[0, 255, 0, 9, 255, 255, 255, 0],
                None,
            ),
            false,
        )
        .unwrap();
        assert_eq!((rgba.grey, rgba.rgb), (vec![150, 255], None));
        // 16-bit grey keeps the high byte.
        let g16 = decode_still(
            StillFormat::Png,
            &encode_png(
                2,
                1,
                C::Grayscale,
                D::Sixteen,
                &[0x12, 0x34, 0xFF, 0xFF],
                None,
            ),
            false,
        )
        .unwrap();
        assert_eq!(g16.grey, [0x12, 0xFF]);
        // Palette, 2-bit indices.
        let pal = vec![0, 0, 0, 255, 255, 255, 255, 0, 0, 0, 255, 0];
        let p = decode_still(
            StillFormat::Png,
            &encode_png(4, 1, C::Indexed, D::Two, &[0b00_01_10_11], Some(pal)),
            true,
        )
        .unwrap();
        assert_eq!(p.grey, [0, 255, 76, 150]);
        // 1-bit grey.
        let b = decode_still(
            StillFormat::Png,
            &encode_png(8, 1, C::Grayscale, D::One, &[0b1010_0000], None),
            false,
        )
        .unwrap();
        assert_eq!(b.grey, [255, 0, 255, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn real_opencv_jpeg_matches_pillow() {
        // Reference values from Pillow 12 (libjpeg-turbo) on the same files:
        // python: a = np.asarray(Image.open(f).convert("L")); a.shape, a.mean()
        for (name, mean_ref) in crate::test_support::OPENCV_GREY_MEANS {
            let path = shared_data().join("checkerboards/opencv").join(name);
            let img =
                decode_still(StillFormat::Jpeg, &std::fs::read(&path).unwrap(), true).unwrap();
            assert_eq!((img.width, img.height), (640, 480), "{name}");
            // board.jpg is the one colour JPEG of the set.
            assert_eq!(img.rgb.is_some(), name == "board.jpg", "{name}");
            let mean = img.grey.iter().map(|&v| f64::from(v)).sum::<f64>() / img.grey.len() as f64;
            // zune-jpeg's IDCT differs from libjpeg-turbo's by one level on <1% of pixels (checked
            // pixel by pixel when the reference was made), which moves the mean by ~0.004.
            assert!(
                (mean - mean_ref).abs() < 0.01,
                "{name}: mean {mean} vs Pillow {mean_ref}"
            );
        }
    }

    #[test]
    fn real_acfr_png_matches_pillow_exactly() {
        use sha2::{Digest, Sha256};
        // Pillow's convert("L") uses the same 16-bit BT.601 integers, so the grey planes are
        // byte-identical; the hashes were computed with Pillow on the same files.
        for (name, sha_ref, mean_ref) in crate::test_support::ACFR_GREY_SHA256 {
            let path = shared_data().join("checkerboards/acfr_fisheye").join(name);
            let img = decode_still(StillFormat::Png, &std::fs::read(&path).unwrap(), true).unwrap();
            assert_eq!((img.width, img.height), (1920, 1208), "{name}");
            assert_eq!(img.rgb.as_ref().map(Vec::len), Some(1920 * 1208 * 3));
            let mean = img.grey.iter().map(|&v| f64::from(v)).sum::<f64>() / img.grey.len() as f64;
            assert!(
                (mean - mean_ref).abs() < 1e-9,
                "{name}: mean {mean} vs {mean_ref}"
            );
            let sha: String = Sha256::digest(&img.grey)
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect();
            assert_eq!(sha, sha_ref, "{name}");
        }
    }

    #[test]
    fn colour_jpeg_keeps_colour_when_asked() {
        let jpg = encode_test_jpeg(48, 32, true);
        let with = decode_still(StillFormat::Jpeg, &jpg, true).unwrap();
        assert_eq!(with.rgb.as_ref().map(Vec::len), Some(48 * 32 * 3));
        let without = decode_still(StillFormat::Jpeg, &jpg, false).unwrap();
        assert!(without.rgb.is_none());
        assert_eq!(with.grey, without.grey);
        assert!(!is_colour_jpeg(&encode_test_jpeg(16, 16, false)));
    }

    #[test]
    fn corrupt_files_are_errors() {
        assert!(matches!(
            decode_still(StillFormat::Png, b"\x89PNG\r\n\x1a\nxx", false),
            Err(StillError::Png(_))
        ));
        let png = encode_png(
            4,
            4,
            png::ColorType::Rgb,
            png::BitDepth::Eight,
            &[7; 48],
            None,
        );
        assert!(decode_still(StillFormat::Png, &png[..png.len() - 20], false).is_err());
        assert!(matches!(
            decode_still(StillFormat::Jpeg, b"not a jpeg", false),
            Err(StillError::Jpeg(_))
        ));
        assert!(matches!(
            decode_still(StillFormat::Pgm, b"P6\n1 1\n255\n000", false),
            Err(StillError::Pgm(_))
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]
        #[test]
        fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..1024), keep in any::<bool>()) {
            for f in [StillFormat::Png, StillFormat::Jpeg, StillFormat::Pgm] {
                let _ = decode_still(f, &data, keep);
            }
        }

        #[test]
        fn corrupted_png_never_panics(pos in 0usize..10_000, byte in any::<u8>(), cut in 0usize..10_000) {
            let data: Vec<u8> = (0..16 * 16 * 3).map(|i| (i * 7 % 256) as u8).collect();
            let mut png = encode_png(16, 16, png::ColorType::Rgb, png::BitDepth::Eight, &data, None);
            let n = png.len();
            png[pos % n] = byte;
            png.truncate(cut.max(1).min(n));
            let _ = decode_still(StillFormat::Png, &png, true);
        }
    }
}
