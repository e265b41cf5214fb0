//! `planecal::record` end to end: real Ouster packets (the shared OS-1-128 capture) sent over UDP
//! loopback to the live receiver, frames from the synthetic camera source, recorded until the
//! stop flag; then the recording is read back with the pipeline's own readers — the pcap returns
//! every datagram byte for byte with its receive time, the scans assemble as from the original
//! capture, every frame decodes to exactly the pixels produced, the copied files are identical,
//! and camera and LiDAR times lie on one clock within the recording's wall-clock window.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod common;

use camera::source::FrameOptions;
use camera::synthetic::SyntheticSource as SyntheticCamera;
use ouster::capture::{CaptureReader, OwnedDatagram};
use ouster::scan::{DatagramKind, classify};
use ouster::source::SyntheticSource as SyntheticLidar;
use ouster::udp::{UdpConfig, UdpReceiver};
use ouster::{ScanBatcher, SensorInfo};
use planecal::record::{RecordError, RecordProgress, RecordingInputs, StopRule, record};
use std::net::{IpAddr, Ipv4Addr, SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

const LOCALHOST: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);
const PCAP: &str = "ouster/pcaps/OS-1-128_v2.3.0_1024x10_lb_n3.pcap";
const META: &str = "ouster/pcaps/OS-1-128_v2.3.0_1024x10.json";
/// Datagrams sent before waiting for the recorder to have them (keeps loopback loss-free on a
/// loaded machine whatever the granted socket buffer).
const BURST: usize = 8;
/// Reached only when something is broken.
const DEADLINE: Duration = Duration::from_secs(20);
const FRAME_W: u32 = 96;
const FRAME_H: u32 = 64;
const FRAMES: u64 = 12;

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// The files a configuration would name: the real metadata, intrinsics for the synthetic
/// camera's frame size (written into `dir`), the shipped A3 board.
fn inputs(dir: &Path) -> RecordingInputs {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let settings = planecal::sim::recording::Settings {
        size: [FRAME_W, FRAME_H],
        ..Default::default()
    };
    let model = planecal::sim::recording::camera_model(&settings).unwrap();
    let yaml = dir.join("intrinsics.yaml");
    std::fs::write(
        &yaml,
        planecal::sim::recording::camera_info_yaml(&model, "synthetic"),
    )
    .unwrap();
    RecordingInputs {
        lidar_metadata_json: std::fs::read_to_string(common::shared_data().join(META)).unwrap(),
        camera_intrinsics: yaml,
        board: root.join("config/boards/a3_9x6_40mm.toml"),
    }
}

/// Frame content that depends on the frame and every pixel position.
fn pattern(index: u64, x: u32, y: u32) -> u8 {
    ((u64::from(x) * 3 + u64::from(y) * 7 + index * 11) % 256) as u8
}

fn synthetic_camera(times: Vec<u64>) -> SyntheticCamera {
    SyntheticCamera::from_generator(
        FRAME_W,
        FRAME_H,
        times,
        FrameOptions::default(),
        Box::new(|index, _t, grey, _rgb| {
            for (i, g) in grey.iter_mut().enumerate() {
                *g = pattern(index, i as u32 % FRAME_W, i as u32 / FRAME_W);
            }
            true
        }),
    )
    .unwrap()
}

fn original_datagrams() -> Vec<OwnedDatagram> {
    let mut reader = CaptureReader::open(common::shared_data().join(PCAP)).unwrap();
    let mut out = Vec::new();
    while let Some(d) = reader.next().unwrap() {
        out.push(d.to_owned_datagram());
    }
    out
}

/// (frame id, complete, valid pixels) of every scan the capture assembles with the metadata.
fn scans(capture: &Path, meta: &Path) -> Vec<(u32, bool, usize)> {
    let info = SensorInfo::from_path(meta).unwrap();
    let mut batcher = ScanBatcher::new(&info).unwrap();
    let mut scan = batcher.new_scan();
    let mut reader = CaptureReader::open(capture).unwrap();
    let mut out = Vec::new();
    while let Some(d) = reader.next().unwrap() {
        if classify(&info, Some(batcher.format()), d.dst.port(), d.payload.len())
            != DatagramKind::Lidar
        {
            continue;
        }
        if batcher.push(d.payload, d.host_time_ns, &mut scan).unwrap() {
            out.push((scan.frame_id, scan.complete, scan.valid_pixels()));
        }
    }
    while batcher.flush(&mut scan) {
        out.push((scan.frame_id, scan.complete, scan.valid_pixels()));
    }
    out
}

