//! IPv4 reassembly through the reader: order, duplicates, loss, overlap, memory bounds, mixing.
// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod capture_util;

use std::net::{IpAddr, Ipv4Addr};

use capture_util::*;
use ouster::capture::{CaptureCounters, CaptureReader, OwnedDatagram, ReaderOptions};
use proptest::prelude::*;

const T0: u64 = 1_700_000_000_000_000_000;

fn read_with(bytes: &[u8], options: ReaderOptions) -> (Vec<OwnedDatagram>, CaptureCounters) {
    let mut r = CaptureReader::from_bytes_with("reassembly.pcap", bytes, options).unwrap();
    let mut out = Vec::new();
    while let Some(d) = r.next().unwrap() {
        out.push(d.to_owned_datagram());
    }
    (out, *r.counters())
}

fn read_all(bytes: &[u8]) -> (Vec<OwnedDatagram>, CaptureCounters) {
    read_with(bytes, ReaderOptions::default())
}

fn eth(packets: impl IntoIterator<Item = Vec<u8>>) -> Vec<(u64, Vec<u8>)> {
    packets
        .into_iter()
        .enumerate()
        .map(|(i, p)| {
            let ethertype = if p[0] >> 4 == 6 { 0x86dd } else { 0x0800 };
            (T0 + i as u64 * 1000, ethernet(ethertype, &[], &p))
        })
        .collect()
}

fn payload(len: usize, seed: u8) -> Vec<u8> {
    (0..len)
        .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Any order, with any fragments repeated: the datagram bit-exact, dated by the record that
    /// completed it, once per complete set of fragments (as a socket would see it), against a
    /// simple model of the rules.
    #[test]
    fn any_order_with_duplicates(
        len in 1usize..6000,
        chunk8 in 1usize..40,
        order_seed in any::<u64>(),
        dups in prop::collection::vec(any::<prop::sample::Index>(), 0..5),
    ) {
        let data = payload(len, 3);
        let frags = fragments(SRC, DST, 77, 7502, 7502, &data, chunk8 * 8);
        let n = frags.len();
        let mut order: Vec<usize> = (0..n).collect();
        // Fisher–Yates with a splitmix64 stream seeded by proptest.
        let mut s = order_seed;
        for i in (1..n).rev() {
            s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            let j = ((z ^ (z >> 31)) % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        for d in &dups {
            let at = d.index(order.len() + 1);
            let which = order[d.index(n)];
            order.insert(at, which);
        }
        // The model: fragments gather until all are present, which emits the datagram (dated by
        // the completing record) and starts afresh; a fragment already gathered is a duplicate;
        // whatever is gathered at the end is dropped. Unfragmented, every copy is a datagram.
        let bytes = pcap(1, true, false, &eth(order.iter().map(|&i| frags[i].clone())));
        let (got, c) = read_all(&bytes);
        let mut gathered = vec![false; n];
        let mut emitted = Vec::new();
        let mut duplicates = 0u64;
        for (i, &f) in order.iter().enumerate() {
            if n == 1 {
                emitted.push(i);
                continue;
            }
            if gathered[f] {
                duplicates += 1;
                continue;
            }
            gathered[f] = true;
            if gathered.iter().all(|&g| g) {
                emitted.push(i);
                gathered.iter_mut().for_each(|g| *g = false);
            }
        }
        let dropped = u64::from(gathered.iter().any(|&g| g));
        prop_assert!(!emitted.is_empty());
        prop_assert_eq!(got.len(), emitted.len());
        for (d, &at) in got.iter().zip(&emitted) {
            prop_assert_eq!(&d.payload, &data);
            prop_assert_eq!(d.host_time_ns, T0 + at as u64 * 1000);
        }
        if n > 1 {
            prop_assert_eq!(c.reassembled as usize, emitted.len());
            prop_assert_eq!(c.fragments as usize, order.len());
        }
        prop_assert_eq!(c.duplicate_fragments, duplicates);
        prop_assert_eq!(c.reassembly_dropped, dropped);
    }
}

#[test]
fn last_fragment_first() {
    let data = payload(3000, 9);
    let mut frags = fragments(SRC, DST, 5, 1, 2, &data, 1480);
    frags.rotate_right(1);
    let (got, c) = read_all(&pcap(1, true, false, &eth(frags)));
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].payload, data);
    assert_eq!((c.reassembled, c.reassembly_dropped), (1, 0));
}

