//! Arbitrary bytes as a frame file of a recording's `camera/` directory: the first byte picks the
//! format (PNG, JPEG, PGM) and whether colour is kept, the rest is the file. Also the header-only
//! JPEG size probe and the frame-name parser. A hostile file must give an error: never a panic,
//! never an allocation far beyond what a real frame needs.
#![no_main]

use camera::jpeg::jpeg_dimensions;
use camera::replay::parse_frame_name;
use camera::still::{StillFormat, decode_still};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&sel, file)) = data.split_first() else {
        return;
    };
    let format = match sel % 3 {
        0 => StillFormat::Png,
        1 => StillFormat::Jpeg,
        _ => StillFormat::Pgm,
    };
    let keep_colour = sel & 0x80 != 0;
    if let Ok(img) = decode_still(format, file, keep_colour) {
        // What the decoder promises: a tightly packed grey plane of width × height (and RGB of
        // three times that when kept).
        let n = img.width as usize * img.height as usize;
        assert_eq!(img.grey.len(), n);
        if let Some(rgb) = &img.rgb {
            assert_eq!(rgb.len(), 3 * n);
        }
    }
    if format == StillFormat::Jpeg {
        let _ = jpeg_dimensions(file);
    }
    if let Ok(name) = std::str::from_utf8(file) {
        let _ = parse_frame_name(name);
    }
});