/// Checks the frames of a recording against the pattern and returns their times.
fn check_frames(dir: &Path, times: &[u64]) {
    let listing = camera::replay::list_frames(&dir.join("camera")).unwrap();
    assert!(listing.skipped.is_empty(), "{:?}", listing.skipped);
    let got: Vec<u64> = listing.frames.iter().map(|f| f.t_ns).collect();
    assert_eq!(got, times);
    for (index, f) in listing.frames.iter().enumerate() {
        let img =
            camera::still::decode_still(f.format, &std::fs::read(&f.path).unwrap(), false).unwrap();
        assert_eq!([img.width, img.height], [FRAME_W, FRAME_H]);
        for (i, g) in img.grey.iter().enumerate() {
            assert_eq!(
                *g,
                pattern(index as u64, i as u32 % FRAME_W, i as u32 / FRAME_W),
                "frame {index} pixel {i}"
            );
        }
    }
}

fn check_copies(dir: &Path, i: &RecordingInputs) {
    assert_eq!(
        std::fs::read_to_string(dir.join("lidar.json")).unwrap(),
        i.lidar_metadata_json
    );
    assert_eq!(
        std::fs::read(dir.join("camera.yaml")).unwrap(),
        std::fs::read(&i.camera_intrinsics).unwrap()
    );
    assert_eq!(
        std::fs::read(dir.join("board.toml")).unwrap(),
        std::fs::read(&i.board).unwrap()
    );
    planecal::camera::load_intrinsics(&dir.join("camera.yaml")).unwrap();
    planecal::board::Board::from_file(&dir.join("board.toml")).unwrap();
}

#[test]
fn live_udp_and_camera_record_and_read_back_with_the_pipeline_readers() {
    let sent = original_datagrams();
    assert_eq!(sent.len(), 222);
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rec");

    let sender = UdpSocket::bind((LOCALHOST, 0)).unwrap();
    let rx = UdpReceiver::bind(UdpConfig {
        sensor_ip: Some(LOCALHOST),
        ..UdpConfig::new(SocketAddr::new(LOCALHOST, 0))
    })
    .unwrap();
    let to = rx.local_addr();

    let t_before = now_ns();
    let frame_times: Vec<u64> = (0..FRAMES).map(|k| t_before + k * 33_333_333).collect();
    let stop = StopRule::default();
    let progress = Arc::new(RecordProgress::default());
    let recorder = {
        let (out, stop, progress, times) = (
            out.clone(),
            stop.clone(),
            Arc::clone(&progress),
            frame_times.clone(),
        );
        let inputs = inputs(tmp.path());
        std::thread::spawn(move || {
            let mut camera = synthetic_camera(times);
            let mut lidar = rx;
            record(&out, &inputs, &mut camera, &mut lidar, &stop, &progress)
        })
    };
    let wait_for = |what: &str, done: &dyn Fn() -> bool| {
        let start = Instant::now();
        while !done() {
            assert!(!recorder.is_finished(), "recorder ended early");
            assert!(start.elapsed() < DEADLINE, "recorder never got {what}");
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    for (i, chunk) in sent.chunks(BURST).enumerate() {
        for d in chunk {
            sender.send_to(&d.payload, to).unwrap();
        }
        let want = (i * BURST + chunk.len()) as u64;
        wait_for("the datagrams", &|| {
            progress.datagrams.load(Ordering::Acquire) >= want
        });
    }
    wait_for("the frames", &|| {
        progress.frames.load(Ordering::Acquire) >= FRAMES
    });
    stop.flag.store(true, Ordering::Release);
    let report = recorder.join().unwrap().unwrap();
    let t_after = now_ns();

    assert!(report.stopped);
    assert_eq!(report.datagrams, sent.len() as u64);
    assert_eq!(report.datagrams_skipped, 0);
    assert_eq!(report.lidar_source_dropped, 0);
    assert_eq!(report.frames, FRAMES);

    // The pcap: every datagram, in order, byte for byte, with a receive time on the host clock.
    let mut reader = CaptureReader::open(out.join("lidar.pcap")).unwrap();
    let mut last = 0;
    let mut n = 0;
    while let Some(d) = reader.next().unwrap() {
        assert_eq!(d.payload, &sent[n].payload[..], "datagram {n}");
        assert_eq!(d.dst.port(), to.port());
        assert!(d.host_time_ns >= last, "receive times go forward");
        // Kernel receive time: after the test started (1 s slack for a coarse socket clock),
        // not after it ended.
        assert!(d.host_time_ns + 1_000_000_000 >= t_before && d.host_time_ns <= t_after);
        last = d.host_time_ns;
        n += 1;
    }
    assert_eq!(n, sent.len());
    let (lo, hi) = report.lidar_span_ns.unwrap();
    assert!(lo <= hi && hi == last);

    // The scans assemble exactly as from the original capture.
    let meta = common::shared_data().join(META);
    let original = scans(&common::shared_data().join(PCAP), &meta);
    assert_eq!(original.len(), 3);
    assert_eq!(
        scans(&out.join("lidar.pcap"), &out.join("lidar.json")),
        original
    );

    check_frames(&out, &frame_times);
    check_copies(&out, &inputs(tmp.path()));
    // One clock: the frames' times lie inside the recording's wall-clock window like the packets'.
    let (flo, fhi) = report.camera_span_ns.unwrap();
    assert!(flo >= t_before && fhi <= t_before + FRAMES * 33_333_333);
    // Nothing else in the directory (no temporary files left).
    let mut names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "board.toml",
            "camera",
            "camera.yaml",
            "lidar.json",
            "lidar.pcap"
        ]
    );
}

