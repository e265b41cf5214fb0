//! The observation log: round trips, torn-tail recovery at every byte of the last record, bit-flip
//! detection, arbitrary bytes, and a writer SIGKILLed mid-append that must lose no acknowledged
//! record.

// Test helpers outside `#[test]` functions are test code too (clippy.toml allows these in tests).
#![allow(clippy::unwrap_used, clippy::panic, clippy::indexing_slicing)]

use nalgebra::{Matrix4, Matrix6, Vector2, Vector3};
use planecal::output::obslog::{ObsLog, ObsLogError, Record, ScanEnd};
use planecal::solve::synth::{PinholeCamera, SceneConfig, SynthRng, random_extrinsic, simulate};
use planecal::solve::{Corner, LidarPoint, Observation, PlaneFit};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A small random observation (few corners, few points) so byte-level sweeps stay fast; `id` goes
/// into `host_time_ns` so records can be identified.
fn small_observation(rng: &mut SynthRng, id: u64) -> Observation {
    let pose = random_extrinsic(rng);
    let a = Matrix6::from_fn(|_, _| rng.normal());
    let corners = (0..rng.range(1.0, 6.0) as u32)
        .map(|i| Corner {
            index: [i, i % 3],
            pixel: Vector2::new(rng.range(0.0, 1920.0), rng.range(0.0, 1200.0)),
        })
        .collect();
    let point = |rng: &mut SynthRng| LidarPoint {
        p_in_lidar: Vector3::new(rng.normal(), rng.normal(), rng.normal()),
        beam_origin_in_lidar: Vector3::new(rng.normal() * 0.01, rng.normal() * 0.01, 0.036),
        beam_direction_in_lidar: Vector3::new(rng.normal(), rng.normal(), rng.normal()).normalize(),
        range_m: rng.range(0.5, 50.0),
    };
    let lidar_points = (0..rng.range(1.0, 8.0) as usize)
        .map(|_| point(rng))
        .collect();
    let lidar_edge_points = (0..2).map(|_| point(rng)).collect();
    let b = Matrix4::from_fn(|_, _| rng.normal());
    Observation {
        host_time_ns: id,
        corners,
        sigma_px: rng.range(0.05, 1.0),
        camera_from_board: pose,
        camera_from_board_covariance: a * a.transpose() * 1e-6,
        lidar_points,
        lidar_edge_points,
        lidar_plane: PlaneFit {
            normal: Vector3::new(rng.normal(), rng.normal(), rng.normal()).normalize(),
            d_m: rng.range(0.5, 5.0),
            covariance: b * b.transpose() * 1e-8,
            rms_m: rng.range(0.001, 0.02),
        },
        sigma_range_m: 0.01,
        camera_scatter: planecal::solve::WithinHoldScatter {
            samples: 5,
            tilt_variance_rad2: 1e-6,
            offset_variance_m2: 4e-6,
            noise_tilt_variance_rad2: 2e-7,
            noise_offset_variance_m2: 1e-7,
            lag_one: Some(planecal::solve::LagOneCovariance {
                tilt_sum_rad2: 3e-7,
                offset_sum_m2: -1e-6,
                sample_period_s: 0.2,
            }),
        },
        lidar_scatter: Default::default(),
    }
}

fn record(rng: &mut SynthRng, id: u64) -> Record {
    let o = small_observation(rng, id);
    if id % 3 == 2 {
        Record::Quarantined {
            observation: o,
            reason: format!("plane residual 7.{id} σ above the fit (test {id})"),
        }
    } else {
        Record::Accepted(o)
    }
}

fn write_log(path: &Path, records: &[Record]) {
    let (mut log, existing) = ObsLog::open(path).unwrap();
    assert!(existing.is_empty());
    for r in records {
        log.append(r).unwrap();
    }
}

