//! JPEG / Motion-JPEG decoding (zune-jpeg), with the Huffman tables many UVC cameras leave out.
//!
//! Motion JPEG as UVC cameras send it is often "abbreviated": the frames carry no DHT segment and
//! rely on the standard tables of the JPEG spec (ITU-T T.81, Annex K.3, tables K.3–K.6). zune-jpeg
//! falls back to those tables only when the frame has an `AVI1` APP0 segment, which many cameras do
//! not write, so [`with_default_huffman_tables`] inserts the standard DHT segment in front of the
//! first SOS when the frame has none.

use std::borrow::Cow;

use zune_jpeg::JpegDecoder;
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;

/// Largest width or height a JPEG may declare before we refuse to allocate for it (pixels). Far
/// above any automotive camera; stops a corrupt header from asking for gigabytes.
pub const MAX_JPEG_DIMENSION_PX: usize = 16_384;

/// Most pixels one byte of a JPEG can decode to. Every 8×8 block of the full-resolution component
/// costs at least one Huffman-coded bit (its DC category; Huffman codes are 1–16 bits, and
/// zune-jpeg decodes no arithmetic-coded JPEG), so `n` bytes hold at most `8n` blocks = `512n`
/// pixels. A header declaring more is corrupt: refusing it before decoding stops a 100-byte file
/// from costing gigabytes and tens of seconds (a declared 16384×16384 grey took 27 s).
pub const MAX_JPEG_PIXELS_PER_BYTE: usize = 8 * 64;

/// Why a JPEG could not be decoded.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum JpegError {
    /// The decoder rejected the data (truncated, corrupt, or an unsupported JPEG flavour).
    #[error("JPEG decode failed: {0}")]
    Decode(String),
    /// The image decoded but its size is not the size the caller expected (e.g. the negotiated
    /// V4L2 mode).
    #[error("JPEG is {width}x{height}, expected {expected_width}x{expected_height}")]
    SizeMismatch {
        /// Decoded width.
        width: usize,
        /// Decoded height.
        height: usize,
        /// Expected width.
        expected_width: usize,
        /// Expected height.
        expected_height: usize,
    },
    /// No end-of-image marker (after any trailing zero padding): the frame was cut short. zune-jpeg
    /// cannot notice a cut inside the last MCU row, so this is checked first.
    #[error("JPEG has no end-of-image marker: truncated ({len} bytes)")]
    Truncated {
        /// Bytes present.
        len: usize,
    },
    /// The header declares more pixels than the file's bytes can encode (see
    /// [`MAX_JPEG_PIXELS_PER_BYTE`]): a corrupt or hostile header.
    #[error(
        "JPEG header declares {width}x{height}, more than its {len} bytes can encode (at most {MAX_JPEG_PIXELS_PER_BYTE} pixels per byte)"
    )]
    SizeExceedsData {
        /// Declared width.
        width: usize,
        /// Declared height.
        height: usize,
        /// Bytes of the file.
        len: usize,
    },
    /// The output buffer is not the size the decoded image needs.
    #[error("output buffer holds {len} bytes, the decoded image needs {needed}")]
    OutputSize {
        /// Bytes in the caller's buffer.
        len: usize,
        /// Bytes needed.
        needed: usize,
    },
}

/// The standard DHT segment (T.81 Annex K.3): luminance DC (class 0, id 0), luminance AC (class 1,
/// id 0), chrominance DC (class 0, id 1), chrominance AC (class 1, id 1), as one marker segment.
pub fn standard_dht_segment() -> Vec<u8> {
    let tables: [(u8, &[u8; 16], &[u8]); 4] = [
        (0x00, &DC_LUMA_BITS, &DC_VALUES),
        (0x10, &AC_LUMA_BITS, &AC_LUMA_VALUES),
        (0x01, &DC_CHROMA_BITS, &DC_VALUES),
        (0x11, &AC_CHROMA_BITS, &AC_CHROMA_VALUES),
    ];
    let body: usize = tables
        .iter()
        .map(|(_, bits, vals)| 1 + bits.len() + vals.len())
        .sum();
    let length = body + 2; // the length field counts itself
    let mut seg = Vec::with_capacity(length + 2);
    seg.extend_from_slice(&[0xFF, 0xC4]);
    seg.extend_from_slice(&(length as u16).to_be_bytes());
    for (class_id, bits, vals) in tables {
        seg.push(class_id);
        seg.extend_from_slice(bits);
        seg.extend_from_slice(vals);
    }
    seg
}

