//! Writes the seed corpus `corpus/still/` from the shared checkerboard photographs (JPEG, PNG) and
//! PGMs made from them, each prefixed with the selector byte `still` reads (format, colour).

use camera::pgm::write_pgm;
use camera::still::{StillFormat, decode_still};
use std::path::{Path, PathBuf};

/// The shared checkerboard folder.
fn boards_dir() -> PathBuf {
    if let Ok(d) = std::env::var("CAMERA_FUZZ_BOARDS") {
        return PathBuf::from(d);
    }
    let local = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../../shared/data/checkerboards"
    ));
    if local.is_dir() {
        local
    } else {
        PathBuf::from("/work/shared/data/checkerboards")
    }
}

/// Selector byte of `still` for a format (colour kept when `colour`).
fn selector(format: StillFormat, colour: bool) -> u8 {
    let f = match format {
        StillFormat::Png => 0,
        StillFormat::Jpeg => 1,
        StillFormat::Pgm => 2,
    };
    f | if colour { 0x80 } else { 0 }
}

fn write(dir: &Path, name: &str, sel: u8, bytes: &[u8]) -> std::io::Result<()> {
    let mut seed = vec![sel];
    seed.extend_from_slice(bytes);
    std::fs::write(dir.join(name), seed)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let src = boards_dir();
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus/still");
    std::fs::create_dir_all(&out)?;
    let mut n = 0;
    // Small files only: libFuzzer mutates whole inputs, a 3 MB PNG would make each run slow. The
    // 640×480 OpenCV JPEGs are ~30 KB; the 1920×1208 PNGs are skipped as inputs but give a PGM crop.
    for (sub, name) in [
        ("opencv", "left01.jpg"),
        ("opencv", "left02.jpg"),
        ("opencv", "board.jpg"),
        ("acfr_fisheye", "pose1.png"),
    ] {
        let bytes = std::fs::read(src.join(sub).join(name))?;
        let format = if name.ends_with(".png") {
            StillFormat::Png
        } else {
            StillFormat::Jpeg
        };
        if bytes.len() <= 200 * 1024 {
            write(&out, name, selector(format, false), &bytes)?;
            write(
                &out,
                &format!("{name}.colour"),
                selector(format, true),
                &bytes,
            )?;
            n += 2;
        }
        // A small grey PGM from the top-left corner of the image, 8-bit and 16-bit.
        let img = decode_still(format, &bytes, false)?;
        let (w, h) = (64u32.min(img.width), 48u32.min(img.height));
        let crop: Vec<u8> = (0..h as usize)
            .flat_map(|r| {
                let start = r * img.width as usize;
                img.grey
                    .get(start..start + w as usize)
                    .unwrap_or(&[])
                    .to_vec()
            })
            .collect();
        write(
            &out,
            &format!("{name}.pgm"),
            selector(StillFormat::Pgm, false),
            &write_pgm(w, h, &crop),
        )?;
        let mut p16 = format!("P5\n# 16-bit\n{w} {h}\n65535\n").into_bytes();
        p16.extend(
            crop.iter()
                .flat_map(|&v| (u16::from(v) * 257).to_be_bytes()),
        );
        write(
            &out,
            &format!("{name}.16.pgm"),
            selector(StillFormat::Pgm, false),
            &p16,
        )?;
        // The same crop as a small grey PNG and an RGB PNG (all three channels the crop).
        for (colour, tag) in [
            (png::ColorType::Grayscale, "g"),
            (png::ColorType::Rgb, "rgb"),
        ] {
            let mut buf = Vec::new();
            let mut enc = png::Encoder::new(&mut buf, w, h);
            enc.set_color(colour);
            enc.set_depth(png::BitDepth::Eight);
            let data: Vec<u8> = if colour == png::ColorType::Rgb {
                crop.iter().flat_map(|&v| [v, v, v]).collect()
            } else {
                crop.clone()
            };
            enc.write_header()?.write_image_data(&data)?;
            write(
                &out,
                &format!("{name}.{tag}.png"),
                selector(StillFormat::Png, true),
                &buf,
            )?;
        }
        n += 4;
    }
    println!("wrote {n} still seeds under {}", out.display());
    Ok(())
}
