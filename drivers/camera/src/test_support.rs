//! Helpers shared by the unit tests: the real-data directory and synthetic JPEGs.

use std::path::PathBuf;

/// `/work/shared/data` (or wherever `shared/` sits beside the workspace): tries
/// `<workspace root>/../shared/data`, then the canonical `/work/shared/data`, so tests run from the
/// main checkout, from a worktree and from CI's clone alike.
pub(crate) fn shared_data() -> PathBuf {
    let workspace = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    let beside = workspace.join("../shared/data");
    if beside.is_dir() {
        beside
    } else {
        PathBuf::from("/work/shared/data")
    }
}

/// Encodes a smooth test image as a baseline JPEG with jpeg-encoder (standard Annex K tables).
pub(crate) fn encode_test_jpeg(width: u16, height: u16, colour: bool) -> Vec<u8> {
    let mut out = Vec::new();
    let enc = jpeg_encoder::Encoder::new(&mut out, 90);
    let (w, h) = (usize::from(width), usize::from(height));
    if colour {
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let i = 3 * (y * w + x);
                rgb[i] = (x * 255 / w.max(1)) as u8;
                rgb[i + 1] = (y * 255 / h.max(1)) as u8;
                rgb[i + 2] = (((x / 16) + (y / 16)) % 2 * 200) as u8;
            }
        }
        enc.encode(&rgb, width, height, jpeg_encoder::ColorType::Rgb)
            .unwrap();
    } else {
        let mut g = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                g[y * w + x] = if ((x / 20) + (y / 20)) % 2 == 0 {
                    30
                } else {
                    220
                };
            }
        }
        enc.encode(&g, width, height, jpeg_encoder::ColorType::Luma)
            .unwrap();
    }
    out
}

/// Removes every DHT segment before the first SOS, as an abbreviated MJPEG frame has none.
pub(crate) fn strip_dht(data: &[u8]) -> Vec<u8> {
    try_strip_dht(data).expect("a well-formed JPEG header")
}

/// `strip_dht` for possibly corrupt input: `None` when the header does not parse.
pub(crate) fn try_strip_dht(data: &[u8]) -> Option<Vec<u8>> {
    let mut out = data.get(..2)?.to_vec();
    let mut pos = 2;
    loop {
        if *data.get(pos)? != 0xFF {
            return None;
        }
        let marker = *data.get(pos + 1)?;
        if marker == 0xDA {
            out.extend_from_slice(data.get(pos..)?);
            return Some(out);
        }
        let len = usize::from(u16::from_be_bytes([
            *data.get(pos + 2)?,
            *data.get(pos + 3)?,
        ]));
        if marker != 0xC4 {
            out.extend_from_slice(data.get(pos..pos + 2 + len)?);
        }
        pos += 2 + len;
    }
}

/// Luma mean of each OpenCV sample JPEG as Pillow 13.0 (libjpeg-turbo, 6.2 API) decodes it:
/// `np.asarray(Image.open(f).convert("L")).mean()` for the grey files; for the colour board.jpg
/// the Y channel libjpeg outputs directly (`im.draft("YCbCr", im.size)`), which is what the driver
/// keeps as grey. Pixel by pixel the decodes differ by at most 1 level (0.7% of pixels).
pub(crate) const OPENCV_GREY_MEANS: [(&str, f64); 14] = [
    ("board.jpg", 103.9745703125),
    ("left01.jpg", 116.560_195_312_5),
    ("left02.jpg", 109.01914388020833),
    ("left03.jpg", 122.86502278645834),
    ("left04.jpg", 117.76733723958333),
    ("left05.jpg", 129.80055013020834),
    ("left06.jpg", 111.62724283854166),
    ("left07.jpg", 119.45980794270834),
    ("left08.jpg", 127.28846028645833),
    ("left09.jpg", 110.43920247395833),
    ("left11.jpg", 108.59836263020833),
    ("left12.jpg", 129.51551106770833),
    ("left13.jpg", 103.09299479166667),
    ("left14.jpg", 109.94486979166666),
];

/// SHA-256 and mean of the grey plane of the ACFR fisheye PNGs (8-bit palette images) as Pillow
/// 13.0 computes it: `a = np.asarray(Image.open(f).convert("L")); sha256(a.tobytes()), a.mean()`.
pub(crate) const ACFR_GREY_SHA256: [(&str, &str, f64); 2] = [
    (
        "pose1.png",
        "d8f16b47d9724b208a1af75a9d851d0d998499d5e9b21c2e69e5adf931ef4781",
        124.04318130863686,
    ),
    (
        "pose10.png",
        "e24d7bc5535c78a272fe64f0963254caaf9246975e893dc348597bdef6060290",
        120.93162294770971,
    ),
];
