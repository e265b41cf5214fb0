//! One conformance test over every `PacketSource`: live (UDP over loopback), replay (a capture
//! written by the writer, read by the reader) and synthetic (a Vec). The same datagrams go in;
//! each source must give them back in order and bit-exact (the live one re-dated by the kernel),
//! end or time out cleanly and repeatedly, and keep counters that agree with what it returned.
// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use std::net::{IpAddr, Ipv4Addr, SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use ouster::capture::writer::{PcapWriter, WriterOptions};
use ouster::capture::{CaptureReader, OwnedDatagram, ReaderOptions, Selection};
use ouster::source::{Next, PacketSource, SourceCounters, SourceError, SyntheticSource};
use ouster::udp::{UdpConfig, UdpReceiver};

const LOCALHOST: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);
const TIMEOUT: Duration = Duration::from_secs(5);
const WINDOW: usize = 8;

/// Datagrams of the sizes an Ouster sends (legacy 128-channel lidar packets of 24896 bytes, IMU
/// packets of 48) and odd ones, from `src` to `dst`, with distinct contents.
fn datagrams(src: SocketAddr, dst: SocketAddr, seed: u64) -> Vec<OwnedDatagram> {
    let sizes = [24_896usize, 48, 1, 0, 8_490, 1_472, 1_473, 33_024];
    (0..40u64)
        .map(|i| {
            let len = sizes[(i as usize + seed as usize) % sizes.len()];
            OwnedDatagram {
                host_time_ns: 1_700_000_000_000_000_000 + i * 781_250 + seed,
                src,
                dst,
                payload: (0..len)
                    .map(|k| (k as u64 * 131 + i * 7 + seed) as u8)
                    .collect(),
            }
        })
        .collect()
}

/// Wraps a source, publishing how many datagrams it has returned (the live sender's flow control).
struct Counting<S> {
    inner: S,
    returned: Arc<AtomicUsize>,
}

impl<S: PacketSource> PacketSource for Counting<S> {
    fn next_datagram(&mut self, timeout: Duration) -> Result<Next<'_>, SourceError> {
        let next = self.inner.next_datagram(timeout)?;
        if matches!(next, Next::Datagram(_)) {
            self.returned.fetch_add(1, Ordering::SeqCst);
        }
        Ok(next)
    }
    fn counters(&self) -> SourceCounters {
        self.inner.counters()
    }
}

/// The checks every source must pass.
fn conformance(name: &str, source: &mut dyn PacketSource, expected: &[OwnedDatagram], live: bool) {
    assert_eq!(
        source.counters(),
        SourceCounters::default(),
        "{name}: fresh counters"
    );
    let mut last_time = 0;
    for (i, want) in expected.iter().enumerate() {
        let got = match source.next_datagram(TIMEOUT).unwrap() {
            Next::Datagram(d) => d.to_owned_datagram(),
            other => panic!("{name}: datagram {i}: got {other:?}"),
        };
        assert_eq!(got.payload, want.payload, "{name}: datagram {i} payload");
        assert_eq!(
            (got.src, got.dst),
            (want.src, want.dst),
            "{name}: datagram {i} addresses"
        );
        if live {
            assert!(
                got.host_time_ns >= last_time,
                "{name}: receive times go forward"
            );
            last_time = got.host_time_ns;
        } else {
            assert_eq!(
                got.host_time_ns, want.host_time_ns,
                "{name}: datagram {i} time"
            );
        }
        assert_eq!(
            source.counters().datagrams,
            i as u64 + 1,
            "{name}: counted as returned"
        );
    }
    // A clean end (or, live, a clean timeout), and the same again when asked again.
    let wait = Duration::from_millis(30);
    for _ in 0..3 {
        let next = source.next_datagram(wait).unwrap();
        if live {
            assert_eq!(next, Next::Timeout, "{name}");
        } else {
            assert_eq!(next, Next::End, "{name}");
        }
    }
    let c = source.counters();
    assert_eq!(c.datagrams, expected.len() as u64, "{name}");
    assert_eq!(c.dropped, 0, "{name}: nothing dropped from a clean stream");
}