#[test]
fn missing_fragments_drop_the_datagram_with_bounded_memory() {
    let options = ReaderOptions {
        max_in_flight: 4,
        ..ReaderOptions::default()
    };
    let mut packets = Vec::new();
    // 100 datagrams each missing their second fragment...
    for id in 0..100u16 {
        let mut f = fragments(SRC, DST, id, 1, 7502, &payload(4000, id as u8), 1480);
        f.remove(1);
        packets.extend(f);
    }
    // ...then one complete one.
    let good = payload(4000, 200);
    packets.extend(fragments(SRC, DST, 1000, 1, 7502, &good, 1480));
    let bytes = pcap(1, true, false, &eth(packets));
    let mut r = CaptureReader::from_bytes_with("loss.pcap", &bytes, options).unwrap();
    let d = r.next().unwrap().unwrap();
    assert_eq!(d.payload, &good[..]);
    // Only 4 may be held: by the time the good one completed, at least 100 - 4 + 1 were evicted
    // (the good datagram needed a slot too).
    assert!(r.counters().reassembly_dropped >= 97, "{:?}", r.counters());
    assert!(r.next().unwrap().is_none());
    assert_eq!(r.counters().reassembly_dropped, 100);
    assert_eq!(r.counters().datagrams, 1);
}

#[test]
fn incomplete_datagrams_expire_by_capture_time() {
    let options = ReaderOptions {
        max_age_ns: 10_000_000,
        ..ReaderOptions::default()
    };
    let mut stale = fragments(SRC, DST, 1, 1, 7502, &payload(3000, 1), 1480);
    stale.pop();
    let fresh = fragments(SRC, DST, 2, 1, 7502, &payload(3000, 2), 1480);
    let mut records: Vec<(u64, Vec<u8>)> = stale
        .into_iter()
        .map(|p| (T0, ethernet(0x0800, &[], &p)))
        .collect();
    records.extend(
        fresh
            .into_iter()
            .map(|p| (T0 + 20_000_000, ethernet(0x0800, &[], &p))),
    );
    let bytes = pcap(1, true, false, &records);
    let mut r = CaptureReader::from_bytes_with("age.pcap", &bytes, options).unwrap();
    assert!(r.next().unwrap().is_some());
    // Dropped as soon as the fresh datagram opened (20 ms > 10 ms), not only at the end.
    assert_eq!(r.counters().reassembly_dropped, 1);
}

#[test]
fn overlapping_fragments_that_agree_are_accepted() {
    let data = payload(40, 5);
    let body = udp(1, 7502, &data); // 48 bytes
    let f = |off: usize, end: usize, more: bool| {
        ipv4_with(SRC, DST, 17, 9, off, more, &[], &body[off..end])
    };
    let (got, c) = read_all(&pcap(
        1,
        true,
        false,
        &eth([
            f(0, 24, true),
            f(16, 40, true),
            f(8, 16, true),
            f(32, 48, false),
        ]),
    ));
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].payload, data);
    assert_eq!(c.duplicate_fragments, 1); // [8, 16) was already there
}

