//! One conformance test run over every frame source that can run without a camera: the directory
//! replay source and the synthetic source (generator and image list). The V4L2 source's logic is
//! covered by the unit tests of the pure pieces it is built from (negotiate, convert, jpeg,
//! timestamp, device, retry) and of its thin layer's error paths.
//!
//! Truth: frames drawn by a known pattern at known times; the replay source must give back
//! exactly the frames a synthetic source produced and that were written to disk losslessly.

// Test helpers outside #[test] functions are test code too; clippy.toml only relaxes #[test] fns.
#![allow(clippy::unwrap_used, clippy::panic, clippy::indexing_slicing)]

use std::path::Path;
use std::time::Duration;

use camera::still::StillImage;
use camera::{
    Frame, FrameOptions, FrameSource, NextFrame, NextFrameInto, ReplaySource, SourceError,
    SyntheticSource,
};

mod common;
use common::shared_data;

/// A pattern with a per-frame shift, so every frame differs and its content is predictable.
fn pattern(index: u64, w: u32, grey: &mut [u8]) {
    for (i, px) in grey.iter_mut().enumerate() {
        let (x, y) = (i as u64 % u64::from(w), i as u64 / u64::from(w));
        *px = ((x * 7 + y * 13 + index * 31) % 256) as u8;
    }
}

/// What a conforming source must do, whatever it is. Returns the frames it delivered.
fn check_conformance(source: &mut dyn FrameSource, keep_colour: bool) -> (Vec<Frame>, Vec<String>) {
    let mut frames: Vec<Frame> = Vec::new();
    let mut errors = Vec::new();
    let mut calls = 0;
    loop {
        calls += 1;
        assert!(calls < 10_000, "source never ends: {}", source.describe());
        match source.next_frame(Duration::from_millis(10)) {
            Ok(NextFrame::Frame(f)) => {
                assert_eq!(
                    f.grey.len(),
                    f.width as usize * f.height as usize,
                    "grey is tightly packed"
                );
                if let Some(rgb) = &f.rgb {
                    assert!(keep_colour, "colour only when asked");
                    assert_eq!(rgb.len(), 3 * f.grey.len());
                }
                if let Some(prev) = frames.last() {
                    assert!(
                        f.t_ns > prev.t_ns,
                        "time strictly increases: {} then {}",
                        prev.t_ns,
                        f.t_ns
                    );
                    assert!(f.sequence > prev.sequence, "sequence strictly increases");
                }
                frames.push(f);
            }
            Ok(NextFrame::TimedOut) => panic!("offline sources never time out"),
            Ok(NextFrame::EndOfStream) => break,
            // An error about one frame does not end the stream.
            Err(e) => errors.push(e.to_string()),
        }
    }
    // End of stream is sticky.
    for _ in 0..3 {
        assert!(matches!(
            source.next_frame(Duration::ZERO),
            Ok(NextFrame::EndOfStream)
        ));
    }
    let c = source.counters();
    assert_eq!(
        c.frames,
        frames.len() as u64,
        "counters count what was delivered"
    );
    assert_eq!(c.decode_errors, errors.len() as u64);
    assert!(!source.describe().is_empty());
    (frames, errors)
}

fn times(n: u64) -> Vec<u64> {
    // 30 fps with a little jitter, starting at a realistic epoch time.
    (0..n)
        .map(|i| 1_760_000_000_000_000_000 + i * 33_333_333 + (i * 7919) % 1000)
        .collect()
}

fn generator_source(w: u32, h: u32, n: u64, keep_colour: bool) -> SyntheticSource {
    SyntheticSource::from_generator(
        w,
        h,
        times(n),
        FrameOptions { keep_colour },
        Box::new(move |i, _t, grey, rgb| {
            pattern(i, w, grey);
            if let Some(rgb) = rgb {
                for (px, &g) in rgb.chunks_exact_mut(3).zip(grey.iter()) {
                    px.copy_from_slice(&[g, 255 - g, g / 2]);
                }
            }
            true
        }),
    )
    .unwrap()
}