/// Where the markers of a JPEG stand, as far as the header goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum HeaderScan {
    /// A DHT segment precedes the first SOS: nothing to insert.
    HasDht,
    /// No DHT before the SOS at this byte offset.
    NoDhtBeforeSos(usize),
    /// Not a parseable JPEG header; leave it to the decoder to report.
    Unparseable,
}

/// Walks the marker segments from SOI to the first SOS (T.81 B.1.1). Never reads out of bounds.
fn scan_header(data: &[u8]) -> HeaderScan {
    if data.get(0..2) != Some(&[0xFF, 0xD8]) {
        return HeaderScan::Unparseable;
    }
    let mut pos = 2usize;
    loop {
        // Markers may be preceded by any number of 0xFF fill bytes.
        if data.get(pos) != Some(&0xFF) {
            return HeaderScan::Unparseable;
        }
        while data.get(pos) == Some(&0xFF) {
            pos += 1;
        }
        let Some(&marker) = data.get(pos) else {
            return HeaderScan::Unparseable;
        };
        let marker_start = pos - 1;
        pos += 1;
        match marker {
            0xDA => return HeaderScan::NoDhtBeforeSos(marker_start),
            0xC4 => return HeaderScan::HasDht,
            // Standalone markers without a length: TEM, RSTn.
            0x01 | 0xD0..=0xD7 => {}
            0xD9 | 0x00 => return HeaderScan::Unparseable,
            _ => {
                let Some(&[hi, lo]) = data
                    .get(pos..pos + 2)
                    .and_then(|b| <&[u8; 2]>::try_from(b).ok())
                else {
                    return HeaderScan::Unparseable;
                };
                let len = usize::from(u16::from_be_bytes([hi, lo]));
                if len < 2 {
                    return HeaderScan::Unparseable;
                }
                pos += len;
            }
        }
    }
}

/// The JPEG with the standard Huffman tables inserted before the first SOS if it has no DHT
/// segment before it; borrowed unchanged otherwise (also when the header does not parse: the
/// decoder then reports what is wrong).
pub fn with_default_huffman_tables(data: &[u8]) -> Cow<'_, [u8]> {
    match scan_header(data) {
        HeaderScan::NoDhtBeforeSos(sos) => {
            let (head, tail) = data.split_at(sos.min(data.len()));
            let dht = standard_dht_segment();
            let mut out = Vec::with_capacity(data.len() + dht.len());
            out.extend_from_slice(head);
            out.extend_from_slice(&dht);
            out.extend_from_slice(tail);
            Cow::Owned(out)
        }
        HeaderScan::HasDht | HeaderScan::Unparseable => Cow::Borrowed(data),
    }
}

/// Whether the JPEG ends with an EOI marker, ignoring trailing zero bytes (UVC drivers pad
/// buffers). `FF D9` cannot occur inside entropy-coded data (an `FF` there is always followed by
/// `00` or a restart marker), so finding it at the end means the stream is complete.
pub fn ends_with_eoi(data: &[u8]) -> bool {
    let end = data.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    data.get(..end).is_some_and(|d| d.ends_with(&[0xFF, 0xD9]))
}

/// The decoded size of a JPEG (width, height) from its header.
/// Also refuses a size the data cannot encode ([`JpegError::SizeExceedsData`]), so a caller may
/// allocate for the size it returns.
pub fn jpeg_dimensions(data: &[u8]) -> Result<(usize, usize), JpegError> {
    let len = data.len();
    let data = with_default_huffman_tables(data);
    let mut dec = JpegDecoder::new_with_options(ZCursor::new(&*data), options(ColorSpace::Luma));
    dec.decode_headers()
        .map_err(|e| JpegError::Decode(format!("{e:?}")))?;
    checked_dimensions(&dec, len)
}

