//! reader(writer(x)) == x, bit for bit, over payload sizes, MTUs, VLAN stacks and counts; and the
//! writer's fragments look like a real host's (sizes, offsets, checksums).
// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod capture_util;

use std::net::{IpAddr, Ipv4Addr, SocketAddr};

use ouster::capture::writer::{
    MAX_UDP_PAYLOAD_BYTES, PcapWriter, TimestampResolution, WriteError, WriterOptions,
};
use ouster::capture::{CaptureReader, OwnedDatagram};
use proptest::prelude::*;

fn datagram_strategy(us: bool) -> impl Strategy<Value = OwnedDatagram> {
    (
        prop_oneof![
            0usize..100,
            100usize..3000,
            20_000usize..=MAX_UDP_PAYLOAD_BYTES
        ],
        any::<u8>(),
        1u8..255,
        any::<u16>(),
        any::<u16>(),
        0u64..4_000_000_000_000_000_000,
    )
        .prop_map(move |(len, seed, host, sport, dport, t)| OwnedDatagram {
            host_time_ns: if us { t / 1000 * 1000 } else { t },
            src: SocketAddr::new(IpAddr::V4(Ipv4Addr::new(10, 0, 0, host)), sport),
            dst: SocketAddr::new(IpAddr::V4(Ipv4Addr::new(10, 0, 1, 1)), dport),
            payload: (0..len).map(|i| (i as u8) ^ seed).collect(),
        })
}

fn write(datagrams: &[OwnedDatagram], options: WriterOptions) -> Vec<u8> {
    let mut w = PcapWriter::new(Vec::new(), options).unwrap();
    for d in datagrams {
        w.write(&d.as_datagram()).unwrap();
    }
    w.into_inner().unwrap()
}

fn read(bytes: &[u8]) -> Vec<OwnedDatagram> {
    let mut r = CaptureReader::from_bytes(bytes).unwrap();
    let mut out = Vec::new();
    while let Some(d) = r.next().unwrap() {
        out.push(d.to_owned_datagram());
    }
    assert_eq!(r.counters().malformed, 0);
    assert_eq!(r.counters().reassembly_dropped, 0);
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn round_trip_is_exact(
        us in any::<bool>(),
        mtu in prop_oneof![Just(1500usize), Just(9000), 68usize..2000],
        vlan in prop::collection::vec(0u16..4096, 0..3),
        datagrams in prop::collection::vec(datagram_strategy(false), 0..12),
    ) {
        let datagrams: Vec<OwnedDatagram> = datagrams
            .into_iter()
            .map(|mut d| {
                if us {
                    d.host_time_ns = d.host_time_ns / 1000 * 1000;
                }
                d
            })
            .collect();
        let options = WriterOptions {
            resolution: if us { TimestampResolution::Microsecond } else { TimestampResolution::Nanosecond },
            mtu,
            vlan_ids: vlan,
        };
        let bytes = write(&datagrams, options);
        prop_assert_eq!(read(&bytes), datagrams);
    }
}

#[test]
fn fragments_are_cut_like_a_host_at_1500() {
    // An Ouster 128-channel legacy packet: 16 columns of 1556 bytes = 24896 bytes.
    let d = OwnedDatagram {
        host_time_ns: 1_700_000_000_000_000_000,
        src: "192.168.1.50:7502".parse().unwrap(),
        dst: "192.168.1.1:7502".parse().unwrap(),
        payload: vec![0xab; 24_896],
    };
    let bytes = write(std::slice::from_ref(&d), WriterOptions::default());
    // Walk the records by hand: 17 fragments, 1480 IP payload bytes each but the last.
    let mut at = 24;
    let mut offsets = Vec::new();
    while at < bytes.len() {
        let caplen = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()) as usize;
        let ip = &bytes[at + 16 + 14..at + 16 + caplen];
        let total = usize::from(u16::from_be_bytes([ip[2], ip[3]]));
        let fo = u16::from_be_bytes([ip[6], ip[7]]);
        // The header checksum verifies (sums to 0xffff).
        let mut sum: u32 = ip[..20]
            .chunks(2)
            .map(|w| u32::from(u16::from_be_bytes([w[0], w[1]])))
            .sum();
        while sum > 0xffff {
            sum = (sum & 0xffff) + (sum >> 16);
        }
        assert_eq!(sum, 0xffff);
        assert!(total <= 1500);
        offsets.push((usize::from(fo & 0x1fff) * 8, total - 20, fo & 0x2000 != 0));
        at += 16 + caplen;
    }
    assert_eq!(offsets.len(), 17);
    for (i, &(off, len, more)) in offsets.iter().enumerate() {
        assert_eq!(off, i * 1480);
        assert_eq!(more, i < 16);
        if i < 16 {
            assert_eq!(len, 1480);
        } else {
            assert_eq!(len, 24_896 + 8 - 16 * 1480);
        }
    }
    assert_eq!(read(&bytes), vec![d]);
}

#[test]
fn the_writer_rejects_what_it_cannot_write() {
    let mut w = PcapWriter::new(Vec::new(), WriterOptions::default()).unwrap();
    let v6 = OwnedDatagram {
        host_time_ns: 0,
        src: "[::1]:1".parse().unwrap(),
        dst: "[::1]:2".parse().unwrap(),
        payload: vec![],
    };
    assert!(matches!(
        w.write(&v6.as_datagram()),
        Err(WriteError::NotIpv4 { .. })
    ));
    let big = OwnedDatagram {
        host_time_ns: 0,
        src: "10.0.0.1:1".parse().unwrap(),
        dst: "10.0.0.2:2".parse().unwrap(),
        payload: vec![0; MAX_UDP_PAYLOAD_BYTES + 1],
    };
    assert!(matches!(
        w.write(&big.as_datagram()),
        Err(WriteError::PayloadTooLarge { .. })
    ));
    let late = OwnedDatagram {
        host_time_ns: u64::MAX,
        payload: vec![],
        ..big
    };
    assert!(matches!(
        w.write(&late.as_datagram()),
        Err(WriteError::TimeOutOfRange { .. })
    ));
    let small_mtu = WriterOptions {
        mtu: 60,
        ..WriterOptions::default()
    };
    assert!(matches!(
        PcapWriter::new(Vec::new(), small_mtu),
        Err(WriteError::MtuTooSmall { mtu: 60 })
    ));
}

#[test]
fn the_benchmark_capture_is_what_it_claims() {
    use ouster::capture::bench::{DATAGRAM_BYTES, DATAGRAMS_PER_FRAME, synthetic_capture};
    let bytes = synthetic_capture(2, 1500).unwrap();
    let mut r = CaptureReader::from_bytes(&bytes).unwrap();
    let mut n = 0;
    while let Some(d) = r.next().unwrap() {
        assert_eq!(d.payload.len(), DATAGRAM_BYTES);
        n += 1;
    }
    assert_eq!(n, 2 * DATAGRAMS_PER_FRAME);
    assert_eq!(r.counters().fragments, 17 * n as u64);
    assert_eq!(r.counters().reassembled, n as u64);
}