#[test]
fn every_source_gives_back_the_same_datagrams() {
    for seed in 0..3 {
        // Fresh sockets per seed, so every source starts with fresh counters.
        let sender = UdpSocket::bind((LOCALHOST, 0)).unwrap();
        let src = sender.local_addr().unwrap();
        let receiver = UdpReceiver::bind(UdpConfig {
            sensor_ip: Some(LOCALHOST),
            sensor_port: Some(src.port()),
            ..UdpConfig::new(SocketAddr::new(LOCALHOST, 0))
        })
        .unwrap();
        let dst = receiver.local_addr();
        let expected = datagrams(src, dst, seed);

        // Synthetic.
        let mut synthetic = SyntheticSource::new(expected.clone());
        conformance("synthetic", &mut synthetic, &expected, false);

        // Replay: written by the writer at MTU 1500 (so the large ones are fragmented), read back.
        let mut w = PcapWriter::new(Vec::new(), WriterOptions::default()).unwrap();
        for d in &expected {
            w.write(&d.as_datagram()).unwrap();
        }
        let bytes = w.into_inner().unwrap();
        let mut replay = CaptureReader::from_bytes(&bytes).unwrap();
        conformance("replay", &mut replay, &expected, false);
        assert!(replay.counters().reassembled > 0);
        // With a selection that matches nothing, the deselected ones count as dropped.
        let options = ReaderOptions {
            selection: Selection::dst_port(dst.port().wrapping_add(1)),
            ..ReaderOptions::default()
        };
        let mut none = CaptureReader::from_bytes_with("other port", &bytes, options).unwrap();
        assert_eq!(none.next_datagram(TIMEOUT).unwrap(), Next::End);
        assert_eq!(PacketSource::counters(&none).dropped, expected.len() as u64);

        // Live: the same payloads over loopback, at most WINDOW ahead of the receiver.
        let returned = Arc::new(AtomicUsize::new(0));
        let progress = returned.clone();
        let payloads: Vec<Vec<u8>> = expected.iter().map(|d| d.payload.clone()).collect();
        let thread = std::thread::spawn(move || {
            for (i, p) in payloads.iter().enumerate() {
                let deadline = std::time::Instant::now() + TIMEOUT;
                while i >= progress.load(Ordering::SeqCst) + WINDOW {
                    assert!(std::time::Instant::now() < deadline, "receiver stalled");
                    std::thread::sleep(Duration::from_micros(200));
                }
                sender.send_to(p, dst).unwrap();
            }
        });
        let mut live = Counting {
            inner: receiver,
            returned,
        };
        conformance("live", &mut live, &expected, true);
        thread.join().unwrap();
    }
}

fn timed(times_ms: &[u64]) -> Vec<OwnedDatagram> {
    times_ms
        .iter()
        .map(|&t| OwnedDatagram {
            host_time_ns: 1_700_000_000_000_000_000 + t * 1_000_000,
            src: "10.0.0.1:7502".parse().unwrap(),
            dst: "10.0.0.2:7502".parse().unwrap(),
            payload: t.to_le_bytes().to_vec(),
        })
        .collect()
}

#[test]
fn paced_replay_follows_the_recorded_times() {
    use ouster::source::Paced;
    use std::time::Instant;
    let expected = timed(&[0, 10, 30, 60]);
    // At recorded speed the last datagram cannot come before 60 ms; at 4x not before 15 ms.
    for (speed, at_least_ms) in [(1.0, 60), (4.0, 15)] {
        let mut paced = Paced::new(SyntheticSource::new(expected.clone()), speed);
        let start = Instant::now();
        conformance("paced", &mut paced, &expected, false);
        assert!(
            start.elapsed() >= Duration::from_millis(at_least_ms),
            "speed {speed}"
        );
    }
    // A long gap is not waited out (the test would take 100 s otherwise).
    let gap = timed(&[0, 100_000, 100_001]);
    let mut paced = Paced::new(SyntheticSource::new(gap.clone()), 1.0);
    let start = Instant::now();
    conformance("paced with a gap", &mut paced, &gap, false);
    assert!(start.elapsed() < Duration::from_secs(50));
}