#[test]
fn round_trip_of_many_observations_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("observations.log");
    let mut rng = SynthRng::new(7);
    let mut records: Vec<Record> = (0..200).map(|i| record(&mut rng, i)).collect();
    // Real solver input: a simulated A3 scene with thousands of LiDAR points per hold.
    let cfg = SceneConfig {
        poses: 4,
        ..SceneConfig::a3_default()
    };
    let truth = random_extrinsic(&mut rng);
    let scene = simulate(&cfg, &PinholeCamera::default_automotive(), &truth, &mut rng).unwrap();
    records.extend(scene.observations.into_iter().map(Record::Accepted));
    let (first, second) = records.split_at(120);
    write_log(&path, first);
    // Reopen and continue: appends after a restart land after the old records.
    {
        let (mut log, got) = ObsLog::open(&path).unwrap();
        assert_eq!(got, first);
        for r in second {
            log.append(r).unwrap();
        }
    }
    let (_, got) = ObsLog::open(&path).unwrap();
    assert_eq!(got.len(), records.len());
    assert_eq!(got, records, "records must come back bit for bit");
    let quarantined = got
        .iter()
        .filter(|r| matches!(r, Record::Quarantined { .. }))
        .count();
    assert_eq!(quarantined, 200 / 3);
}

#[test]
fn truncation_at_every_byte_of_the_last_record_recovers_the_prefix() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.log");
    for seed in 0..3u64 {
        let mut rng = SynthRng::new(100 + seed);
        let records: Vec<Record> = (0..4).map(|i| record(&mut rng, i)).collect();
        let _ = std::fs::remove_file(&path);
        write_log(&path, &records[..3]);
        let prefix_len = std::fs::metadata(&path).unwrap().len() as usize;
        {
            let (mut log, _) = ObsLog::open(&path).unwrap();
            log.append(&records[3]).unwrap();
        }
        let full = std::fs::read(&path).unwrap();
        let cut_path = dir.path().join("cut.log");
        for cut in prefix_len..full.len() {
            // Every offset through the scanner (what open runs), in memory: fast.
            let scan = ObsLog::scan(&full[..cut], &cut_path).unwrap();
            assert_eq!(scan.records, &records[..3], "seed {seed}, cut at {cut}");
            assert_eq!(scan.valid_len as usize, prefix_len);
            let torn = matches!(scan.end, ScanEnd::TornTail { .. });
            assert_eq!(torn, cut > prefix_len, "cut at {cut}: {:?}", scan.end);
            // A sample of offsets (and the last byte) through the file: truncation and re-append.
            if (cut - prefix_len) % 61 != 1 && cut != full.len() - 1 {
                continue;
            }
            std::fs::write(&cut_path, &full[..cut]).unwrap();
            let (mut log, got) = ObsLog::open(&cut_path).unwrap();
            assert_eq!(got, &records[..3], "seed {seed}, cut at {cut}");
            // The torn tail is gone and the log is appendable again.
            assert_eq!(
                std::fs::metadata(&cut_path).unwrap().len() as usize,
                prefix_len
            );
            log.append(&records[3]).unwrap();
            drop(log);
            assert_eq!(std::fs::read(&cut_path).unwrap(), full, "cut at {cut}");
        }
        // A tail of zeros (file extended, data never written) is torn too.
        let mut zeroed = full[..prefix_len].to_vec();
        zeroed.extend(std::iter::repeat_n(0u8, 37));
        std::fs::write(&cut_path, &zeroed).unwrap();
        let (_, got) = ObsLog::open(&cut_path).unwrap();
        assert_eq!(got, &records[..3]);
    }
    // Cuts inside the file header give an empty, usable log.
    let full = std::fs::read(&path).unwrap();
    for cut in 0..16 {
        let p = dir.path().join(format!("head{cut}.log"));
        std::fs::write(&p, &full[..cut]).unwrap();
        let (mut log, got) = ObsLog::open(&p).unwrap();
        assert!(got.is_empty());
        log.append(&Record::Accepted(small_observation(
            &mut SynthRng::new(1),
            1,
        )))
        .unwrap();
    }
}

