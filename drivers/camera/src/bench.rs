//! Conversion benchmark for `planecal bench camera`: milliseconds per frame for each capture
//! format to grey at the camera sizes that matter, with two ratios that carry across machines:
//! to a `memcpy` of one grey plane of that size (a reference measured on the same machine, same
//! run) and to
//! the 33.3 ms frame period of a 30 fps camera (real time).

use std::time::Instant;

use crate::convert::{self, ConvertError, RawLayout};
use crate::frame::PixelFormat;

/// Frame period of a 30 fps camera (ms): the real-time budget a conversion is compared to.
pub const FRAME_PERIOD_30FPS_MS: f64 = 1000.0 / 30.0;

/// JPEG quality of the synthetic MJPEG input (typical of UVC cameras' default).
pub const BENCH_JPEG_QUALITY: u8 = 85;

/// One benchmark result.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchRow {
    /// Input format.
    pub format: PixelFormat,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Input bytes per frame.
    pub input_bytes: usize,
    /// Median wall time per conversion (ms).
    pub ms_per_frame: f64,
    /// Median CPU time of the converting thread per conversion (ms): the cost without the time
    /// spent waiting for other processes on a loaded machine.
    pub cpu_ms_per_frame: f64,
    /// Median CPU time of copying one grey plane of this size (ms): the same-machine reference, the
    /// least any conversion that writes the plane can cost.
    pub memcpy_ms: f64,
    /// `cpu_ms_per_frame / memcpy_ms`.
    pub ratio_to_memcpy: f64,
    /// `cpu_ms_per_frame / 33.3 ms`: the share of a 30 fps frame period spent converting.
    pub ratio_to_30fps_period: f64,
}

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The synthetic JPEG could not be encoded.
    #[error("encoding the synthetic MJPEG frame: {0}")]
    Encode(String),
    /// A conversion failed (a bug: the inputs are generated to be valid).
    #[error("converting {format} {width}x{height}: {source}")]
    Convert {
        /// Format.
        format: PixelFormat,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// The error.
        source: ConvertError,
    },
}

/// Peak-to-peak sensor noise added to the synthetic scene (grey levels). Without it the JPEG
/// compresses to a few percent of a real camera frame's size and decodes unrealistically fast.
pub const BENCH_NOISE_LEVELS: u32 = 24;

/// A synthetic scene: a checkerboard with a soft gradient and sensor-like noise (xorshift64).
fn scene(w: usize, h: usize) -> Vec<u8> {
    let mut rgb = vec![0u8; 3 * w * h];
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    for (i, px) in rgb.as_chunks_mut::<3>().0.iter_mut().enumerate() {
        let (x, y) = (i % w, i / w);
        let check = if ((x / 60) + (y / 60)) % 2 == 0 {
            40u32
        } else {
            190
        };
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let noise = (state >> 40) as u32 % BENCH_NOISE_LEVELS;
        let g = (check + (x * 30 / w) as u32 + noise) as u8;
        *px = [g, g.saturating_add(5), g.saturating_sub(5)];
    }
    rgb
}

/// The input buffer of `format` for the scene.
fn input(format: PixelFormat, w: usize, h: usize) -> Result<Vec<u8>, BenchError> {
    let rgb = scene(w, h);
    let luma: Vec<u8> = rgb
        .as_chunks::<3>()
        .0
        .iter()
        .map(|&[r, g, b]| convert::luma_bt601(r, g, b))
        .collect();
    Ok(match format {
        PixelFormat::Yuyv | PixelFormat::Uyvy => {
            let mut v = Vec::with_capacity(2 * w * h);
            for pair in luma.chunks(2) {
                let (y0, y1) = (
                    pair.first().copied().unwrap_or(0),
                    pair.get(1).copied().unwrap_or(0),
                );
                if format == PixelFormat::Yuyv {
                    v.extend_from_slice(&[y0, 128, y1, 128]);
                } else {
                    v.extend_from_slice(&[128, y0, 128, y1]);
                }
            }
            v
        }
        PixelFormat::Nv12 => {
            let mut v = luma;
            v.resize(w * h + w.div_ceil(2) * 2 * h.div_ceil(2), 128);
            v
        }
        PixelFormat::Grey => luma,
        PixelFormat::Rgb24 => rgb,
        PixelFormat::Bgr24 => rgb
            .as_chunks::<3>()
            .0
            .iter()
            .flat_map(|&[r, g, b]| [b, g, r])
            .collect(),
        PixelFormat::Mjpeg | PixelFormat::Image => {
            let mut out = Vec::new();
            let mut enc = jpeg_encoder::Encoder::new(&mut out, BENCH_JPEG_QUALITY);
            // UVC cameras send 4:2:2 MJPEG.
            enc.set_sampling_factor(jpeg_encoder::SamplingFactor::R_4_2_2);
            let (ew, eh) = (u16::try_from(w), u16::try_from(h));
            let (Ok(ew), Ok(eh)) = (ew, eh) else {
                return Err(BenchError::Encode(format!("{w}x{h} too large for JPEG")));
            };
            enc.encode(&rgb, ew, eh, jpeg_encoder::ColorType::Rgb)
                .map_err(|e| BenchError::Encode(e.to_string()))?;
            out
        }
    })
}