fn write_png_grey(path: &Path, w: u32, h: u32, grey: &[u8]) {
    let file = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header().unwrap().write_image_data(grey).unwrap();
}

#[test]
fn synthetic_generator_conforms_and_delivers_the_pattern() {
    for keep_colour in [false, true] {
        for (w, h, n) in [(64u32, 48u32, 20u64), (7, 3, 5), (1, 1, 1), (16, 16, 0)] {
            let mut src = generator_source(w, h, n, keep_colour);
            let (frames, errors) = check_conformance(&mut src, keep_colour);
            assert!(errors.is_empty());
            assert_eq!(frames.len() as u64, n);
            for (i, f) in frames.iter().enumerate() {
                let mut expect = vec![0u8; (w * h) as usize];
                pattern(i as u64, w, &mut expect);
                assert_eq!(f.grey, expect);
                assert_eq!(f.t_ns, times(n)[i]);
                assert_eq!(f.rgb.is_some(), keep_colour);
            }
        }
    }
}

#[test]
fn synthetic_images_conform() {
    let imgs: Vec<(u64, StillImage)> = times(6)
        .into_iter()
        .enumerate()
        .map(|(i, t)| {
            let mut grey = vec![0u8; 12];
            pattern(i as u64, 4, &mut grey);
            (
                t,
                StillImage {
                    width: 4,
                    height: 3,
                    grey,
                    rgb: Some(vec![9; 36]),
                },
            )
        })
        .collect();
    for keep in [false, true] {
        let mut src =
            SyntheticSource::from_images(imgs.clone(), FrameOptions { keep_colour: keep }).unwrap();
        let (frames, _) = check_conformance(&mut src, keep);
        assert_eq!(frames.len(), 6);
        assert_eq!(frames[3].grey, imgs[3].1.grey);
    }
    // Times that do not increase, and images whose size is a lie, are refused up front.
    let mut bad = imgs.clone();
    bad.swap(1, 2);
    assert!(matches!(
        SyntheticSource::from_images(bad, FrameOptions::default()),
        Err(SourceError::Synthetic { index: 2, .. })
    ));
    let mut lie = imgs;
    lie[4].1.width = 5;
    assert!(matches!(
        SyntheticSource::from_images(lie, FrameOptions::default()),
        Err(SourceError::Synthetic { index: 4, .. })
    ));
}

#[test]
fn replay_gives_back_what_the_synthetic_source_recorded() {
    // Record a synthetic stream to a frame directory (alternating lossless PGM and PNG), add the
    // kinds of clutter real recordings have, replay it, and compare frame by frame.
    let dir = tempfile::tempdir().unwrap();
    let cam = dir.path().join("camera");
    std::fs::create_dir(&cam).unwrap();
    let (w, h) = (40u32, 30u32);
    let mut synth = generator_source(w, h, 12, false);
    let mut recorded = Vec::new();
    while let NextFrame::Frame(f) = synth.next_frame(Duration::ZERO).unwrap() {
        if f.sequence % 2 == 0 {
            std::fs::write(
                cam.join(format!("{}.pgm", f.t_ns)),
                camera::pgm::write_pgm(w, h, &f.grey),
            )
            .unwrap();
        } else {
            write_png_grey(&cam.join(format!("{}.png", f.t_ns)), w, h, &f.grey);
        }
        recorded.push(f);
    }
    std::fs::write(cam.join("README.txt"), b"not a frame").unwrap();
    std::fs::write(cam.join("0042.png"), b"leading zero: not a frame name").unwrap();
    std::fs::create_dir(cam.join("thumbnails")).unwrap();

    let mut replay = ReplaySource::open_recording(dir.path(), FrameOptions::default()).unwrap();
    assert_eq!(replay.counters().skipped_files, 3);
    let (frames, errors) = check_conformance(&mut replay, false);
    assert!(errors.is_empty(), "{errors:?}");
    assert_eq!(frames.len(), recorded.len());
    for (a, b) in frames.iter().zip(&recorded) {
        assert_eq!((a.t_ns, a.width, a.height), (b.t_ns, b.width, b.height));
        assert_eq!(
            a.grey, b.grey,
            "frame {} differs after the disk round trip",
            a.t_ns
        );
    }
}