/// The decoder's (width, height) after its headers, refused when more than `len` bytes of JPEG
/// can encode.
fn checked_dimensions(
    dec: &JpegDecoder<ZCursor<&[u8]>>,
    len: usize,
) -> Result<(usize, usize), JpegError> {
    let (width, height) = dec
        .dimensions()
        .ok_or_else(|| JpegError::Decode("no frame header".into()))?;
    if width.saturating_mul(height) > len.saturating_mul(MAX_JPEG_PIXELS_PER_BYTE) {
        return Err(JpegError::SizeExceedsData { width, height, len });
    }
    Ok((width, height))
}

/// Strict mode: a truncated or corrupt entropy-coded segment is an error. By default zune-jpeg
/// (like browsers) fills the missing part with grey and succeeds, which for a camera frame cut
/// short by a USB bandwidth hiccup would hand the detector half an image.
fn options(out: ColorSpace) -> DecoderOptions {
    DecoderOptions::default()
        .set_strict_mode(true)
        .set_max_width(MAX_JPEG_DIMENSION_PX)
        .set_max_height(MAX_JPEG_DIMENSION_PX)
        .jpeg_set_out_colorspace(out)
}

/// Decodes a JPEG into `out` in the given output colour space, checking the size first. Returns
/// the decoded (width, height).
fn decode_into(
    data: &[u8],
    colorspace: ColorSpace,
    expected: Option<(usize, usize)>,
    out: Option<&mut [u8]>,
) -> Result<(usize, usize, Vec<u8>), JpegError> {
    if !ends_with_eoi(data) {
        return Err(JpegError::Truncated { len: data.len() });
    }
    let len = data.len();
    let data = with_default_huffman_tables(data);
    let mut dec = JpegDecoder::new_with_options(ZCursor::new(&*data), options(colorspace));
    dec.decode_headers()
        .map_err(|e| JpegError::Decode(format!("{e:?}")))?;
    let (width, height) = checked_dimensions(&dec, len)?;
    if let Some((expected_width, expected_height)) = expected
        && (width, height) != (expected_width, expected_height)
    {
        return Err(JpegError::SizeMismatch {
            width,
            height,
            expected_width,
            expected_height,
        });
    }
    let needed = width * height * colorspace.num_components();
    match out {
        Some(out) => {
            if out.len() != needed {
                return Err(JpegError::OutputSize {
                    len: out.len(),
                    needed,
                });
            }
            dec.decode_into(out)
                .map_err(|e| JpegError::Decode(format!("{e:?}")))?;
            Ok((width, height, Vec::new()))
        }
        None => {
            let mut buf = vec![0u8; needed];
            dec.decode_into(&mut buf)
                .map_err(|e| JpegError::Decode(format!("{e:?}")))?;
            Ok((width, height, buf))
        }
    }
}

/// Decodes a (Motion-)JPEG of known size to 8-bit grey (the JPEG's own luma, Y of YCbCr) into
/// `grey` (`width * height` bytes).
pub fn decode_grey_into(
    data: &[u8],
    width: usize,
    height: usize,
    grey: &mut [u8],
) -> Result<(), JpegError> {
    decode_into(data, ColorSpace::Luma, Some((width, height)), Some(grey)).map(|_| ())
}

/// Decodes a (Motion-)JPEG of known size to packed RGB8 into `rgb` (`3 * width * height` bytes).
pub fn decode_rgb_into(
    data: &[u8],
    width: usize,
    height: usize,
    rgb: &mut [u8],
) -> Result<(), JpegError> {
    decode_into(data, ColorSpace::RGB, Some((width, height)), Some(rgb)).map(|_| ())
}

/// Decodes a JPEG of any size to grey: (width, height, grey plane).
pub fn decode_grey(data: &[u8]) -> Result<(usize, usize, Vec<u8>), JpegError> {
    decode_into(data, ColorSpace::Luma, None, None)
}

