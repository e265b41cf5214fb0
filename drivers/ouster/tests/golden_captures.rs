//! Every shared Ouster capture decodes exactly as the vendor SDK (ouster-sdk 1.0.1) decoded it:
//! `../shared/data/ouster/reference/<stem>.reference.json`.

// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use ouster::capture::CaptureReader;
use ouster::meta::SensorInfo;
use ouster::scan::{Channels, DatagramKind, LidarScan, ScanBatcher, classify};
use ouster::xyz::XyzLut;
use serde_json::Value;
use sha2::{Digest, Sha256};

mod common;
use common::shared_data as data_dir;

fn sha_u32(v: &[u32]) -> String {
    let mut h = Sha256::new();
    for x in v {
        h.update(x.to_le_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Decodes a capture into scans (all of them, cloned).
fn decode(pcap: &str, meta: &str) -> (SensorInfo, Vec<LidarScan>) {
    decode_with(pcap, meta, Channels::ALL)
}

/// Decodes a capture into scans keeping `keep`'s channels.
fn decode_with(pcap: &str, meta: &str, keep: Channels) -> (SensorInfo, Vec<LidarScan>) {
    let dir = data_dir().join("ouster/pcaps");
    let info = SensorInfo::from_path(&dir.join(meta)).unwrap();
    let mut batcher = ScanBatcher::with_channels(&info, keep).unwrap();
    let mut scan = batcher.new_scan();
    let mut out = Vec::new();
    let mut reader = CaptureReader::open(dir.join(pcap)).unwrap();
    while let Some(d) = reader.next().unwrap() {
        if classify(&info, Some(batcher.format()), d.dst.port(), d.payload.len())
            != DatagramKind::Lidar
        {
            continue;
        }
        if let Ok(true) = batcher.push(d.payload, d.host_time_ns, &mut scan) {
            out.push(scan.clone());
        }
    }
    while batcher.flush(&mut scan) {
        out.push(scan.clone());
    }
    (info, out)
}

/// Decoding with fewer channels gives exactly the kept channels of the full decode (itself checked
/// against the SDK) and empty planes for the others: for the detector's set (the lean block
/// kernel) and for a mix (the per-pixel path).
fn check_channel_subsets(pcap: &str, meta: &str, full: &[LidarScan]) {
    let mixed = Channels {
        signal: true,
        near_ir: false,
        flags: true,
        second_return: true,
    };
    for keep in [Channels::RANGE_REFLECTIVITY, mixed] {
        let (_, scans) = decode_with(pcap, meta, keep);
        assert_eq!(scans.len(), full.len(), "{pcap} {keep:?} scan count");
        for (s, f) in scans.iter().zip(full) {
            let pick = |on: bool, v: &Vec<u16>| if on { v.clone() } else { Vec::new() };
            let pick8 = |on: bool, v: &Vec<u8>| if on { v.clone() } else { Vec::new() };
            let pick32 = |on: bool, v: &Vec<u32>| if on { v.clone() } else { Vec::new() };
            assert_eq!(s.range, f.range, "{pcap} {keep:?} range");
            assert_eq!(
                s.reflectivity, f.reflectivity,
                "{pcap} {keep:?} reflectivity"
            );
            assert_eq!(
                s.signal,
                pick(keep.signal, &f.signal),
                "{pcap} {keep:?} signal"
            );
            assert_eq!(
                s.near_ir,
                pick(keep.near_ir, &f.near_ir),
                "{pcap} {keep:?} nir"
            );
            assert_eq!(
                s.flags,
                pick8(keep.flags, &f.flags),
                "{pcap} {keep:?} flags"
            );
            assert_eq!(s.range2, pick32(keep.second_return, &f.range2));
            assert_eq!(s.reflectivity2, pick8(keep.second_return, &f.reflectivity2));
            assert_eq!(
                s.signal2,
                pick(keep.second_return && keep.signal, &f.signal2)
            );
            assert_eq!(s.flags2, pick8(keep.second_return && keep.flags, &f.flags2));
            assert_eq!(
                (&s.timestamps_ns, &s.measurement_ids, &s.status),
                (&f.timestamps_ns, &f.measurement_ids, &f.status)
            );
            assert_eq!(
                (s.frame_id, s.complete, s.packets),
                (f.frame_id, f.complete, f.packets)
            );
        }
    }
}

fn check(stem: &str) {
    let refp = data_dir().join(format!("ouster/reference/{stem}.reference.json"));
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&refp).unwrap()).unwrap();
    let (info, scans) = decode(r["pcap"].as_str().unwrap(), r["metadata"].as_str().unwrap());
    check_channel_subsets(
        r["pcap"].as_str().unwrap(),
        r["metadata"].as_str().unwrap(),
        &scans,
    );

    // Metadata against the reference.
    assert_eq!(info.serial, r["serial"].as_u64().unwrap(), "{stem} serial");
    assert_eq!(
        u64::from(info.init_id),
        r["init_id"].as_u64().unwrap(),
        "{stem} init_id"
    );
    assert_eq!(info.lidar_mode, r["lidar_mode"].as_str().unwrap());
    assert_eq!(
        info.udp_profile.name(),
        r["udp_profile_lidar"].as_str().unwrap()
    );
    assert_eq!(info.header_type.name(), r["header_type"].as_str().unwrap());
    assert_eq!(
        u64::from(info.columns_per_frame),
        r["columns_per_frame"].as_u64().unwrap()
    );
    assert_eq!(
        u64::from(info.pixels_per_column),
        r["pixels_per_column"].as_u64().unwrap()
    );
    let win = r["column_window"].as_array().unwrap();
    assert_eq!(
        (
            u64::from(info.column_window.0),
            u64::from(info.column_window.1)
        ),
        (win[0].as_u64().unwrap(), win[1].as_u64().unwrap())
    );
    let shifts: Vec<i64> = r["pixel_shift_by_row"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    assert_eq!(
        info.pixel_shift_by_row
            .iter()
            .map(|s| i64::from(*s))
            .collect::<Vec<_>>(),
        shifts
    );
    for (name, m) in [
        ("beam_to_lidar_transform", &info.beam_to_lidar_transform),
        ("lidar_to_sensor_transform", &info.lidar_to_sensor_transform),
    ] {
        for (i, row) in r[name].as_array().unwrap().iter().enumerate() {
            for (j, v) in row.as_array().unwrap().iter().enumerate() {
                assert_eq!(m[i][j], v.as_f64().unwrap(), "{stem} {name}[{i}][{j}]");
            }
        }
    }
    assert_eq!(
        info.lidar_origin_to_beam_origin_mm,
        r["lidar_origin_to_beam_origin_mm"].as_f64().unwrap()
    );

    let lut = XyzLut::new(&info);
    let frames = r["frames"].as_array().unwrap();
    let ids: Vec<u32> = scans.iter().map(|s| s.frame_id).collect();
    let ref_ids: Vec<u32> = frames
        .iter()
        .map(|f| f["frame_id"].as_u64().unwrap() as u32)
        .collect();
    assert_eq!(ids, ref_ids, "{stem}: frame ids");
    let mut xyz = [Vec::new(), Vec::new(), Vec::new()];
    let mut destag = Vec::new();
    for (s, f) in scans.iter().zip(frames) {
        let fid = s.frame_id;
        assert_eq!(
            s.complete,
            f["complete"].as_bool().unwrap(),
            "{stem} {fid} complete"
        );
        assert_eq!(
            s.valid_pixels() as u64,
            f["valid_pixels"].as_u64().unwrap(),
            "{stem} {fid} valid_pixels"
        );
        assert_eq!(
            s.valid_columns() as u64,
            f["valid_columns"].as_u64().unwrap(),
            "{stem} {fid} valid_columns"
        );
        let sum: u64 = s.range.iter().map(|x| u64::from(*x)).sum();
        assert_eq!(
            sum,
            f["range_sum_mm"].as_u64().unwrap(),
            "{stem} {fid} range sum"
        );
        assert_eq!(
            sha_u32(&s.range),
            f["range_u32le_sha256"].as_str().unwrap(),
            "{stem} {fid} staggered sha"
        );
        LidarScan::destagger(&s.range, s.width, &info.pixel_shift_by_row, &mut destag);
        assert_eq!(
            sha_u32(&destag),
            f["range_destaggered_u32le_sha256"].as_str().unwrap(),
            "{stem} {fid} destaggered sha"
        );
        assert_eq!(
            s.first_valid_column_timestamp_ns(),
            f["first_col_timestamp_ns"].as_u64(),
            "{stem} {fid} first column timestamp"
        );
        let sums: [(&str, u64); 5] = [
            (
                "reflectivity_sum",
                s.reflectivity.iter().map(|x| u64::from(*x)).sum(),
            ),
            ("signal_sum", s.signal.iter().map(|x| u64::from(*x)).sum()),
            ("near_ir_sum", s.near_ir.iter().map(|x| u64::from(*x)).sum()),
            ("range2_sum", s.range2.iter().map(|x| u64::from(*x)).sum()),
            ("flags_sum", s.flags.iter().map(|x| u64::from(*x)).sum()),
        ];
        for (k, v) in sums {
            if let Some(want) = f.get(k).and_then(Value::as_u64) {
                assert_eq!(v, want, "{stem} {fid} {k}");
            }
        }
        // xyz: sum (f64 path) and samples (both paths) to 1e-4 m.
        let xs = lut.sum_f64(&s.range);
        for (k, want) in f["xyz_sum_m"].as_array().unwrap().iter().enumerate() {
            let want = want.as_f64().unwrap();
            assert!(
                (xs[k] - want).abs() < 1e-4,
                "{stem} {fid} xyz_sum[{k}] {} vs {want}",
                xs[k]
            );
        }
        lut.cartesian_f32(&s.range, &mut xyz);
        let samples = f["samples"].as_array().unwrap();
        assert_eq!(samples.len(), 400);
        for smp in samples {
            let (row, col, idx) = (
                smp["row"].as_u64().unwrap() as usize,
                smp["col"].as_u64().unwrap() as usize,
                smp["idx"].as_u64().unwrap() as usize,
            );
            assert_eq!(idx, row * s.width + col);
            let p = s.pixel(row, col).unwrap();
            assert_eq!(
                u64::from(p.range_mm),
                smp["range_mm"].as_u64().unwrap(),
                "{stem} {fid} ({row},{col}) range"
            );
            for (k, v) in [
                ("reflectivity", u64::from(p.reflectivity)),
                ("signal", u64::from(p.signal)),
                ("near_ir", u64::from(p.near_ir)),
                ("range2", u64::from(p.range2_mm)),
                ("flags", u64::from(p.flags)),
            ] {
                if let Some(want) = smp.get(k).and_then(Value::as_u64) {
                    assert_eq!(v, want, "{stem} {fid} ({row},{col}) {k}");
                }
            }
            let p64 = lut.point_f64(idx, p.range_mm);
            for (k, want) in smp["xyz_m"].as_array().unwrap().iter().enumerate() {
                let want = want.as_f64().unwrap();
                assert!(
                    (p64[k] - want).abs() < 1e-9,
                    "{stem} {fid} ({row},{col}) xyz64[{k}] {} vs {want}",
                    p64[k]
                );
                let got32 = f64::from(xyz[k][idx]);
                assert!(
                    (got32 - want).abs() < 1e-4,
                    "{stem} {fid} ({row},{col}) xyz32[{k}] {got32} vs {want}"
                );
            }
        }
    }
}

#[test]
fn golden_legacy_os1_32() {
    check("OS-1-32-G_v2.1.1_1024x10");
}

#[test]
fn golden_rng19_single_os2_128() {
    check("OS-2-128-U1_v2.3.0_1024x10");
}

#[test]
fn golden_rng19_dual_os0_32() {
    check("OS-0-32-U1_v2.2.0_1024x10");
}

#[test]
fn golden_rng15_low_rate_os1_128() {
    check("OS-1-128_v2.3.0_1024x10_lb_n3");
}

#[test]
fn golden_fusa_dual_partial_frame() {
    check("OS-1-128_767798045_1024x10_20230712_120049");
}

#[test]
fn golden_crc_checked_capture() {
    check("crc_test");
}

#[test]
fn golden_shot_limiting() {
    check("shot_limiting_test");
    // The capture's one packet reports thermal shutdown imminent (status 1, 5 s countdown) and
    // shot limiting active (status 1), alert flags 0x98.
    let (_, scans) = decode("shot_limiting_test.pcap", "shot_limiting_test.json");
    let s = &scans[0];
    assert_eq!((s.thermal_shutdown, s.countdown_thermal_shutdown), (1, 5));
    assert_eq!((s.shot_limiting, s.countdown_shot_limiting), (1, 0));
    assert!(s.alert_flags.contains(&0x98));
}

#[test]
fn golden_windowed_frame() {
    check("windowed_frame1");
}

/// IMU and zone-monitor packets (profile RNG19_RFL8_SIG16_NIR16_ZONE16, which this crate cannot
/// decode) are all recognised as such: nothing is lidar, nothing unexplained.
#[test]
fn imu_and_zone_only_capture_has_no_lidar_packets() {
    let dir = data_dir().join("ouster/pcaps");
    let info = SensorInfo::from_path(&dir.join("imu_zm_no_lidar_0.json")).unwrap();
    assert!(
        ScanBatcher::new(&info).is_err(),
        "ZONE16 profile is not decodable"
    );
    let mut reader = CaptureReader::open(dir.join("imu_zm_no_lidar.pcap")).unwrap();
    let (mut imu, mut zm, mut n) = (0, 0, 0);
    while let Some(d) = reader.next().unwrap() {
        n += 1;
        match classify(&info, None, d.dst.port(), d.payload.len()) {
            DatagramKind::Imu => imu += 1,
            DatagramKind::ZoneMonitor => zm += 1,
            k => panic!(
                "unexpected {k:?} datagram of {} bytes on port {}",
                d.payload.len(),
                d.dst.port()
            ),
        }
    }
    assert_eq!((n, imu, zm), (9, 8, 1));
}
