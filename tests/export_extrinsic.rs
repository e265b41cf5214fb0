//! `extrinsic.json`: round trips over many random results, history, the larger-uncertainty rule,
//! and a writer SIGKILLed at random times never leaving a torn or invalid file.

// Test helpers outside `#[test]` functions are test code too (clippy.toml allows these in tests).
#![allow(clippy::unwrap_used, clippy::panic, clippy::indexing_slicing)]

use nalgebra::{Matrix6, Vector6};
use planecal::geometry::left_delta;
use planecal::output::extrinsic::{
    ExtrinsicError, FILE_NAME, HISTORY_DIR, Uncertainty, rfc3339_utc,
};
use planecal::output::{
    Extrinsic, Mode, Provenance, Residuals, WriteOutcome, WritePolicy, read_extrinsic,
    write_extrinsic,
};
use planecal::solve::synth::{SynthRng, random_extrinsic};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, UNIX_EPOCH};

/// A random result: random pose, random full-rank covariance with rotation σ ≈ `rot_sigma_rad` and
/// translation σ ≈ `trans_sigma_m`, and cross terms.
fn result(
    rng: &mut SynthRng,
    rot_sigma_rad: f64,
    trans_sigma_m: f64,
    observations: u32,
) -> Extrinsic {
    let pose = random_extrinsic(rng);
    let a = Matrix6::from_fn(|_, _| rng.normal());
    let corr = a * a.transpose() / 6.0 + Matrix6::identity() * 0.2;
    let s = Vector6::new(
        rot_sigma_rad,
        rot_sigma_rad,
        rot_sigma_rad,
        trans_sigma_m,
        trans_sigma_m,
        trans_sigma_m,
    );
    let cov = Matrix6::from_diagonal(&s) * corr * Matrix6::from_diagonal(&s);
    Extrinsic::new(
        &pose,
        &cov,
        observations,
        Residuals {
            camera_rms_px: rng.range(0.05, 0.5),
            lidar_rms_m: rng.range(0.002, 0.02),
        },
        UNIX_EPOCH + Duration::from_secs(1_772_445_631 + u64::from(observations)),
        Provenance {
            lidar_serial: "122201000998".into(),
            lidar_firmware: "v3.1.0".into(),
            camera: "/dev/video0 (test)".into(),
            software: Provenance::this_software(),
            input: format!("{:064x}", u64::from(observations)),
            mode: Mode::Replay,
        },
    )
}

fn history_entries(dir: &Path) -> Vec<std::path::PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir.join(HISTORY_DIR)) else {
        return Vec::new();
    };
    let mut v: Vec<_> = rd.map(|e| e.unwrap().path()).collect();
    v.sort();
    v
}

#[test]
fn round_trip_over_many_seeds_is_exact_and_validates() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(FILE_NAME);
    for seed in 0..200 {
        let mut rng = SynthRng::new(seed);
        let ex = result(&mut rng, 1e-3, 2e-3, 12);
        // Every seed through the JSON text, the first 20 through the file (fsyncs are slow).
        let back: Extrinsic = serde_json::from_str(&ex.to_json()).unwrap();
        back.validate(&path).unwrap();
        if seed < 20 {
            let _ = std::fs::remove_file(&path);
            let out = write_extrinsic(&path, &ex, WritePolicy::default()).unwrap();
            assert_eq!(
                out,
                WriteOutcome::Written {
                    previous_in_history: None
                }
            );
            assert_eq!(read_extrinsic(&path).unwrap(), ex, "seed {seed}");
        }
        assert_eq!(back, ex, "seed {seed}");
        // The file's transform is the solution's to round-off (JSON is exact; the rotation is
        // re-orthonormalised on reading).
        let truth = random_extrinsic(&mut SynthRng::new(seed));
        let got = back.camera_from_lidar().unwrap();
        assert!(left_delta(&truth, &got).norm() < 1e-14, "seed {seed}");
        // Sigmas are the covariance diagonal in human units.
        let c = back.covariance_matrix();
        assert!((back.sigma_rotation_deg[1] - c[(1, 1)].sqrt().to_degrees()).abs() < 1e-15);
        assert!((back.sigma_translation_mm[2] - c[(5, 5)].sqrt() * 1e3).abs() < 1e-12);
    }
    // The file is the documented layout.
    let text = std::fs::read_to_string(&path).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["schema"], "planecal.extrinsic/1");
    assert_eq!(v["T_camera_lidar"].as_array().unwrap().len(), 4);
    assert_eq!(v["covariance"][5].as_array().unwrap().len(), 6);
    assert_eq!(v["provenance"]["mode"], "replay");
    assert_eq!(
        v["created_utc"],
        rfc3339_utc(UNIX_EPOCH + Duration::from_secs(1_772_445_643))
    );
    assert_eq!(v["created_utc"], "2026-03-02T10:00:43Z");
    assert!(
        v["provenance"]["software"]
            .as_str()
            .unwrap()
            .starts_with("planecal ")
    );
}

