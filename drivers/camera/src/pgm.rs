//! Binary PGM (Netpbm `P5`) parsing: 8-bit and 16-bit samples, comments anywhere in the header.
//!
//! Format (netpbm.sourceforge.net/doc/pgm.html): `P5`, whitespace, width, whitespace, height,
//! whitespace, maxval (1..=65535), exactly one whitespace byte, then `width * height` samples, one
//! byte each when maxval < 256, else two bytes big-endian. A `#` starts a comment that runs to the
//! end of the line, anywhere before the maxval's terminating whitespace. Samples are scaled to
//! 0..=255 by `round(v * 255 / maxval)`. Bytes after the first image are ignored (Netpbm allows
//! several images in one file).

/// Largest image the parser accepts (pixels): 100 Mpx, far above any camera here; a corrupt
/// header cannot make it allocate gigabytes.
pub const MAX_PGM_PIXELS: u64 = 100_000_000;

/// What is wrong with a PGM file.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PgmError {
    /// Not `P5` (e.g. `P2`, the ASCII variant, or another file type).
    #[error("not a binary PGM: magic {0:?}, expected \"P5\"")]
    BadMagic(String),
    /// The header ended or held something that is not a number where one was expected.
    #[error("header field {field}: {detail}")]
    BadHeader {
        /// "width", "height" or "maxval".
        field: &'static str,
        /// What was found.
        detail: String,
    },
    /// A width or height of zero, or too large an image.
    #[error("bad size {width}x{height} (at most {MAX_PGM_PIXELS} pixels, none zero)")]
    BadSize {
        /// Width.
        width: u64,
        /// Height.
        height: u64,
    },
    /// maxval is 0 or above 65535.
    #[error("maxval {0} outside 1..=65535")]
    BadMaxval(u64),
    /// The file ends before the last sample.
    #[error("pixel data truncated: {len} bytes, expected {expected}")]
    Truncated {
        /// Bytes present.
        len: usize,
        /// Bytes the header promises.
        expected: usize,
    },
    /// A sample exceeds maxval.
    #[error("sample {value} at pixel {index} exceeds maxval {maxval}")]
    SampleAboveMaxval {
        /// The value.
        value: u16,
        /// Pixel index (row-major).
        index: usize,
        /// The header's maxval.
        maxval: u16,
    },
}

/// A parsed PGM scaled to 8 bits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pgm {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// The file's maxval.
    pub maxval: u16,
    /// Grey, row-major, 0..=255.
    pub grey: Vec<u8>,
}

struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
}

impl Cursor<'_> {
    /// Skips whitespace and comments before a header token.
    fn skip_space(&mut self) {
        while let Some(&b) = self.data.get(self.pos) {
            if b == b'#' {
                while let Some(&c) = self.data.get(self.pos) {
                    self.pos += 1;
                    if c == b'\n' || c == b'\r' {
                        break;
                    }
                }
            } else if b.is_ascii_whitespace() {
                self.pos += 1;
            } else {
                break;
            }
        }
    }

    fn number(&mut self, field: &'static str) -> Result<u64, PgmError> {
        self.skip_space();
        let start = self.pos;
        let mut value: u64 = 0;
        while let Some(&b) = self.data.get(self.pos) {
            if !b.is_ascii_digit() {
                break;
            }
            value = value
                .checked_mul(10)
                .and_then(|v| v.checked_add(u64::from(b - b'0')))
                .ok_or_else(|| PgmError::BadHeader {
                    field,
                    detail: "number too large".into(),
                })?;
            self.pos += 1;
        }
        if self.pos == start {
            let detail = match self.data.get(self.pos) {
                None => "header ends".to_string(),
                Some(b) => format!("expected a decimal number, found byte 0x{b:02x}"),
            };
            return Err(PgmError::BadHeader { field, detail });
        }
        Ok(value)
    }
}

/// An 8-bit PGM's samples borrowed from the file's bytes (maxval 255: no scaling to do).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PgmRef<'a> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Grey, row-major, `width * height` bytes.
    pub grey: &'a [u8],
}