#[test]
fn a_flipped_bit_is_detected_at_its_record() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("obs.log");
    let mut rng = SynthRng::new(42);
    let records: Vec<Record> = (0..3).map(|i| record(&mut rng, i)).collect();
    // Record boundaries, from the lengths after each append.
    let mut bounds = vec![];
    {
        let (mut log, _) = ObsLog::open(&path).unwrap();
        bounds.push(log.len_bytes());
        for r in &records {
            log.append(r).unwrap();
            bounds.push(log.len_bytes());
        }
    }
    let full = std::fs::read(&path).unwrap();
    let flipped = dir.path().join("flipped.log");
    let mut checked = 0;
    // Every bit of the first two records (middle of the file), a sample of bits of the header.
    for byte in 0..bounds[2] as usize {
        for bit in [0u8, 3, 7] {
            let mut bytes = full.clone();
            bytes[byte] ^= 1 << bit;
            checked += 1;
            let rec = bounds
                .iter()
                .rposition(|&b| b as usize <= byte)
                .unwrap_or(0);
            let file_header = byte < bounds[0] as usize;
            match ObsLog::scan(&bytes, &flipped) {
                Err(ObsLogError::NotALog { .. } | ObsLogError::UnsupportedVersion { .. })
                    if file_header => {}
                Ok(scan) if !file_header => {
                    assert!(
                        matches!(scan.end, ScanEnd::Corrupt { .. }),
                        "byte {byte} bit {bit}: {:?}",
                        scan.end
                    );
                    assert_eq!(scan.valid_len, bounds[rec], "byte {byte} bit {bit}");
                    assert_eq!(scan.records, &records[..rec]);
                }
                other => panic!("byte {byte} bit {bit}: {other:?}"),
            }
            if byte % 53 != 17 || file_header {
                continue;
            }
            // A sample through open: the error names file and offset, the file is untouched.
            std::fs::write(&flipped, &bytes).unwrap();
            let res = ObsLog::open(&flipped);
            let msg = res
                .as_ref()
                .err()
                .map(ToString::to_string)
                .unwrap_or_default();
            match res {
                Err(ObsLogError::Corrupt {
                    path,
                    offset,
                    valid_records,
                    ..
                }) => {
                    assert_eq!(path, flipped);
                    assert!(
                        msg.contains("flipped.log") && msg.contains(&format!("offset {offset}"))
                    );
                    assert!(msg.contains("CRC-32C") || msg.contains("kind"), "{msg}");
                    assert_eq!(offset, bounds[rec]);
                    assert_eq!(valid_records, rec);
                }
                other => panic!("byte {byte} bit {bit}: {other:?}"),
            }
            assert_eq!(std::fs::read(&flipped).unwrap(), bytes);
        }
    }
    assert!(checked > 300);
    // A flipped bit in the last record: the scan reports it; opening treats it as the torn tail of
    // an interrupted append (it reaches the end of the file) and keeps the two records before it.
    let mut bytes = full.clone();
    let last = bounds[2] as usize + 20;
    bytes[last] ^= 0x10;
    let scan = ObsLog::scan(&bytes, &flipped).unwrap();
    assert_eq!(scan.records, &records[..2]);
    assert!(matches!(scan.end, ScanEnd::TornTail { .. }));
}

/// A log file of `version` holding `payloads` as accepted records, byte by byte as the module
/// docs lay the format out (not through the writer, so an older version can be written).
fn raw_log(version: u32, payloads: &[Vec<u8>]) -> Vec<u8> {
    let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);
    let mut bytes = b"PCOBSLOG".to_vec();
    bytes.extend_from_slice(&version.to_le_bytes());
    let header_crc = crc.checksum(&bytes);
    bytes.extend_from_slice(&header_crc.to_le_bytes());
    for p in payloads {
        let mut head = (p.len() as u32).to_le_bytes().to_vec();
        head.push(1);
        let head_crc = crc.checksum(&head);
        bytes.extend_from_slice(&head);
        bytes.extend_from_slice(&head_crc.to_le_bytes());
        bytes.extend_from_slice(p);
        bytes.extend_from_slice(&crc.checksum(p).to_le_bytes());
    }
    bytes
}