#[test]
fn reading_a_damaged_file_names_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(FILE_NAME);
    let ex = result(&mut SynthRng::new(1), 1e-3, 2e-3, 9);
    write_extrinsic(&path, &ex, WritePolicy::default()).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["quaternion_xyzw"][0] = serde_json::json!(0.9);
    std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
    let e = read_extrinsic(&path).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            ExtrinsicError::Invalid {
                field: "quaternion_xyzw",
                ..
            }
        ),
        "{e:?}"
    );
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    // A missing field: the JSON error names it.
    v.as_object_mut().unwrap().remove("covariance");
    std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
    let msg = read_extrinsic(&path).unwrap_err().to_string();
    assert!(
        msg.contains("covariance") && msg.contains(FILE_NAME),
        "{msg}"
    );
    // Truncated JSON.
    std::fs::write(&path, &text[..text.len() / 2]).unwrap();
    assert!(matches!(
        read_extrinsic(&path),
        Err(ExtrinsicError::Json { .. })
    ));
}

#[test]
fn history_keeps_every_replaced_result() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(FILE_NAME);
    let mut rng = SynthRng::new(3);
    // Five results, each more certain than the last; two share a time stamp (same `observations`
    // → same created_utc in this helper) to exercise the counter.
    let mut written = Vec::new();
    for (k, obs) in [10u32, 11, 11, 12, 13].into_iter().enumerate() {
        // Same covariance shape, scaled down: each result strictly more certain than the last.
        let shrink = 0.8f64.powi(k as i32);
        let shape = result(&mut SynthRng::new(99), 1e-3, 2e-3, obs);
        let r = result(&mut rng, 1e-3, 2e-3, obs);
        let ex = Extrinsic::new(
            &r.camera_from_lidar().unwrap(),
            &(shape.covariance_matrix() * shrink * shrink),
            obs,
            r.residuals,
            UNIX_EPOCH + Duration::from_secs(1_772_445_631 + u64::from(obs)),
            r.provenance.clone(),
        );
        let out = write_extrinsic(&path, &ex, WritePolicy::default()).unwrap();
        match (&out, k) {
            (
                WriteOutcome::Written {
                    previous_in_history: None,
                },
                0,
            ) => {}
            (
                WriteOutcome::Written {
                    previous_in_history: Some(p),
                },
                _,
            ) => {
                assert!(p.starts_with(dir.path().join(HISTORY_DIR)));
                assert_eq!(read_extrinsic(p).unwrap(), written[k - 1]);
            }
            other => panic!("{other:?}"),
        }
        written.push(ex);
    }
    assert_eq!(read_extrinsic(&path).unwrap(), written[4]);
    let hist = history_entries(dir.path());
    assert_eq!(hist.len(), 4, "{hist:?}");
    let mut in_history: Vec<Extrinsic> = hist.iter().map(|p| read_extrinsic(p).unwrap()).collect();
    in_history.sort_by_key(|e| (e.created_utc.clone(), e.sigma_translation_mm[0].to_bits()));
    let mut expected = written[..4].to_vec();
    expected.sort_by_key(|e| (e.created_utc.clone(), e.sigma_translation_mm[0].to_bits()));
    assert_eq!(in_history, expected);
    // Names: created_utc (':' → '-') and a counter; the shared stamp got two counters.
    let names: Vec<String> = hist
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert!(
        names.contains(&"2026-03-02T10-00-42Z-000.json".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"2026-03-02T10-00-42Z-001.json".to_string()),
        "{names:?}"
    );
    // No temp files left behind.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn a_result_with_larger_uncertainty_never_replaces_unless_forced() {
    for seed in 0..12u64 {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(FILE_NAME);
        let mut rng = SynthRng::new(1000 + seed);
        let base = result(&mut rng, 1e-3, 2e-3, 10);
        write_extrinsic(&path, &base, WritePolicy::default()).unwrap();
        let u0: Uncertainty = base.uncertainty();
        // Candidates scaled in rotation and translation blocks separately.
        let scaled = |rs: f64, ts: f64| {
            let c = base.covariance_matrix();
            let s = Vector6::new(rs, rs, rs, ts, ts, ts);
            let c = Matrix6::from_diagonal(&s) * c * Matrix6::from_diagonal(&s);
            Extrinsic::new(
                &base.camera_from_lidar().unwrap(),
                &c,
                11,
                base.residuals,
                UNIX_EPOCH + Duration::from_secs(1_772_500_000),
                base.provenance.clone(),
            )
        };
        for (rs, ts, replaces) in [
            (1.1, 1.0, false), // rotation worse
            (1.0, 1.1, false), // translation worse
            (0.5, 1.1, false), // better rotation cannot buy worse translation
            (1.1, 0.5, false),
            (1.0, 1.0, true), // equal: a fresh result of the same quality replaces
            (0.9, 0.99, true),
        ] {
            let cand = scaled(rs, ts);
            let u = cand.uncertainty();
            assert!((u.rotation_rad2 / u0.rotation_rad2 - rs * rs).abs() < 1e-9);
            assert!((u.translation_m2 / u0.translation_m2 - ts * ts).abs() < 1e-9);
            let out = write_extrinsic(&path, &cand, WritePolicy::default()).unwrap();
            let current = read_extrinsic(&path).unwrap();
            if replaces {
                assert!(
                    matches!(out, WriteOutcome::Written { .. }),
                    "{rs} {ts}: {out:?}"
                );
                assert_eq!(current, cand);
                // Put the base back for the next candidate.
                write_extrinsic(&path, &base, WritePolicy { force: true }).unwrap();
            } else {
                match out {
                    WriteOutcome::KeptExisting { reason } => {
                        assert!(reason.contains("larger uncertainty"), "{reason}");
                        let which = if rs > 1.0 { "rotation" } else { "translation" };
                        assert!(reason.contains(which), "{reason}");
                    }
                    other => panic!("seed {seed}, {rs} {ts}: {other:?}"),
                }
                assert_eq!(current, base, "kept result must be untouched");
                // Forced, it replaces.
                let out = write_extrinsic(&path, &cand, WritePolicy { force: true }).unwrap();
                assert!(matches!(
                    out,
                    WriteOutcome::Written {
                        previous_in_history: Some(_)
                    }
                ));
                assert_eq!(read_extrinsic(&path).unwrap(), cand);
                write_extrinsic(&path, &base, WritePolicy { force: true }).unwrap();
            }
        }
    }
}

