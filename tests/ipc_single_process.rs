//! Behaviour of `planecal::ipc` that needs no second process: lidar layout in real shared memory,
//! lossless back-pressure, mode and schema mismatches, the control stop event.

// Test code: failing loudly is the point (clippy.toml allows this only inside #[test] fns).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use planecal::ipc::{
    Delivery, Flow, Ipc, IpcConfig, IpcError, LidarScanHeader, Role, RunEnd, SliceHeader,
    WireMessage,
};
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

fn config(tag: &str, root: &tempfile::TempDir) -> IpcConfig {
    IpcConfig::new(&instance(tag)).with_root(root.path())
}

fn instance(tag: &str) -> String {
    format!("t{}{tag}", std::process::id())
}

/// Removes what an instance leaves in /dev/shm after its last node is gone (iceoryx2 keeps a
/// 16-byte global management segment per prefix; test instance names are unique per run).
/// Declare it first in a test, so it drops after every `Ipc`.
struct ShmCleanup(&'static [&'static str]);

impl Drop for ShmCleanup {
    fn drop(&mut self) {
        for tag in self.0 {
            let prefix = format!("planecal_{}_", instance(tag));
            for e in std::fs::read_dir("/dev/shm")
                .into_iter()
                .flatten()
                .flatten()
            {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StatusV1 {
    accepted: u32,
    text: String,
}
impl WireMessage for StatusV1 {
    const SCHEMA_VERSION: u32 = 1;
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StatusV2 {
    accepted: u64,
}
impl WireMessage for StatusV2 {
    const SCHEMA_VERSION: u32 = 2;
}

#[test]
fn lidar_scan_round_trips_through_shared_memory_in_place() {
    let _shm = ShmCleanup(&["lidar"]);
    let root = tempfile::tempdir().unwrap();
    let ipc = Ipc::open(&config("lidar", &root), Role::Lidar).unwrap();
    // The publisher starts with room for 1 KiB; each larger scan (a sensor mode change, here up to
    // an OS-1 128 × 1024 and 64 × 2048) makes it grow its segment.
    let mut publisher = ipc.lidar_publisher(1024).unwrap();
    let subscriber = ipc.lidar_subscriber().unwrap();
    for (height, width) in [(16u32, 513u32), (128, 1024), (64, 2048), (16, 513)] {
        let header = LidarScanHeader {
            host_receive_time_ns: 1_700_000_000_123_456_789,
            sensor_serial: 992_211_000_123,
            init_id: 5_431_292,
            frame_id: 77,
            height,
            width,
            valid_columns: width - 1,
            packets: width / 16,
            flags: 0,
            reserved: 0,
        };
        let len = header.payload_len().unwrap();
        publisher
            .publish_with(len, |h, bytes| {
                *h = header;
                let v = h.view_mut(bytes)?;
                for (c, t) in v.column_timestamps_ns.iter_mut().enumerate() {
                    *t = 10_000_000 + c as u64 * 48_828;
                }
                for (p, t) in v.packet_host_time_ns.iter_mut().enumerate() {
                    *t = 1_700_000_000_000_000_000 + p as u64 * 781_250;
                }
                for (i, (r, f)) in v
                    .range_mm
                    .iter_mut()
                    .zip(v.reflectivity.iter_mut())
                    .enumerate()
                {
                    *r = (i as u32 * 7) % 120_000;
                    *f = (i % 251) as u8;
                }
                for (c, s) in v.column_status.iter_mut().enumerate() {
                    *s = u32::from(c as u32 != width - 1);
                }
                Ok::<(), IpcError>(())
            })
            .unwrap();
        let sample = subscriber.receive().unwrap().unwrap();
        assert_eq!(*sample.header(), header);
        let v = sample.scan().unwrap();
        let pixels = (height * width) as usize;
        assert_eq!(v.range_mm.len(), pixels);
        assert_eq!(v.reflectivity.len(), pixels);
        assert_eq!(v.column_timestamps_ns.len(), width as usize);
        assert_eq!(v.packet_host_time_ns.len(), (width / 16) as usize);
        for (c, t) in v.column_timestamps_ns.iter().enumerate() {
            assert_eq!(*t, 10_000_000 + c as u64 * 48_828);
        }
        for (p, t) in v.packet_host_time_ns.iter().enumerate() {
            assert_eq!(*t, 1_700_000_000_000_000_000 + p as u64 * 781_250);
        }
        for i in [0, 1, pixels / 2, pixels - 1] {
            assert_eq!(v.range_mm[i], (i as u32 * 7) % 120_000);
            assert_eq!(v.reflectivity[i], (i % 251) as u8);
        }
        assert_eq!(
            v.column_status.iter().sum::<u32>(),
            width - 1,
            "status of the last column"
        );
        drop(sample);
    }
}

#[test]
fn lossless_publisher_reports_a_stuck_subscriber_instead_of_dropping() {
    let _shm = ShmCleanup(&["stuck"]);
    let root = tempfile::tempdir().unwrap();
    let cfg = config("stuck", &root)
        .with_delivery(Delivery::Lossless)
        .with_lossless_timeout(Duration::from_millis(150));
    let ipc = Ipc::open(&cfg, Role::Camera).unwrap();
    let mut publisher = ipc.camera_publisher(16).unwrap();
    let subscriber = ipc.camera_subscriber().unwrap();
    let send = |p: &mut planecal::ipc::CameraPublisher, seq: u64| {
        p.publish_with(16, |h, bytes| {
            h.sequence = seq;
            h.width = 4;
            h.height = 4;
            h.grey_stride = 4;
            bytes.fill(seq as u8);
            Ok::<(), IpcError>(())
        })
    };
    // The lossless queue is 4 deep: four sends fit, the fifth waits and then fails.
    for seq in 0..4 {
        send(&mut publisher, seq).unwrap();
    }
    let t = Instant::now();
    let r = send(&mut publisher, 4);
    assert!(
        matches!(r, Err(IpcError::DeliveryTimeout { .. })),
        "expected a delivery timeout, got {r:?}"
    );
    assert!(t.elapsed() >= Duration::from_millis(150));
    // Nothing that was accepted was dropped, in order.
    let mut got = Vec::new();
    while let Some(s) = subscriber.receive().unwrap() {
        got.push(s.header().sequence);
    }
    assert_eq!(got, vec![0, 1, 2, 3]);
    // With room again, sending works.
    send(&mut publisher, 5).unwrap();
    assert_eq!(subscriber.receive().unwrap().unwrap().header().sequence, 5);
}

#[test]
fn processes_of_one_instance_must_agree_on_the_delivery_mode() {
    let _shm = ShmCleanup(&["mode"]);
    let root = tempfile::tempdir().unwrap();
    let live = Ipc::open(&config("mode", &root), Role::Camera).unwrap();
    let _publisher = live.camera_publisher(16).unwrap();
    let lossless = Ipc::open(
        &config("mode", &root).with_delivery(Delivery::Lossless),
        Role::Detector,
    )
    .unwrap();
    let r = lossless.camera_subscriber();
    assert!(matches!(r, Err(IpcError::ServiceOpen { .. })), "{r:?}");
}

#[test]
fn message_of_another_schema_version_is_rejected_not_misread() {
    let _shm = ShmCleanup(&["schema"]);
    let root = tempfile::tempdir().unwrap();
    let ipc = Ipc::open(&config("schema", &root), Role::Solver).unwrap();
    let mut publisher = ipc.status_publisher::<StatusV1>().unwrap();
    let reader_v1 = ipc.status_subscriber::<StatusV1>().unwrap();
    let reader_v2 = ipc.status_subscriber::<StatusV2>().unwrap();
    let value = StatusV1 {
        accepted: 3,
        text: "show the board tilted up".into(),
    };
    publisher.publish(&value).unwrap();
    publisher.publish(&value).unwrap();
    let got = reader_v1.receive().unwrap().unwrap();
    assert_eq!(got.value, value);
    assert_eq!(got.sequence, 0);
    assert_eq!(reader_v1.receive().unwrap().unwrap().sequence, 1);
    let r = reader_v2.receive();
    assert!(matches!(r, Err(IpcError::Codec { .. })), "{r:?}");
}

#[test]
fn control_stop_event_ends_every_waiter_of_the_instance() {
    let _shm = ShmCleanup(&["ctl", "ctl2"]);
    let root = tempfile::tempdir().unwrap();
    let cfg = config("ctl", &root);
    let other_root = tempfile::tempdir().unwrap();
    let handle = std::thread::spawn({
        let cfg = cfg.clone();
        move || {
            let ipc = Ipc::open(&cfg, Role::Detector).unwrap();
            let sub = ipc.camera_subscriber().unwrap();
            let waiter = ipc.waiter().unwrap();
            let start = Instant::now();
            let end = waiter
                .run(&[&sub], Some(Duration::from_millis(50)), |_| {
                    if start.elapsed() > Duration::from_secs(20) {
                        Flow::Stop
                    } else {
                        Flow::Continue
                    }
                })
                .unwrap();
            (end, ipc.stop_flag().is_set())
        }
    });
    let supervisor = Ipc::open(&cfg, Role::Supervisor).unwrap();
    // A driver that blocks in its own reads and checks `keep_running` between them.
    let driver = Ipc::open(&cfg, Role::Lidar).unwrap();
    assert!(driver.keep_running());
    // A stop sent on another instance must not reach this one.
    let stranger = Ipc::open(&config("ctl2", &other_root), Role::Supervisor).unwrap();
    let stop_elsewhere = stranger.stop_sender().unwrap();
    let stop = supervisor.stop_sender().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    stop_elsewhere.send().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    assert!(
        !handle.is_finished(),
        "stop of another instance reached this one"
    );
    stop.send().unwrap();
    let (end, flag) = handle.join().unwrap();
    assert_eq!(end, RunEnd::StopRequested);
    assert!(flag);
    assert!(!driver.keep_running());
    assert!(driver.stop_flag().is_set());
}

#[test]
fn waiter_reports_which_of_several_sources_woke_it() {
    let _shm = ShmCleanup(&["multi"]);
    let root = tempfile::tempdir().unwrap();
    let cfg = config("multi", &root);
    let ipc = Ipc::open(&cfg, Role::Detector).unwrap();
    let camera = ipc.camera_subscriber().unwrap();
    let lidar = ipc.lidar_subscriber().unwrap();
    let waiter = ipc.waiter().unwrap();
    let sender = std::thread::spawn({
        let cfg = cfg.clone();
        move || {
            let ipc = Ipc::open(&cfg, Role::Camera).unwrap();
            let mut cam = ipc.camera_publisher(16).unwrap();
            let mut lid = ipc.lidar_publisher(64).unwrap();
            let scan = LidarScanHeader {
                height: 1,
                width: 2,
                frame_id: 42,
                ..Default::default()
            };
            // Scan first, then frame, with pauses so each is a separate wake-up.
            std::thread::sleep(Duration::from_millis(100));
            lid.publish_with(scan.payload_len().unwrap(), |h, b| {
                *h = scan;
                b.fill(0);
                Ok::<(), IpcError>(())
            })
            .unwrap();
            std::thread::sleep(Duration::from_millis(100));
            cam.publish_with(16, |h, b| {
                h.sequence = 7;
                h.width = 4;
                h.height = 4;
                h.grey_stride = 4;
                b.fill(0);
                Ok::<(), IpcError>(())
            })
            .unwrap();
            // Stay alive until the frame is read (the segments belong to this publisher).
            std::thread::sleep(Duration::from_millis(300));
        }
    });
    let mut events = Vec::new();
    let start = Instant::now();
    waiter
        .run(&[&camera, &lidar], None, |woken| {
            match woken {
                planecal::ipc::Woken::Ready(0) => {
                    while let Some(f) = camera.receive().unwrap() {
                        events.push(format!("camera {}", f.header().sequence));
                    }
                }
                planecal::ipc::Woken::Ready(1) => {
                    while let Some(s) = lidar.receive().unwrap() {
                        events.push(format!("lidar {}", s.header().frame_id));
                    }
                }
                other => panic!("unexpected {other:?}"),
            }
            if events.len() == 2 || start.elapsed() > Duration::from_secs(20) {
                Flow::Stop
            } else {
                Flow::Continue
            }
        })
        .unwrap();
    sender.join().unwrap();
    assert_eq!(events, vec!["lidar 42".to_string(), "camera 7".to_string()]);
}
