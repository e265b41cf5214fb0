//! Pixel-format conversion: any format the driver captures to a tightly packed 8-bit grey plane
//! (and, when asked, packed RGB8), written into caller-provided buffers so a publisher can hand in
//! a shared-memory slice and no copy is made.
//!
//! Grey is the luma the camera encodes: Y of YUYV/UYVY/NV12 as is (no range expansion: corner
//! detection is invariant to an affine change of intensity), the JPEG's own Y for MJPEG (whether or
//! not colour is kept), and BT.601
//! luma for RGB input, `Y = (19595 R + 38470 G + 7471 B + 2^15) >> 16` (0.299, 0.587, 0.114 in 16-bit
//! fixed point; the same integers Pillow and libjpeg use, so results match them exactly).
//! Colour from YUV uses BT.601 limited range (V4L2's default for SMPTE 170M YUV).

use crate::frame::PixelFormat;
use crate::jpeg::{self, JpegError};

/// Largest image the converters accept (pixels): 2^28, 268 Mpx, far beyond any camera; it keeps
/// every size computation below (up to 3 bytes × pixels + a stride per row) far from overflow.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 28;

/// Layout of a raw capture buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawLayout {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes from the start of one row to the next (V4L2 `bytesperline`; for NV12 the stride of
    /// both planes). 0 means "tightly packed". Ignored for MJPEG.
    pub bytes_per_line: u32,
}

impl RawLayout {
    /// A tightly packed layout.
    pub const fn packed(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            bytes_per_line: 0,
        }
    }
}

/// Why a buffer could not be converted.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ConvertError {
    /// Width or height is zero.
    #[error("{format}: empty image {width}x{height}")]
    EmptyImage {
        /// The format being converted.
        format: PixelFormat,
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
    },
    /// The image is larger than [`MAX_IMAGE_PIXELS`] or its stride makes the buffer size overflow.
    #[error("{format}: image {width}x{height} (bytes_per_line {bytes_per_line}) is too large")]
    TooLarge {
        /// The format being converted.
        format: PixelFormat,
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// The stride given.
        bytes_per_line: u32,
    },
    /// `bytes_per_line` is smaller than a row of pixels needs.
    #[error(
        "{format}: bytes_per_line {bytes_per_line} is less than the {min} a {width}-pixel row needs"
    )]
    StrideTooSmall {
        /// The format being converted.
        format: PixelFormat,
        /// The stride given.
        bytes_per_line: u32,
        /// The smallest valid stride.
        min: usize,
        /// Width in pixels.
        width: u32,
    },
    /// The capture buffer is shorter than the image (truncated frame).
    #[error("{format}: buffer holds {len} bytes, a {width}x{height} image needs {needed}")]
    BufferTooShort {
        /// The format being converted.
        format: PixelFormat,
        /// Bytes in the buffer.
        len: usize,
        /// Bytes needed.
        needed: usize,
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
    },
    /// An output buffer is not the size of the image.
    #[error("{plane} output buffer holds {len} bytes, expected {expected}")]
    OutputSize {
        /// "grey" or "rgb".
        plane: &'static str,
        /// Bytes in the buffer.
        len: usize,
        /// Bytes expected.
        expected: usize,
    },
    /// The format cannot be converted here (a decoded still image has no raw layout).
    #[error("{0}: not a raw capture format")]
    Unsupported(PixelFormat),
    /// The MJPEG frame did not decode.
    #[error("MJPEG: {0}")]
    Jpeg(#[from] JpegError),
}

