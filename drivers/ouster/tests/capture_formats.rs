//! The reader on small hand-built captures: every container variant and link type, VLAN tags,
//! IPv4 options, IPv6, non-UDP traffic, malformed headers, truncation and selection.
// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod capture_util;

use std::net::{IpAddr, Ipv4Addr, SocketAddr};

use capture_util::*;
use ouster::capture::{
    CaptureCounters, CaptureError, CaptureFormat, CaptureReader, OwnedDatagram, ReaderOptions,
    Selection,
};

fn read_all(bytes: &[u8]) -> (Vec<OwnedDatagram>, CaptureCounters) {
    read_with(bytes, ReaderOptions::default())
}

fn read_with(bytes: &[u8], options: ReaderOptions) -> (Vec<OwnedDatagram>, CaptureCounters) {
    let mut r = CaptureReader::from_bytes_with("test.pcap", bytes, options).unwrap();
    let mut out = Vec::new();
    while let Some(d) = r.next().unwrap() {
        out.push(d.to_owned_datagram());
    }
    (out, *r.counters())
}

fn expect(t_ns: u64, sport: u16, dport: u16, payload: &[u8]) -> OwnedDatagram {
    OwnedDatagram {
        host_time_ns: t_ns,
        src: SocketAddr::new(IpAddr::V4(SRC), sport),
        dst: SocketAddr::new(IpAddr::V4(DST), dport),
        payload: payload.to_vec(),
    }
}

const T0: u64 = 1_700_000_000_123_456_789;
const T0_US: u64 = 1_700_000_000_123_456_000;

#[test]
fn every_link_type_gives_the_datagram() {
    let ip = ipv4_udp(SRC, DST, 7502, 7502, b"lidar bytes");
    let cases: Vec<(&str, u32, Vec<u8>)> = vec![
        ("ethernet", 1, ethernet(0x0800, &[], &ip)),
        ("sll", 113, sll(0x0800, &ip)),
        ("sll2", 276, sll2(0x0800, &ip)),
        ("raw 101", 101, ip.clone()),
        ("raw DLT 12", 12, ip.clone()),
        ("raw DLT 14", 14, ip.clone()),
        ("ipv4 228", 228, ip.clone()),
        ("null le", 0, [&2u32.to_le_bytes()[..], &ip].concat()),
        ("null be", 0, [&2u32.to_be_bytes()[..], &ip].concat()),
        ("loop", 108, [&2u32.to_be_bytes()[..], &ip].concat()),
    ];
    for (name, linktype, frame) in cases {
        let (got, c) = read_all(&pcap(linktype, true, false, &[(T0, frame)]));
        assert_eq!(got, vec![expect(T0, 7502, 7502, b"lidar bytes")], "{name}");
        assert_eq!((c.records, c.datagrams, c.malformed), (1, 1, 0), "{name}");
    }
}

#[test]
fn vlan_tags_single_and_stacked() {
    let ip = ipv4_udp(SRC, DST, 1, 7502, b"tagged");
    let stacks: [&[(u16, u16)]; 4] = [
        &[(0x8100, 5)],
        &[(0x88a8, 100), (0x8100, 5)],
        &[(0x9100, 7), (0x8100, 5)],
        &[(0x88a8, 1), (0x88a8, 2), (0x8100, 3)],
    ];
    for tags in stacks {
        let (got, _) = read_all(&pcap(1, true, false, &[(T0, ethernet(0x0800, tags, &ip))]));
        assert_eq!(got, vec![expect(T0, 1, 7502, b"tagged")], "{tags:?}");
    }
    // A tag kept in a Linux cooked capture.
    let mut tagged = vec![0x00, 0x05, 0x08, 0x00];
    tagged.extend_from_slice(&ip);
    let (got, _) = read_all(&pcap(113, true, false, &[(T0, sll(0x8100, &tagged))]));
    assert_eq!(got.len(), 1);
}

#[test]
fn pcap_resolutions_and_byte_orders() {
    let frame = ethernet(0x0800, &[], &ipv4_udp(SRC, DST, 9, 7502, &[1, 2, 3]));
    for big_endian in [false, true] {
        for (nanos, t) in [(true, T0), (false, T0_US)] {
            let bytes = pcap(
                1,
                nanos,
                big_endian,
                &[(T0, frame.clone()), (T0 + 1000, frame.clone())],
            );
            let r = CaptureReader::from_bytes(&bytes).unwrap();
            assert_eq!(
                r.format(),
                CaptureFormat::Pcap {
                    big_endian,
                    nanosecond: nanos
                }
            );
            let (got, _) = read_all(&bytes);
            let times: Vec<u64> = got.iter().map(|d| d.host_time_ns).collect();
            assert_eq!(times, vec![t, t + 1000], "nanos {nanos} be {big_endian}");
        }
    }
}

