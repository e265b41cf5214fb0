//! `planecal calibrate` on missing and damaged inputs: exit 1, the offending file named on
//! stderr, nothing written to the output directory.

// Test helpers outside `#[test]` functions are test code too (clippy.toml allows these in tests).
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::Command;

fn calibrate(recording: &Path, out: &Path) -> (i32, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_planecal"))
        .arg("calibrate")
        .arg(recording)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    (
        o.status.code().unwrap(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn assert_nothing_written(out: &Path) {
    assert!(!out.join("extrinsic.json").exists());
    if out.exists() {
        assert_eq!(
            std::fs::read_dir(out).unwrap().count(),
            0,
            "{}",
            out.display()
        );
    }
}

/// A recording with every file present: pcap and metadata as given, the example intrinsics, one
/// frame file.
fn recording(dir: &Path, pcap: &[u8], meta: &[u8], yaml: Option<&[u8]>) {
    std::fs::write(dir.join("lidar.pcap"), pcap).unwrap();
    std::fs::write(dir.join("lidar.json"), meta).unwrap();
    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/config/camera.example.yaml");
    match yaml {
        Some(y) => std::fs::write(dir.join("camera.yaml"), y).unwrap(),
        None => {
            std::fs::copy(example, dir.join("camera.yaml")).unwrap();
        }
    }
    std::fs::create_dir_all(dir.join("camera")).unwrap();
}

#[test]
fn each_missing_file_is_named() {
    let files = ["lidar.pcap", "lidar.json", "camera.yaml", "camera"];
    for missing in files {
        let tmp = tempfile::tempdir().unwrap();
        let rec = tmp.path().join("rec");
        std::fs::create_dir(&rec).unwrap();
        recording(&rec, b"x", b"{}", None);
        let p = rec.join(missing);
        if p.is_dir() {
            std::fs::remove_dir(&p).unwrap();
        } else {
            std::fs::remove_file(&p).unwrap();
        }
        let out = tmp.path().join("out");
        let (code, err) = calibrate(&rec, &out);
        assert_eq!(code, 1, "{missing}: {err}");
        assert!(
            err.contains(missing) && err.contains("missing"),
            "{missing}: {err}"
        );
        assert_nothing_written(&out);
    }
}

#[test]
fn missing_recording_directory_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("no-such-recording");
    let out = tmp.path().join("out");
    let (code, err) = calibrate(&rec, &out);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("no-such-recording"), "{err}");
    assert_nothing_written(&out);
}

#[test]
fn garbage_intrinsics_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path();
    recording(rec, b"x", b"{}", Some(b"image_width: [unclosed\n"));
    let out = tmp.path().join("out");
    let (code, err) = calibrate(rec, &out);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("camera.yaml"), "{err}");
    assert_nothing_written(&out);
}

#[test]
fn garbage_metadata_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path();
    recording(rec, b"x", b"this is not json", None);
    let out = tmp.path().join("out");
    let (code, err) = calibrate(rec, &out);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("lidar.json"), "{err}");
    assert_nothing_written(&out);
}
