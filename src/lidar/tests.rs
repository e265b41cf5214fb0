//! Extractor tests over many simulated scenes (truth from the simulator).

use super::extract::{BoardDetection, ExtractConfig, Extractor};
use super::plane::{BeamSample, Plane, SplitMix64, plane_information};
use super::sim::{self, BeamModel, Scene, SceneSpec, SensorSpec, SimScan, Surface};
use nalgebra::{Matrix2, Vector2, Vector3};
use std::path::PathBuf;

/// `<workspace>/../shared/data`, else `/work/shared/data`.
fn shared_data() -> PathBuf {
    let here = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"));
    if here.is_dir() {
        here
    } else {
        PathBuf::from("/work/shared/data")
    }
}

fn beams(rel: &str) -> BeamModel {
    let path = shared_data().join("ouster").join(rel);
    let text = std::fs::read_to_string(&path).unwrap();
    BeamModel::from_metadata_json(&text, &path.display().to_string()).unwrap()
}

fn os1_128() -> BeamModel {
    beams("pcaps/OS-1-128_v2.3.0_1024x10.json")
}
fn os1_64() -> BeamModel {
    beams("metadata/2_1_2_os1-991913000010-64.json")
}
fn os1_32() -> BeamModel {
    beams("pcaps/OS-1-32-G_v2.1.1_1024x10.json")
}

/// Board placed around sensor-frame azimuth 0, which is column W/2 (the lidar-to-sensor transform
/// turns the lidar frame by π); only the ±60° window around it is cast, to keep tests fast.
fn spec(board: bool, person: bool) -> SceneSpec {
    SceneSpec {
        board,
        person,
        ..SceneSpec::default()
    }
}

fn sensor(w: usize, sigma: f64) -> SensorSpec {
    SensorSpec {
        range_sigma_m: sigma,
        columns: Some((w / 2 - w / 6, w / 2 + w / 6)),
        ..SensorSpec::default()
    }
}

/// Fraction of the detection's inliers on the board, and of the board's returns it covers.
fn overlap(d: &BoardDetection, s: &SimScan) -> (f64, f64) {
    let on = d
        .inliers
        .iter()
        .filter(|&&p| s.surface[p as usize] == Surface::Board)
        .count();
    (
        on as f64 / d.inliers.len().max(1) as f64,
        on as f64 / s.board_returns.max(1) as f64,
    )
}

/// Normal error χ² (2 dof) against the bound from the Fisher information of the board's inlier beams.
fn normal_chi2(d: &BoardDetection, s: &SimScan) -> f64 {
    let pose = s.board_in_sensor.unwrap();
    let n = pose.rotation * Vector3::z();
    let truth = Plane::oriented(n, n.dot(&pose.translation.vector));
    let samples: Vec<BeamSample> = d
        .inliers
        .iter()
        .filter(|&&p| s.surface[p as usize] == Surface::Board)
        .map(|&p| {
            let o = s.scan.beam_origin_m[p as usize];
            let u = s.scan.beam_dir[p as usize];
            BeamSample {
                origin: Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64),
                dir: Vector3::new(u[0] as f64, u[1] as f64, u[2] as f64),
                range: 0.0,
            }
        })
        .collect();
    let info = plane_information(&samples, &truth, s.range_sigma_m);
    let cov = info.try_inverse().unwrap();
    let cnn = Matrix2::new(cov[(0, 0)], cov[(0, 1)], cov[(1, 0)], cov[(1, 1)]);
    let (b1, b2) = truth.tangent_basis();
    let m = d.fit.plane.normal;
    let m = if m.dot(&n) < 0.0 { -m } else { m };
    let e = Vector2::new(m.dot(&b1), m.dot(&b2));
    (e.transpose() * cnn.try_inverse().unwrap() * e)[0]
}

#[derive(Default, Debug)]
struct Tally {
    eligible: usize,
    found: usize,
    false_boards: usize,
    scans: usize,
    chi2: Vec<f64>,
}

fn run(beams: &BeamModel, scene: &SceneSpec, sigma: f64, seeds: std::ops::Range<u64>) -> Tally {
    let board = sim::a3_board();
    let mut ex = Extractor::new(
        &board,
        ExtractConfig {
            range_sigma_m: sigma,
            ..ExtractConfig::default()
        },
    );
    let mut t = Tally::default();
    for seed in seeds {
        let mut rng = SplitMix64(seed * 7919 + 1);
        let sc = Scene::random(scene, &board, &mut rng);
        let s = sim::render(&sc, &board, beams, &sensor(beams.width, sigma), &mut rng);
        let d = ex.extract(&s.scan.view(), None).unwrap();
        t.scans += 1;
        let eligible = s.board_returns >= 30;
        if eligible {
            t.eligible += 1;
        }
        match d {
            Some(d) => {
                let (purity, cover) = overlap(&d, &s);
                if purity >= 0.8 && cover >= 0.5 {
                    if eligible {
                        t.found += 1;
                        t.chi2.push(normal_chi2(&d, &s));
                        let person = d
                            .inliers
                            .iter()
                            .filter(|&&p| s.surface[p as usize] == Surface::Person)
                            .count();
                        eprintln!(
                            "chi2 {:.1} person inliers {person} of {} rms {:.4}",
                            t.chi2.last().unwrap(),
                            d.inliers.len(),
                            d.quality.rms_range_m
                        );
                    }
                } else if purity < 0.5 {
                    t.false_boards += 1;
                    eprintln!(
                        "seed {seed}: false board purity {purity:.2} q {:?} ext {:?}",
                        d.quality, d.extent_m
                    );
                }
            }
            None => {
                if eligible {
                    eprintln!(
                        "seed {seed}: missed board with {} returns / {} beams",
                        s.board_returns, s.board_beams
                    );
                }
            }
        }
    }
    t
}