#[test]
fn pcapng_interfaces_with_their_own_link_types_and_resolutions() {
    for big_endian in [false, true] {
        let ip = ipv4_udp(SRC, DST, 7502, 7502, b"ng");
        let mut ng = PcapNg::new(big_endian);
        ng.interface(1, None); // Ethernet, default µs
        ng.interface(276, Some(9)); // SLL2, ns
        ng.interface(101, Some(0x80 | 20)); // raw IP, 2^-20 s
        ng.interface(147, Some(9)); // a user link type the reader does not decode
        ng.other();
        ng.packet(0, T0_US / 1000, &ethernet(0x0800, &[], &ip));
        ng.packet(1, T0, &sll2(0x0800, &ip));
        ng.packet(2, 5 << 20, &ip); // 5 s
        ng.packet(3, 0, &ip);
        ng.packet(9, 0, &ip); // no such interface
        // A second section: interfaces start again, link type Linux SLL with 10^-3 s.
        ng.section();
        ng.interface(113, Some(3));
        ng.packet(0, 1_700_000_000_123, &sll(0x0800, &ip));
        let bytes = ng.bytes;
        assert_eq!(
            CaptureReader::from_bytes(&bytes).unwrap().format(),
            CaptureFormat::PcapNg
        );
        let (got, c) = read_all(&bytes);
        let times: Vec<u64> = got.iter().map(|d| d.host_time_ns).collect();
        assert_eq!(
            times,
            vec![T0_US, T0, 5_000_000_000, 1_700_000_000_123_000_000],
            "big endian {big_endian}"
        );
        assert!(got.iter().all(|d| d.payload == b"ng"));
        assert_eq!(c.unsupported_link, 1);
        assert_eq!(c.malformed, 1);
        assert_eq!(c.records, 6);
    }
}

#[test]
fn ipv4_options_are_skipped() {
    // IHL 8: 12 bytes of options (a record-route option padded with NOPs).
    let options = [7, 11, 4, 0, 0, 0, 0, 0, 0, 0, 0, 1];
    let ip = ipv4_with(
        SRC,
        DST,
        17,
        3,
        0,
        false,
        &options,
        &udp(5, 7502, b"with options"),
    );
    let (got, _) = read_all(&pcap(1, true, false, &[(T0, ethernet(0x0800, &[], &ip))]));
    assert_eq!(got, vec![expect(T0, 5, 7502, b"with options")]);
}

#[test]
fn non_udp_and_ipv6_are_skipped_or_parsed_never_errors() {
    let records = vec![
        (T0, ethernet(0x0806, &[], &[0u8; 28])), // ARP
        (
            T0,
            ethernet(
                0x0800,
                &[],
                &ipv4_with(SRC, DST, 6, 1, 0, false, &[], &[0; 20]),
            ),
        ), // TCP
        (
            T0,
            ethernet(
                0x0800,
                &[],
                &ipv4_with(SRC, DST, 1, 1, 0, false, &[], &[8, 0, 0, 0]),
            ),
        ), // ICMP
        (
            T0,
            ethernet(0x86dd, &[], &ipv6_udp(1000, 7502, b"v6", None)),
        ),
        (
            T0,
            ethernet(
                0x86dd,
                &[],
                &ipv6_udp(1000, 7502, b"v6 fragment 1234", Some((0, true))),
            ),
        ),
        (
            T0,
            ethernet(0x0800, &[], &ipv4_udp(SRC, DST, 1, 7502, b"v4")),
        ),
    ];
    let (got, c) = read_all(&pcap(1, true, false, &records));
    assert_eq!(got.len(), 2);
    assert_eq!(got[0].payload, b"v6");
    assert_eq!(got[0].src, "[fe80::1]:1000".parse().unwrap());
    assert_eq!(got[1].payload, b"v4");
    assert_eq!(c.non_udp_skipped, 3);
    // The lone first IPv6 fragment (24 bytes, a multiple of 8) waits for the rest, which never
    // comes.
    assert_eq!((c.fragments, c.reassembly_dropped), (1, 1));
    assert_eq!(c.records, 6);
}