#[test]
fn replay_reports_a_corrupt_frame_by_name_and_continues() {
    let dir = tempfile::tempdir().unwrap();
    for t in [100u64, 200, 300] {
        std::fs::write(
            dir.path().join(format!("{t}.pgm")),
            camera::pgm::write_pgm(2, 2, &[1, 2, 3, 4]),
        )
        .unwrap();
    }
    // A truncated PGM, a JPEG that is not one, and an empty PNG, between good frames.
    std::fs::write(dir.path().join("150.pgm"), b"P5\n2 2\n255\n\x01").unwrap();
    std::fs::write(dir.path().join("250.jpg"), b"\xFF\xD8garbage").unwrap();
    std::fs::write(dir.path().join("350.png"), b"").unwrap();
    let mut replay = ReplaySource::open(dir.path(), FrameOptions::default()).unwrap();
    let (frames, errors) = check_conformance(&mut replay, false);
    assert_eq!(
        frames.iter().map(|f| f.t_ns).collect::<Vec<_>>(),
        [100, 200, 300]
    );
    assert_eq!(errors.len(), 3);
    assert!(
        errors[0].contains("150.pgm") && errors[0].contains("truncated"),
        "{}",
        errors[0]
    );
    assert!(
        errors[1].contains("250.jpg") && errors[1].contains("JPEG"),
        "{}",
        errors[1]
    );
    assert!(
        errors[2].contains("350.png") && errors[2].contains("PNG"),
        "{}",
        errors[2]
    );
}

#[test]
fn replay_of_real_checkerboard_photographs() {
    // The real third-party images, named as a recording would name them.
    let data = shared_data().join("checkerboards");
    let dir = tempfile::tempdir().unwrap();
    let files = [
        ("opencv/left01.jpg", 1_000u64, (640u32, 480u32), false),
        ("opencv/board.jpg", 2_000, (640, 480), true),
        ("acfr_fisheye/pose1.png", 3_000, (1920, 1208), true),
    ];
    for (src, t, _, _) in files {
        let ext = Path::new(src).extension().unwrap().to_str().unwrap();
        std::fs::copy(data.join(src), dir.path().join(format!("{t}.{ext}"))).unwrap();
    }
    let mut replay = ReplaySource::open(dir.path(), FrameOptions { keep_colour: true }).unwrap();
    let (frames, errors) = check_conformance(&mut replay, true);
    assert!(errors.is_empty(), "{errors:?}");
    for (f, (name, t, (w, h), colour)) in frames.iter().zip(files) {
        assert_eq!((f.t_ns, f.width, f.height), (t, w, h), "{name}");
        assert_eq!(f.rgb.is_some(), colour, "{name}");
        // Not blank: a checkerboard photo spans most of the grey range.
        let (min, max) = f
            .grey
            .iter()
            .fold((255u8, 0u8), |(a, b), &v| (a.min(v), b.max(v)));
        assert!(max - min > 150, "{name}: grey range {min}..{max}");
    }
}

