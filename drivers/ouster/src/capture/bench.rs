//! Reader throughput benchmark, for `planecal bench` and `examples/capture_bench.rs`.
//!
//! Builds, with the [`writer`](super::writer), an in-memory capture of Ouster-sized traffic —
//! 128 × 1024 frames of 64 lidar datagrams of 24 896 bytes (16 columns of the legacy profile),
//! fragmented at MTU 1500 into 17 IPv4 fragments each — and times the reader over it. Reported
//! next to a reference measured on the same machine: one `memcpy` of the same bytes, the floor
//! for any reader that must copy fragments into a contiguous datagram.

use std::hint::black_box;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use super::writer::{PcapWriter, WriteError, WriterOptions};
use super::{CaptureError, CaptureReader, Datagram, ReaderOptions};

/// Datagrams per 128 × 1024 frame (16 columns per datagram).
pub const DATAGRAMS_PER_FRAME: usize = 64;
/// Bytes per datagram: 16 columns × (16 header + 128 × 12 pixel + 4 status) bytes.
pub const DATAGRAM_BYTES: usize = 24_896;
/// The sensor's frame rate at 1024 × 10, for the real-time ratio.
pub const SENSOR_FRAMES_PER_S: f64 = 10.0;

/// An in-memory pcap of `frames` synthetic 128 × 1024 frames, fragmented at `mtu`.
pub fn synthetic_capture(frames: usize, mtu: usize) -> Result<Vec<u8>, WriteError> {
    let options = WriterOptions {
        mtu,
        ..WriterOptions::default()
    };
    let src: SocketAddr = SocketAddr::from(([192, 168, 1, 50], 7502));
    let dst: SocketAddr = SocketAddr::from(([192, 168, 1, 1], 7502));
    let per_frame_bytes = DATAGRAMS_PER_FRAME * (DATAGRAM_BYTES + 17 * 50);
    let mut writer = PcapWriter::new(Vec::with_capacity(frames * per_frame_bytes), options)?;
    let mut payload = vec![0u8; DATAGRAM_BYTES];
    for frame in 0..frames {
        for packet in 0..DATAGRAMS_PER_FRAME {
            // Distinct contents per datagram, so nothing can be skipped as a repeat.
            let tag = (frame * DATAGRAMS_PER_FRAME + packet) as u32;
            for (i, b) in payload.iter_mut().enumerate() {
                *b = (i as u32).wrapping_mul(2_654_435_761).wrapping_add(tag) as u8;
            }
            let t = 1_700_000_000_000_000_000
                + (frame * DATAGRAMS_PER_FRAME + packet) as u64 * 1_562_500;
            writer.write(&Datagram {
                host_time_ns: t,
                src,
                dst,
                payload: &payload,
            })?;
        }
    }
    writer.into_inner()
}

/// One benchmark result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReaderBench {
    /// Size of the capture.
    pub capture_bytes: usize,
    /// Datagrams read per pass.
    pub datagrams: u64,
    /// Payload bytes read per pass.
    pub payload_bytes: u64,
    /// Best wall time of one pass of the reader.
    pub reader: Duration,
    /// Best CPU time of the reading thread for one pass (Linux `schedstat`), when available:
    /// on a shared machine wall time includes waiting for a core.
    pub reader_cpu: Option<Duration>,
    /// Best time of one `memcpy` of the capture (the reference).
    pub memcpy: Duration,
}

impl ReaderBench {
    /// Datagrams per second (of wall time).
    pub fn datagrams_per_s(&self) -> f64 {
        self.datagrams as f64 / self.reader.as_secs_f64()
    }
    /// 128 × 1024 frames per CPU-second of the reading thread.
    pub fn frames_per_cpu_s(&self) -> Option<f64> {
        self.reader_cpu
            .map(|cpu| self.datagrams as f64 / DATAGRAMS_PER_FRAME as f64 / cpu.as_secs_f64())
    }
    /// Payload MB (10^6 bytes) per second.
    pub fn payload_mb_per_s(&self) -> f64 {
        self.payload_bytes as f64 / 1e6 / self.reader.as_secs_f64()
    }
    /// 128 × 1024 frames per second.
    pub fn frames_per_s(&self) -> f64 {
        self.datagrams_per_s() / DATAGRAMS_PER_FRAME as f64
    }
    /// How many times faster than the sensor produces data.
    pub fn real_time_ratio(&self) -> f64 {
        self.frames_per_s() / SENSOR_FRAMES_PER_S
    }
    /// Reader time over memcpy time of the same bytes.
    pub fn memcpy_ratio(&self) -> f64 {
        self.reader.as_secs_f64() / self.memcpy.as_secs_f64()
    }
}

/// Times the reader over `capture` in memory (best of `passes`), and the memcpy reference.
pub fn bench_reader(capture: &[u8], passes: usize) -> Result<ReaderBench, CaptureError> {
    let (reader, reader_cpu, datagrams, payload_bytes) = time_passes(passes, || {
        CaptureReader::from_bytes_with("bench", capture, ReaderOptions::default())
    })?;
    Ok(ReaderBench {
        capture_bytes: capture.len(),
        datagrams,
        payload_bytes,
        reader,
        reader_cpu,
        memcpy: memcpy_time(capture, passes),
    })
}

/// Times the reader streaming `path` (best of `passes`; the file is in the page cache after the
/// first), with `capture` (the same bytes) for the memcpy reference.
pub fn bench_reader_file(
    path: &std::path::Path,
    capture: &[u8],
    passes: usize,
) -> Result<ReaderBench, CaptureError> {
    let (reader, reader_cpu, datagrams, payload_bytes) =
        time_passes(passes, || CaptureReader::open(path))?;
    Ok(ReaderBench {
        capture_bytes: capture.len(),
        datagrams,
        payload_bytes,
        reader,
        reader_cpu,
        memcpy: memcpy_time(capture, passes),
    })
}

fn time_passes<'a>(
    passes: usize,
    mut open: impl FnMut() -> Result<CaptureReader<'a>, CaptureError>,
) -> Result<(Duration, Option<Duration>, u64, u64), CaptureError> {
    let mut best = Duration::MAX;
    let mut best_cpu: Option<Duration> = None;
    let mut datagrams = 0;
    let mut payload_bytes = 0;
    for _ in 0..passes.max(1) {
        let cpu_start = thread_cpu_ns();
        let start = Instant::now();
        let mut reader = open()?;
        let mut n = 0u64;
        let mut bytes = 0u64;
        while let Some(d) = reader.next()? {
            // Touch the payload as a consumer would (first and last byte), so nothing is elided.
            black_box(d.payload.first());
            black_box(d.payload.last());
            n += 1;
            bytes += d.payload.len() as u64;
        }
        best = best.min(start.elapsed());
        if let (Some(a), Some(b)) = (cpu_start, thread_cpu_ns()) {
            let cpu = Duration::from_nanos(b.saturating_sub(a));
            best_cpu = Some(best_cpu.map_or(cpu, |c| c.min(cpu)));
        }
        datagrams = n;
        payload_bytes = bytes;
    }
    Ok((best, best_cpu, datagrams, payload_bytes))
}

/// CPU time of the calling thread in ns, from `/proc/thread-self/schedstat` (Linux).
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

fn memcpy_time(capture: &[u8], passes: usize) -> Duration {
    let mut copy = vec![0u8; capture.len()];
    let mut best = Duration::MAX;
    for _ in 0..passes.max(1) {
        let start = Instant::now();
        copy.copy_from_slice(black_box(capture));
        black_box(&copy);
        best = best.min(start.elapsed());
    }
    best
}