#[test]
fn malformed_headers_are_skipped_and_counted() {
    let good = ipv4_udp(SRC, DST, 1, 7502, b"good payload");
    let mut bad_ihl = good.clone();
    bad_ihl[0] = 0x44; // IHL 4 < 5
    let mut huge_ihl = good.clone();
    huge_ihl[0] = 0x4f; // 60-byte header, but the packet is shorter than 60
    huge_ihl.truncate(40);
    let mut total_too_long = good.clone();
    total_too_long[2..4].copy_from_slice(&500u16.to_be_bytes());
    let mut total_too_short = good.clone();
    total_too_short[2..4].copy_from_slice(&10u16.to_be_bytes());
    let mut udp_too_long = good.clone();
    udp_too_long[24..26].copy_from_slice(&400u16.to_be_bytes());
    let mut udp_too_short = good.clone();
    udp_too_short[24..26].copy_from_slice(&4u16.to_be_bytes());
    let mut version = good.clone();
    version[0] = 0x55;
    let bad = [
        bad_ihl,
        huge_ihl,
        total_too_long,
        total_too_short,
        udp_too_long,
        udp_too_short,
        version,
    ];
    let mut records: Vec<(u64, Vec<u8>)> =
        bad.iter().map(|p| (T0, ethernet(0x0800, &[], p))).collect();
    records.push((T0, vec![0u8; 10])); // shorter than an Ethernet header
    records.push((T0, ethernet(0x8100, &[], &[0, 1])[..16].to_vec())); // VLAN tag cut short
    records.push((T0, ethernet(0x0800, &[], &good)));
    let (got, c) = read_all(&pcap(1, true, false, &records));
    assert_eq!(got, vec![expect(T0, 1, 7502, b"good payload")]);
    assert_eq!(c.malformed, 9);
    assert_eq!(c.records, 10);
}

#[test]
fn udp_length_shorter_than_ip_payload_cuts_the_payload() {
    let mut ip = ipv4_udp(SRC, DST, 1, 7502, b"abcdef");
    ip[24..26].copy_from_slice(&11u16.to_be_bytes()); // UDP says 3 payload bytes
    let (got, _) = read_all(&pcap(1, true, false, &[(T0, ethernet(0x0800, &[], &ip))]));
    assert_eq!(got[0].payload, b"abc");
}

#[test]
fn a_truncated_last_record_ends_the_stream_with_a_flag() {
    let frame = ethernet(0x0800, &[], &ipv4_udp(SRC, DST, 1, 7502, &[7; 100]));
    let whole = pcap(1, true, false, &[(T0, frame.clone()), (T0 + 1, frame)]);
    for cut in [1, 10, 15, 16, 17, 60] {
        let bytes = &whole[..whole.len() - cut];
        let (got, c) = read_all(bytes);
        assert_eq!(got.len(), 1, "cut {cut}");
        assert!(c.truncated, "cut {cut}");
    }
    let (_, c) = read_all(&whole);
    assert!(!c.truncated);
    // pcapng too.
    let mut ng = PcapNg::new(false);
    ng.interface(1, Some(9));
    ng.packet(
        0,
        T0,
        &ethernet(0x0800, &[], &ipv4_udp(SRC, DST, 1, 2, &[1; 40])),
    );
    ng.packet(
        0,
        T0,
        &ethernet(0x0800, &[], &ipv4_udp(SRC, DST, 1, 2, &[1; 40])),
    );
    let (got, c) = read_all(&ng.bytes[..ng.bytes.len() - 5]);
    assert_eq!((got.len(), c.truncated), (1, true));
}

#[test]
fn not_a_capture_and_bad_headers_are_errors() {
    let cases: [&[u8]; 4] = [
        b"",
        b"{\"json\": true}\n........................",
        &[0xd4, 0xc3, 0xb2, 0xa1, 2, 0],
        &[0x0a, 0x0d, 0x0d, 0x0a, 0xff, 0xff],
    ];
    for bytes in cases {
        let err =
            CaptureReader::from_bytes_with("x.pcap", bytes, ReaderOptions::default()).unwrap_err();
        assert!(err.to_string().contains("x.pcap"), "{err}");
        assert!(
            matches!(
                err,
                CaptureError::NotACapture { .. } | CaptureError::HeaderTruncated { .. }
            ),
            "{err:?}"
        );
    }
    let err = CaptureReader::from_bytes(&pcap(147, true, false, &[])).unwrap_err();
    assert!(matches!(
        err,
        CaptureError::UnsupportedLinkType { linktype: 147, .. }
    ));
}