/// Bytes per row (without padding) and number of bytes of a whole buffer, per format.
fn geometry(format: PixelFormat, layout: RawLayout) -> Result<(usize, usize), ConvertError> {
    let (w, h) = (layout.width as usize, layout.height as usize);
    if w == 0 || h == 0 {
        return Err(ConvertError::EmptyImage {
            format,
            width: layout.width,
            height: layout.height,
        });
    }
    let min_row = match format {
        // A 4:2:2 macropixel is 4 bytes for 2 pixels; an odd width still needs the whole one.
        PixelFormat::Yuyv | PixelFormat::Uyvy => w.div_ceil(2) * 4,
        PixelFormat::Grey | PixelFormat::Nv12 => w,
        PixelFormat::Rgb24 | PixelFormat::Bgr24 => 3 * w,
        PixelFormat::Mjpeg | PixelFormat::Image => return Err(ConvertError::Unsupported(format)),
    };
    let stride = if layout.bytes_per_line == 0 {
        min_row
    } else {
        layout.bytes_per_line as usize
    };
    if stride < min_row {
        return Err(ConvertError::StrideTooSmall {
            format,
            bytes_per_line: layout.bytes_per_line,
            min: min_row,
            width: layout.width,
        });
    }
    // The last row needs no padding after it (drivers trim bytesused to the data).
    let needed = match format {
        PixelFormat::Nv12 => {
            // Y plane of h rows, then h/2 (rounded up) rows of interleaved CbCr, same stride.
            let uv_rows = h.div_ceil(2);
            stride * h + stride * (uv_rows - 1) + w.div_ceil(2) * 2
        }
        _ => stride * (h - 1) + min_row,
    };
    Ok((stride, needed))
}

fn check_output(plane: &'static str, buf: &[u8], expected: usize) -> Result<(), ConvertError> {
    if buf.len() == expected {
        Ok(())
    } else {
        Err(ConvertError::OutputSize {
            plane,
            len: buf.len(),
            expected,
        })
    }
}

/// Converts one captured buffer to grey (always) and RGB8 (when `rgb` is given).
///
/// `grey` must hold `width * height` bytes, `rgb` `3 * width * height`. For MJPEG the layout's
/// width and height are the negotiated size the JPEG must have.
pub fn convert(
    format: PixelFormat,
    src: &[u8],
    layout: RawLayout,
    grey: &mut [u8],
    rgb: Option<&mut [u8]>,
) -> Result<(), ConvertError> {
    let too_large = ConvertError::TooLarge {
        format,
        width: layout.width,
        height: layout.height,
        bytes_per_line: layout.bytes_per_line,
    };
    if u64::from(layout.width) * u64::from(layout.height) > MAX_IMAGE_PIXELS
        || u64::from(layout.bytes_per_line) * u64::from(layout.height) > 4 * MAX_IMAGE_PIXELS
    {
        return Err(too_large);
    }
    let (w, h) = (layout.width as usize, layout.height as usize);
    check_output("grey", grey, w * h)?;
    if let Some(rgb) = rgb.as_deref() {
        check_output("rgb", rgb, 3 * w * h)?;
    }
    if format == PixelFormat::Mjpeg {
        if w == 0 || h == 0 {
            return Err(ConvertError::EmptyImage {
                format,
                width: layout.width,
                height: layout.height,
            });
        }
        return match rgb {
            Some(rgb) => Ok(jpeg::decode_grey_rgb_into(src, w, h, grey, rgb)?),
            None => Ok(jpeg::decode_grey_into(src, w, h, grey)?),
        };
    }
    let (stride, needed) = geometry(format, layout)?;
    if src.len() < needed {
        return Err(ConvertError::BufferTooShort {
            format,
            len: src.len(),
            needed,
            width: layout.width,
            height: layout.height,
        });
    }
    match format {
        PixelFormat::Yuyv => {
            packed422_grey_kernel(src, stride, w, h, grey, 0);
            if let Some(rgb) = rgb {
                packed422_rgb_kernel(src, stride, w, h, rgb, false);
            }
        }
        PixelFormat::Uyvy => {
            packed422_grey_kernel(src, stride, w, h, grey, 1);
            if let Some(rgb) = rgb {
                packed422_rgb_kernel(src, stride, w, h, rgb, true);
            }
        }
        PixelFormat::Grey => {
            copy_rows(src, stride, w, h, grey);
            if let Some(rgb) = rgb {
                for (px, &g) in rgb.chunks_exact_mut(3).zip(grey.iter()) {
                    px.fill(g);
                }
            }
        }
        PixelFormat::Nv12 => {
            copy_rows(src, stride, w, h, grey);
            if let Some(rgb) = rgb {
                nv12_rgb_kernel(src, stride, w, h, rgb);
            }
        }
        PixelFormat::Rgb24 => {
            rgb24_grey_kernel(src, stride, w, h, grey, false);
            if let Some(rgb) = rgb {
                copy_rows(src, stride, 3 * w, h, rgb);
            }
        }
        PixelFormat::Bgr24 => {
            rgb24_grey_kernel(src, stride, w, h, grey, true);
            if let Some(rgb) = rgb {
                for (dst_row, src_row) in rgb.chunks_exact_mut(3 * w).zip(src.chunks(stride)) {
                    for (d, &[b, g, r]) in dst_row
                        .as_chunks_mut::<3>()
                        .0
                        .iter_mut()
                        .zip(src_row.as_chunks::<3>().0)
                    {
                        *d = [r, g, b];
                    }
                }
            }
        }
        PixelFormat::Mjpeg | PixelFormat::Image => return Err(ConvertError::Unsupported(format)),
    }
    Ok(())
}