/// The header of a PGM and its raw samples (1 or 2 bytes each, as maxval says).
fn split_pgm(data: &[u8]) -> Result<(u32, u32, u16, &[u8]), PgmError> {
    let magic = data.get(..2).unwrap_or(data);
    if magic != b"P5" {
        return Err(PgmError::BadMagic(
            String::from_utf8_lossy(magic).into_owned(),
        ));
    }
    let mut c = Cursor { data, pos: 2 };
    // The magic must be followed by whitespace (or a comment), not glued to the width.
    if !c
        .data
        .get(2)
        .is_some_and(|b| b.is_ascii_whitespace() || *b == b'#')
    {
        return Err(PgmError::BadHeader {
            field: "width",
            detail: "no whitespace after the magic".into(),
        });
    }
    let width = c.number("width")?;
    let height = c.number("height")?;
    let maxval = c.number("maxval")?;
    match c.data.get(c.pos) {
        Some(b) if b.is_ascii_whitespace() => c.pos += 1,
        Some(b) => {
            return Err(PgmError::BadHeader {
                field: "maxval",
                detail: format!("expected one whitespace byte before the pixels, found 0x{b:02x}"),
            });
        }
        None => {
            return Err(PgmError::BadHeader {
                field: "maxval",
                detail: "header ends".into(),
            });
        }
    }
    let pixels = width.saturating_mul(height);
    if width == 0 || height == 0 || pixels > MAX_PGM_PIXELS {
        return Err(PgmError::BadSize { width, height });
    }
    if maxval == 0 || maxval > 65535 {
        return Err(PgmError::BadMaxval(maxval));
    }
    let maxval = maxval as u16;
    let n = pixels as usize;
    let bytes_per = if maxval < 256 { 1 } else { 2 };
    let body = data.get(c.pos..).unwrap_or(&[]);
    let expected = n * bytes_per;
    let samples = body.get(..expected).ok_or(PgmError::Truncated {
        len: body.len(),
        expected,
    })?;
    Ok((width as u32, height as u32, maxval, samples))
}

/// The samples of an 8-bit PGM with maxval 255 borrowed from `data` (a replay reads a frame file
/// into a buffer it reuses and copies the samples once, into shared memory); `Ok(None)` for
/// any other maxval, which [`parse_pgm`] scales.
pub fn borrow_pgm(data: &[u8]) -> Result<Option<PgmRef<'_>>, PgmError> {
    let (width, height, maxval, samples) = split_pgm(data)?;
    Ok((maxval == 255).then_some(PgmRef {
        width,
        height,
        grey: samples,
    }))
}

/// Parses a binary PGM.
pub fn parse_pgm(data: &[u8]) -> Result<Pgm, PgmError> {
    let (width, height, maxval, samples) = split_pgm(data)?;
    let bytes_per = if maxval < 256 { 1 } else { 2 };
    let m = u32::from(maxval);
    let scale = |value: u16, index: usize| -> Result<u8, PgmError> {
        if value > maxval {
            return Err(PgmError::SampleAboveMaxval {
                value,
                index,
                maxval,
            });
        }
        Ok(((u32::from(value) * 255 + m / 2) / m) as u8)
    };
    let grey = if bytes_per == 1 {
        if maxval == 255 {
            samples.to_vec()
        } else {
            samples
                .iter()
                .enumerate()
                .map(|(i, &v)| scale(u16::from(v), i))
                .collect::<Result<_, _>>()?
        }
    } else {
        samples
            .as_chunks::<2>()
            .0
            .iter()
            .enumerate()
            .map(|(i, &s)| scale(u16::from_be_bytes(s), i))
            .collect::<Result<_, _>>()?
    };
    Ok(Pgm {
        width,
        height,
        maxval,
        grey,
    })
}

