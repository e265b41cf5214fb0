//! The live receiver over loopback only: a sender replays a real capture to 127.0.0.1 on an
//! ephemeral port, in acknowledged bursts so a small kernel buffer cannot drop anything; every
//! datagram must arrive byte-exact and in order, foreign senders must be dropped and counted.
// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use std::net::{IpAddr, Ipv4Addr, SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ouster::capture::CaptureReader;
use ouster::udp::{UdpConfig, UdpReceiver};

const LOCALHOST: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);
/// Generous: only reached if a datagram is lost, which fails the test anyway.
const RECV_TIMEOUT: Duration = Duration::from_secs(5);
const BURST: usize = 8;

mod common;

fn pcap(name: &str) -> PathBuf {
    common::shared_data().join("ouster/pcaps").join(name)
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

#[test]
fn replayed_capture_arrives_byte_exact_and_foreign_senders_are_dropped() {
    let mut reader = CaptureReader::open(pcap("OS-1-128_v2.3.0_1024x10_lb_n3.pcap")).unwrap();
    let mut payloads = Vec::new();
    while let Some(d) = reader.next().unwrap() {
        payloads.push(d.payload.to_vec());
    }
    assert_eq!(payloads.len(), 222);

    let sender = UdpSocket::bind((LOCALHOST, 0)).unwrap();
    let foreign = UdpSocket::bind((LOCALHOST, 0)).unwrap();
    let config = UdpConfig {
        sensor_ip: Some(LOCALHOST),
        sensor_port: Some(sender.local_addr().unwrap().port()),
        ..UdpConfig::new(SocketAddr::new(LOCALHOST, 0))
    };
    let mut rx = UdpReceiver::bind(config).unwrap();
    assert!(rx.recv_buffer_bytes() > 0);
    let to = rx.local_addr();
    assert_ne!(to.port(), 0);

    // Foreign datagrams first: the receiver must consume and count them before the real ones.
    for i in 0..5u8 {
        foreign.send_to(&[0xee, i], to).unwrap();
    }
    let (ack_tx, ack_rx) = mpsc::channel::<usize>();
    let to_send = payloads.clone();
    let t_start = now_ns();
    let thread = std::thread::spawn(move || {
        for (i, chunk) in to_send.chunks(BURST).enumerate() {
            for p in chunk {
                sender.send_to(p, to).unwrap();
            }
            // Wait until the receiver has this burst before sending the next.
            let want = (i * BURST + chunk.len()).min(to_send.len());
            while ack_rx.recv_timeout(RECV_TIMEOUT).expect("receiver stalled") < want {}
        }
    });
    let mut last_time = 0;
    for (i, expected) in payloads.iter().enumerate() {
        let d = rx
            .recv(RECV_TIMEOUT)
            .unwrap()
            .unwrap_or_else(|| panic!("datagram {i} lost"));
        assert_eq!(d.payload, &expected[..], "datagram {i}");
        assert_eq!(d.dst, to);
        assert!(d.host_time_ns >= last_time, "receive times go forward");
        assert!(
            d.host_time_ns >= t_start - 1_000_000_000,
            "kernel time is realtime"
        );
        last_time = d.host_time_ns;
        ack_tx.send(i + 1).unwrap();
    }
    thread.join().unwrap();
    assert!(last_time <= now_ns());
    let c = *rx.counters();
    eprintln!(
        "granted receive buffer {} bytes, kernel timestamps {}, {c:?}",
        rx.recv_buffer_bytes(),
        rx.kernel_timestamps()
    );
    assert_eq!(c.datagrams, 222);
    assert_eq!(c.foreign_dropped, 5);
    assert_eq!(c.received, 227);
    assert_eq!(c.kernel_dropped, 0);
    if rx.kernel_timestamps() {
        assert_eq!(c.clock_fallback, 0);
    }
    // Batching: fewer system calls than datagrams.
    assert!(c.batches < c.received, "{c:?}");
}

#[test]
fn receive_times_out_cleanly_without_traffic() {
    let mut rx = UdpReceiver::bind(UdpConfig::new(SocketAddr::new(LOCALHOST, 0))).unwrap();
    let start = Instant::now();
    assert!(rx.recv(Duration::from_millis(50)).unwrap().is_none());
    // It waited (blocked in the kernel) rather than returning at once.
    assert!(start.elapsed() >= Duration::from_millis(45));
    assert!(rx.recv(Duration::ZERO).unwrap().is_none());
    assert_eq!(rx.counters().received, 0);
}

#[test]
fn binding_a_port_in_use_without_reuse_is_an_error_naming_it() {
    let taken = UdpSocket::bind((LOCALHOST, 0)).unwrap(); // no SO_REUSEADDR
    let addr = taken.local_addr().unwrap();
    let err = UdpReceiver::bind(UdpConfig::new(addr)).unwrap_err();
    assert!(err.to_string().contains(&addr.to_string()), "{err}");
}

#[test]
fn an_unbounded_timeout_waits_without_overflow() {
    let mut rx = UdpReceiver::bind(UdpConfig::new(SocketAddr::new(LOCALHOST, 0))).unwrap();
    let sender = UdpSocket::bind((LOCALHOST, 0)).unwrap();
    sender.send_to(b"ping", rx.local_addr()).unwrap();
    let d = rx.recv(Duration::MAX).unwrap().unwrap();
    assert_eq!(d.payload, b"ping");
    assert_eq!(d.src, sender.local_addr().unwrap());
}
