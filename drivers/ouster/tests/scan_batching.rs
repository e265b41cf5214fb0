//! Synthetic scans with known truth, over many seeds and every profile: encode → (pcap writer →
//! reader) → batcher gives the scan back bit-exactly; lost, reordered, duplicated and foreign
//! packets are handled as documented; arbitrary bytes never panic the parser or the batcher.

// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use ouster::capture::writer::{PcapWriter, WriterOptions};
use ouster::capture::{CaptureReader, Datagram};
use ouster::meta::{
    DEFAULT_IMU_TO_SENSOR, DEFAULT_LIDAR_TO_SENSOR, HeaderType, SensorInfo, UdpProfile,
};
use ouster::packet::{PacketError, PacketFormat, PacketHeader, PixelLayout};
use ouster::scan::{LidarScan, ScanBatcher, encode_scan};
use proptest::prelude::*;
use std::net::SocketAddr;

const PROFILES: [(UdpProfile, HeaderType); 6] = [
    (UdpProfile::Legacy, HeaderType::Standard),
    (UdpProfile::Rng19Rfl8Sig16Nir16, HeaderType::Standard),
    (UdpProfile::Rng19Rfl8Sig16Nir16Dual, HeaderType::Standard),
    (UdpProfile::Rng15Rfl8Nir8, HeaderType::Standard),
    (UdpProfile::Rng15Rfl8Nir8Dual, HeaderType::Standard),
    (UdpProfile::FusaRng15Rfl8Nir8Dual, HeaderType::Fusa),
];

fn info(profile: UdpProfile, header: HeaderType, w: u32, h: u32, window: (u32, u32)) -> SensorInfo {
    SensorInfo {
        serial: 122_246_000_293,
        firmware: "v3.1.0".into(),
        firmware_version: Some(ouster::meta::FirmwareVersion {
            major: 3,
            minor: 1,
            patch: 0,
        }),
        prod_line: "OS-1-16".into(),
        init_id: 390_076,
        lidar_mode: format!("{w}x10"),
        columns_per_frame: w,
        frequency_hz: 10,
        udp_profile: profile,
        header_type: header,
        columns_per_packet: 16,
        pixels_per_column: h,
        column_window: window,
        pixel_shift_by_row: (0..h as i32).map(|r| (r % 4) * 3).collect(),
        beam_altitude_angles_deg: (0..h).map(|r| 15.0 - r as f64).collect(),
        beam_azimuth_angles_deg: (0..h)
            .map(|r| if r % 2 == 0 { 1.5 } else { -1.5 })
            .collect(),
        beam_to_lidar_transform: [
            [1.0, 0.0, 0.0, 15.806],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        lidar_to_sensor_transform: DEFAULT_LIDAR_TO_SENSOR,
        imu_to_sensor_transform: DEFAULT_IMU_TO_SENSOR,
        lidar_origin_to_beam_origin_mm: 15.806,
        udp_port_lidar: Some(7502),
        udp_port_imu: Some(7503),
        udp_port_zm: None,
    }
}

/// xorshift64*, so the tests need no RNG crate and every seed is reproducible.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
}