#[test]
fn an_invalid_existing_file_does_not_block_and_is_kept_in_history() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(FILE_NAME);
    std::fs::write(&path, b"{ not json").unwrap();
    let ex = result(&mut SynthRng::new(8), 1e-2, 1e-2, 5);
    let out = write_extrinsic(&path, &ex, WritePolicy::default()).unwrap();
    let WriteOutcome::Written {
        previous_in_history: Some(p),
    } = out
    else {
        panic!("{out:?}")
    };
    assert_eq!(std::fs::read(p).unwrap(), b"{ not json");
    assert_eq!(read_extrinsic(&path).unwrap(), ex);
}

#[test]
fn an_invalid_result_is_never_written() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(FILE_NAME);
    let mut ex = result(&mut SynthRng::new(9), 1e-3, 1e-3, 5);
    ex.covariance[2][2] = -1.0;
    assert!(write_extrinsic(&path, &ex, WritePolicy { force: true }).is_err());
    assert!(!path.exists());
}

/// Child side of the SIGKILL test: writes results forever (forced, so each one replaces the last),
/// printing `ack <n>` after write `n` returned; result `n` has `observations = n`.
#[test]
#[ignore = "child process of a_writer_killed_at_random_times_never_leaves_a_torn_file"]
fn child_writer() {
    let Ok(path) = std::env::var("PLANECAL_TEST_EXTRINSIC_CHILD") else {
        return;
    };
    let path = Path::new(&path);
    let start = read_extrinsic(path).map_or(0, |e| e.observations + 1);
    for n in start.. {
        let ex = result(&mut SynthRng::new(u64::from(n)), 1e-3, 2e-3, n);
        write_extrinsic(path, &ex, WritePolicy { force: true }).unwrap();
        println!("ack {n}");
    }
}