/// A version-2 log (observations written before the within-hold lag-one statistic existed) is
/// read, its observations without the statistic, and appended to; a version-1 log is refused.
#[test]
fn a_version_2_log_is_read_without_the_lag_one_statistic() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = SynthRng::new(77);
    let mut expected = Vec::new();
    let mut payloads = Vec::new();
    for id in 0..4 {
        let mut o = small_observation(&mut rng, id);
        let mut json = serde_json::to_value(&o).unwrap();
        for side in ["camera_scatter", "lidar_scatter"] {
            let removed = json[side].as_object_mut().unwrap().remove("lag_one");
            assert!(removed.is_some(), "the version-3 JSON has the field");
        }
        o.camera_scatter.lag_one = None;
        o.lidar_scatter.lag_one = None;
        payloads.push(serde_json::to_vec(&json).unwrap());
        expected.push(Record::Accepted(o));
    }
    let path = dir.path().join("v2.log");
    std::fs::write(&path, raw_log(2, &payloads)).unwrap();
    let (mut log, got) = ObsLog::open(&path).unwrap();
    assert_eq!(got, expected);
    let newer = record(&mut rng, 9);
    log.append(&newer).unwrap();
    drop(log);
    let (_, got) = ObsLog::open(&path).unwrap();
    assert_eq!(got.len(), 5);
    assert_eq!(got.last(), Some(&newer));

    let old = dir.path().join("v1.log");
    let bytes = raw_log(1, &payloads);
    std::fs::write(&old, &bytes).unwrap();
    match ObsLog::open(&old) {
        Err(ObsLogError::UnsupportedVersion { found: 1, .. }) => {}
        other => panic!("{other:?}"),
    }
    assert_eq!(
        std::fs::read(&old).unwrap(),
        bytes,
        "a refused log is left untouched"
    );
}

#[test]
fn a_foreign_file_is_refused_not_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("not-a-log");
    std::fs::write(&path, b"{\"hello\": 1}\n").unwrap();
    match ObsLog::open(&path) {
        Err(ObsLogError::NotALog { path: p, .. }) => assert_eq!(p, path),
        other => panic!("{other:?}"),
    }
    assert_eq!(std::fs::read(&path).unwrap(), b"{\"hello\": 1}\n");
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig { cases: 256, ..Default::default() })]
    /// Arbitrary bytes, raw or behind a valid header, never panic the scanner.
    #[test]
    fn arbitrary_bytes_never_panic(tail in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..600), with_header: bool) {
        static HEADER: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
        let header = HEADER.get_or_init(|| {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("h.log");
            drop(ObsLog::open(&p).unwrap());
            std::fs::read(&p).unwrap()
        });
        let mut bytes = if with_header { header.clone() } else { Vec::new() };
        bytes.extend_from_slice(&tail);
        let _ = ObsLog::scan(&bytes, Path::new("fuzz.log"));
    }

    /// Arbitrary bytes after valid records never lose those records' prefix silently: either the
    /// records come back, or the scan says where it stopped.
    #[test]
    fn garbage_after_records_keeps_the_prefix(tail in proptest::collection::vec(proptest::prelude::any::<u8>(), 1..200)) {
        // Two records written once through a real log; each case appends garbage in memory.
        static BASE: std::sync::OnceLock<(Vec<u8>, Vec<Record>)> = std::sync::OnceLock::new();
        let (base, records) = BASE.get_or_init(|| {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("g.log");
            let mut rng = SynthRng::new(5);
            let records: Vec<Record> = (0..2).map(|i| record(&mut rng, i)).collect();
            write_log(&p, &records);
            (std::fs::read(&p).unwrap(), records)
        });
        let mut bytes = base.clone();
        bytes.extend_from_slice(&tail);
        let scan = ObsLog::scan(&bytes, Path::new("g.log")).unwrap();
        proptest::prop_assert_eq!(&scan.records[..2], &records[..]);
        proptest::prop_assert!(scan.valid_len as usize >= base.len());
    }
}

