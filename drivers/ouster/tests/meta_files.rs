//! Every shared metadata file (firmware 1.12–3.x, both layouts) parses into a consistent
//! `SensorInfo`, and each malformed one either fails naming its field or takes the documented
//! fallback.

// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use ouster::meta::{HeaderType, MetaError, SensorInfo, UdpProfile};
use ouster::packet::{CrcPolicy, PacketFormat};

mod common;
use common::shared_data as data_dir;

fn parse(rel: &str) -> Result<SensorInfo, MetaError> {
    SensorInfo::from_path(&data_dir().join("ouster").join(rel))
}

#[test]
fn every_good_metadata_file_parses_consistently() {
    let mut n = 0;
    for dir in ["metadata", "pcaps"] {
        for e in std::fs::read_dir(data_dir().join("ouster").join(dir)).unwrap() {
            let path = e.unwrap().path();
            if path.extension().is_none_or(|x| x != "json") {
                continue;
            }
            let info =
                SensorInfo::from_path(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let h = info.pixels_per_column as usize;
            assert_eq!(info.beam_altitude_angles_deg.len(), h, "{}", path.display());
            assert_eq!(info.beam_azimuth_angles_deg.len(), h);
            assert_eq!(info.pixel_shift_by_row.len(), h);
            assert!(
                info.columns_per_frame
                    .is_multiple_of(info.columns_per_packet)
            );
            assert!(info.in_window(info.column_window.0) && info.in_window(info.column_window.1));
            let reduced = path.ends_with("ouster-studio-reduced-config-v1.json");
            assert_eq!(info.serial == 0, reduced, "{}", path.display());
            // Rotation parts of the transforms are orthonormal.
            for m in [
                &info.lidar_to_sensor_transform,
                &info.imu_to_sensor_transform,
            ] {
                for i in 0..3 {
                    for j in 0..3 {
                        let dot: f64 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
                        let want = if i == j { 1.0 } else { 0.0 };
                        assert!(
                            (dot - want).abs() < 1e-3,
                            "{}: row {i}·{j} = {dot}",
                            path.display()
                        );
                    }
                }
            }
            n += 1;
        }
    }
    assert_eq!(
        n,
        26 + 10,
        "25 sensor metadata + 1 Ouster Studio config, 10 capture metadata files"
    );
}

#[test]
fn flat_and_nested_files_of_one_sensor_agree() {
    for (flat, nested) in [
        (
            "metadata/2_5_0_os-992146000760-128_legacy.json",
            "metadata/2_5_0_os-992146000760-128.json",
        ),
        (
            "metadata/3_0_1_os-122246000293-128_legacy.json",
            "metadata/3_0_1_os-122246000293-128.json",
        ),
        (
            "metadata/2_2_os-992119000444-128_legacy.json",
            "metadata/2_2_os-992119000444-128.json",
        ),
    ] {
        let a = parse(flat).unwrap();
        let b = parse(nested).unwrap();
        assert_eq!(a.serial, b.serial);
        assert_eq!(a.init_id, b.init_id);
        assert_eq!(a.udp_profile, b.udp_profile);
        assert_eq!(a.column_window, b.column_window);
        assert_eq!(a.pixel_shift_by_row, b.pixel_shift_by_row);
        assert_eq!(a.beam_altitude_angles_deg, b.beam_altitude_angles_deg);
        assert_eq!(a.beam_to_lidar_transform, b.beam_to_lidar_transform);
        assert_eq!(a.lidar_to_sensor_transform, b.lidar_to_sensor_transform);
    }
}

#[test]
fn old_firmware_gets_the_sdk_defaults() {
    // Firmware 1.12 has no data_format, no init id, no beam_to_lidar_transform.
    let i = parse("metadata/1_12_os1-991913000010-64.json").unwrap();
    assert_eq!(i.pixels_per_column, 64);
    assert_eq!(i.columns_per_packet, 16);
    assert_eq!(i.udp_profile, UdpProfile::Legacy);
    assert_eq!(i.init_id, 0);
    assert_eq!(&i.pixel_shift_by_row[..4], &[18, 12, 6, 0][..]);
    assert_eq!(i.column_window, (0, i.columns_per_frame - 1));
    assert_eq!(
        i.beam_to_lidar_transform[0][3],
        i.lidar_origin_to_beam_origin_mm
    );
}

#[test]
fn header_type_and_crc_policy_follow_profile_and_firmware() {
    let fusa = parse("pcaps/OS-1-128_767798045_1024x10_20230712_120049.json").unwrap();
    assert_eq!(fusa.header_type, HeaderType::Fusa);
    assert_eq!(PacketFormat::new(&fusa).unwrap().crc, CrcPolicy::Skip);
    // fw 3.2 dev build: version from image_rev; CRC checked.
    let crc = parse("pcaps/crc_test.json").unwrap();
    assert_eq!(
        crc.firmware_version.map(|v| (v.major, v.minor)),
        Some((3, 2))
    );
    assert_eq!(PacketFormat::new(&crc).unwrap().crc, CrcPolicy::Verify);
    // fw 2.3 writes placeholder footers: not checked.
    let old = parse("pcaps/OS-2-128-U1_v2.3.0_1024x10.json").unwrap();
    assert_eq!(PacketFormat::new(&old).unwrap().crc, CrcPolicy::Skip);
    let legacy = parse("pcaps/OS-1-32-G_v2.1.1_1024x10.json").unwrap();
    assert_eq!(PacketFormat::new(&legacy).unwrap().crc, CrcPolicy::Skip);
}

fn err_field(rel: &str) -> String {
    match parse(rel) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("{rel} should fail"),
    }
}