/// A random scan whose values fit the profile's fields (so the round trip is exact), valid
/// columns exactly on the window.
fn random_scan(fmt: &PacketFormat, info: &SensorInfo, seed: u64) -> LidarScan {
    let mut rng = Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    let mut s = LidarScan::new(fmt);
    s.frame_id = 77;
    let (range_mask, scale_r, nir_mask, flag_mask) = match fmt.pixel {
        PixelLayout::Legacy => (0x000f_ffff, 1, 0xffff, 0xf),
        PixelLayout::Single | PixelLayout::Dual => (0x0007_ffff, 1, 0xffff, 0x1f),
        PixelLayout::LowRate | PixelLayout::LowRateDual => (0x7fff, 8, 0xff, 0x1),
    };
    let nir_scale = if scale_r == 8 { 16 } else { 1 };
    let legacy = fmt.pixel == PixelLayout::Legacy;
    for m in 0..s.width {
        if !info.in_window(m as u32) {
            continue;
        }
        s.timestamps_ns[m] = 1_000_000_000 + m as u64 * 97_656 + (rng.next() % 7);
        s.measurement_ids[m] = m as u16;
        s.status[m] = if legacy { 0xffff_ffff } else { 1 };
        for r in 0..s.height {
            let i = r * s.width + m;
            // Some zero ranges (no return), as real data has.
            let zero = rng.next().is_multiple_of(10);
            s.range[i] = if zero {
                0
            } else {
                (rng.next() as u32 & range_mask) * scale_r
            };
            s.reflectivity[i] = rng.next() as u8;
            s.near_ir[i] = (rng.next() as u16 & nir_mask) * nir_scale;
            s.flags[i] = rng.next() as u8 & flag_mask;
            if !s.signal.is_empty() {
                s.signal[i] = rng.next() as u16;
            }
            if !s.range2.is_empty() {
                s.range2[i] = (rng.next() as u32 & range_mask) * scale_r;
                s.reflectivity2[i] = rng.next() as u8;
                s.flags2[i] = rng.next() as u8 & flag_mask;
            }
            if !s.signal2.is_empty() {
                s.signal2[i] = rng.next() as u16;
            }
        }
    }
    s
}

fn header(frame_id: u32) -> PacketHeader {
    PacketHeader {
        frame_id,
        shot_limiting: 2,
        thermal_shutdown: 1,
        countdown_shot_limiting: 9,
        countdown_thermal_shutdown: 30,
        alert_flags: 0,
    }
}

/// Batches `packets` (in order), returning every scan emitted, flushed at the end.
fn batch_all(b: &mut ScanBatcher, packets: &[Vec<u8>]) -> Vec<LidarScan> {
    let mut scan = b.new_scan();
    let mut out = Vec::new();
    for (k, p) in packets.iter().enumerate() {
        if let Ok(true) = b.push(p, 5_000 + k as u64, &mut scan) {
            out.push(scan.clone());
        }
    }
    while b.flush(&mut scan) {
        out.push(scan.clone());
    }
    out
}

fn same_pixels(a: &LidarScan, b: &LidarScan) {
    assert_eq!(a.range, b.range);
    assert_eq!(a.reflectivity, b.reflectivity);
    assert_eq!(a.signal, b.signal);
    assert_eq!(a.near_ir, b.near_ir);
    assert_eq!(a.flags, b.flags);
    assert_eq!(a.range2, b.range2);
    assert_eq!(a.reflectivity2, b.reflectivity2);
    assert_eq!(a.signal2, b.signal2);
    assert_eq!(a.flags2, b.flags2);
    assert_eq!(a.timestamps_ns, b.timestamps_ns);
    assert_eq!(a.status, b.status);
    assert_eq!(a.measurement_ids, b.measurement_ids);
}

#[test]
fn encode_then_batch_is_exact_for_every_profile_and_window() {
    for (profile, htype) in PROFILES {
        for (seed, window) in [
            (1u64, (0, 127)),
            (2, (16, 79)),
            (3, (100, 20)),
            (4, (5, 122)),
            (5, (0, 15)),
        ] {
            let info = info(profile.clone(), htype, 128, 16, window);
            let mut b = ScanBatcher::new(&info).unwrap();
            let truth = random_scan(b.format(), &info, seed);
            let mut packets = Vec::new();
            encode_scan(b.format(), &info, &truth, &header(77), &mut packets).unwrap();
            let scans = batch_all(&mut b, &packets);
            assert_eq!(scans.len(), 1, "{profile:?} {window:?}");
            let s = &scans[0];
            same_pixels(s, &truth);
            // Partial packets at the window's edges carry invalid columns: the window is complete.
            assert!(s.complete, "{profile:?} {window:?}");
            assert_eq!(s.frame_id, 77);
            if profile != UdpProfile::Legacy {
                assert_eq!((s.shot_limiting, s.thermal_shutdown), (2, 1));
                assert_eq!(
                    (s.countdown_shot_limiting, s.countdown_thermal_shutdown),
                    (9, 30)
                );
            }
            assert_eq!(b.stats().lidar_packets as usize, packets.len());
        }
    }
}