/// Child side of the SIGKILL test: appends records forever, printing `ack <n>` after each append
/// returned. Run only by the parent (it sets the env var).
#[test]
#[ignore = "child process of a_writer_killed_mid_append_loses_no_acknowledged_record"]
fn child_appender() {
    let Ok(path) = std::env::var("PLANECAL_TEST_OBSLOG_CHILD") else {
        return;
    };
    let (mut log, existing) = ObsLog::open(Path::new(&path)).unwrap();
    let mut rng = SynthRng::new(existing.len() as u64);
    for id in existing.len() as u64.. {
        log.append(&record(&mut rng, id)).unwrap();
        println!("ack {id}");
    }
}

/// Spawns the test binary itself as the child, returns the acknowledged ids after a SIGKILL at a
/// random delay after the first acknowledgement.
fn run_and_kill(test: &str, env: (&str, &Path), delay: Duration) -> Vec<u64> {
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--ignored",
            "--exact",
            test,
            "--nocapture",
            "--test-threads=1",
        ])
        .env(env.0, env.1)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let acks = Arc::new(Mutex::new(Vec::new()));
    let first = Arc::new((Mutex::new(false), std::sync::Condvar::new()));
    let reader = {
        let acks = Arc::clone(&acks);
        let first = Arc::clone(&first);
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if let Some(n) = line.strip_prefix("ack ") {
                    acks.lock().unwrap().push(n.trim().parse::<u64>().unwrap());
                    let (m, c) = &*first;
                    *m.lock().unwrap() = true;
                    c.notify_all();
                }
            }
        })
    };
    {
        let (m, c) = &*first;
        let guard = m.lock().unwrap();
        let (_g, timeout) = c
            .wait_timeout_while(guard, Duration::from_secs(60), |seen| !*seen)
            .unwrap();
        assert!(!timeout.timed_out(), "child never acknowledged a write");
    }
    std::thread::sleep(delay);
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    reader.join().unwrap();
    acks.lock().unwrap().clone()
}

#[test]
fn a_writer_killed_mid_append_loses_no_acknowledged_record() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("killed.log");
    let mut delays = SynthRng::new(2026);
    let mut total_acked = 0;
    for iteration in 0..6 {
        let delay = Duration::from_micros(delays.range(0.0, 30_000.0) as u64);
        let acks = run_and_kill(
            "child_appender",
            ("PLANECAL_TEST_OBSLOG_CHILD", &path),
            delay,
        );
        let last_acked = *acks.last().unwrap();
        let (_, got) = ObsLog::open(&path).unwrap();
        // Every acknowledged record is there, in order; at most the one in flight beyond it.
        assert!(
            got.len() as u64 > last_acked,
            "iteration {iteration}: {} records, last ack {last_acked}",
            got.len()
        );
        assert!(got.len() as u64 <= last_acked + 2);
        for (i, r) in got.iter().enumerate() {
            let id = match r {
                Record::Accepted(o) | Record::Quarantined { observation: o, .. } => o.host_time_ns,
            };
            assert_eq!(id, i as u64, "iteration {iteration}");
        }
        total_acked = got.len();
    }
    assert!(total_acked >= 6);
}

#[test]
fn a_second_writer_is_refused_while_the_first_holds_the_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("locked.log");
    let (first, _) = ObsLog::open(&path).unwrap();
    match ObsLog::open(&path) {
        Err(ObsLogError::Locked { path: p }) => assert_eq!(p, path),
        other => panic!("{other:?}"),
    }
    drop(first);
    ObsLog::open(&path).unwrap();
}