#[test]
fn malformed_files_fail_naming_the_field_or_take_the_fallback() {
    // All-zero beam angles: the SDK only warns; xyz would be meaningless, so refused.
    let e = err_field("metadata/malformed/complete_but_all_zeros_legacy.json");
    assert!(
        e.contains("beam_altitude_angles") && e.contains("all zero"),
        "{e}"
    );
    // Nested sections mixed with flat fields: refused (as the SDK does).
    let e = err_field("metadata/malformed/garbled_legacy_and_nonlegacy.json");
    assert!(e.contains("mixes the nested layout"), "{e}");
    // 63 altitude angles for 64 beams.
    let e = err_field("metadata/malformed/incorrect_nbeam_angles_legacy_113.json");
    assert!(
        e.contains("beam_altitude_angles") && e.contains("64 angles") && e.contains("63"),
        "{e}"
    );
    // No sensor_info: no serial, no init id: refused.
    let e = err_field("metadata/malformed/incomplete_no_sensor_info_nonlegacy.json");
    assert!(e.contains("sensor_info"), "{e}");

    // Fallbacks (the SDK's): columns_per_frame from lidar_mode, pixels_per_column from prod_line.
    let i = parse("metadata/malformed/incomplete_data_format_legacy.json").unwrap();
    assert_eq!(i.columns_per_frame, 1024);
    assert_eq!(i.udp_profile, UdpProfile::Rng19Rfl8Sig16Nir16);
    let i = parse("metadata/malformed/incomplete_data_format_nonlegacy.json").unwrap();
    assert_eq!(i.pixels_per_column, 128);
    // calibration_status is not needed here: accepted with or without it.
    let i = parse("metadata/malformed/incomplete_no_calref_nonlegacy.json").unwrap();
    assert_eq!((i.serial, i.init_id), (992_119_000_444, 7_109_745));
    let i = parse("metadata/malformed/legacy_with_calibration_status.json").unwrap();
    assert_eq!(i.udp_profile, UdpProfile::Rng15Rfl8Nir8);
}

#[test]
fn broken_values_name_their_field() {
    let base =
        std::fs::read_to_string(data_dir().join("ouster/pcaps/OS-1-32-G_v2.1.1_1024x10.json"))
            .unwrap();
    let cases = [
        (
            "\"lidar_mode\": \"1024x10\"",
            "\"lidar_mode\": \"fast\"",
            "lidar_mode",
        ),
        (
            "\"prod_sn\": \"992101000280\"",
            "\"prod_sn\": \"abc\"",
            "prod_sn",
        ),
        (
            "\"columns_per_packet\": 16",
            "\"columns_per_packet\": 0",
            "columns_per_packet",
        ),
        (
            "\"column_window\": [0, 1023]",
            "\"column_window\": [0, 1024]",
            "column_window",
        ),
        (
            "\"pixels_per_column\": 32",
            "\"pixels_per_column\": 33",
            "beam_altitude_angles",
        ),
        (
            "\"beam_altitude_angles\"",
            "\"beam_altitude_angles_x\"",
            "beam_altitude_angles",
        ),
    ];
    for (from, to, field) in cases {
        assert!(base.contains(from), "{from}");
        let text = base.replace(from, to);
        let e = SensorInfo::from_json_str(&text).unwrap_err().to_string();
        assert!(e.contains(field), "{to}: {e}");
    }
    assert!(matches!(
        SensorInfo::from_json_str("{\"a\": "),
        Err(MetaError::Json(_))
    ));
    assert!(SensorInfo::from_json_str("[1, 2]").is_err());
}