#[test]
fn a_writer_killed_at_random_times_never_leaves_a_torn_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(FILE_NAME);
    let mut delays = SynthRng::new(77);
    for iteration in 0..8 {
        let delay = Duration::from_micros(delays.range(0.0, 25_000.0) as u64);
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args([
                "--ignored",
                "--exact",
                "child_writer",
                "--nocapture",
                "--test-threads=1",
            ])
            .env("PLANECAL_TEST_EXTRINSIC_CHILD", &path)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let acks = Arc::new(Mutex::new(Vec::<u32>::new()));
        let seen = Arc::new((Mutex::new(false), Condvar::new()));
        let reader = {
            let (acks, seen) = (Arc::clone(&acks), Arc::clone(&seen));
            std::thread::spawn(move || {
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { break };
                    if let Some(n) = line.strip_prefix("ack ") {
                        acks.lock().unwrap().push(n.trim().parse().unwrap());
                        *seen.0.lock().unwrap() = true;
                        seen.1.notify_all();
                    }
                }
            })
        };
        {
            let guard = seen.0.lock().unwrap();
            let (_g, t) = seen
                .1
                .wait_timeout_while(guard, Duration::from_secs(60), |s| !*s)
                .unwrap();
            assert!(!t.timed_out(), "child never acknowledged a write");
        }
        // While the child is writing: every read sees a complete, valid file.
        let until = std::time::Instant::now() + delay;
        let mut reads = 0;
        while std::time::Instant::now() < until {
            read_extrinsic(&path).unwrap_or_else(|e| panic!("iteration {iteration}: {e}"));
            reads += 1;
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        reader.join().unwrap();
        let last = *acks.lock().unwrap().last().unwrap();
        // After the kill: the file is the last acknowledged result or the one in flight.
        let got = read_extrinsic(&path).unwrap_or_else(|e| panic!("iteration {iteration}: {e}"));
        assert!(
            got.observations == last || got.observations == last + 1,
            "iteration {iteration}: file holds result {}, last ack {last} ({reads} reads)",
            got.observations
        );
        assert_eq!(
            got,
            result(
                &mut SynthRng::new(u64::from(got.observations)),
                1e-3,
                2e-3,
                got.observations
            )
        );
    }
    // Evidence that kills landed mid-write: temp files a killed writer never renamed.
    let stale = std::fs::read_dir(dir.path())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .contains(".tmp-")
        })
        .count();
    eprintln!("8 kills, {stale} interrupted writes left a temp file");
    // Every history entry is a complete, valid result too.
    let hist = history_entries(dir.path());
    assert!(hist.len() >= 8, "{}", hist.len());
    for h in hist {
        read_extrinsic(&h).unwrap_or_else(|e| panic!("{}: {e}", h.display()));
    }
}