#[test]
fn sources_that_end_finish_the_recording_and_it_calibrates_as_a_recording() {
    // Replay-like sources end by themselves: the recording ends with both, flushed.
    let sent = original_datagrams();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rec");
    let t0 = sent[0].host_time_ns;
    let times: Vec<u64> = (0..4).map(|k| t0 + k * 100_000_000).collect();
    let mut camera = synthetic_camera(times.clone());
    let mut lidar = SyntheticLidar::new(sent.clone());
    let progress = RecordProgress::default();
    let report = record(
        &out,
        &inputs(tmp.path()),
        &mut camera,
        &mut lidar,
        &StopRule::default(),
        &progress,
    )
    .unwrap();
    assert!(!report.stopped);
    assert_eq!(report.datagrams, sent.len() as u64);
    assert_eq!(report.frames, 4);
    // The replayed times are kept exactly (ns pcap).
    let mut reader = CaptureReader::open(out.join("lidar.pcap")).unwrap();
    for (i, want) in sent.iter().enumerate() {
        let d = reader.next().unwrap().unwrap();
        assert_eq!(d.host_time_ns, want.host_time_ns, "datagram {i}");
        assert_eq!(d.payload, &want.payload[..]);
    }
    assert!(reader.next().unwrap().is_none());
    check_frames(&out, &times);
    check_copies(&out, &inputs(tmp.path()));
    // The one-process pipeline reads it as a recording (no board in these frames: it refuses
    // for lack of coverage, which is an answer, not an input error).
    let report = planecal::pipeline::calibrate(&out, &Default::default()).unwrap();
    assert_eq!(report.frames, 4);
    assert_eq!(report.scans, 3);
}