#[test]
fn pcap_writer_then_reader_then_batcher_is_exact() {
    for (k, (profile, htype)) in PROFILES.into_iter().enumerate() {
        let info = info(profile.clone(), htype, 256, 32, (0, 255));
        let mut b = ScanBatcher::new(&info).unwrap();
        let mut packets = Vec::new();
        let mut truths = Vec::new();
        for f in 0..3u32 {
            let truth = random_scan(b.format(), &info, 100 + k as u64 * 10 + u64::from(f));
            let mut ps = Vec::new();
            encode_scan(b.format(), &info, &truth, &header(65_534 + f), &mut ps).unwrap();
            packets.extend(ps);
            truths.push(truth);
        }
        let src: SocketAddr = "192.168.1.20:7502".parse().unwrap();
        let dst: SocketAddr = "192.168.1.1:7502".parse().unwrap();
        let mut w = PcapWriter::new(Vec::new(), WriterOptions::default()).unwrap();
        for (i, p) in packets.iter().enumerate() {
            w.write(&Datagram {
                host_time_ns: 1_700_000_000_000_000_000 + i as u64 * 1000,
                src,
                dst,
                payload: p,
            })
            .unwrap();
        }
        let bytes = w.into_inner().unwrap();
        let mut reader = CaptureReader::from_bytes(&bytes).unwrap();
        let mut scan = b.new_scan();
        let mut got = Vec::new();
        let mut n = 0;
        while let Some(d) = reader.next().unwrap() {
            assert_eq!(
                d.payload,
                &packets[n][..],
                "datagram {n} survives the pcap round trip"
            );
            if b.push(d.payload, d.host_time_ns, &mut scan).unwrap() {
                got.push(scan.clone());
            }
            n += 1;
        }
        while b.flush(&mut scan) {
            got.push(scan.clone());
        }
        assert_eq!(n, packets.len());
        assert_eq!(got.len(), 3, "{profile:?}");
        for (g, t) in got.iter().zip(&truths) {
            same_pixels(g, t);
            assert!(g.complete);
        }
        // Frame ids wrap 65535 → 0 for 16-bit headers (FUSA: 32-bit, no wrap).
        let ids: Vec<u32> = got.iter().map(|s| s.frame_id).collect();
        if htype == HeaderType::Fusa || profile == UdpProfile::Legacy {
            assert_eq!(ids[0], 65_534);
        } else {
            assert_eq!(ids, vec![65_534, 65_535, 0]);
        }
        assert!(reader.counters().fragments > 0 || packets[0].len() <= 1472);
    }
}