#[test]
fn explore() {
    for (name, b) in [("128", os1_128()), ("64", os1_64()), ("32", os1_32())] {
        let t = run(&b, &spec(true, true), 0.01, 0..40);
        let mean = t.chi2.iter().sum::<f64>() / t.chi2.len().max(1) as f64;
        let mut c = t.chi2.clone();
        c.sort_by(f64::total_cmp);
        eprintln!(
            "chi2 sorted {:?}",
            c.iter()
                .map(|v| (v * 10.0).round() / 10.0)
                .collect::<Vec<_>>()
        );
        eprintln!(
            "{name}: scans {} eligible {} found {} false {} mean chi2 {mean:.2}",
            t.scans, t.eligible, t.found, t.false_boards
        );
    }
}

#[test]
fn debug_hits() {
    let b = os1_128();
    let board = sim::a3_board();
    let mut rng = SplitMix64(5);
    let sc = Scene::random(&spec(true, true), &board, &mut rng);
    let s = sim::render(&sc, &board, &b, &sensor(b.width, 0.01), &mut rng);
    let mut counts = [0usize; 6];
    for x in &s.surface {
        counts[*x as usize] += 1;
    }
    eprintln!("{counts:?} pose {:?}", sc.board_in_sensor);
}

#[test]
fn debug_cast() {
    let board = sim::a3_board();
    let mut rng = SplitMix64(5);
    let sc = Scene::random(&spec(true, true), &board, &mut rng);
    let pose = sc.board_in_sensor.unwrap();
    let c = pose * nalgebra::Point3::new(0.14, 0.08, 0.0);
    let u = c.coords.normalize();
    eprintln!("cast {:?}", sc.cast(&Vector3::zeros(), &u, Some(&pose)));
    let b = os1_128();
    let (dirs, _) = b.lut();
    let col = b.width / 2;
    eprintln!(
        "dir at row 64 col W/2 {:?} u {:?}",
        dirs[64 * b.width + col],
        u
    );
}

#[test]
fn debug_explain() {
    let b = match std::env::var("BEAMS").as_deref() {
        Ok("64") => os1_64(),
        Ok("32") => os1_32(),
        _ => os1_128(),
    };
    let board = sim::a3_board();
    let seed: u64 = std::env::var("SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let mut rng = SplitMix64(seed * 7919 + 1);
    let sc = Scene::random(&spec(true, true), &board, &mut rng);
    let s = sim::render(&sc, &board, &b, &sensor(b.width, 0.01), &mut rng);
    let mut ex = Extractor::new(&board, ExtractConfig::default());
    eprintln!("board returns {} beams {}", s.board_returns, s.board_beams);
    for (px, r) in ex.explain(&s.scan.view()).unwrap() {
        let on = px
            .iter()
            .filter(|&&p| s.surface[p as usize] == Surface::Board)
            .count();
        if on * 5 > px.len() || r.is_ok() {
            let mut c = [0usize; 6];
            for &p in &px {
                c[s.surface[p as usize] as usize] += 1;
            }
            eprintln!("region {} px, {:?}: {:?}", px.len(), c, r);
        }
    }
}

#[test]
fn debug_merge() {
    let b = os1_128();
    let board = sim::a3_board();
    let seed: u64 = std::env::var("SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(15);
    let mut rng = SplitMix64(seed * 7919 + 1);
    let sc = Scene::random(&spec(true, true), &board, &mut rng);
    let s = sim::render(&sc, &board, &b, &sensor(b.width, 0.01), &mut rng);
    let pose = s.board_in_sensor.unwrap();
    let n = pose.rotation * Vector3::z();
    let d = n.dot(&pose.translation.vector);
    let mut ex = Extractor::new(&board, ExtractConfig::default());
    for (px, _) in ex.explain(&s.scan.view()).unwrap() {
        let on = px
            .iter()
            .filter(|&&p| s.surface[p as usize] == Surface::Board)
            .count();
        if on > 10 && on < px.len() - 20 {
            let w = s.scan.width;
            for &p in px.iter().take(3000) {
                let p = p as usize;
                if s.surface[p] == Surface::Person {
                    let x = s.scan.xyz_m[p];
                    let dist = n.dot(&Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64)) - d;
                    let _ = dist;
                }
            }
            eprintln!();
            eprintln!(
                "first pixel {} {} surf {:?}",
                px[0] as usize / w,
                px[0] as usize % w,
                s.surface[px[0] as usize]
            );
            let mut runs: Vec<(Surface, usize, f32)> = Vec::new();
            for &p in &px {
                let sf = s.surface[p as usize];
                match runs.last_mut() {
                    Some((l, c, _)) if *l == sf => *c += 1,
                    _ => runs.push((sf, 1, s.scan.range_m[p as usize])),
                }
            }
            eprintln!("runs {:?}", runs);
        }
    }
}
