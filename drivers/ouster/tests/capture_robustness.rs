//! Arbitrary and corrupted input never panics the reader: it returns datagrams, skips, or errors.
// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod capture_util;

use capture_util::*;
use ouster::capture::CaptureReader;
use proptest::prelude::*;

fn drain(bytes: &[u8]) {
    if let Ok(mut r) = CaptureReader::from_bytes(bytes) {
        let mut n = 0u64;
        while let Ok(Some(d)) = r.next() {
            assert!(d.payload.len() <= 65_535);
            n += 1;
        }
        assert_eq!(r.counters().datagrams, n);
    }
}

/// A valid capture exercising most paths: fragments, VLAN, IPv6, pcapng interfaces.
fn seeds() -> Vec<Vec<u8>> {
    let payload: Vec<u8> = (0..3000u32).map(|i| i as u8).collect();
    let mut records = Vec::new();
    for (i, f) in fragments(SRC, DST, 3, 1, 7502, &payload, 1480)
        .into_iter()
        .enumerate()
    {
        records.push((i as u64, ethernet(0x0800, &[(0x8100, 3)], &f)));
    }
    records.push((9, ethernet(0x86dd, &[], &ipv6_udp(1, 2, b"x", None))));
    let legacy = pcap(1, false, false, &records);
    let mut ng = PcapNg::new(false);
    ng.interface(1, Some(9));
    ng.interface(276, None);
    for (t, r) in &records {
        ng.packet(0, *t, r);
    }
    ng.packet(1, 5, &sll2(0x0800, &ipv4_udp(SRC, DST, 1, 2, b"sll2")));
    vec![legacy, ng.bytes]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        drain(&bytes);
    }

    #[test]
    fn arbitrary_bytes_behind_a_valid_header_never_panic(
        pcapng in any::<bool>(),
        body in prop::collection::vec(any::<u8>(), 0..4096),
    ) {
        let mut bytes = if pcapng { PcapNg::new(false).bytes } else { pcap(1, true, false, &[]) };
        bytes.extend_from_slice(&body);
        drain(&bytes);
    }

    #[test]
    fn corrupted_captures_never_panic(
        which in 0usize..2,
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..16),
        cut in any::<prop::sample::Index>(),
    ) {
        let mut bytes = seeds()[which].clone();
        for (at, v) in edits {
            let i = at.index(bytes.len());
            bytes[i] = v;
        }
        let keep = cut.index(bytes.len() + 1);
        drain(&bytes[..keep]);
    }
}
