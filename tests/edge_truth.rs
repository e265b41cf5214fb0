//! The extractor's border returns against the simulator's truth: where the true sheet border lies
//! relative to each return the extractor marks as the board's last, on whole simulated recordings
//! through the pipeline (pcap, decoder, extractor, hold averaging). The ML adjustment's edge model
//! ([`planecal::solve::model`]) takes the border to cross between the return's hit and the next
//! grid step outwards, uniformly: the inside distance over the step is uniform on [0, 1].
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing,
    clippy::print_stderr
)]

mod common;
use common::a3_board as board;
use nalgebra::{Isometry3, Point3, Vector3};
use planecal::pipeline::{CalibrateOptions, calibrate};
use planecal::sim::recording::{LensKind, Settings, simulate};
use planecal::solve::LidarPoint;

const META_128: &str = include_str!("../config/ouster/os1-128_v2.4.0_1024x10.json");

/// Where `p`'s beam meets the board plane of `lidar_from_board`, board frame.
fn hit(
    lidar_from_board: &Isometry3<f64>,
    o: &Vector3<f64>,
    b: &Vector3<f64>,
) -> Option<Point3<f64>> {
    let inv = lidar_from_board.inverse();
    let ol = inv * Point3::from(*o);
    let ul = inv * b;
    if ul.z.abs() < 1e-9 {
        return None;
    }
    let t = -ol.z / ul.z;
    (t > 0.0).then(|| ol + ul * t)
}

/// `tests/calibrate_sim.rs`'s `an_independent_looking_recording_still_solves` recording.
fn independent_settings(seed: u64, tremor_m: f64, person: bool) -> Settings {
    Settings {
        seed,
        holds: 15,
        fps: 3.0,
        size: [640, 400],
        lens: LensKind::Pinhole,
        lidar_window_s: Some(1.2),
        range_sigma_m: 0.01,
        degenerate: false,
        move_fps: 5.0,
        camera_window_s: None,
        lidar_half_window_deg: None,
        tremor_m,
        person,
        ..Settings::default()
    }
}

#[derive(Default, Clone)]
struct Stats {
    n: usize,
    sum: f64,
    sq: f64,
    below: usize,
    above: usize,
    hist: [usize; 12],
}

impl Stats {
    fn add(&mut self, f: f64) {
        self.n += 1;
        self.sum += f;
        self.sq += f * f;
        if f < 0.0 {
            self.below += 1;
        } else if f > 1.0 {
            self.above += 1;
        }
        let k = ((f + 0.5) * 6.0).floor().clamp(0.0, 11.0) as usize;
        self.hist[k] += 1;
    }
    fn show(&self, what: &str) {
        let n = self.n.max(1) as f64;
        let m = self.sum / n;
        eprintln!(
            "{what:<28} n {:>6}  mean {:+.3} sd {:.3} (uniform: 0.500, 0.289)  <0 {:.3} >1 {:.3}  hist[-0.5..1.5 by 1/6] {:?}",
            self.n,
            m,
            (self.sq / n - m * m).max(0.0).sqrt(),
            self.below as f64 / n,
            self.above as f64 / n,
            self.hist
        );
    }
}