#[test]
fn next_frame_into_caller_buffers_matches_next_frame() {
    // The publisher's path (planes written into its buffers) gives the same frames as the owned
    // path, for every source; a buffer of the wrong size is an error naming the sizes.
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (12u32, 8u32);
    let mut synth = generator_source(w, h, 4, false);
    while let NextFrame::Frame(f) = synth.next_frame(Duration::ZERO).unwrap() {
        std::fs::write(
            dir.path().join(format!("{}.pgm", f.t_ns)),
            camera::pgm::write_pgm(w, h, &f.grey),
        )
        .unwrap();
    }
    type Make = Box<dyn Fn() -> Box<dyn FrameSource>>;
    let path = dir.path().to_path_buf();
    let makers: Vec<Make> = vec![
        Box::new(move || Box::new(generator_source(w, h, 4, true))),
        Box::new(move || Box::new(ReplaySource::open(&path, FrameOptions::default()).unwrap())),
    ];
    for make in makers {
        let mut owned = make();
        let mut into = make();
        let mut grey = vec![0u8; (w * h) as usize];
        let mut rgb = vec![0u8; 3 * (w * h) as usize];
        loop {
            let a = owned.next_frame(Duration::ZERO).unwrap();
            let b = into
                .next_frame_into(Duration::ZERO, &mut grey, Some(&mut rgb))
                .unwrap();
            match (a, b) {
                (NextFrame::Frame(f), NextFrameInto::Frame(hd)) => {
                    assert_eq!(f.header(), hd);
                    assert_eq!(f.grey, grey);
                    if let Some(c) = &f.rgb {
                        assert_eq!(c, &rgb);
                    }
                }
                (NextFrame::EndOfStream, NextFrameInto::EndOfStream) => break,
                (a, b) => panic!("sources disagree: {a:?} vs {b:?}"),
            }
        }
        let mut small = vec![0u8; 3];
        let mut again = make();
        let err = again
            .next_frame_into(Duration::ZERO, &mut small, None)
            .unwrap_err();
        assert!(
            matches!(
                err,
                SourceError::BufferSize {
                    len: 3,
                    needed: 96,
                    plane: "grey",
                    ..
                }
            ),
            "{err}"
        );
    }
}

#[test]
fn next_frame_ref_gives_what_next_frame_gives() {
    // The camera driver's path (the file read into a reused buffer, an 8-bit PGM's samples
    // borrowed from it) against the owned path, over 8-bit and 16-bit PGM, PNG, real JPEGs and
    // corrupt files between them; frames of different sizes in one directory.
    let data = shared_data().join("checkerboards");
    let dir = tempfile::tempdir().unwrap();
    let mut synth = generator_source(12, 8, 3, false);
    let mut t = 100u64;
    while let NextFrame::Frame(f) = synth.next_frame(Duration::ZERO).unwrap() {
        std::fs::write(
            dir.path().join(format!("{t}.pgm")),
            camera::pgm::write_pgm(f.width, f.height, &f.grey),
        )
        .unwrap();
        write_png_grey(
            &dir.path().join(format!("{}.png", t + 1)),
            f.width,
            f.height,
            &f.grey,
        );
        // 16-bit samples (maxval 1000), which are scaled, not borrowed.
        let mut p16 = format!("P5\n{} {}\n1000\n", f.width, f.height).into_bytes();
        for &v in &f.grey {
            p16.extend_from_slice(&(u16::from(v) * 3).to_be_bytes());
        }
        std::fs::write(dir.path().join(format!("{}.pgm", t + 2)), p16).unwrap();
        t += 10;
    }
    std::fs::copy(data.join("opencv/left01.jpg"), dir.path().join("500.jpg")).unwrap();
    std::fs::write(dir.path().join("510.pgm"), b"P5\n2 2\n255\n\x01").unwrap();
    std::fs::write(dir.path().join("520.png"), b"").unwrap();
    std::fs::write(
        dir.path().join("530.pgm"),
        camera::pgm::write_pgm(3, 2, &[9, 8, 7, 6, 5, 4]),
    )
    .unwrap();
    let mut owned = ReplaySource::open(dir.path(), FrameOptions::default()).unwrap();
    let mut borrowed = ReplaySource::open(dir.path(), FrameOptions::default()).unwrap();
    let mut compared = 0;
    loop {
        let a = owned.next_frame(Duration::ZERO);
        let b = borrowed.next_frame_ref();
        match (a, b) {
            (Ok(NextFrame::Frame(a)), Ok(Some(b))) => {
                assert_eq!(
                    (a.t_ns, a.sequence, a.width, a.height),
                    (b.t_ns, b.sequence, b.width, b.height)
                );
                assert_eq!(a.grey.as_slice(), b.grey, "frame {}", a.t_ns);
                compared += 1;
            }
            (Ok(NextFrame::EndOfStream), Ok(None)) => break,
            (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string()),
            (a, b) => panic!("owned {a:?}, borrowed {:?}", b.map(|f| f.map(|f| f.t_ns))),
        }
    }
    assert_eq!(compared, 3 * 3 + 2);
    assert_eq!(owned.counters(), borrowed.counters());
}