/// Decodes a JPEG of any size to packed RGB8: (width, height, rgb).
pub fn decode_rgb(data: &[u8]) -> Result<(usize, usize, Vec<u8>), JpegError> {
    decode_into(data, ColorSpace::RGB, None, None)
}

/// Decodes a (Motion-)JPEG of known size to grey and RGB8 in one pass: the grey plane is the
/// JPEG's own Y (the same bytes [`decode_grey_into`] gives, so grey never depends on whether
/// colour is kept) and RGB is the JFIF full-range YCbCr→RGB conversion (libjpeg's 16-bit fixed
/// point, `jdcolor.c`). Grey JPEGs give R = G = B = Y.
pub fn decode_grey_rgb_into(
    data: &[u8],
    width: usize,
    height: usize,
    grey: &mut [u8],
    rgb: &mut [u8],
) -> Result<(), JpegError> {
    let n = width * height;
    if grey.len() != n {
        return Err(JpegError::OutputSize {
            len: grey.len(),
            needed: n,
        });
    }
    if rgb.len() != 3 * n {
        return Err(JpegError::OutputSize {
            len: rgb.len(),
            needed: 3 * n,
        });
    }
    let data = with_default_huffman_tables(data);
    let mut probe = JpegDecoder::new_with_options(ZCursor::new(&*data), options(ColorSpace::Luma));
    probe
        .decode_headers()
        .map_err(|e| JpegError::Decode(format!("{e:?}")))?;
    match probe.input_colorspace() {
        Some(ColorSpace::Luma) => {
            decode_grey_into(&data, width, height, grey)?;
            for (px, &y) in rgb.chunks_exact_mut(3).zip(grey.iter()) {
                px.fill(y);
            }
        }
        Some(ColorSpace::YCbCr) => {
            let (_, _, ycc) = decode_into(&data, ColorSpace::YCbCr, Some((width, height)), None)?;
            let pixels = rgb.as_chunks_mut::<3>().0.iter_mut().zip(grey.iter_mut());
            for ((px, g), &[y, cb, cr]) in pixels.zip(ycc.as_chunks::<3>().0) {
                *g = y;
                *px = jfif_ycbcr_to_rgb(y, cb, cr);
            }
        }
        // Adobe RGB/CMYK/YCCK JPEGs (never from a camera): the decoder's RGB, grey from it.
        _ => {
            decode_rgb_into(&data, width, height, rgb)?;
            for (g, &[r, gg, b]) in grey.iter_mut().zip(rgb.as_chunks::<3>().0) {
                *g = crate::convert::luma_bt601(r, gg, b);
            }
        }
    }
    Ok(())
}

/// JFIF (full-range BT.601) YCbCr to RGB in libjpeg's 16-bit fixed point:
/// R = Y + 1.402 Cr', G = Y − 0.34414 Cb' − 0.71414 Cr', B = Y + 1.772 Cb'.
#[inline]
pub fn jfif_ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let (y, cb, cr) = (i32::from(y), i32::from(cb) - 128, i32::from(cr) - 128);
    let half = 1 << 15;
    let r = y + ((91_881 * cr + half) >> 16);
    let g = y + ((-22_554 * cb - 46_802 * cr + half) >> 16);
    let b = y + ((116_130 * cb + half) >> 16);
    [
        r.clamp(0, 255) as u8,
        g.clamp(0, 255) as u8,
        b.clamp(0, 255) as u8,
    ]
}

/// Decodes a JPEG of any size to grey (its Y) and RGB8: (width, height, grey, rgb).
pub fn decode_grey_rgb(data: &[u8]) -> Result<(usize, usize, Vec<u8>, Vec<u8>), JpegError> {
    let (width, height) = jpeg_dimensions(data)?;
    let mut grey = vec![0u8; width * height];
    let mut rgb = vec![0u8; 3 * width * height];
    decode_grey_rgb_into(data, width, height, &mut grey, &mut rgb)?;
    Ok((width, height, grey, rgb))
}