/// Converts to grey only; see [`convert`].
pub fn to_grey(
    format: PixelFormat,
    src: &[u8],
    layout: RawLayout,
    grey: &mut [u8],
) -> Result<(), ConvertError> {
    convert(format, src, layout, grey, None)
}

/// BT.601 luma of one RGB pixel in 16-bit fixed point, rounded.
#[inline]
pub fn luma_bt601(r: u8, g: u8, b: u8) -> u8 {
    ((19595 * u32::from(r) + 38470 * u32::from(g) + 7471 * u32::from(b) + 32768) >> 16) as u8
}

/// Copies `h` rows of `row_bytes` from a strided source into a packed destination. The caller
/// has checked `src` holds `stride * (h - 1) + row_bytes` bytes and `dst` `row_bytes * h`.
fn copy_rows(src: &[u8], stride: usize, row_bytes: usize, h: usize, dst: &mut [u8]) {
    for (dst_row, src_row) in dst
        .chunks_exact_mut(row_bytes)
        .zip(src.chunks(stride))
        .take(h)
    {
        if let Some(s) = src_row.get(..row_bytes) {
            dst_row.copy_from_slice(s);
        }
    }
}

/// Y of packed 4:2:2: every other byte starting at `y_offset` (0 for YUYV, 1 for UYVY).
fn packed422_grey_kernel(
    src: &[u8],
    stride: usize,
    w: usize,
    h: usize,
    grey: &mut [u8],
    y_offset: usize,
) {
    for (dst_row, src_row) in grey.chunks_exact_mut(w).zip(src.chunks(stride)).take(h) {
        let (pairs, last) = dst_row.as_chunks_mut::<2>();
        let macro_px = src_row.as_chunks::<4>().0;
        for (d, &[a, b, c, e]) in pairs.iter_mut().zip(macro_px) {
            *d = if y_offset == 0 { [a, c] } else { [b, e] };
        }
        // Odd width: the last pixel is the first Y of one more macropixel.
        if let ([last], Some(s)) = (last, macro_px.get(pairs.len())) {
            *last = s.get(y_offset).copied().unwrap_or(0);
        }
    }
}

/// BT.601 limited-range YCbCr to RGB (ITU-R BT.601 with 8-bit integer coefficients ×256).
#[inline]
fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let c = 298 * (i32::from(y) - 16);
    let d = i32::from(cb) - 128;
    let e = i32::from(cr) - 128;
    let clip = |v: i32| ((v + 128) >> 8).clamp(0, 255) as u8;
    [
        clip(c + 409 * e),
        clip(c - 100 * d - 208 * e),
        clip(c + 516 * d),
    ]
}