#[test]
fn lost_reordered_and_duplicated_packets_over_many_seeds() {
    for seed in 0..40u64 {
        let (profile, htype) = PROFILES[seed as usize % PROFILES.len()].clone();
        let info = info(profile, htype, 256, 16, (0, 255));
        let mut b = ScanBatcher::new(&info).unwrap();
        let mut rng = Rng(seed + 17);
        let f1 = random_scan(b.format(), &info, seed * 3 + 1);
        let f2 = random_scan(b.format(), &info, seed * 3 + 2);
        let (mut p1, mut p2) = (Vec::new(), Vec::new());
        encode_scan(b.format(), &info, &f1, &header(10), &mut p1).unwrap();
        encode_scan(b.format(), &info, &f2, &header(11), &mut p2).unwrap();
        // Frame 1: drop one packet, swap two others, duplicate one.
        let lost = (rng.next() % p1.len() as u64) as usize;
        let mut s1: Vec<Vec<u8>> = p1
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != lost)
            .map(|(_, p)| p.clone())
            .collect();
        let a = (rng.next() % s1.len() as u64) as usize;
        let c = (rng.next() % s1.len() as u64) as usize;
        s1.swap(a, c);
        let dup = s1[(rng.next() % s1.len() as u64) as usize].clone();
        s1.insert((rng.next() % s1.len() as u64) as usize, dup);
        // Then frame 2 complete, with a late packet of frame 1 after its first packet and a
        // duplicate of frame 2's last packet after it finished.
        let mut stream = s1;
        stream.push(p2[0].clone());
        stream.push(p1[(lost + 1) % p1.len()].clone());
        stream.extend(p2[1..].iter().cloned());
        stream.push(p2[p2.len() - 1].clone());
        let scans = batch_all(&mut b, &stream);
        assert_eq!(scans.len(), 2, "seed {seed}");
        let (g1, g2) = (&scans[0], &scans[1]);
        assert!(!g1.complete, "seed {seed}: a packet was lost");
        assert!(g2.complete, "seed {seed}");
        same_pixels(g2, &f2);
        // Frame 1 equals the truth except the lost packet's columns, which are all zero.
        let lost_cols = lost * 16..lost * 16 + 16;
        let w = g1.width;
        for m in 0..w {
            for r in 0..g1.height {
                let i = r * w + m;
                let want = if lost_cols.contains(&m) {
                    0
                } else {
                    f1.range[i]
                };
                assert_eq!(g1.range[i], want, "seed {seed} col {m} row {r}");
            }
            let want_ts = if lost_cols.contains(&m) {
                0
            } else {
                f1.timestamps_ns[m]
            };
            assert_eq!(g1.timestamps_ns[m], want_ts);
        }
        assert_eq!(g1.valid_columns(), w - 16);
        let st = b.stats();
        assert_eq!(st.dropped_reordered, 1, "seed {seed}");
        assert_eq!(st.dropped_duplicate, 1, "seed {seed}");
    }
}

#[test]
fn one_packet_windows_finish_per_packet_and_drop_duplicates() {
    for (profile, htype) in PROFILES {
        let info = info(profile.clone(), htype, 128, 16, (0, 15));
        let mut b = ScanBatcher::new(&info).unwrap();
        let mut stream = Vec::new();
        let mut truths = Vec::new();
        for f in 0..3u32 {
            let t = random_scan(b.format(), &info, 500 + u64::from(f));
            let mut ps = Vec::new();
            encode_scan(b.format(), &info, &t, &header(20 + f), &mut ps).unwrap();
            assert_eq!(ps.len(), 1);
            stream.push(ps[0].clone());
            if f < 2 {
                stream.push(ps[0].clone());
            }
            truths.push(t);
        }
        let scans = batch_all(&mut b, &stream);
        assert_eq!(scans.len(), 3, "{profile:?}");
        for (s, t) in scans.iter().zip(&truths) {
            same_pixels(s, t);
            assert!(s.complete);
        }
        assert_eq!(b.stats().dropped_duplicate, 2, "{profile:?}");
    }
}

#[test]
fn foreign_and_corrupt_packets_are_rejected_and_counted() {
    let info = info(
        UdpProfile::Rng19Rfl8Sig16Nir16,
        HeaderType::Standard,
        128,
        16,
        (0, 127),
    );
    let mut b = ScanBatcher::new(&info).unwrap();
    let truth = random_scan(b.format(), &info, 9);
    let mut ps = Vec::new();
    encode_scan(b.format(), &info, &truth, &header(3), &mut ps).unwrap();
    let mut scan = b.new_scan();
    // Another sensor's serial.
    let mut other = info.clone();
    other.serial += 1;
    let fo = PacketFormat::new(&other).unwrap();
    let mut foreign = Vec::new();
    encode_scan(&fo, &other, &truth, &header(3), &mut foreign).unwrap();
    assert!(matches!(
        b.push(&foreign[0], 0, &mut scan),
        Err(PacketError::IdMismatch { .. })
    ));
    // A flipped bit: CRC (firmware 3.1) catches it.
    let mut bad = ps[0].clone();
    bad[100] ^= 0x10;
    assert!(matches!(
        b.push(&bad, 0, &mut scan),
        Err(PacketError::BadCrc { .. })
    ));
    // Wrong size.
    assert!(matches!(
        b.push(&ps[0][..100], 0, &mut scan),
        Err(PacketError::PacketTruncated { .. })
    ));
    let st = b.stats();
    assert_eq!(
        (
            st.id_mismatch,
            st.bad_crc,
            st.size_mismatch,
            st.lidar_packets
        ),
        (1, 1, 1, 0)
    );
    // An all-zero CRC footer is tolerated.
    let mut zero = ps[0].clone();
    let n = zero.len();
    zero[n - 8..].fill(0);
    assert!(b.push(&zero, 0, &mut scan).is_ok());
}