#[test]
fn overlapping_fragments_that_disagree_drop_the_datagram() {
    let data = payload(40, 5);
    let body = udp(1, 7502, &data);
    let mut forged = body[16..32].to_vec();
    forged[3] ^= 0xff;
    let packets = [
        ipv4_with(SRC, DST, 17, 9, 0, true, &[], &body[0..24]),
        ipv4_with(SRC, DST, 17, 9, 16, true, &[], &forged),
        ipv4_with(SRC, DST, 17, 9, 32, false, &[], &body[32..48]),
    ];
    let (got, c) = read_all(&pcap(1, true, false, &eth(packets)));
    // The rest of the datagram then opens anew and never completes: two drops, no datagram.
    assert!(got.is_empty());
    assert_eq!(c.reassembly_dropped, 2);
    // Two final fragments disagreeing on the end, and data beyond the end, are conflicts too.
    let packets = [
        ipv4_with(SRC, DST, 17, 9, 32, false, &[], &body[32..48]),
        ipv4_with(SRC, DST, 17, 9, 24, false, &[], &body[24..32]),
    ];
    let (got, c) = read_all(&pcap(1, true, false, &eth(packets)));
    assert!(got.is_empty());
    assert!(c.reassembly_dropped >= 1);
}

#[test]
fn fragments_that_cannot_fit_a_datagram_are_malformed() {
    let packets = [
        // Offset 65528 + 16 bytes > 65535.
        ipv4_with(SRC, DST, 17, 1, 65_528, false, &[], &[0; 16]),
        // A non-final fragment whose length is not a multiple of 8.
        ipv4_with(SRC, DST, 17, 2, 0, true, &[], &[0; 13]),
    ];
    let (got, c) = read_all(&pcap(1, true, false, &eth(packets)));
    assert!(got.is_empty());
    assert_eq!(c.malformed, 2);
}

#[test]
fn interleaved_datagrams_from_two_sources_with_the_same_id() {
    let a = Ipv4Addr::new(10, 0, 0, 11);
    let b = Ipv4Addr::new(10, 0, 0, 12);
    let da = payload(5000, 1);
    let db = payload(4100, 2);
    let fa = fragments(a, DST, 42, 7502, 7502, &da, 1480);
    let fb = fragments(b, DST, 42, 7502, 7502, &db, 1480);
    let mut packets = Vec::new();
    for i in 0..fa.len().max(fb.len()) {
        packets.extend(fa.get(i).cloned());
        packets.extend(fb.get(i).cloned());
        // IPv6 and a small unfragmented datagram in between.
        packets.push(ipv6_udp(5, 6, b"v6", None));
    }
    let (got, c) = read_all(&pcap(1, true, false, &eth(packets)));
    let from = |ip: Ipv4Addr| got.iter().find(|d| d.src.ip() == IpAddr::V4(ip)).unwrap();
    assert_eq!(from(a).payload, da);
    assert_eq!(from(b).payload, db);
    assert_eq!(got.len(), 2 + fa.len().max(fb.len()));
    assert_eq!((c.reassembled, c.reassembly_dropped), (2, 0));
}

#[test]
fn ipv6_fragments_reassemble_and_do_not_mix_with_ipv4() {
    let d6 = payload(4000, 6);
    let d4 = payload(4000, 4);
    let mut f6 = ipv6_fragments(42, 7502, 7502, &d6, 1232);
    f6.reverse();
    let f4 = fragments(SRC, DST, 42, 7502, 7502, &d4, 1480);
    let mut packets = Vec::new();
    for i in 0..f6.len().max(f4.len()) {
        packets.extend(f6.get(i).cloned());
        packets.extend(f4.get(i).cloned());
    }
    // An atomic fragment (offset 0, no more fragments) is a whole datagram.
    packets.push(ipv6_udp(1, 2, b"atomic", Some((0, false))));
    let (got, c) = read_all(&pcap(1, true, false, &eth(packets)));
    assert_eq!(got.len(), 3);
    let v6 = got
        .iter()
        .find(|d| d.src.is_ipv6() && d.payload.len() == 4000)
        .unwrap();
    assert_eq!(v6.payload, d6);
    assert_eq!(v6.src, "[fe80::1]:7502".parse().unwrap());
    let v4 = got.iter().find(|d| d.src.is_ipv4()).unwrap();
    assert_eq!(v4.payload, d4);
    assert_eq!(got[2].payload, b"atomic");
    assert_eq!((c.reassembled, c.reassembly_dropped), (2, 0));
}