/// Packed 4:2:2 to RGB: YUYV (Y0 U Y1 V) or, with `uyvy`, UYVY (U Y0 V Y1).
fn packed422_rgb_kernel(src: &[u8], stride: usize, w: usize, h: usize, rgb: &mut [u8], uyvy: bool) {
    for (dst_row, src_row) in rgb.chunks_exact_mut(3 * w).zip(src.chunks(stride)).take(h) {
        let mut pixels = dst_row.as_chunks_mut::<3>().0.iter_mut();
        for &[a, b, c, d] in src_row.as_chunks::<4>().0.iter().take(w.div_ceil(2)) {
            let (y0, u, y1, v) = if uyvy { (b, a, d, c) } else { (a, b, c, d) };
            if let Some(p) = pixels.next() {
                *p = ycbcr_to_rgb(y0, u, v);
            }
            if let Some(p) = pixels.next() {
                *p = ycbcr_to_rgb(y1, u, v);
            }
        }
    }
}

/// NV12 to RGB: each CbCr pair covers a 2×2 block of Y.
fn nv12_rgb_kernel(src: &[u8], stride: usize, w: usize, h: usize, rgb: &mut [u8]) {
    let Some((y_plane, uv_plane)) = src.split_at_checked(stride * h) else {
        return; // unreachable: the caller checked the buffer holds both planes
    };
    for (row, (dst_row, y_row)) in rgb
        .chunks_exact_mut(3 * w)
        .zip(y_plane.chunks(stride))
        .enumerate()
    {
        let uv_row = uv_plane.get((row / 2) * stride..).unwrap_or(&[]);
        for (x, (p, &y)) in dst_row
            .as_chunks_mut::<3>()
            .0
            .iter_mut()
            .zip(y_row.iter())
            .enumerate()
        {
            let cb = uv_row.get((x / 2) * 2).copied().unwrap_or(128);
            let cr = uv_row.get((x / 2) * 2 + 1).copied().unwrap_or(128);
            *p = ycbcr_to_rgb(y, cb, cr);
        }
    }
}

