//! The reader on the real Ouster captures in `shared/data/ouster/pcaps`, cross-checked against an
//! independent count: a minimal legacy-pcap + Ethernet + IPv4 walk written here, which reads each
//! UDP length from the first fragment and counts datagrams by their final fragment (MF = 0).
// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use std::path::PathBuf;

use ouster::capture::{CaptureError, CaptureReader, ReaderOptions, Selection};

mod common;

fn pcaps_dir() -> PathBuf {
    common::shared_data().join("ouster/pcaps")
}

/// (dst port, UDP payload length) of every complete UDP datagram, by an independent walk.
fn independent(bytes: &[u8]) -> Vec<(u16, usize)> {
    assert_eq!(
        &bytes[..4],
        &[0xd4, 0xc3, 0xb2, 0xa1],
        "test walk is little-endian µs only"
    );
    let mut out = Vec::new();
    let mut first: std::collections::HashMap<(u32, u32, u16), (u16, usize)> = Default::default();
    let mut at = 24;
    while at + 16 <= bytes.len() {
        let caplen = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()) as usize;
        let frame = &bytes[at + 16..at + 16 + caplen];
        at += 16 + caplen;
        if u16::from_be_bytes([frame[12], frame[13]]) != 0x0800 {
            continue;
        }
        let ip = &frame[14..];
        if ip[9] != 17 {
            continue;
        }
        let ihl = usize::from(ip[0] & 15) * 4;
        let flags = u16::from_be_bytes([ip[6], ip[7]]);
        let id = u16::from_be_bytes([ip[4], ip[5]]);
        let src = u32::from_be_bytes(ip[12..16].try_into().unwrap());
        let dst = u32::from_be_bytes(ip[16..20].try_into().unwrap());
        let key = (src, dst, id);
        if flags & 0x1fff == 0 {
            let udp = &ip[ihl..];
            let port = u16::from_be_bytes([udp[2], udp[3]]);
            let len = usize::from(u16::from_be_bytes([udp[4], udp[5]])) - 8;
            first.insert(key, (port, len));
        }
        if flags & 0x2000 == 0 {
            out.push(
                first
                    .remove(&key)
                    .expect("final fragment without a first one"),
            );
        }
    }
    out
}

#[test]
fn shared_captures_match_an_independent_count() {
    let dir = pcaps_dir();
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("pcap") {
            continue;
        }
        seen += 1;
        let bytes = std::fs::read(&path).unwrap();
        let expected = independent(&bytes);
        // Streamed from the file and from memory: the same datagrams.
        let mut from_file = CaptureReader::open(&path).unwrap();
        let mut got = Vec::new();
        while let Some(d) = from_file.next().unwrap() {
            got.push((d.dst.port(), d.payload.len(), d.payload.to_vec()));
        }
        let mut from_memory = CaptureReader::from_bytes(&bytes).unwrap();
        let mut i = 0;
        while let Some(d) = from_memory.next().unwrap() {
            assert_eq!(d.payload, &got[i].2[..], "{path:?} datagram {i}");
            i += 1;
        }
        assert_eq!(i, got.len());
        let got_summary: Vec<(u16, usize)> = got.iter().map(|g| (g.0, g.1)).collect();
        assert_eq!(got_summary, expected, "{path:?}");
        let c = from_file.counters();
        assert_eq!(c.datagrams as usize, expected.len());
        assert_eq!(c.reassembly_dropped, 0, "{path:?}");
        assert_eq!(c.malformed, 0, "{path:?}");
        assert!(!c.truncated, "{path:?}");
        eprintln!("{}: {c:?}", path.display());
    }
    assert!(seen >= 11, "expected the 11 shared pcaps, found {seen}");
}

#[test]
fn empty_capture_gives_no_datagrams() {
    let mut r = CaptureReader::open(pcaps_dir().join("empty_pcap.pcap")).unwrap();
    assert!(r.next().unwrap().is_none());
    assert_eq!(r.counters().records, 0);
    assert!(r.next().unwrap().is_none(), "stays at the end");
}

#[test]
fn velodyne_capture_reads_at_this_layer() {
    let mut r = CaptureReader::open(pcaps_dir().join("VLI-16-one-packet.pcap")).unwrap();
    let d = r.next().unwrap().unwrap();
    // Port 2368 (Velodyne data); the file's UDP header says length 1220 (0x04c4), payload 1212.
    assert_eq!((d.dst.port(), d.payload.len()), (2368, 1212));
    assert_eq!(d.src.ip().to_string(), "192.168.1.200");
    assert!(r.next().unwrap().is_none());
}

#[test]
fn selection_by_port_keeps_only_that_port() {
    let path = pcaps_dir().join("imu_zm_no_lidar.pcap");
    let bytes = std::fs::read(&path).unwrap();
    let all = independent(&bytes);
    let ports: std::collections::BTreeSet<u16> = all.iter().map(|a| a.0).collect();
    for port in ports {
        let options = ReaderOptions {
            selection: Selection::dst_port(port),
            ..ReaderOptions::default()
        };
        let mut r = CaptureReader::open_with(&path, options).unwrap();
        let mut n = 0;
        while let Some(d) = r.next().unwrap() {
            assert_eq!(d.dst.port(), port);
            n += 1;
        }
        assert_eq!(n, all.iter().filter(|a| a.0 == port).count());
        assert_eq!(r.counters().filtered as usize, all.len() - n);
    }
}

#[test]
fn a_file_that_is_not_a_capture_is_an_error_naming_it() {
    let path = pcaps_dir().join("crc_test.json");
    let err = CaptureReader::open(&path).unwrap_err();
    assert!(matches!(err, CaptureError::NotACapture { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("crc_test.json") && msg.contains("pcap"),
        "{msg}"
    );
    let err = CaptureReader::open(pcaps_dir().join("no_such.pcap")).unwrap_err();
    assert!(err.to_string().contains("no_such.pcap"));
}
