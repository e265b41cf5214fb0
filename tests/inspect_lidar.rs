//! `planecal inspect lidar` on the shared captures, driven as a user would: every frame line
//! matches the vendor SDK's reference exactly (xyz sums to 1e-4 m); bad inputs fail cleanly.

// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use serde_json::Value;
use std::process::Command;

mod common;
use common::shared_data as data_dir;

fn inspect(pcap: &str, meta: &str) -> (bool, String, String) {
    let d = data_dir().join("ouster/pcaps");
    let out = Command::new(env!("CARGO_BIN_EXE_planecal"))
        .args(["inspect", "lidar"])
        .arg(d.join(pcap))
        .arg("--meta")
        .arg(d.join(meta))
        .env("PLANECAL_LOG", "error")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

const KEYS: [&str; 9] = [
    "frame_id",
    "complete",
    "valid_pixels",
    "valid_columns",
    "range_sum_mm",
    "range_u32le_sha256",
    "range_destaggered_u32le_sha256",
    "xyz_sum_m",
    "first_col_timestamp_ns",
];

#[test]
fn every_reference_capture_matches_the_sdk() {
    let refs = std::fs::read_dir(data_dir().join("ouster/reference")).unwrap();
    let mut n = 0;
    for e in refs {
        let r: Value =
            serde_json::from_str(&std::fs::read_to_string(e.unwrap().path()).unwrap()).unwrap();
        let (ok, stdout, stderr) =
            inspect(r["pcap"].as_str().unwrap(), r["metadata"].as_str().unwrap());
        assert!(ok, "{}: {stderr}", r["pcap"]);
        assert!(stderr.contains("frames"), "summary on stderr: {stderr}");
        let lines: Vec<Value> = stdout
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let frames = r["frames"].as_array().unwrap();
        assert_eq!(lines.len(), frames.len(), "{}", r["pcap"]);
        for (got, want) in lines.iter().zip(frames) {
            let obj = got.as_object().unwrap();
            let mut keys: Vec<&str> = obj.keys().map(String::as_str).collect();
            keys.sort_unstable();
            let mut expect = KEYS.to_vec();
            expect.sort_unstable();
            assert_eq!(keys, expect);
            for k in KEYS {
                if k == "xyz_sum_m" {
                    for (a, b) in got[k]
                        .as_array()
                        .unwrap()
                        .iter()
                        .zip(want[k].as_array().unwrap())
                    {
                        let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
                        assert!((a - b).abs() < 1e-4, "{} {k}: {a} vs {b}", r["pcap"]);
                    }
                } else {
                    assert_eq!(
                        got[k], want[k],
                        "{} frame {} {k}",
                        r["pcap"], want["frame_id"]
                    );
                }
            }
        }
        n += 1;
    }
    assert_eq!(n, 8);
}

#[test]
fn captures_without_lidar_give_zero_frames() {
    for (pcap, meta) in [
        ("imu_zm_no_lidar.pcap", "imu_zm_no_lidar_0.json"),
        ("empty_pcap.pcap", "empty_pcap.json"),
    ] {
        let (ok, stdout, stderr) = inspect(pcap, meta);
        assert!(ok, "{pcap}: {stderr}");
        assert!(stdout.is_empty(), "{pcap}: {stdout}");
    }
}

#[test]
fn a_velodyne_capture_is_rejected_with_a_reason() {
    let (ok, stdout, stderr) = inspect("VLI-16-one-packet.pcap", "OS-1-32-G_v2.1.1_1024x10.json");
    assert!(!ok);
    assert!(stdout.is_empty());
    let last = stderr.lines().last().unwrap();
    assert!(last.contains("not an Ouster capture"), "{stderr}");
}

#[test]
fn a_capture_with_the_wrong_metadata_is_rejected() {
    // Same-size packets would collide without the identity check: OS-0-32 dual (8448 B) against
    // the 128-beam low-rate metadata (also 8448 B).
    let (ok, _, stderr) = inspect("OS-0-32-U1_v2.2.0_1024x10.pcap", "crc_test.json");
    assert!(!ok, "{stderr}");
    assert!(stderr.contains("no lidar packet matched"), "{stderr}");
    assert!(stderr.contains("64 serial/init_id mismatch"), "{stderr}");
}