/// BT.601 luma of packed RGB (or, with `bgr`, BGR) pixels.
fn rgb24_grey_kernel(src: &[u8], stride: usize, w: usize, h: usize, grey: &mut [u8], bgr: bool) {
    for (dst_row, src_row) in grey.chunks_exact_mut(w).zip(src.chunks(stride)).take(h) {
        for (d, &[a, b, c]) in dst_row.iter_mut().zip(src_row.as_chunks::<3>().0) {
            *d = if bgr {
                luma_bt601(c, b, a)
            } else {
                luma_bt601(a, b, c)
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn lcg(seed: u64) -> impl FnMut() -> u8 {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as u8
        }
    }

    #[test]
    fn yuyv_and_uyvy_grey_is_the_y_samples_with_padding_skipped() {
        for seed in 0..20u64 {
            let mut rnd = lcg(seed);
            let w = 2 + (rnd() as usize % 40);
            let h = 1 + (rnd() as usize % 20);
            let pad = rnd() as usize % 9;
            let stride = w.div_ceil(2) * 4 + pad;
            let src: Vec<u8> = (0..stride * h).map(|_| rnd()).collect();
            for (fmt, yo) in [(PixelFormat::Yuyv, 0usize), (PixelFormat::Uyvy, 1)] {
                let mut grey = vec![0u8; w * h];
                let layout = RawLayout {
                    width: w as u32,
                    height: h as u32,
                    bytes_per_line: stride as u32,
                };
                to_grey(fmt, &src, layout, &mut grey).unwrap();
                for y in 0..h {
                    for x in 0..w {
                        assert_eq!(
                            grey[y * w + x],
                            src[y * stride + 2 * x + yo],
                            "{fmt} seed {seed}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn nv12_grey_is_the_y_plane_and_colour_uses_the_shared_chroma() {
        for seed in 0..20u64 {
            let mut rnd = lcg(seed);
            let w = 1 + (rnd() as usize % 30);
            let h = 1 + (rnd() as usize % 30);
            let stride = w + rnd() as usize % 17;
            let uv_rows = h.div_ceil(2);
            let src: Vec<u8> = (0..stride * (h + uv_rows)).map(|_| rnd()).collect();
            let layout = RawLayout {
                width: w as u32,
                height: h as u32,
                bytes_per_line: stride as u32,
            };
            let mut grey = vec![0u8; w * h];
            let mut rgb = vec![0u8; 3 * w * h];
            convert(PixelFormat::Nv12, &src, layout, &mut grey, Some(&mut rgb)).unwrap();
            for y in 0..h {
                for x in 0..w {
                    let yv = src[y * stride + x];
                    assert_eq!(grey[y * w + x], yv);
                    let uv = stride * h + (y / 2) * stride + (x / 2) * 2;
                    let expect = ycbcr_to_rgb(yv, src[uv], src[uv + 1]);
                    assert_eq!(&rgb[3 * (y * w + x)..3 * (y * w + x) + 3], &expect);
                }
            }
        }
    }

    #[test]
    fn rgb_and_bgr_luma_match_float_reference_within_one() {
        let mut max_err = 0i32;
        for seed in 0..50u64 {
            let mut rnd = lcg(seed);
            let (w, h) = (17usize, 5usize);
            let src: Vec<u8> = (0..3 * w * h).map(|_| rnd()).collect();
            let mut grey_rgb = vec![0u8; w * h];
            let mut grey_bgr = vec![0u8; w * h];
            to_grey(
                PixelFormat::Rgb24,
                &src,
                RawLayout::packed(w as u32, h as u32),
                &mut grey_rgb,
            )
            .unwrap();
            to_grey(
                PixelFormat::Bgr24,
                &src,
                RawLayout::packed(w as u32, h as u32),
                &mut grey_bgr,
            )
            .unwrap();
            for (i, px) in src.chunks_exact(3).enumerate() {
                let (r, g, b) = (f64::from(px[0]), f64::from(px[1]), f64::from(px[2]));
                let reference = (0.299 * r + 0.587 * g + 0.114 * b).round() as i32;
                let reference_bgr = (0.299 * b + 0.587 * g + 0.114 * r).round() as i32;
                let e1 = (i32::from(grey_rgb[i]) - reference).abs();
                let e2 = (i32::from(grey_bgr[i]) - reference_bgr).abs();
                max_err = max_err.max(e1).max(e2);
            }
        }
        assert!(max_err <= 1, "max error {max_err}");
        // Known values: pure primaries and the extremes.
        assert_eq!(luma_bt601(255, 255, 255), 255);
        assert_eq!(luma_bt601(0, 0, 0), 0);
        assert_eq!(luma_bt601(255, 0, 0), 76);
        assert_eq!(luma_bt601(0, 255, 0), 150);
        assert_eq!(luma_bt601(0, 0, 255), 29);
    }

    #[test]
    fn yuv_to_rgb_known_values() {
        // BT.601 limited range: Y=16 black, Y=235 white, and the 75% colour bars (SMPTE) values.
        assert_eq!(ycbcr_to_rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(ycbcr_to_rgb(235, 128, 128), [255, 255, 255]);
        // 100% red in BT.601 limited range is (Y, Cb, Cr) = (81, 90, 240).
        let red = ycbcr_to_rgb(81, 90, 240);
        assert!(red[0] >= 254 && red[1] <= 1 && red[2] <= 1, "{red:?}");
        // A YUYV buffer of that red keeps it through the packed kernel, and grey is its Y.
        let src = [81u8, 90, 81, 240];
        let mut grey = [0u8; 2];
        let mut rgb = [0u8; 6];
        convert(
            PixelFormat::Yuyv,
            &src,
            RawLayout::packed(2, 1),
            &mut grey,
            Some(&mut rgb),
        )
        .unwrap();
        assert_eq!(grey, [81, 81]);
        assert_eq!(&rgb[..3], &red);
        assert_eq!(&rgb[3..], &red);
    }

    #[test]
    fn grey_with_stride_drops_the_padding() {
        let src: Vec<u8> = (0..4 * 7).map(|i| i as u8).collect();
        let mut grey = vec![0u8; 3 * 4];
        to_grey(
            PixelFormat::Grey,
            &src,
            RawLayout {
                width: 3,
                height: 4,
                bytes_per_line: 7,
            },
            &mut grey,
        )
        .unwrap();
        assert_eq!(grey, [0, 1, 2, 7, 8, 9, 14, 15, 16, 21, 22, 23]);
    }

    #[test]
    fn truncated_buffers_and_bad_strides_are_errors() {
        let layout = RawLayout {
            width: 8,
            height: 4,
            bytes_per_line: 0,
        };
        let mut grey = vec![0u8; 32];
        for fmt in [
            PixelFormat::Yuyv,
            PixelFormat::Uyvy,
            PixelFormat::Grey,
            PixelFormat::Nv12,
            PixelFormat::Rgb24,
        ] {
            let full = match fmt {
                PixelFormat::Yuyv | PixelFormat::Uyvy => 64,
                PixelFormat::Grey => 32,
                PixelFormat::Nv12 => 48,
                _ => 96,
            };
            to_grey(fmt, &vec![0; full], layout, &mut grey).unwrap();
            assert!(
                matches!(
                    to_grey(fmt, &vec![0; full - 1], layout, &mut grey),
                    Err(ConvertError::BufferTooShort { needed, .. }) if needed == full
                ),
                "{fmt}"
            );
        }
        assert!(matches!(
            to_grey(
                PixelFormat::Yuyv,
                &[0; 64],
                RawLayout {
                    width: 8,
                    height: 4,
                    bytes_per_line: 15
                },
                &mut grey
            ),
            Err(ConvertError::StrideTooSmall { min: 16, .. })
        ));
        assert!(matches!(
            to_grey(
                PixelFormat::Grey,
                &[0; 64],
                RawLayout::packed(8, 4),
                &mut [0u8; 31]
            ),
            Err(ConvertError::OutputSize { .. })
        ));
        assert!(matches!(
            to_grey(PixelFormat::Grey, &[], RawLayout::packed(0, 4), &mut []),
            Err(ConvertError::EmptyImage { .. })
        ));
        assert!(matches!(
            to_grey(
                PixelFormat::Mjpeg,
                &[0xFF, 0xD8, 0xFF],
                RawLayout::packed(8, 4),
                &mut grey
            ),
            Err(ConvertError::Jpeg(_))
        ));
    }

    #[test]
    fn mjpeg_colour_and_grey_agree() {
        let jpg = crate::test_support::encode_test_jpeg(64, 32, true);
        let layout = RawLayout::packed(64, 32);
        let mut grey_only = vec![0u8; 64 * 32];
        to_grey(PixelFormat::Mjpeg, &jpg, layout, &mut grey_only).unwrap();
        let mut grey = vec![0u8; 64 * 32];
        let mut rgb = vec![0u8; 3 * 64 * 32];
        convert(PixelFormat::Mjpeg, &jpg, layout, &mut grey, Some(&mut rgb)).unwrap();
        // Grey does not depend on whether colour is kept.
        assert_eq!(grey, grey_only);
        assert!(rgb.chunks_exact(3).any(|p| p[0] != p[2]), "colour survives");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]
        #[test]
        fn conversions_never_panic(
            fmt_i in 0usize..7, w in 0u32..40, h in 0u32..40, bpl in 0u32..200,
            len in 0usize..12_000, keep_rgb in any::<bool>(), out_delta in -2i64..2,
        ) {
            let fmt = PixelFormat::V4L2_DEFAULT_PREFERENCE[fmt_i];
            let src: Vec<u8> = (0..len).map(|i| (i * 31 % 251) as u8).collect();
            let n = ((w * h) as i64 + if out_delta == 1 { 1 } else { 0 }).max(0) as usize;
            // Sizes at the limit must be refused before any allocation or arithmetic.
            let huge = RawLayout { width: u32::MAX, height: u32::MAX, bytes_per_line: u32::MAX };
            let refused = matches!(convert(fmt, &src, huge, &mut [], None), Err(ConvertError::TooLarge { .. }));
            prop_assert!(refused);
            let mut grey = vec![0u8; n];
            let mut rgb = vec![0u8; 3 * (w * h) as usize];
            let layout = RawLayout { width: w, height: h, bytes_per_line: bpl };
            let result = convert(fmt, &src, layout, &mut grey, keep_rgb.then_some(&mut rgb[..]));
            if result.is_ok() {
                prop_assert_eq!(grey.len(), (w * h) as usize);
            }
        }
    }
}