#[test]
fn destagger_matches_its_definition() {
    let img: Vec<u32> = (0..4 * 6).collect();
    let mut out = Vec::new();
    LidarScan::destagger(&img, 6, &[0, 1, -2, 7], &mut out);
    for r in 0..4 {
        let s = [0i64, 1, -2, 7][r];
        for c in 0..6 {
            let d = (c as i64 + s).rem_euclid(6) as usize;
            assert_eq!(out[r * 6 + d], img[r * 6 + c]);
        }
    }
}

fn arb_info() -> impl Strategy<Value = SensorInfo> {
    (
        0usize..6,
        prop_oneof![Just(16u32), Just(32u32)],
        0u32..128,
        0u32..128,
    )
        .prop_map(|(p, h, a, e)| {
            let (profile, htype) = PROFILES[p].clone();
            info(profile, htype, 128, h, (a, e))
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Arbitrary bytes, of arbitrary or of exactly the packet size, never panic the parser or
    /// the batcher.
    #[test]
    fn arbitrary_bytes_never_panic(info in arb_info(), bytes in proptest::collection::vec(any::<u8>(), 0..20_000), exact in any::<bool>()) {
        let mut b = ScanBatcher::new(&info).unwrap();
        let fmt = b.format().clone();
        let mut buf = bytes;
        if exact {
            buf.resize(fmt.packet_bytes, 0x5a);
        }
        if let Ok(p) = fmt.parse_unchecked_ids(&buf) {
            for c in p.columns() {
                let _ = (c.timestamp_ns(), c.measurement_id(), c.status(), c.pixel(0), c.pixel(10_000));
            }
            let _ = (p.frame_id(), p.init_id(), p.serial(), p.check_crc(), p.column(999));
        }
        let mut scan = b.new_scan();
        let _ = b.push(&buf, 0, &mut scan);
        // A packet of the right size with the right identity but random content.
        if exact && !fmt.is_legacy() {
            let mut forged = buf.clone();
            let mut ps = Vec::new();
            let truth = LidarScan::new(&fmt);
            encode_scan(&fmt, &info, &truth, &header(1), &mut ps).unwrap();
            forged[..32].copy_from_slice(&ps[0][..32]);
            let _ = b.push(&forged, 0, &mut scan);
        }
        while b.flush(&mut scan) {}
    }

    /// Encode → decode of single packets is the identity for every profile.
    #[test]
    fn packet_round_trip(info in arb_info(), seed in any::<u64>()) {
        let b = ScanBatcher::new(&info).unwrap();
        let fmt = b.format();
        let truth = random_scan(fmt, &info, seed);
        let mut ps = Vec::new();
        encode_scan(fmt, &info, &truth, &header(5), &mut ps).unwrap();
        for p in &ps {
            let pkt = fmt.parse(p).unwrap();
            prop_assert_eq!(pkt.frame_id(), 5);
            for c in pkt.columns() {
                let m = c.measurement_id() as usize;
                prop_assert_eq!(c.timestamp_ns(), truth.timestamps_ns[m]);
                for r in 0..truth.height {
                    prop_assert_eq!(c.pixel(r).unwrap(), truth.pixel(r, m).unwrap());
                }
            }
        }
    }
}