#[test]
fn an_existing_non_empty_directory_is_refused_and_left_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rec");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("notes.txt"), "keep me").unwrap();
    let mut camera = synthetic_camera(vec![1]);
    let mut lidar = SyntheticLidar::new(original_datagrams());
    let err = record(
        &out,
        &inputs(tmp.path()),
        &mut camera,
        &mut lidar,
        &StopRule::default(),
        &RecordProgress::default(),
    )
    .unwrap_err();
    assert!(matches!(err, RecordError::OutNotEmpty { .. }), "{err}");
    assert!(err.to_string().contains(&out.display().to_string()));
    let names: Vec<PathBuf> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(names, [out.join("notes.txt")]);
    assert_eq!(
        std::fs::read_to_string(out.join("notes.txt")).unwrap(),
        "keep me"
    );

    // The command refuses it the same way, before opening any device.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_planecal"))
        .args(["record", "--out"])
        .arg(&out)
        .arg("--config")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/planecal.toml"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("exists and is not empty"), "{stderr}");
    assert_eq!(
        std::fs::read_dir(&out).unwrap().count(),
        1,
        "the command created nothing"
    );
    // A new directory passes the command's check without being created by it (the check runs
    // before anything is read or opened; here it then stops at the shipped config's lidar.json,
    // which only an installed system has).
    let fresh = tmp.path().join("fresh");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_planecal"))
        .args(["record", "--duration", "1", "--out"])
        .arg(&fresh)
        .arg("--config")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/planecal.toml"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!stderr.contains("not empty"), "{stderr}");
    assert!(stderr.contains("lidar.json"), "{stderr}");
    assert!(!fresh.exists());

    // An empty existing directory is fine.
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let mut camera = synthetic_camera(vec![1]);
    let mut lidar = SyntheticLidar::new(Vec::new());
    record(
        &empty,
        &inputs(tmp.path()),
        &mut camera,
        &mut lidar,
        &StopRule::default(),
        &RecordProgress::default(),
    )
    .unwrap();
}

#[test]
fn the_duration_stops_a_live_recording_and_leaves_valid_files() {
    // A live receiver with no traffic never ends by itself: the duration must stop it, promptly,
    // and the capture must still be a valid (empty) pcap.
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rec");
    let mut lidar = UdpReceiver::bind(UdpConfig::new(SocketAddr::new(LOCALHOST, 0))).unwrap();
    let mut camera = synthetic_camera(vec![5, 6]);
    let stop = StopRule {
        duration: Some(Duration::from_millis(300)),
        ..StopRule::default()
    };
    let start = Instant::now();
    let report = record(
        &out,
        &inputs(tmp.path()),
        &mut camera,
        &mut lidar,
        &stop,
        &RecordProgress::default(),
    )
    .unwrap();
    let took = start.elapsed();
    assert!(report.stopped);
    assert!(took >= Duration::from_millis(300), "{took:?}");
    // One stop-check interval after the duration, plus scheduling on a loaded machine.
    assert!(took < Duration::from_secs(5), "{took:?}");
    assert_eq!(report.datagrams, 0);
    assert_eq!(report.frames, 2);
    let mut reader = CaptureReader::open(out.join("lidar.pcap")).unwrap();
    assert!(reader.next().unwrap().is_none());
    check_frames(&out, &[5, 6]);
}

#[test]
fn a_missing_camera_is_one_clear_error_and_nothing_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let i = inputs(tmp.path());
    let meta = tmp.path().join("lidar.json");
    std::fs::write(&meta, &i.lidar_metadata_json).unwrap();
    let config = tmp.path().join("planecal.toml");
    std::fs::write(
        &config,
        format!(
            "[camera]\ndevice = \"/dev/planecal-no-such-camera\"\nintrinsics = \"{}\"\n\
             [lidar]\nmetadata = \"{}\"\nbind_address = \"127.0.0.1\"\nudp_port = {}\n\
             [board]\nfile = \"{}\"\n",
            i.camera_intrinsics.display(),
            meta.display(),
            // The camera is opened first and fails, so the port is never bound; any valid one.
            UdpSocket::bind((LOCALHOST, 0))
                .unwrap()
                .local_addr()
                .unwrap()
                .port(),
            i.board.display()
        ),
    )
    .unwrap();
    let out = tmp.path().join("rec");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_planecal"))
        .args(["record", "--duration", "1", "--out"])
        .arg(&out)
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("opening the camera") && stderr.contains("/dev/planecal-no-such-camera"),
        "{stderr}"
    );
    assert!(
        !out.exists(),
        "nothing written when a sensor cannot be opened"
    );
}