/// Per side class and range band: the inside distance of the true border from each border
/// return's hit, over the grid step along the side's normal (the larger of the azimuth and
/// elevation steps, as the model takes it), and the model's side offsets at the true poses over
/// their σ. Prints the table (`--nocapture`; `EDGE_TRUTH_SEEDS`, `EDGE_TRUTH_PERSON=1`,
/// `EDGE_TRUTH_TREMOR_MM`, `EDGE_TRUTH_VERBOSE` per side) and checks that the side offsets are
/// within 2× of their σ (RMS z per side class below 2). Seeds 10000-10002 without a person or
/// tremor: the z RMS were 3.0, 3.0, 11.8, 13.1 (right, left, bottom, top) while the scan grid's
/// azimuth step was misread, 1.0, 1.0, 0.9, 1.3 after, 0.93, 0.92, 0.93, 1.29 with the
/// extractor's border returns only where the neighbour's own return is far (20 s in release).
#[test]
#[ignore = "diagnostic sweep: cargo test --release --test edge_truth -- --ignored --nocapture"]
fn border_returns_against_the_true_border() {
    let seeds: u64 = std::env::var("EDGE_TRUTH_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let person = std::env::var("EDGE_TRUTH_PERSON").is_ok_and(|v| v == "1");
    let tremor_m = std::env::var("EDGE_TRUTH_TREMOR_MM")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .unwrap_or(0.0)
        * 1e-3;
    let board = board();
    let [x0, y0, x1, y1] = board.outline_m.unwrap();
    let sides = [
        (Vector3::x(), x1, "+x (right)"),
        (-Vector3::x(), -x0, "-x (left)"),
        (Vector3::y(), y1, "+y (bottom)"),
        (-Vector3::y(), -y0, "-y (top)"),
    ];
    let mut per_side = vec![Stats::default(); 4];
    let mut per_side_az = vec![Stats::default(); 4];
    let mut per_side_el = vec![Stats::default(); 4];
    let mut per_range = vec![Stats::default(); 3];
    let mut per_cos = vec![Stats::default(); 3];
    let mut inside_missed = [(0usize, 0usize); 4];
    let mut per_side_true = vec![Stats::default(); 4];
    let mut step_ratio = vec![Stats::default(); 4];
    // Per side class at the true poses: (count, Σ z_offset, Σ z_offset², Σ z_slope²) of the
    // model's side residuals, raw and with each hold's weighted mean offset (β) taken out.
    let mut side_z = [(0usize, 0.0f64, 0.0f64, 0.0f64, 0.0f64); 4];
    let d_az = std::f64::consts::TAU / 1024.0;
    // `EDGE_TRUTH_CASE=independent`: `tests/calibrate_sim.rs`'s recording at another cadence
    // (3 fps, 1.2 s of scans per hold, 15 holds, seeds from 11).
    let independent = std::env::var("EDGE_TRUTH_CASE").is_ok_and(|v| v == "independent");
    for k in 0..seeds {
        let dir = tempfile::tempdir().unwrap();
        let settings = if independent {
            independent_settings(11 + k, tremor_m, person)
        } else {
            Settings {
                seed: 10_000 + k,
                holds: 12,
                fps: 5.0,
                size: [640, 400],
                lens: LensKind::Pinhole,
                lidar_window_s: Some(0.6),
                tremor_m,
                person,
                ..Settings::default()
            }
        };
        let seed = settings.seed;
        let sim = simulate(&settings, META_128, "meta", &board, dir.path()).unwrap();
        let report = calibrate(dir.path(), &CalibrateOptions::default()).unwrap();
        let beams = planecal::lidar::sim::BeamModel::from_metadata_json(
            &std::fs::read_to_string(dir.path().join("lidar.json")).unwrap(),
            "lidar.json",
        )
        .unwrap();
        let (ld, lo) = beams.destaggered_lut();
        let (lw, lh) = (beams.width, beams.height());
        let lut = |i: usize| {
            let d = ld[i];
            let o = lo[i];
            (
                Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64),
                Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64),
            )
        };
        // The pixel of a beam: nearest direction in the LUT.
        let pixel_of = |b: &Vector3<f64>| {
            let mut best = (f64::INFINITY, 0usize);
            for r in 0..lh {
                let (_, d0) = lut(r * lw);
                if (d0.z - b.z).abs() > 2e-3 {
                    continue;
                }
                for c in 0..lw {
                    let (_, d) = lut(r * lw + c);
                    let e = (d - b).norm_squared();
                    if e < best.0 {
                        best = (e, r * lw + c);
                    }
                }
            }
            (best.0 < 1e-8).then_some(best.1)
        };
        for o in &report.observations {
            // The hold: the true plane the board's returns lie on.
            let (hold, rms) = sim
                .lidar_from_board
                .iter()
                .enumerate()
                .map(|(i, t)| {
                    let n = t.rotation * Vector3::z();
                    let d = n.dot(&t.translation.vector);
                    let s: f64 = o
                        .lidar_points
                        .iter()
                        .map(|p| (n.dot(&p.p_in_lidar) - d).powi(2))
                        .sum();
                    (i, (s / o.lidar_points.len().max(1) as f64).sqrt())
                })
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            let t = sim.lidar_from_board[hold];
            let el_steps: Vec<f64> = {
                let mut e: Vec<f64> = o
                    .lidar_points
                    .iter()
                    .map(|p| p.beam_direction_in_lidar.z.asin())
                    .collect();
                e.sort_by(f64::total_cmp);
                e.dedup_by(|a, b| (*a - *b).abs() < 1e-5);
                let mut g: Vec<f64> = e.windows(2).map(|w| w[1] - w[0]).collect();
                g.sort_by(f64::total_cmp);
                g
            };
            let d_el = el_steps[el_steps.len() / 2];
            let classify = |p: &LidarPoint| {
                let o_ = p.beam_origin_in_lidar;
                let b = p.beam_direction_in_lidar;
                let h = hit(&t, &o_, &b)?;
                let rot = |axis: Vector3<f64>, ang: f64| {
                    nalgebra::UnitQuaternion::from_scaled_axis(axis.normalize() * ang) * b
                };
                let h_az = hit(&t, &o_, &rot(Vector3::z(), d_az))?;
                let h_el = hit(&t, &o_, &rot(b.cross(&Vector3::z()), -d_el))?;
                let mut best = (f64::NEG_INFINITY, 0usize);
                for (k, (m, x, _)) in sides.iter().enumerate() {
                    let dist = m.dot(&h.coords) - x;
                    if dist > best.0 {
                        best = (dist, k);
                    }
                }
                let (m, _, _) = sides[best.1];
                let az_m = m.dot(&(h_az - h)).abs();
                let el_m = m.dot(&(h_el - h)).abs();
                // Corner: within a step of another side.
                let near_corner = sides.iter().enumerate().any(|(k, (m2, x2, _))| {
                    k != best.1 && m2.dot(&h.coords) - x2 > -(az_m.max(el_m) + 0.005)
                });
                Some((
                    best.1,
                    -best.0,
                    az_m,
                    el_m,
                    near_corner,
                    p.range_m,
                    (t.rotation * Vector3::z()).dot(&b).abs(),
                ))
            };
            for p in &o.lidar_edge_points {
                let Some((side, inside, az_m, el_m, corner, range, cos)) = classify(p) else {
                    continue;
                };
                if corner {
                    continue;
                }
                let step = az_m.max(el_m);
                let f = inside / step;
                per_side[side].add(f);
                if let Some(i) = pixel_of(&p.beam_direction_in_lidar) {
                    let (r, c) = ((i / lw) as isize, (i % lw) as isize);
                    let h = hit(&t, &p.beam_origin_in_lidar, &p.beam_direction_in_lidar).unwrap();
                    let m = sides[side].0;
                    let mut step_true: f64 = 0.0;
                    for (dr, dc) in [(0, 1), (0, -1), (1, 0), (-1, 0)] {
                        let (rr, cc) = (r + dr, (c + dc).rem_euclid(lw as isize));
                        if rr < 0 || rr >= lh as isize {
                            continue;
                        }
                        let (on, dn) = lut(rr as usize * lw + cc as usize);
                        if let Some(hn) = hit(&t, &on, &dn) {
                            step_true = step_true.max(m.dot(&(hn - h)));
                        }
                    }
                    per_side_true[side].add(inside / step_true);
                    step_ratio[side].add(step / step_true);
                }
                per_side_az[side].add(inside / az_m);
                per_side_el[side].add(inside / el_m);
                per_range[((range - 1.0).floor().clamp(0.0, 2.0)) as usize].add(f);
                per_cos[if cos > 0.9 {
                    0
                } else if cos > 0.7 {
                    1
                } else {
                    2
                }]
                .add(f);
            }
            // Completeness: board returns within a step of a side (not at a corner) that the
            // extractor did not mark.
            let edge_set: std::collections::HashSet<[u64; 3]> = o
                .lidar_edge_points
                .iter()
                .map(|p| p.beam_direction_in_lidar.map(|v| v.to_bits()).into())
                .collect();
            for p in &o.lidar_points {
                let Some((side, inside, az_m, el_m, corner, _, _)) = classify(p) else {
                    continue;
                };
                if corner || inside > az_m.max(el_m) || inside < 0.0 {
                    continue;
                }
                let key: [u64; 3] = p.beam_direction_in_lidar.map(|v| v.to_bits()).into();
                inside_missed[side].0 += 1;
                if !edge_set.contains(&key) {
                    inside_missed[side].1 += 1;
                }
            }
            let _ = rms;
            let cfl = sim.camera_from_lidar;
            let cfb = cfl * t;
            let model = planecal::solve::model::RangeModel::new(&cfl, &cfb);
            let es = planecal::solve::model::edge_measurements(&board, o, &cfl, &cfb);
            let zs: Vec<(usize, f64, f64, f64)> = es
                .iter()
                .filter_map(|e| {
                    let r = e.residuals(&model)?;
                    let n = e.returns.first()?.side_normal_in_board;
                    let k = sides.iter().position(|s| (s.0 - n).norm() < 1e-9)?;
                    Some((
                        k,
                        r.offset_m,
                        e.offset_variance_m2,
                        r.slope / e.slope_variance.sqrt(),
                    ))
                })
                .collect();
            let (num, den) = zs
                .iter()
                .fold((0.0, 0.0), |(a, b), z| (a + z.1 / z.2, b + 1.0 / z.2));
            let beta = num / den.max(1e-300);
            if std::env::var("EDGE_TRUTH_VERBOSE").is_ok() {
                let all = [o.lidar_points.as_slice(), &o.lidar_edge_points].concat();
                let st = planecal::solve::model::scan_steps(&all);
                let mut zs: Vec<f64> = all.iter().map(|p| p.beam_direction_in_lidar.z).collect();
                zs.sort_by(f64::total_cmp);
                eprintln!(
                    "scan steps {st:?} (true az {:.5}, el {d_el:.5}); z first {:?}",
                    d_az,
                    &zs[..8]
                );
                for e in &es {
                    let Some(r) = e.residuals(&model) else {
                        continue;
                    };
                    let a =
                        e.returns.iter().map(|x| x.step_m).sum::<f64>() / e.returns.len() as f64;
                    let fs: Vec<f64> = e
                        .returns
                        .iter()
                        .filter_map(|x| x.residual(&model).map(|(rr, _)| 0.5 - rr / x.step_m))
                        .collect();
                    let mf = fs.iter().sum::<f64>() / fs.len() as f64;
                    if std::env::var("EDGE_TRUTH_VERBOSE").is_ok_and(|v| v == "2")
                        && (r.offset_m / e.offset_variance_m2.sqrt()).abs() > 2.0
                    {
                        let mut rows: Vec<(f64, f64, f64, f64)> = e
                            .returns
                            .iter()
                            .filter_map(|x| {
                                let (rr, _) = x.residual(&model)?;
                                Some((
                                    x.along_m,
                                    0.5 - rr / x.step_m,
                                    x.point.range_m,
                                    x.point.beam_direction_in_lidar.z.asin().to_degrees(),
                                ))
                            })
                            .collect();
                        rows.sort_by(|a, b| a.0.total_cmp(&b.0));
                        for (t, f, rg, el) in rows {
                            eprintln!(
                                "    along {:+.3} m  f {f:+.2}  range {rg:.3}  el {el:+.2}°",
                                t
                            );
                        }
                    }
                    eprintln!(
                        "hold {hold} side {:?}: n {} used {} step {:.1} mm mean f {:.3} offset {:+.3} mm σ {:.3} mm (σ/a {:.3}) z {:+.2} slope z {:+.2}",
                        e.returns[0].side_normal_in_board.map(|v| v.round() as i32),
                        e.returns.len(),
                        r.used,
                        a * 1e3,
                        mf,
                        r.offset_m * 1e3,
                        e.offset_variance_m2.sqrt() * 1e3,
                        e.offset_variance_m2.sqrt() / a,
                        r.offset_m / e.offset_variance_m2.sqrt(),
                        r.slope / e.slope_variance.sqrt()
                    );
                }
            }
            for (k, off, var, zk) in zs {
                let e = &mut side_z[k];
                e.0 += 1;
                e.1 += off / var.sqrt();
                e.2 += off * off / var;
                e.3 += zk * zk;
                e.4 += (off - beta).powi(2) / var;
            }
        }
        eprintln!("seed {seed}: {} observations", report.observations.len());
    }
    eprintln!("inside distance of the true border / step (model: uniform on [0, 1])");
    for (k, (_, _, name)) in sides.iter().enumerate() {
        per_side[k].show(name);
        per_side_az[k].show(&format!("{name} / az step"));
        per_side_el[k].show(&format!("{name} / el step"));
        per_side_true[k].show(&format!("{name} / true step"));
        step_ratio[k].show(&format!("{name} model/true step"));
        let z = side_z[k];
        let n = z.0.max(1) as f64;
        eprintln!(
            "{name}: {} sides at truth: offset z mean {:+.2} rms {:.2} (β out: rms {:.2}), slope z rms {:.2}",
            z.0,
            z.1 / n,
            (z.2 / n).sqrt(),
            (z.4 / n).sqrt(),
            (z.3 / n).sqrt()
        );
        eprintln!(
            "{name}: board returns within a step of the side {}, not marked {}",
            inside_missed[k].0, inside_missed[k].1
        );
    }
    for (k, (_, _, name)) in sides.iter().enumerate() {
        let z = side_z[k];
        let rms = (z.2 / z.0.max(1) as f64).sqrt();
        assert!(
            z.0 > 0 && rms < 2.0,
            "{name}: side offset z RMS {rms:.2} over {} sides",
            z.0
        );
    }
    for (k, s) in per_range.iter().enumerate() {
        s.show(&format!("range {}-{} m", k + 1, k + 2));
    }
    for (k, s) in per_cos.iter().enumerate() {
        s.show(["cos > 0.9", "cos 0.7-0.9", "cos < 0.7"][k]);
    }
}