/// CPU time of the calling thread (ms). On a shared machine a conversion longer than a
/// scheduler slice also waits for other processes, so its wall time overstates its cost; the
/// thread's CPU time does not.
fn thread_cpu_ms() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec and CLOCK_THREAD_CPUTIME_ID exists on Linux.
    unsafe {
        libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts);
    }
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6
}

/// Median wall time and median thread CPU time of `f` (ms).
fn median_ms(
    mut f: impl FnMut() -> Result<(), BenchError>,
    repeats: u32,
) -> Result<(f64, f64), BenchError> {
    f()?; // warm-up: page in buffers, fill caches
    let mut wall = Vec::with_capacity(repeats as usize);
    let mut cpu = Vec::with_capacity(repeats as usize);
    for _ in 0..repeats.max(1) {
        let c0 = thread_cpu_ms();
        let t0 = Instant::now();
        f()?;
        wall.push(t0.elapsed().as_secs_f64() * 1e3);
        cpu.push(thread_cpu_ms() - c0);
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    Ok((median(wall), median(cpu)))
}

/// The sizes and formats `planecal bench camera` measures.
pub const BENCH_CASES: [(u32, u32); 2] = [(1280, 800), (1920, 1200)];

/// The formats benchmarked.
pub const BENCH_FORMATS: [PixelFormat; 4] = [
    PixelFormat::Yuyv,
    PixelFormat::Nv12,
    PixelFormat::Mjpeg,
    PixelFormat::Rgb24,
];

/// Runs the conversion benchmark (`repeats` timed runs per case, median reported).
pub fn bench_conversions(repeats: u32) -> Result<Vec<BenchRow>, BenchError> {
    let mut rows = Vec::new();
    for (width, height) in BENCH_CASES {
        for format in BENCH_FORMATS {
            let (w, h) = (width as usize, height as usize);
            let src = input(format, w, h)?;
            let layout = RawLayout::packed(width, height);
            let mut grey = vec![0u8; w * h];
            let (ms, cpu_ms) = median_ms(
                || {
                    convert::to_grey(format, &src, layout, &mut grey).map_err(|source| {
                        BenchError::Convert {
                            format,
                            width,
                            height,
                            source,
                        }
                    })
                },
                repeats,
            )?;
            let plane = vec![1u8; w * h];
            let mut copy = vec![0u8; w * h];
            let (_, memcpy_ms) = median_ms(
                || {
                    copy.copy_from_slice(&plane);
                    std::hint::black_box(&copy);
                    Ok(())
                },
                repeats,
            )?;
            rows.push(BenchRow {
                format,
                width,
                height,
                input_bytes: src.len(),
                ms_per_frame: ms,
                cpu_ms_per_frame: cpu_ms,
                memcpy_ms,
                ratio_to_memcpy: cpu_ms / memcpy_ms.max(1e-6),
                ratio_to_30fps_period: cpu_ms / FRAME_PERIOD_30FPS_MS,
            });
        }
    }
    Ok(rows)
}

/// The rows as a text table.
pub fn format_table(rows: &[BenchRow]) -> String {
    let mut s = String::from(
        "format  size       input_MB  wall_ms  cpu_ms  memcpy_cpu_ms  x_memcpy  cpu_share_of_30fps\n",
    );
    for r in rows {
        s.push_str(&format!(
            "{:<6}  {:>4}x{:<4}  {:>8.2}  {:>7.3}  {:>6.3}  {:>13.3}  {:>8.1}  {:>17.1}%\n",
            r.format.to_string(),
            r.width,
            r.height,
            r.input_bytes as f64 / 1e6,
            r.ms_per_frame,
            r.cpu_ms_per_frame,
            r.memcpy_ms,
            r.ratio_to_memcpy,
            100.0 * r.ratio_to_30fps_period
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_inputs_convert_to_the_scene_luma() {
        // The benchmark's inputs are valid and decode to the scene (checks the bench measures real
        // work on correct data, not error paths); small size to keep the test fast.
        let (w, h) = (64usize, 48usize);
        let rgb = scene(w, h);
        let luma: Vec<u8> = rgb
            .as_chunks::<3>()
            .0
            .iter()
            .map(|&[r, g, b]| convert::luma_bt601(r, g, b))
            .collect();
        for format in BENCH_FORMATS {
            let src = input(format, w, h).unwrap();
            let mut grey = vec![0u8; w * h];
            convert::to_grey(
                format,
                &src,
                RawLayout::packed(w as u32, h as u32),
                &mut grey,
            )
            .unwrap();
            let max = grey
                .iter()
                .zip(&luma)
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap();
            let tolerance = if format == PixelFormat::Mjpeg { 40 } else { 0 };
            assert!(max <= tolerance, "{format}: max diff {max}");
        }
    }
}