/// Writes an 8-bit binary PGM (for recordings and tests).
pub fn write_pgm(width: u32, height: u32, grey: &[u8]) -> Vec<u8> {
    let mut out = format!("P5\n{width} {height}\n255\n").into_bytes();
    out.extend_from_slice(grey);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn eight_bit_with_comments() {
        let mut f = b"P5 # a comment\n# another\n3 # w\n2\n# before maxval\n255\n".to_vec();
        f.extend_from_slice(&[0, 1, 2, 253, 254, 255]);
        let p = parse_pgm(&f).unwrap();
        assert_eq!((p.width, p.height, p.maxval), (3, 2, 255));
        assert_eq!(p.grey, [0, 1, 2, 253, 254, 255]);
    }

    #[test]
    fn sixteen_bit_big_endian_is_scaled() {
        let mut f = b"P5\n2 2\n65535\n".to_vec();
        for v in [0u16, 65535, 32768, 257] {
            f.extend_from_slice(&v.to_be_bytes());
        }
        assert_eq!(parse_pgm(&f).unwrap().grey, [0, 255, 128, 1]);
        // 12-bit data (maxval 4095), common from industrial cameras.
        let mut f = b"P5\n3 1\n4095\n".to_vec();
        for v in [0u16, 4095, 2048] {
            f.extend_from_slice(&v.to_be_bytes());
        }
        assert_eq!(parse_pgm(&f).unwrap().grey, [0, 255, 128]);
        // Small maxval, one byte per sample.
        let f = b"P5\n3 1\n15\n\x00\x0f\x08".to_vec();
        assert_eq!(parse_pgm(&f).unwrap().grey, [0, 255, 136]);
    }

    #[test]
    fn round_trip_of_writer() {
        let grey: Vec<u8> = (0..=255).collect();
        let p = parse_pgm(&write_pgm(16, 16, &grey)).unwrap();
        assert_eq!((p.width, p.height, p.grey), (16, 16, grey));
    }

    #[test]
    fn errors_name_what_is_wrong() {
        assert!(matches!(parse_pgm(b"P2\n1 1\n255\n0"), Err(PgmError::BadMagic(m)) if m == "P2"));
        assert!(matches!(parse_pgm(b""), Err(PgmError::BadMagic(_))));
        assert!(matches!(
            parse_pgm(b"P5\nx 1\n255\n"),
            Err(PgmError::BadHeader { field: "width", .. })
        ));
        assert!(matches!(
            parse_pgm(b"P5\n1"),
            Err(PgmError::BadHeader {
                field: "height",
                ..
            })
        ));
        assert!(matches!(
            parse_pgm(b"P5\n1 1\n255"),
            Err(PgmError::BadHeader {
                field: "maxval",
                ..
            })
        ));
        assert!(matches!(
            parse_pgm(b"P5\n0 1\n255\n"),
            Err(PgmError::BadSize { .. })
        ));
        assert!(matches!(
            parse_pgm(b"P5\n100000 100000\n255\n"),
            Err(PgmError::BadSize { .. })
        ));
        assert!(matches!(
            parse_pgm(b"P5\n1 1\n0\n\x00"),
            Err(PgmError::BadMaxval(0))
        ));
        assert!(matches!(
            parse_pgm(b"P5\n1 1\n65536\n\x00\x00"),
            Err(PgmError::BadMaxval(65536))
        ));
        assert!(matches!(
            parse_pgm(b"P5\n2 2\n255\n\x00\x00\x00"),
            Err(PgmError::Truncated {
                len: 3,
                expected: 4
            })
        ));
        assert!(matches!(
            parse_pgm(b"P5\n2 1\n255\n\x00"),
            Err(PgmError::Truncated { .. })
        ));
        assert!(matches!(
            parse_pgm(b"P5\n2 1\n10\n\x05\x0b"),
            Err(PgmError::SampleAboveMaxval {
                value: 11,
                index: 1,
                maxval: 10
            })
        ));
        assert!(matches!(
            parse_pgm(b"P5\n1 1\n99999999999999999999999\n"),
            Err(PgmError::BadHeader { .. })
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]
        #[test]
        fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = parse_pgm(&data);
        }

        #[test]
        fn arbitrary_after_valid_magic_never_panics(tail in proptest::collection::vec(any::<u8>(), 0..300)) {
            let mut data = b"P5 ".to_vec();
            data.extend_from_slice(&tail);
            if let Ok(p) = parse_pgm(&data) {
                prop_assert_eq!(p.grey.len(), (p.width * p.height) as usize);
            }
        }

        #[test]
        fn valid_files_parse_exactly(w in 1u32..20, h in 1u32..20, maxval in 1u16..=65535, seed in any::<u64>()) {
            let mut s = seed;
            let samples: Vec<u16> = (0..w * h).map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 33) % (u64::from(maxval) + 1)) as u16
            }).collect();
            let mut f = format!("P5\n# c\n{w} {h}\n{maxval}\n").into_bytes();
            for &v in &samples {
                if maxval < 256 { f.push(v as u8) } else { f.extend_from_slice(&v.to_be_bytes()) }
            }
            let p = parse_pgm(&f).unwrap();
            for (g, v) in p.grey.iter().zip(&samples) {
                let reference = (f64::from(*v) * 255.0 / f64::from(maxval)).round() as u8;
                prop_assert_eq!(*g, reference);
            }
        }
    }
}