/// The ML solution of `observations` with or without the border returns: (error against
/// `truth`, NEES, per-axis error over σ).
fn solve_against(
    camera: &dyn planecal::camera::Projection,
    observations: &[planecal::solve::Observation],
    truth: &Isometry3<f64>,
    edges: bool,
) -> Option<(nalgebra::Vector6<f64>, f64, [f64; 6])> {
    let config = planecal::solve::ml::MlConfig {
        board_edges: edges,
        ..planecal::solve::ml::MlConfig::default()
    };
    let start = planecal::solve::closed_form::closed_form(observations).ok()?;
    let ml = planecal::solve::ml::solve_ml(camera, &board(), observations, &start, &config).ok()?;
    let e = planecal::geometry::left_delta(truth, &ml.camera_from_lidar);
    let nees = e.dot(&(ml.covariance.try_inverse()? * e));
    let z = std::array::from_fn(|i| e[i] / ml.covariance[(i, i)].sqrt());
    Some((e, nees, z))
}

/// What drives one recording's NEES with the border returns: the accepted set's error per axis
/// over σ, with and without edges, and the NEES with each observation left out. The recording
/// is `tests/calibrate_sim.rs`'s `an_independent_looking_recording_still_solves` one
/// (`EDGE_SEED`, default 11; `EDGE_TRUTH_TREMOR_MM`, default 1; `EDGE_TRUTH_PERSON`, default 1).
#[test]
#[ignore = "diagnostic: cargo test --release --test edge_truth nees_drivers -- --ignored --nocapture"]
fn nees_drivers_of_one_recording() {
    let env = |k: &str, d: f64| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse::<f64>().ok())
            .unwrap_or(d)
    };
    let seed = env("EDGE_SEED", 11.0) as u64;
    let settings = independent_settings(
        seed,
        env("EDGE_TRUTH_TREMOR_MM", 1.0) * 1e-3,
        env("EDGE_TRUTH_PERSON", 1.0) > 0.5,
    );
    let dir = tempfile::tempdir().unwrap();
    let sim = simulate(&settings, META_128, "meta", &board(), dir.path()).unwrap();
    let report = calibrate(dir.path(), &CalibrateOptions::default()).unwrap();
    let camera = planecal::camera::intrinsics::load_intrinsics(&dir.path().join("camera.yaml"))
        .unwrap()
        .model;
    let mut stage = planecal::pipeline::solver::SolverStage::new(
        Box::new(camera.clone()),
        board(),
        planecal::pipeline::SolveMode::Ml,
        planecal::solve::coverage::CoverageConfig::default(),
    );
    for o in report.observations.iter().cloned() {
        stage.push(o);
    }
    let accepted: Vec<planecal::solve::Observation> =
        stage.coverage().accepted().into_iter().cloned().collect();
    let truth = sim.camera_from_lidar;
    eprintln!(
        "seed {seed}: {} observations, {} accepted",
        report.observations.len(),
        accepted.len()
    );
    for (name, set) in [("accepted", &accepted), ("all", &report.observations)] {
        for edges in [true, false] {
            if let Some((e, nees, z)) = solve_against(&camera, set, &truth, edges) {
                eprintln!(
                    "{name:<8} edges {edges:<5}: NEES {nees:6.2}  z rot {:+.2} {:+.2} {:+.2} tr {:+.2} {:+.2} {:+.2}  err mdeg {:.1} {:.1} {:.1} mm {:.2} {:.2} {:.2}",
                    z[0],
                    z[1],
                    z[2],
                    z[3],
                    z[4],
                    z[5],
                    e[0].to_degrees() * 1e3,
                    e[1].to_degrees() * 1e3,
                    e[2].to_degrees() * 1e3,
                    e[3] * 1e3,
                    e[4] * 1e3,
                    e[5] * 1e3
                );
            }
        }
    }
    // Per accepted observation against the truth of its hold (the nominal pose: the tremor
    // only translates): the camera pose's rotation error and its z, and the LiDAR plane's tilt
    // error (camera frame), mrad.
    for (i, o) in accepted.iter().enumerate() {
        let (hold, t) = sim
            .lidar_from_board
            .iter()
            .enumerate()
            .map(|(h, t)| {
                let n = t.rotation * Vector3::z();
                let d = n.dot(&t.translation.vector);
                let s: f64 = o
                    .lidar_points
                    .iter()
                    .map(|p| (n.dot(&p.p_in_lidar) - d).powi(2))
                    .sum();
                ((h, *t), s)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap()
            .0;
        let cfb = truth * t;
        let dc = planecal::geometry::left_delta(&cfb, &o.camera_from_board);
        let cz: Vec<String> = (0..6)
            .map(|k| {
                format!(
                    "{:+.1}",
                    dc[k] / o.camera_from_board_covariance[(k, k)].sqrt()
                )
            })
            .collect();
        let n_true = t.rotation * Vector3::z();
        let flip = if o.lidar_plane.normal.dot(&n_true) < 0.0 {
            -1.0
        } else {
            1.0
        };
        let n_obs = o.lidar_plane.normal * flip;
        let tilt = truth.rotation * n_true.cross(&n_obs);
        let d_true = n_true.dot(&t.translation.vector);
        let d_obs = o.lidar_plane.d_m * flip;
        eprintln!(
            "obs {i:>2} hold {hold:>2}: camera rot err mrad {:+.2} {:+.2} {:+.2} tr mm {:+.2} {:+.2} {:+.2} (z {}) | lidar tilt mrad {:+.2} {:+.2} {:+.2} offset mm {:+.2} | samples cam {} lidar {}",
            dc[0] * 1e3,
            dc[1] * 1e3,
            dc[2] * 1e3,
            dc[3] * 1e3,
            dc[4] * 1e3,
            dc[5] * 1e3,
            cz.join(" "),
            tilt.x * 1e3,
            tilt.y * 1e3,
            tilt.z * 1e3,
            (d_obs - d_true) * 1e3,
            o.camera_scatter.samples,
            o.lidar_scatter.samples
        );
    }
    // The returns against the true plane of their hold, board frame: where the simulated hands
    // grip (the outline's left and right edges at mid-height, see `lidar::sim::scene`) and
    // elsewhere, and the tilt a plane fitted to all of them and to those off the grips has.
    let [x0, y0, x1, y1] = board().outline_m.unwrap();
    let ymid = 0.5 * (y0 + y1);
    for (i, o) in accepted.iter().enumerate() {
        let t = sim
            .lidar_from_board
            .iter()
            .min_by(|a, b| {
                let f = |t: &Isometry3<f64>| {
                    let inv = t.inverse();
                    o.lidar_points
                        .iter()
                        .map(|p| (inv * Point3::from(p.p_in_lidar)).z.powi(2))
                        .sum::<f64>()
                };
                f(a).total_cmp(&f(b))
            })
            .unwrap();
        let inv = t.inverse();
        let pts: Vec<(Point3<f64>, bool)> = o
            .lidar_points
            .iter()
            .map(|p| {
                let q = inv * Point3::from(p.p_in_lidar);
                let grip = (q.x - x0 < 0.07 || x1 - q.x < 0.07) && (q.y - ymid).abs() < 0.06;
                (q, grip)
            })
            .collect();
        let fit = |keep: &dyn Fn(bool) -> bool| {
            let mut a = nalgebra::Matrix3::<f64>::zeros();
            let mut b = Vector3::<f64>::zeros();
            let mut n = 0;
            for (q, g) in &pts {
                if !keep(*g) {
                    continue;
                }
                let v = Vector3::new(1.0, q.x, q.y);
                a += v * v.transpose();
                b += v * q.z;
                n += 1;
            }
            (a.try_inverse().map(|ai| ai * b), n)
        };
        let mean = |grip: bool| {
            let v: Vec<f64> = pts.iter().filter(|p| p.1 == grip).map(|p| p.0.z).collect();
            (v.iter().sum::<f64>() / v.len().max(1) as f64, v.len())
        };
        let ((mg, ng), (mo, no)) = (mean(true), mean(false));
        let (Some(all), _) = fit(&|_| true) else {
            continue;
        };
        let (Some(off), _) = fit(&|g| !g) else {
            continue;
        };
        eprintln!(
            "obs {i:>2}: grip returns {ng} mean z {:+.2} mm, others {no} mean z {:+.2} mm | fitted slope mrad all (x {:+.2}, y {:+.2}) off the grips (x {:+.2}, y {:+.2})",
            mg * 1e3,
            mo * 1e3,
            all[1] * 1e3,
            all[2] * 1e3,
            off[1] * 1e3,
            off[2] * 1e3
        );
    }
    for i in 0..accepted.len() {
        let rest: Vec<_> = accepted
            .iter()
            .enumerate()
            .filter(|(k, _)| *k != i)
            .map(|(_, o)| o.clone())
            .collect();
        if let Some((_, nees, z)) = solve_against(&camera, &rest, &truth, true) {
            let t = accepted[i].camera_from_board.translation.vector;
            eprintln!(
                "without {i:>2} (board at {:+.2} {:+.2} {:+.2} m, {} edge returns): NEES {nees:6.2}  z rot {:+.2} {:+.2} {:+.2} tr {:+.2} {:+.2} {:+.2}",
                t.x,
                t.y,
                t.z,
                accepted[i].lidar_edge_points.len(),
                z[0],
                z[1],
                z[2],
                z[3],
                z[4],
                z[5]
            );
        }
    }
}