const DC_LUMA_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
const DC_CHROMA_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
const AC_LUMA_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7D];
const AC_LUMA_VALUES: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xA1, 0x08, 0x23, 0x42, 0xB1, 0xC1, 0x15, 0x52, 0xD1, 0xF0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0A, 0x16, 0x17, 0x18, 0x19, 0x1A, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2A, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7,
    0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3, 0xC4, 0xC5,
    0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA, 0xE1, 0xE2,
    0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF1, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];
const AC_CHROMA_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
const AC_CHROMA_VALUES: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xA1, 0xB1, 0xC1, 0x09, 0x23, 0x33, 0x52, 0xF0,
    0x15, 0x62, 0x72, 0xD1, 0x0A, 0x16, 0x24, 0x34, 0xE1, 0x25, 0xF1, 0x17, 0x18, 0x19, 0x1A, 0x26,
    0x27, 0x28, 0x29, 0x2A, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5,
    0xA6, 0xA7, 0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3,
    0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA,
    0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{encode_test_jpeg, shared_data, strip_dht};
    use proptest::prelude::*;

    /// The fuzzer's (`drivers/camera/fuzz`, target `still`) slow input, minimised: 100 bytes
    /// declaring a 16384×16384 grey baseline JPEG with 4 bytes of scan data. It decoded for 27 s
    /// (under ASan) into a 268 MB buffer, and 1 GB for the colour path, before failing.
    fn huge_header_tiny_jpeg() -> Vec<u8> {
        [
            b"\xff\xd8\xff\xdb\x00\x43\x00".as_slice(),
            &[1u8; 64],
            b"\xff\xc0\x00\x0b\x08\x40\x00\x40\x00\x01\x01\x11\x00",
            b"\xff\xda\x00\x08\x01\x01\x00\x00\x3f\x00\x00\x00\x00\x00\xff\xd9",
        ]
        .concat()
    }

    #[test]
    fn a_header_declaring_more_pixels_than_the_data_can_encode_is_refused_before_decoding() {
        let data = huge_header_tiny_jpeg();
        let refused = || JpegError::SizeExceedsData {
            width: 16_384,
            height: 16_384,
            len: data.len(),
        };
        assert_eq!(jpeg_dimensions(&data), Err(refused()));
        assert_eq!(decode_grey(&data).map(|_| ()), Err(refused()));
        assert_eq!(decode_rgb(&data).map(|_| ()), Err(refused()));
        assert_eq!(decode_grey_rgb(&data).map(|_| ()), Err(refused()));
        let mut grey = vec![0u8; 16_384 * 16_384];
        assert_eq!(
            decode_grey_into(&data, 16_384, 16_384, &mut grey),
            Err(refused())
        );
    }

    #[test]
    fn the_data_bound_keeps_real_and_low_entropy_frames() {
        // Real photographs are more than an order of magnitude inside the bound (left01: 11
        // pixels per byte).
        for name in ["left01.jpg", "board.jpg"] {
            let path = shared_data().join("checkerboards/opencv").join(name);
            let data = std::fs::read(&path).unwrap();
            let (w, h, grey) = decode_grey(&data).unwrap();
            assert_eq!(grey.len(), w * h);
            assert!(w * h * 10 < data.len() * MAX_JPEG_PIXELS_PER_BYTE, "{name}");
        }
        // A two-level pattern of large squares (about the least data a camera JPEG has) at a
        // full-HD size decodes.
        let data = encode_test_jpeg(1920, 1080, false);
        let (w, h, _) = decode_grey(&data).unwrap();
        assert_eq!((w, h), (1920, 1080));
        assert!(w * h <= data.len() * MAX_JPEG_PIXELS_PER_BYTE);
    }

    /// The Huffman tables (class/id byte → bits + values) of every DHT segment in a JPEG header.
    fn dht_tables(data: &[u8]) -> Vec<(u8, Vec<u8>)> {
        let mut tables = Vec::new();
        let mut pos = 2;
        while data[pos + 1] != 0xDA {
            let len = usize::from(u16::from_be_bytes([data[pos + 2], data[pos + 3]]));
            if data[pos + 1] == 0xC4 {
                let mut p = pos + 4;
                while p < pos + 2 + len {
                    let class_id = data[p];
                    let bits = &data[p + 1..p + 17];
                    let n: usize = bits.iter().map(|&b| usize::from(b)).sum();
                    tables.push((class_id, data[p + 1..p + 17 + n].to_vec()));
                    p += 17 + n;
                }
            }
            pos += 2 + len;
        }
        tables.sort();
        tables
    }

    #[test]
    fn standard_tables_are_consistent() {
        // Each table's code-length counts must add up to its number of symbols.
        for (bits, n) in [
            (DC_LUMA_BITS, DC_VALUES.len()),
            (DC_CHROMA_BITS, DC_VALUES.len()),
            (AC_LUMA_BITS, AC_LUMA_VALUES.len()),
            (AC_CHROMA_BITS, AC_CHROMA_VALUES.len()),
        ] {
            assert_eq!(bits.iter().map(|&b| usize::from(b)).sum::<usize>(), n);
        }
    }

    #[test]
    fn standard_tables_equal_libjpeg_defaults_in_real_file() {
        // OpenCV's board.jpg (colour) was written by libjpeg with its default (Annex K) tables; the
        // grey left*.jpg files use optimised tables and cannot serve here. Our segment must carry
        // exactly the same four tables, and so must jpeg-encoder's output (an independent encoder).
        let path = shared_data().join("checkerboards/opencv/board.jpg");
        let real = std::fs::read(&path).unwrap();
        let mut ours = vec![0xFF, 0xD8];
        ours.extend_from_slice(&standard_dht_segment());
        ours.extend_from_slice(&[0xFF, 0xDA]);
        assert_eq!(dht_tables(&ours), dht_tables(&real));
        assert_eq!(
            dht_tables(&ours),
            dht_tables(&encode_test_jpeg(16, 16, true))
        );
    }

    #[test]
    fn abbreviated_mjpeg_decodes_like_the_full_jpeg() {
        for (w, h, colour) in [
            (64u16, 48u16, true),
            (77, 33, true),
            (40, 40, false),
            (320, 240, true),
        ] {
            let full = encode_test_jpeg(w, h, colour);
            let abbreviated = strip_dht(&full);
            assert!(abbreviated.len() < full.len());
            // Without the inserted tables zune-jpeg cannot decode it (no AVI1 marker): this is the
            // case the insertion exists for.
            let mut raw = JpegDecoder::new(ZCursor::new(&abbreviated));
            assert!(raw.decode().is_err());
            let (w0, h0, g0) = decode_grey(&full).unwrap();
            let (w1, h1, g1) = decode_grey(&abbreviated).unwrap();
            assert_eq!((w0, h0), (usize::from(w), usize::from(h)));
            assert_eq!((w0, h0, &g0), (w1, h1, &g1));
            let (_, _, c0) = decode_rgb(&full).unwrap();
            let (_, _, c1) = decode_rgb(&abbreviated).unwrap();
            assert_eq!(c0, c1);
        }
    }

    #[test]
    fn real_jpeg_with_tables_removed_decodes_identically() {
        // A real camera JPEG with standard tables, made abbreviated like a UVC MJPEG frame.
        let path = shared_data().join("checkerboards/opencv/board.jpg");
        let real = std::fs::read(&path).unwrap();
        let (w, h, g) = decode_grey(&real).unwrap();
        assert_eq!((w, h), (640, 480));
        let abbreviated = strip_dht(&real);
        assert!(
            JpegDecoder::new(ZCursor::new(&abbreviated))
                .decode()
                .is_err()
        );
        let (w1, h1, g1) = decode_grey(&abbreviated).unwrap();
        assert_eq!((w1, h1), (w, h));
        assert_eq!(g, g1);
        assert_eq!(
            decode_rgb(&real).unwrap(),
            decode_rgb(&abbreviated).unwrap()
        );
    }

    #[test]
    fn grey_and_colour_decode_agree_with_the_decoder() {
        let path = shared_data().join("checkerboards/opencv/board.jpg");
        for data in [
            std::fs::read(&path).unwrap(),
            encode_test_jpeg(77, 41, true),
            encode_test_jpeg(40, 24, false),
        ] {
            let (w, h, grey, rgb) = decode_grey_rgb(&data).unwrap();
            // Grey is exactly the Y-only decode.
            assert_eq!(decode_grey(&data).unwrap(), (w, h, grey.clone()));
            // RGB agrees with zune-jpeg's own conversion within rounding.
            let (_, _, reference) = decode_rgb(&data).unwrap();
            let max = rgb
                .iter()
                .zip(&reference)
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap();
            assert!(max <= 2, "max RGB difference {max}");
        }
        // Known values: neutral grey stays grey; full-range red (JFIF Y=76, Cb=85, Cr=255).
        assert_eq!(jfif_ycbcr_to_rgb(128, 128, 128), [128, 128, 128]);
        let red = jfif_ycbcr_to_rgb(76, 85, 255);
        assert!(red[0] >= 254 && red[1] <= 1 && red[2] <= 1, "{red:?}");
    }

    #[test]
    fn size_mismatch_and_output_size_are_errors() {
        let jpg = encode_test_jpeg(32, 16, true);
        let mut out = vec![0u8; 32 * 16];
        assert!(matches!(
            decode_grey_into(&jpg, 16, 32, &mut out),
            Err(JpegError::SizeMismatch {
                width: 32,
                height: 16,
                ..
            })
        ));
        let mut small = vec![0u8; 10];
        assert!(matches!(
            decode_grey_into(&jpg, 32, 16, &mut small),
            Err(JpegError::OutputSize {
                len: 10,
                needed: 512
            })
        ));
        decode_grey_into(&jpg, 32, 16, &mut out).unwrap();
    }

    #[test]
    fn truncated_jpeg_is_an_error() {
        for (w, h, colour) in [(64u16, 64u16, true), (320, 240, true), (100, 60, false)] {
            let jpg = encode_test_jpeg(w, h, colour);
            for cut in [
                0,
                1,
                2,
                3,
                10,
                100,
                300,
                jpg.len() / 2,
                jpg.len() * 9 / 10,
                jpg.len() - 8,
            ] {
                let cut = cut.min(jpg.len() - 8);
                assert!(
                    decode_grey(&jpg[..cut]).is_err(),
                    "{w}x{h} cut at {cut} of {}",
                    jpg.len()
                );
                assert!(decode_rgb(&jpg[..cut]).is_err(), "{w}x{h} cut at {cut}");
                let mut out = vec![0u8; usize::from(w) * usize::from(h)];
                assert!(
                    decode_grey_into(&jpg[..cut], usize::from(w), usize::from(h), &mut out)
                        .is_err()
                );
            }
            // Even with only the EOI missing it is an error: a cut inside the last MCU row looks
            // the same to the decoder, so completeness is decided by the marker.
            assert_eq!(
                decode_grey(&jpg[..jpg.len() - 2]),
                Err(JpegError::Truncated { len: jpg.len() - 2 })
            );
            // Zero padding after EOI, as UVC drivers leave in the buffer, is fine.
            let mut padded = jpg.clone();
            padded.extend_from_slice(&[0; 37]);
            assert_eq!(decode_grey(&padded).unwrap(), decode_grey(&jpg).unwrap());
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        #[test]
        fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..2048)) {
            let _ = decode_grey(&data);
            let _ = decode_rgb(&data);
            let _ = with_default_huffman_tables(&data);
        }

        #[test]
        fn corrupted_jpeg_never_panics(pos in 0usize..4096, byte in any::<u8>(), cut in 0usize..4096) {
            let mut jpg = encode_test_jpeg(48, 40, true);
            let n = jpg.len();
            jpg[pos % n] = byte;
            jpg.truncate(cut.max(1).min(n));
            let _ = decode_grey(&jpg);
            let abbreviated = crate::test_support::try_strip_dht(&jpg).unwrap_or_else(|| jpg.clone());
            let _ = decode_rgb(&abbreviated);
        }
    }
}