#[test]
fn selection_by_source_separates_two_sensors_on_one_port() {
    let a = Ipv4Addr::new(10, 5, 5, 1);
    let b = Ipv4Addr::new(10, 5, 5, 2);
    let mut records = Vec::new();
    for i in 0..20u8 {
        let (src, payload) = if i % 3 == 0 {
            (a, [b'a', i])
        } else {
            (b, [b'b', i])
        };
        records.push((
            T0 + u64::from(i),
            ethernet(0x0800, &[], &ipv4_udp(src, DST, 7502, 7502, &payload)),
        ));
    }
    let bytes = pcap(1, true, false, &records);
    for (sensor, tag, n) in [(a, b'a', 7), (b, b'b', 13)] {
        let options = ReaderOptions {
            selection: Selection {
                dst_ports: vec![7502],
                src_ip: Some(IpAddr::V4(sensor)),
                src_port: None,
            },
            ..ReaderOptions::default()
        };
        let (got, c) = read_with(&bytes, options);
        assert_eq!(got.len(), n);
        assert!(
            got.iter()
                .all(|d| d.payload[0] == tag && d.src.ip() == IpAddr::V4(sensor))
        );
        assert_eq!(c.filtered as usize, 20 - n);
    }
}

#[test]
fn streaming_from_a_reader_matches_memory_across_buffer_refills() {
    // Enough data to need several refills of the 4 MiB read buffer.
    let mut records = Vec::new();
    for i in 0..400u32 {
        let payload: Vec<u8> = (0..30_000u32).map(|k| (k * 7 + i) as u8).collect();
        for frag in fragments(SRC, DST, i as u16, 1, 7502, &payload, 1480) {
            records.push((T0 + u64::from(i), ethernet(0x0800, &[], &frag)));
        }
    }
    let bytes = pcap(1, true, false, &records);
    assert!(bytes.len() > 10 << 20);
    let (from_memory, _) = read_all(&bytes);
    let mut r = CaptureReader::from_reader(
        "stream",
        std::io::Cursor::new(&bytes),
        ReaderOptions::default(),
    )
    .unwrap();
    let mut n = 0;
    while let Some(d) = r.next().unwrap() {
        assert_eq!(d.to_owned_datagram(), from_memory[n]);
        n += 1;
    }
    assert_eq!(n, 400);
    assert_eq!(r.counters().reassembled, 400);
}

#[test]
fn pcapng_tsoffset_is_read_in_the_section_byte_order() {
    for big_endian in [false, true] {
        let mut ng = PcapNg::new(big_endian);
        ng.interface_with_offset(1, Some(9), Some(1_700_000_000));
        ng.packet(
            0,
            123_456_789,
            &ethernet(0x0800, &[], &ipv4_udp(SRC, DST, 1, 2, b"t")),
        );
        let (got, _) = read_all(&ng.bytes);
        assert_eq!(
            got[0].host_time_ns, 1_700_000_000_123_456_789,
            "big endian {big_endian}"
        );
    }
}

#[test]
fn an_absurd_record_length_is_bounded_not_buffered_whole() {
    let mut bytes = pcap(1, true, false, &[]);
    let mut record = [0u8; 16];
    record[8..12].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
    record[12..16].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
    bytes.extend_from_slice(&record);
    bytes.resize(bytes.len() + (20 << 20), 0);
    // Streamed: the reader stops growing its buffer at its record limit and says why.
    let mut r = CaptureReader::from_reader(
        "huge.pcap",
        std::io::Cursor::new(&bytes),
        ReaderOptions::default(),
    )
    .unwrap();
    let err = r.next().unwrap_err();
    assert!(matches!(err, CaptureError::Corrupt { .. }), "{err:?}");
    assert!(err.to_string().contains("huge.pcap"));
    assert!(
        r.next().unwrap().is_none(),
        "the stream ends after an error"
    );
    // In memory the same rule applies: more than the limit present and still incomplete.
    let mut r = CaptureReader::from_bytes(&bytes).unwrap();
    assert!(matches!(r.next(), Err(CaptureError::Corrupt { .. })));
    // A short capture whose last record claims more than is left is merely truncated.
    let (got, c) = read_all(&bytes[..1000]);
    assert!(got.is_empty() && c.truncated);
}

#[test]
fn pcapng_simple_packets_take_interface_zero_and_the_previous_time() {
    let mut ng = PcapNg::new(false);
    ng.interface(276, Some(9));
    let ip = ipv4_udp(SRC, DST, 1, 7502, b"simple");
    ng.packet(
        0,
        T0,
        &sll2(0x8100, &[&[0x00, 0x07, 0x08, 0x00][..], &ip].concat()),
    );
    ng.simple_packet(&sll2(0x0800, &ip));
    let (got, c) = read_all(&ng.bytes);
    assert_eq!(got, vec![expect(T0, 1, 7502, b"simple"); 2]);
    assert_eq!(c.records, 2);
}

#[test]
fn readers_and_receivers_can_move_to_another_thread() {
    fn assert_send<T: Send>() {}
    assert_send::<CaptureReader<'static>>();
    assert_send::<ouster::udp::UdpReceiver>();
    assert_send::<ouster::source::SyntheticSource>();
}
