//! The IPC hop benchmark, for `planecal bench pipeline`: how long one camera frame takes from the
//! publisher's loan to the subscriber reading its header, against a plain memcpy of the same size.

use super::{CameraFrameHeader, Flow, Ipc, IpcConfig, IpcError, Role, Woken};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Pause between frames: long enough that the subscriber is asleep in `epoll_wait` when a frame
/// arrives (a camera's frame period is 33 ms), so every hop includes a real wake-up.
const FRAME_PACING: Duration = Duration::from_millis(2);

/// How long the publisher waits for the subscriber to connect.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// Order statistics of a set of durations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HopStats {
    /// Median.
    pub median: Duration,
    /// 99th percentile (nearest rank).
    pub p99: Duration,
    /// Largest.
    pub max: Duration,
}

impl HopStats {
    fn of(mut d: Vec<Duration>) -> Option<Self> {
        d.sort_unstable();
        let n = d.len();
        if n == 0 {
            return None;
        }
        let rank = |q: f64| {
            // Nearest rank, 1-based: ceil(q·n); in range for n ≥ 1.
            let r = ((q * n as f64).ceil() as usize).clamp(1, n);
            d.get(r - 1).copied()
        };
        Some(Self {
            median: rank(0.5)?,
            p99: rank(0.99)?,
            max: *d.last()?,
        })
    }
}

/// Result of [`bench_hop`].
#[derive(Debug, Clone, PartialEq)]
pub struct HopBenchmark {
    /// Frame size in bytes.
    pub frame_bytes: usize,
    /// Frames received (of those sent).
    pub received: usize,
    /// Frames sent.
    pub sent: usize,
    /// Loan → header written → send → notify → subscriber wakes → receive → header read.
    pub hop: HopStats,
    /// `copy_from_slice` of `frame_bytes` between two warm buffers.
    pub memcpy: HopStats,
}

impl HopBenchmark {
    /// Median hop over median memcpy.
    pub fn ratio_to_memcpy(&self) -> f64 {
        self.hop.median.as_secs_f64() / self.memcpy.median.as_secs_f64().max(1e-12)
    }
}

/// Measures the hop of `frames` camera frames of `frame_bytes` each between two threads, each with
/// its own node (the same shared-memory path as between processes), on the instance `config`
/// (give it a unique instance name), and `frames` memcpys of the same size for reference.
pub fn bench_hop(
    config: &IpcConfig,
    frame_bytes: usize,
    frames: usize,
) -> Result<HopBenchmark, IpcError> {
    let base = Instant::now();
    let done = Arc::new(AtomicBool::new(false));
    let width = u32::try_from(frame_bytes).map_err(|_| IpcError::Malformed {
        service: "bench",
        detail: format!("frame of {frame_bytes} bytes is too large for the benchmark"),
    })?;
    let ready = Arc::new(AtomicBool::new(false));

    let sub_config = config.clone();
    let sub_done = done.clone();
    let sub_ready = ready.clone();
    let subscriber = std::thread::spawn(move || -> Result<Vec<Duration>, IpcError> {
        let ipc = Ipc::open(&sub_config, Role::Detector)?;
        let sub = ipc.camera_subscriber()?;
        let waiter = ipc.waiter()?;
        sub_ready.store(true, Ordering::Release);
        let mut hops = Vec::with_capacity(frames);
        let mut error = None;
        waiter.run(&[&sub], Some(Duration::from_millis(100)), |woken| {
            loop {
                match sub.receive() {
                    Ok(Some(sample)) => {
                        let sent_ns = sample.header().capture_time_ns;
                        let now_ns = u64::try_from(base.elapsed().as_nanos()).unwrap_or(u64::MAX);
                        hops.push(Duration::from_nanos(now_ns.saturating_sub(sent_ns)));
                    }
                    Ok(None) => break,
                    Err(e) => {
                        error = Some(e);
                        return Flow::Stop;
                    }
                }
            }
            if hops.len() >= frames || (woken == Woken::Tick && sub_done.load(Ordering::Acquire)) {
                Flow::Stop
            } else {
                Flow::Continue
            }
        })?;
        match error {
            Some(e) => Err(e),
            None => Ok(hops),
        }
    });

    let publish = || -> Result<usize, IpcError> {
        let ipc = Ipc::open(config, Role::Camera)?;
        let mut publisher = ipc.camera_publisher(frame_bytes)?;
        let start = Instant::now();
        while publisher.subscriber_count() == 0 || !ready.load(Ordering::Acquire) {
            if start.elapsed() > CONNECT_TIMEOUT {
                return Err(IpcError::Port {
                    service: "planecal/CameraFrame",
                    detail: "benchmark subscriber did not connect".into(),
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        for seq in 0..frames {
            std::thread::sleep(FRAME_PACING);
            let t0 = u64::try_from(base.elapsed().as_nanos()).unwrap_or(u64::MAX);
            publisher.publish_with(frame_bytes, |h: &mut CameraFrameHeader, bytes| {
                *h = CameraFrameHeader {
                    capture_time_ns: t0,
                    sequence: seq as u64,
                    width,
                    height: 1,
                    grey_stride: width,
                    ..CameraFrameHeader::default()
                };
                // The frame content is the driver's business and not part of the hop; mark the
                // ends so the slice is touched as a reader would.
                if let Some(b) = bytes.first_mut() {
                    *b = seq as u8;
                }
                if let Some(b) = bytes.last_mut() {
                    *b = seq as u8;
                }
                Ok::<(), IpcError>(())
            })?;
        }
        // Keep the publisher (and its segment) alive until the subscriber has read everything.
        done.store(true, Ordering::Release);
        while !subscriber.is_finished() {
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(frames)
    };
    let sent = publish();
    done.store(true, Ordering::Release);
    let hops = subscriber.join().map_err(|_| IpcError::Wait {
        detail: "benchmark subscriber thread panicked".into(),
    })??;
    let sent = sent?;

    let memcpy = memcpy_times(frame_bytes, frames);
    let received = hops.len();
    let no_data = || IpcError::Wait {
        detail: "benchmark received no frames".into(),
    };
    Ok(HopBenchmark {
        frame_bytes,
        received,
        sent,
        hop: HopStats::of(hops).ok_or_else(no_data)?,
        memcpy: HopStats::of(memcpy).ok_or_else(no_data)?,
    })
}

fn memcpy_times(bytes: usize, n: usize) -> Vec<Duration> {
    let src: Vec<u8> = (0..bytes).map(|i| (i * 31 + 7) as u8).collect();
    let mut dst = vec![0u8; bytes];
    dst.copy_from_slice(&src); // fault the pages in
    (0..n.max(1))
        .map(|_| {
            let t = Instant::now();
            dst.copy_from_slice(std::hint::black_box(&src));
            std::hint::black_box(&mut dst);
            t.elapsed()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_statistics() {
        let d: Vec<Duration> = (1..=100).rev().map(Duration::from_micros).collect();
        let s = HopStats::of(d).unwrap();
        assert_eq!(s.median, Duration::from_micros(50));
        assert_eq!(s.p99, Duration::from_micros(99));
        assert_eq!(s.max, Duration::from_micros(100));
        assert!(HopStats::of(vec![]).is_none());
    }
}
