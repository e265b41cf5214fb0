//! Hold tracker on synthetic streams with known truth: a motion timeline of holds (with hand
//! tremor) and moves, a 30 fps camera through the real planar PnP, a 10 Hz 128-beam LiDAR
//! ray-cast column by column at each column's time, a drifting LiDAR clock with exponential
//! network delays, dropouts in both sensors.

use super::*;
use crate::camera::Projection;
use crate::camera::pnp::{PixelNoise, estimate_board_pose};
use crate::solve::model::{MIN_BEAM_INCIDENCE_COS, inside_outline};
use crate::solve::pairing::ScanBoard;
use crate::solve::synth::{
    BeamModel, PinholeCamera, SceneConfig, SynthRng, a3_board, random_extrinsic, simulate,
};

const HOST_T0_NS: u64 = 1_780_000_000_000_000_000;
const FRAME_PERIOD_NS: u64 = 33_333_333;
const SCAN_PERIOD_NS: u64 = 100_000_000;
const COLUMNS: usize = 1024;
const COLUMNS_PER_PACKET: usize = 16;
const SIGMA_PX: f64 = 0.2;
const SIGMA_RANGE_M: f64 = 0.01;
const MIN_DELAY_NS: f64 = 200_000.0;
const MEAN_EXTRA_DELAY_NS: f64 = 300_000.0;
const DRIFT: f64 = 50e-6;
/// Tremor amplitudes per axis (a steady hand): 0.4 mm and 0.02°.
const TREMOR_M: f64 = 0.0004;
const TREMOR_RAD: f64 = 0.00035;

#[derive(Debug, Clone)]
struct Segment {
    start_ns: u64,
    end_ns: u64,
    from: Isometry3<f64>,
    to: Isometry3<f64>,
    hold: bool,
}

struct Timeline {
    segments: Vec<Segment>,
    tremor_phase: [f64; 6],
    tremor_hz: [f64; 6],
    /// Tremor amplitude per axis: rotation (rad), translation (m).
    tremor: [f64; 2],
    /// Holds' velocity of a slow drift of the board, board frame, m/s (zero: none).
    drift_m_per_s: Vector3<f64>,
}

impl Timeline {
    fn pose(&self, t_ns: u64) -> Option<Isometry3<f64>> {
        let s = self
            .segments
            .iter()
            .find(|s| t_ns >= s.start_ns && t_ns < s.end_ns)?;
        if s.hold {
            let ts = (t_ns - HOST_T0_NS) as f64 * 1e-9;
            let mut d = Vector6::zeros();
            for k in 0..6 {
                let amp = if k < 3 {
                    self.tremor[0]
                } else {
                    self.tremor[1]
                };
                d[k] = amp
                    * (2.0 * std::f64::consts::PI * self.tremor_hz[k] * ts + self.tremor_phase[k])
                        .sin();
            }
            let dt = (t_ns - s.start_ns) as f64 * 1e-9;
            for k in 0..3 {
                d[3 + k] += self.drift_m_per_s[k] * dt;
            }
            // Tremor about the board's own origin (a hand shakes the board, not the camera).
            Some(s.from * perturb_left(&Isometry3::identity(), &d))
        } else {
            let u = (t_ns - s.start_ns) as f64 / (s.end_ns - s.start_ns) as f64;
            let e = u * u * (3.0 - 2.0 * u);
            Some(perturb_left(&s.from, &(left_delta(&s.from, &s.to) * e)))
        }
    }
}

#[derive(Clone)]
struct Stream {
    camera: Vec<CameraDetection>,
    /// (arrival ns, scan, every packet of it).
    scans: Vec<(u64, LidarBoardScan, Vec<PacketTime>)>,
    holds: Vec<Segment>,
    camera_from_lidar: Isometry3<f64>,
    sensor_s0: u64,
    offset0_ns: i128,
}

impl Stream {
    fn true_offset(&self, sensor_ns: u64) -> i128 {
        self.offset0_ns + (DRIFT * (sensor_ns - self.sensor_s0) as f64) as i128
    }
}

fn project_corners(
    camera: &PinholeCamera,
    pose: &Isometry3<f64>,
    rng: &mut SynthRng,
) -> Option<Vec<Corner>> {
    let board = a3_board();
    let [w, h] = camera.image_size();
    let mut out = Vec::new();
    for r in 0..board.inner_corners[1] {
        for c in 0..board.inner_corners[0] {
            let uv = camera.project(&(pose * board.corner(c, r)).coords)?;
            if uv.x < 10.0
                || uv.y < 10.0
                || uv.x > f64::from(w) - 11.0
                || uv.y > f64::from(h) - 11.0
            {
                return None;
            }
            out.push(Corner {
                index: [c as u32, r as u32],
                pixel: uv + Vector2::new(rng.normal(), rng.normal()) * SIGMA_PX,
            });
        }
    }
    Some(out)
}

fn detect(camera: &PinholeCamera, pose: &Isometry3<f64>, rng: &mut SynthRng) -> Option<FrameBoard> {
    let corners = project_corners(camera, pose, rng)?;
    let board = a3_board();
    let points: Vec<Point3<f64>> = corners
        .iter()
        .map(|c| board.corner(c.index[0] as usize, c.index[1] as usize))
        .collect();
    let pixels: Vec<Vector2<f64>> = corners.iter().map(|c| c.pixel).collect();
    let pose = estimate_board_pose(camera, &points, &pixels, PixelNoise::SigmaPx(SIGMA_PX)).ok()?;
    Some(FrameBoard { corners, pose })
}

/// Ray-casts one column at the board pose of that column's time.
fn cast_column(
    beams: &BeamModel,
    column: usize,
    lidar_from_board: &Isometry3<f64>,
    rng: &mut SynthRng,
    out: &mut Vec<LidarPoint>,
) -> bool {
    let outline = a3_board().outline();
    let n = lidar_from_board.rotation * Vector3::z();
    let d = n.dot(&lidar_from_board.translation.vector);
    let board_from_lidar = lidar_from_board.inverse();
    let a = beams.azimuth(column);
    let mut hit = false;
    for &alt in &beams.altitudes_rad {
        let (o, b) = beams.beam(alt, a);
        let c = n.dot(&b);
        if c.abs() < MIN_BEAM_INCIDENCE_COS {
            continue;
        }
        let rho = (d - n.dot(&o)) / c;
        if rho <= 0.0 {
            continue;
        }
        if !inside_outline(
            &(board_from_lidar * Point3::from(o + b * rho)),
            &outline,
            0.0,
        ) {
            continue;
        }
        let range = rho + rng.normal() * SIGMA_RANGE_M;
        out.push(LidarPoint {
            p_in_lidar: o + b * range,
            beam_origin_in_lidar: o,
            beam_direction_in_lidar: b,
            range_m: range,
        });
        hit = true;
    }
    hit
}

/// Holds of 1–3 s, moves of 0.5–2 s between them, from the solver's synthetic scene poses.
fn make_stream(seed: u64, holds: usize, hold_s: [f64; 2]) -> Stream {
    make_stream_with(
        seed,
        holds,
        hold_s,
        [TREMOR_RAD, TREMOR_M],
        Vector3::zeros(),
    )
}

/// [`make_stream`] with the tremor amplitudes `[rad, m]` per axis, and a drift of the board along
/// `drift_m_per_s` (board frame) during the holds (a slow move the tracker must not take for a
/// hold).
fn make_stream_with(
    seed: u64,
    holds: usize,
    hold_s: [f64; 2],
    tremor: [f64; 2],
    drift_m_per_s: Vector3<f64>,
) -> Stream {
    let mut rng = SynthRng::new(seed);
    let camera = PinholeCamera::default_automotive();
    let truth = random_extrinsic(&mut rng);
    let cfg = SceneConfig {
        poses: holds,
        distance_m: [1.0, 3.0],
        ..SceneConfig::a3_default()
    };
    let scene = simulate(&cfg, &camera, &truth, &mut rng).unwrap();
    let mut segments = Vec::new();
    let mut t = HOST_T0_NS;
    let poses = &scene.camera_from_board;
    for (i, pose) in poses.iter().enumerate() {
        let dur = (rng.range(hold_s[0], hold_s[1]) * 1e9) as u64;
        segments.push(Segment {
            start_ns: t,
            end_ns: t + dur,
            from: *pose,
            to: *pose,
            hold: true,
        });
        t += dur;
        let next = poses.get(i + 1).unwrap_or(&poses[0]);
        let dur = (rng.range(0.5, 2.0) * 1e9) as u64;
        segments.push(Segment {
            start_ns: t,
            end_ns: t + dur,
            from: *pose,
            to: *next,
            hold: false,
        });
        t += dur;
    }
    let end = t;
    let timeline = Timeline {
        segments: segments.clone(),
        tremor_phase: std::array::from_fn(|_| rng.range(0.0, std::f64::consts::TAU)),
        tremor_hz: std::array::from_fn(|_| rng.range(6.0, 12.0)),
        tremor,
        drift_m_per_s,
    };
    // Camera: 30 fps with a little jitter, 5 % of frames without a detection.
    let mut camera_frames = Vec::new();
    let mut tf = HOST_T0_NS;
    while tf < end {
        let t_frame = tf + (rng.uniform() * 1e6) as u64;
        let board = match timeline.pose(t_frame) {
            Some(p) if rng.uniform() > 0.05 => detect(&camera, &p, &mut rng),
            _ => None,
        };
        camera_frames.push(CameraDetection {
            host_time_ns: t_frame,
            board,
        });
        tf += FRAME_PERIOD_NS;
    }
    // LiDAR: the sensor clock started a while ago; host = sensor + offset0 + drift·(s − s0).
    let sensor_s0 = (rng.range(5.0, 5000.0) * 1e9) as u64;
    let offset0_ns = i128::from(HOST_T0_NS) - i128::from(sensor_s0) + rng.range(-1e7, 1e7) as i128;
    let host_of = |s: u64| -> u64 {
        (i128::from(s) + offset0_ns + (DRIFT * (s - sensor_s0) as f64) as i128) as u64
    };
    let beams = BeamModel::ouster_like_128();
    let column_ns = SCAN_PERIOD_NS as f64 / COLUMNS as f64;
    let mut scans = Vec::new();
    let mut s_scan = sensor_s0;
    while host_of(s_scan) < end {
        let col_sensor = |c: usize| s_scan + (c as f64 * column_ns) as u64;
        // Columns near the board: those whose azimuth is within 25° of the board centre's at
        // mid-scan (the A3 sheet spans < 25° from 1 m).
        let mid = timeline.pose(host_of(col_sensor(COLUMNS / 2)));
        let mut points = Vec::new();
        let mut cols = Vec::new();
        if let Some(mid) = mid {
            let centre = truth.inverse() * (mid * Point3::new(0.14, 0.08, 0.0));
            let az = centre.y.atan2(centre.x);
            for c in 0..COLUMNS {
                let da = (beams.azimuth(c) - az + std::f64::consts::PI)
                    .rem_euclid(2.0 * std::f64::consts::PI)
                    - std::f64::consts::PI;
                if da.abs() > 25_f64.to_radians() {
                    continue;
                }
                let Some(pose) = timeline.pose(host_of(col_sensor(c))) else {
                    continue;
                };
                if cast_column(&beams, c, &(truth.inverse() * pose), &mut rng, &mut points) {
                    cols.push(col_sensor(c));
                }
            }
        }
        let packets: Vec<PacketTime> = (0..COLUMNS / COLUMNS_PER_PACKET)
            .map(|p| {
                let s = col_sensor(p * COLUMNS_PER_PACKET + COLUMNS_PER_PACKET - 1);
                let delay = MIN_DELAY_NS - MEAN_EXTRA_DELAY_NS * (1.0 - rng.uniform()).ln();
                let spike = if rng.uniform() < 0.01 {
                    rng.range(5e6, 50e6)
                } else {
                    0.0
                };
                PacketTime {
                    sensor_ns: s,
                    host_ns: host_of(s) + (delay + spike) as u64,
                }
            })
            .collect();
        // 3 % of scans lose the board in the extractor.
        let board = (points.len() >= 3 && rng.uniform() > 0.03)
            .then(|| fit_lidar_plane(&points, SIGMA_RANGE_M))
            .flatten()
            .map(|plane| ScanBoard {
                column_sensor_ns: cols,
                points,
                edge_points: Vec::new(),
                plane,
                sigma_range_m: SIGMA_RANGE_M,
            });
        let (Some(first), Some(last)) = (packets.first().copied(), packets.last().copied()) else {
            unreachable!()
        };
        // The extractor hands the scan over 5 ms after its last packet.
        scans.push((
            last.host_ns + 5_000_000,
            LidarBoardScan {
                first_packet: first,
                last_packet: last,
                board,
            },
            packets,
        ));
        s_scan += SCAN_PERIOD_NS;
    }
    Stream {
        camera: camera_frames,
        scans,
        holds: segments.into_iter().filter(|s| s.hold).collect(),
        camera_from_lidar: truth,
        sensor_s0,
        offset0_ns,
    }
}

/// Feeds both streams in arrival order; every packet goes to the clock before its scan.
fn run_tracker(stream: &Stream, config: HoldConfig) -> (Vec<Observation>, HoldTracker) {
    let mut tracker = HoldTracker::new(&a3_board(), config);
    let mut out = Vec::new();
    let mut scans = stream.scans.iter().peekable();
    for frame in &stream.camera {
        while let Some((arrival, scan, packets)) = scans.peek() {
            if *arrival > frame.host_time_ns {
                break;
            }
            for p in packets {
                tracker.observe_packet(*p);
            }
            out.extend(tracker.push_scan(scan.clone()));
            scans.next();
        }
        out.extend(tracker.push_camera(frame.clone()));
    }
    for (_, scan, packets) in scans {
        for p in packets {
            tracker.observe_packet(*p);
        }
        out.extend(tracker.push_scan(scan.clone()));
    }
    out.extend(tracker.finish());
    (out, tracker)
}

/// `eᵀ Σ⁻¹ e` for a 6-vector.
fn nees6(e: &Vector6<f64>, cov: &Matrix6<f64>) -> f64 {
    e.dot(&(cov.try_inverse().unwrap() * e))
}

#[test]
fn one_observation_per_hold_matching_the_truth() {
    let mut camera_nees = Vec::new();
    let mut lidar_nees = Vec::new();
    let mut sigma_ratio = Vec::new();
    let mut straddling = 0;
    for seed in 0..12u64 {
        let stream = make_stream(seed, 4, [1.0, 3.0]);
        let (obs, tracker) = run_tracker(&stream, HoldConfig::default());
        if obs.len() != stream.holds.len() {
            for o in &obs {
                eprintln!("obs at {:.3}", (o.host_time_ns - HOST_T0_NS) as f64 * 1e-9);
            }
            for h in &stream.holds {
                eprintln!(
                    "hold {:.3}..{:.3}",
                    (h.start_ns - HOST_T0_NS) as f64 * 1e-9,
                    (h.end_ns - HOST_T0_NS) as f64 * 1e-9
                );
            }
        }
        assert_eq!(
            obs.len(),
            stream.holds.len(),
            "seed {seed}: {} observations for {} holds ({:?})",
            obs.len(),
            stream.holds.len(),
            tracker.stats()
        );
        for (o, hold) in obs.iter().zip(&stream.holds) {
            // Each observation lies inside its hold (so none came from a move).
            assert!(
                o.host_time_ns >= hold.start_ns && o.host_time_ns < hold.end_ns,
                "seed {seed}: observation at {} outside its hold {}..{}",
                o.host_time_ns,
                hold.start_ns,
                hold.end_ns
            );
            // Camera side: within its covariance of the hold's pose (tremor is zero-mean
            // over the hold and well inside the allowance).
            let e = left_delta(&hold.from, &o.camera_from_board);
            camera_nees.push(nees6(&e, &o.camera_from_board_covariance));
            sigma_ratio.push(o.sigma_px / SIGMA_PX);
            // LiDAR side: the refitted plane against the true one, in the plane's tangent
            // coordinates (two normal angles and d).
            let lidar_from_board = stream.camera_from_lidar.inverse() * hold.from;
            let n_true = lidar_from_board.rotation * Vector3::z();
            let d_true = n_true.dot(&lidar_from_board.translation.vector);
            let (n_true, d_true) = if d_true < 0.0 {
                (-n_true, -d_true)
            } else {
                (n_true, d_true)
            };
            let p = &o.lidar_plane;
            let (e1, e2) = crate::solve::plane::tangent_basis(&p.normal);
            let r = Vector3::new(
                (n_true - p.normal).dot(&e1),
                (n_true - p.normal).dot(&e2),
                d_true - p.d_m,
            );
            let mut m = nalgebra::Matrix4x3::zeros();
            m.fixed_view_mut::<3, 1>(0, 0).copy_from(&e1);
            m.fixed_view_mut::<3, 1>(0, 1).copy_from(&e2);
            m.m43 = 1.0;
            let cov3 = m.transpose() * p.covariance * m;
            lidar_nees.push(r.dot(&(cov3.try_inverse().unwrap() * r)));
        }
        straddling += tracker.stats().scans_straddling_motion;
        // The clock: within the minimum delay's scale of offset + delay_min at the end.
        let last_sensor = stream.scans.last().unwrap().1.last_packet.sensor_ns;
        let err = tracker.clock().offset_ns(last_sensor).unwrap() - stream.true_offset(last_sensor);
        assert!(
            (err as f64 - MIN_DELAY_NS).abs() < 0.25 * MIN_DELAY_NS,
            "seed {seed}: offset error {err} ns (min delay {MIN_DELAY_NS} ns), drift {} ppm, steps {}, samples {}",
            tracker.clock().drift_ppm(),
            tracker.clock().steps_detected(),
            tracker.clock().samples()
        );
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "camera NEES/6 mean {:.2} max {:.2}; lidar NEES/3 mean {:.2} max {:.2}; σ_mean/σ mean {:.3}",
        mean(&camera_nees) / 6.0,
        max(&camera_nees) / 6.0,
        mean(&lidar_nees) / 3.0,
        max(&lidar_nees) / 3.0,
        mean(&sigma_ratio)
    );
    // Scans during motion at the holds' ends were met and left out (the LiDAR NEES below
    // shows they were not used). The default tremor allowance (3 mm) takes the first ~0.1 s of
    // these slow-starting moves as still, so the straddling scans show with a 1 mm allowance.
    let tight = HoldConfig {
        tremor_translation_m: 0.001,
        ..HoldConfig::default()
    };
    for seed in 0..4u64 {
        let (_, t) = run_tracker(&make_stream(seed, 4, [1.0, 3.0]), tight);
        straddling += t.stats().scans_straddling_motion;
    }
    assert!(straddling > 0);
    // 99.99 % points of χ²₆ and χ²₃ per observation, and the means not above 1 by more than the
    // tremor explains.
    assert!(max(&camera_nees) < 27.9, "camera NEES {camera_nees:?}");
    assert!(max(&lidar_nees) < 21.1, "lidar NEES {lidar_nees:?}");
    assert!(
        mean(&camera_nees) / 6.0 < 1.5,
        "camera NEES {camera_nees:?}"
    );
    assert!(mean(&lidar_nees) / 3.0 < 1.5, "lidar NEES {lidar_nees:?}");
    // The corner noise here is independent per frame: averaging 30+ frames shrinks it by ≈ √N
    // (the residual-based σ sees that), never below the floor.
    assert!(mean(&sigma_ratio) < 0.4, "{sigma_ratio:?}");
    assert!(
        sigma_ratio
            .iter()
            .all(|&r| r >= MIN_MEAN_CORNER_SIGMA_PX / SIGMA_PX - 1e-12)
    );
}

#[test]
fn holds_shorter_than_the_minimum_give_nothing() {
    for seed in 20..24u64 {
        let stream = make_stream(seed, 3, [0.2, 0.4]);
        let (obs, tracker) = run_tracker(&stream, HoldConfig::default());
        assert!(obs.is_empty(), "seed {seed}: {:?}", tracker.stats());
    }
}

#[test]
fn a_hold_the_lidar_never_saw_gives_nothing() {
    let mut stream = make_stream(30, 3, [1.0, 2.0]);
    let hold = stream.holds[1].clone();
    // The extractor lost the board for the whole second hold.
    for (_, scan, _) in &mut stream.scans {
        if scan.first_packet.host_ns > hold.start_ns - 200_000_000
            && scan.last_packet.host_ns < hold.end_ns + 200_000_000
        {
            scan.board = None;
        }
    }
    let (obs, tracker) = run_tracker(&stream, HoldConfig::default());
    assert_eq!(obs.len(), 2, "{:?}", tracker.stats());
    assert!(
        obs.iter()
            .all(|o| o.host_time_ns < hold.start_ns || o.host_time_ns > hold.end_ns)
    );
    assert_eq!(tracker.stats().holds_without_lidar, 1);
}

#[test]
fn a_long_hold_gives_one_observation() {
    let stream = make_stream(40, 2, [9.0, 10.0]);
    let (obs, tracker) = run_tracker(&stream, HoldConfig::default());
    assert_eq!(obs.len(), 2, "{:?}", tracker.stats());
}

/// A frame of the board with the given corner pixels and a PnP on them.
fn frame_with(camera: &PinholeCamera, t_ns: u64, corners: Vec<Corner>) -> TimedFrame {
    let board = a3_board();
    let points: Vec<Point3<f64>> = corners
        .iter()
        .map(|c| board.corner(c.index[0] as usize, c.index[1] as usize))
        .collect();
    let pixels: Vec<Vector2<f64>> = corners.iter().map(|c| c.pixel).collect();
    let pose =
        estimate_board_pose(camera, &points, &pixels, PixelNoise::SigmaPx(SIGMA_PX)).unwrap();
    TimedFrame {
        t_ns,
        board: FrameBoard { corners, pose },
    }
}

#[test]
fn averaging_shrinks_only_the_noise_that_changes_between_frames() {
    let camera = PinholeCamera::default_automotive();
    let pose = Isometry3::new(
        Vector3::new(-0.14, -0.08, 2.0),
        Vector3::new(0.3, -0.2, 0.05),
    );
    let floor = HoldConfig::default().systematic_variance_fraction;
    for seed in 0..6u64 {
        let mut rng = SynthRng::new(500 + seed);
        // Fully systematic: the detector makes the same error in every frame.
        let fixed = project_corners(&camera, &pose, &mut rng).unwrap();
        let same: Vec<TimedFrame> = (0..30)
            .map(|k| frame_with(&camera, k * FRAME_PERIOD_NS, fixed.clone()))
            .collect();
        let refs: Vec<&TimedFrame> = same.iter().collect();
        let avg = average_frames(&refs, floor, &Point3::origin()).unwrap();
        // Not shrunk by averaging (√30 would be 0.18×); the median-based scale of 80 residual
        // components is within ±40 % of the truth at 3σ.
        assert!(
            (avg.sigma_px / SIGMA_PX - 1.0).abs() < 0.4,
            "seed {seed}: {}",
            avg.sigma_px
        );
        // Independent per frame: σ²/N.
        let fresh: Vec<TimedFrame> = (0..30)
            .map(|k| {
                let c = project_corners(&camera, &pose, &mut rng).unwrap();
                frame_with(&camera, k * FRAME_PERIOD_NS, c)
            })
            .collect();
        let refs: Vec<&TimedFrame> = fresh.iter().collect();
        let avg = average_frames(&refs, floor, &Point3::origin()).unwrap();
        let expected = SIGMA_PX * (1.0f64 / 30.0).sqrt();
        assert!(
            (avg.sigma_px / expected - 1.0).abs() < 0.4,
            "seed {seed}: σ_mean {} expected ≈ {expected}",
            avg.sigma_px
        );
        // The mean pose is closer to the truth than a typical frame, within its covariance.
        let e = left_delta(&pose, &avg.camera_from_board);
        assert!(nees6(&e, &avg.covariance) < 22.5, "seed {seed}");
    }
}

/// End to end: the tracker's observations through the closed form and the ML adjustment give
/// the true extrinsic within the reported covariance, and the ML's re-estimated corner noise
/// agrees with the observations' σ (the residual-based σ of the averaged corners).
#[test]
fn observations_from_streams_solve_to_the_true_extrinsic() {
    use crate::solve::closed_form::closed_form;
    use crate::solve::ml::{MlConfig, solve_ml};
    let camera = PinholeCamera::default_automotive();
    let mut nees = Vec::new();
    let mut cam_factors = Vec::new();
    for seed in 60..64u64 {
        let stream = make_stream(seed, 8, [1.0, 2.0]);
        let (obs, tracker) = run_tracker(&stream, HoldConfig::default());
        assert_eq!(obs.len(), 8, "seed {seed}: {:?}", tracker.stats());
        let start = closed_form(&obs).unwrap();
        let ml = solve_ml(&camera, &a3_board(), &obs, &start, &MlConfig::default()).unwrap();
        let e = left_delta(&stream.camera_from_lidar, &ml.camera_from_lidar);
        let n = nees6(&e, &ml.covariance);
        eprintln!(
            "seed {seed}: rot err {:.4}°, trans err {:.2} mm, NEES/6 {:.2}, noise factors cam {:.2} lidar {:.2}",
            e.fixed_rows::<3>(0).norm().to_degrees(),
            e.fixed_rows::<3>(3).norm() * 1e3,
            n / 6.0,
            ml.camera_noise_factor,
            ml.lidar_noise_factor
        );
        nees.push(n);
        cam_factors.push(ml.camera_noise_factor);
    }
    assert!(nees.iter().all(|&n| n < 27.9), "{nees:?}");
    // Within 20 % of the σ the hold reported, on every seed.
    assert!(
        cam_factors.iter().all(|f| (0.8..1.25).contains(f)),
        "{cam_factors:?}"
    );
}

/// The averaged corners' σ on real renders (the simulator's lens, noise, blur and per-frame
/// lighting changes) through the real detector and PnP, against the renderer's exact corners:
/// the σ the hold reports matches the actual error of the averaged corners, and the hold's pose
/// is within its covariance of the truth. (The ML adjustment re-estimates the corner noise from
/// the same kind of residuals, so an honest σ here is what makes its noise factor ≈ 1.)
#[test]
fn averaged_corner_sigma_is_honest_on_renders() {
    use crate::pipeline::camera::CameraStage;
    use crate::sim::recording::{Settings, camera_model};
    use crate::sim::render::{Appearance, Scene, render};
    let board = a3_board();
    let lens = camera_model(&Settings {
        size: [640, 400],
        ..Settings::default()
    })
    .unwrap();
    let stage = CameraStage::new(Box::new(lens.clone()), board.clone(), Default::default());
    let (mut err_sq, mut err_n, mut sigma_sq, mut holds) = (0.0, 0usize, 0.0, 0usize);
    let mut abs_err: Vec<f64> = Vec::new();
    let mut nees = Vec::new();
    for seed in 0..6u64 {
        let mut rng = SynthRng::new(900 + seed);
        let depth = 1.3 + 1.0 * rng.uniform();
        let tilt = Vector3::new(rng.normal() * 0.3, rng.normal() * 0.3, rng.normal() * 0.1);
        let [x0, y0, x1, y1] = board.outline();
        let centre = Vector3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0);
        let rot = nalgebra::UnitQuaternion::from_scaled_axis(tilt);
        let target = Vector3::new(0.3 * rng.normal(), 0.2 * rng.normal(), depth);
        let pose = Isometry3::from_parts((target - rot * centre).into(), rot);
        let mut frames = Vec::new();
        let mut truth = BTreeMap::new();
        for k in 0..6u64 {
            let mut look = Appearance {
                black_level: 25.0 + 15.0 * rng.uniform(),
                white_level: 190.0 + 40.0 * rng.uniform(),
                background_level: 90.0 + 60.0 * rng.uniform(),
                light_gradient: [0.2 * rng.uniform() - 0.1, 0.2 * rng.uniform() - 0.1],
                vignetting: 0.15,
                defocus_sigma_px: 0.6,
                noise_sigma: 2.0,
                supersampling: 4,
                seed: 77 * seed + k,
                ..Appearance::default()
            };
            // The simulator's hands: gripping the outline's left and right edges.
            let ymid = 0.5 * (y0 + y1);
            for (x, inward) in [(x0, 0.05), (x1, -0.05)] {
                let g = lens.project(&(pose * Point3::new(x, ymid, 0.0)).coords);
                let i = lens.project(&(pose * Point3::new(x + inward, ymid, 0.0)).coords);
                if let (Some(g), Some(i)) = (g, i) {
                    let size = ((i - g).norm() * 1.6).max(4.0);
                    let ang = (i.y - g.y).atan2(i.x - g.x);
                    look.occluders
                        .extend(crate::sim::render::hand([g.x, g.y], size, ang, 75.0));
                }
            }
            let r = render(
                &Scene {
                    board: &board,
                    camera_from_board: pose,
                    lens: &lens,
                },
                &look,
            )
            .unwrap();
            for c in &r.corners {
                if let Some(p) = c.pixel {
                    truth.insert([c.index[0] as u32, c.index[1] as u32], p);
                }
            }
            let view = r.image.view().unwrap();
            let d = stage.process(k * FRAME_PERIOD_NS, &view).unwrap();
            if let Some(b) = d.board {
                frames.push(TimedFrame {
                    t_ns: d.host_time_ns,
                    board: b,
                });
            }
        }
        if frames.len() < 4 {
            continue;
        }
        let refs: Vec<&TimedFrame> = frames.iter().collect();
        let avg = average_frames(
            &refs,
            HoldConfig::default().systematic_variance_fraction,
            &Point3::origin(),
        )
        .unwrap();
        for c in &avg.corners {
            let e = c.pixel - truth[&c.index];
            err_sq += e.norm_squared();
            err_n += 2;
            abs_err.extend([e.x.abs(), e.y.abs()]);
        }
        sigma_sq += avg.sigma_px * avg.sigma_px;
        holds += 1;
        {
            let pts: Vec<Point3<f64>> = avg
                .corners
                .iter()
                .map(|c| board.corner(c.index[0] as usize, c.index[1] as usize))
                .collect();
            let px: Vec<Vector2<f64>> = avg.corners.iter().map(|c| c.pixel).collect();
            let refit = estimate_board_pose(&lens, &pts, &px, PixelNoise::FromResiduals).unwrap();
            eprintln!(
                "seed {seed}: frames {} σ frame {:.4} σ mean {:.4} refit σ {:.4}",
                frames.len(),
                frames[0].board.pose.sigma_px,
                avg.sigma_px,
                refit.sigma_px_estimated
            );
        }
        nees.push(nees6(
            &left_delta(&pose, &avg.camera_from_board),
            &avg.covariance,
        ));
    }
    assert!(holds >= 5, "the board was found in only {holds} of 6 holds");
    let actual_rms = (err_sq / err_n as f64).sqrt();
    abs_err.sort_unstable_by(f64::total_cmp);
    // The bulk's scale: median absolute error over the normal's 0.6745.
    let actual = abs_err[abs_err.len() / 2] / 0.6745;
    let reported = (sigma_sq / holds as f64).sqrt();
    let mean_nees = nees.iter().sum::<f64>() / nees.len() as f64;
    eprintln!(
        "averaged corners: error vs truth {actual:.4} px (median-based), {actual_rms:.4} px RMS; reported σ {reported:.4} px, ratio {:.2}; pose NEES/6 mean {:.2} ({nees:?})",
        actual / reported,
        mean_nees / 6.0
    );
    assert!(
        (0.75..1.33).contains(&(actual / reported)),
        "actual {actual:.4} px vs reported {reported:.4} px"
    );
    assert!(mean_nees / 6.0 < 2.0, "{nees:?}");
}

/// The within-hold scatter measures the tremor: pooled over the holds, the camera frames' and the
/// LiDAR scans' scatter beyond their own noise against the truth's per-sample variance (a sinusoid
/// of amplitude `a` has variance `a²/2`; the offset at the board's centre `c` adds the tilts'
/// lever arm `|c|`), and nearly nothing for a still board.
#[test]
fn within_hold_scatter_measures_the_tremor() {
    let centre = Point3::new(0.16, 0.10, 0.0);
    for (tremor, seeds) in [([0.001, 0.001], 10..13), ([0.0, 0.0], 20..22)] {
        let truth_tilt = tremor[0] * tremor[0] / 2.0;
        let truth_offset = tremor[1] * tremor[1] / 2.0 + truth_tilt * centre.coords.norm_squared();
        for seed in seeds {
            let stream = make_stream_with(seed, 5, [1.5, 3.0], tremor, Vector3::zeros());
            let (obs, _) = run_tracker(&stream, HoldConfig::default());
            assert!(obs.len() >= 4, "seed {seed}: {} observations", obs.len());
            let samples: Vec<_> = obs
                .iter()
                .map(|o| (o.camera_scatter.samples, o.lidar_scatter.samples))
                .collect();
            assert!(
                samples.iter().all(|(c, l)| *c >= 10 && *l >= 3),
                "seed {seed}: {samples:?}"
            );
            let m = crate::solve::ml::MeasuredTremor::pooled(&obs);
            // The estimate is a difference of the scatter and the noise: its own sampling error
            // is √(2/dof) of the scatter (pooled over the holds' n − 1 degrees of freedom).
            let tolerance = |pick: fn(&Observation) -> (u32, f64, f64), truth: f64| {
                let (mut dof, mut raw) = (0.0, 0.0);
                for o in &obs {
                    let (n, tilt, offset) = pick(o);
                    let k = f64::from(n) - 1.0;
                    dof += k;
                    raw += k * if truth.is_nan() { tilt } else { offset };
                }
                3.0 * (2.0 / dof).sqrt() * raw / dof
            };
            let cam = |o: &Observation| {
                let s = o.camera_scatter;
                (s.samples, s.tilt_variance_rad2, s.offset_variance_m2)
            };
            let lid = |o: &Observation| {
                let s = o.lidar_scatter;
                (s.samples, s.tilt_variance_rad2, s.offset_variance_m2)
            };
            let checks = [
                (
                    "camera tilt",
                    m.camera_tilt_variance_rad2,
                    truth_tilt,
                    tolerance(cam, f64::NAN),
                ),
                (
                    "camera offset",
                    m.camera_offset_variance_m2,
                    truth_offset,
                    tolerance(cam, 0.0),
                ),
                (
                    "lidar tilt",
                    m.lidar_tilt_variance_rad2,
                    truth_tilt,
                    tolerance(lid, f64::NAN),
                ),
                (
                    "lidar offset",
                    m.lidar_offset_variance_m2,
                    truth_offset,
                    tolerance(lid, 0.0),
                ),
            ];
            for (name, got, truth, sampling) in checks {
                eprintln!("seed {seed} {name}: {got:.3e} vs truth {truth:.3e} (± {sampling:.1e})");
                // The LiDAR's 10 Hz scans alias a tremor near 10 Hz into a constant: they may
                // see less of it than the truth, never (beyond sampling) more.
                let low = if name.starts_with("lidar") {
                    0.0
                } else {
                    0.6 * truth - sampling
                };
                assert!(
                    got >= low && got <= 1.4 * truth + sampling,
                    "seed {seed}: {name} {got:e} vs truth {truth:e} (sampling ± {sampling:e})"
                );
            }
        }
    }
}

/// Holds under a few millimetres of tremor: at 0, 1, 3 and 5 mm amplitude per axis (a
/// sinusoid of 6–12 Hz on each axis, the rotation's 0.35 mrad per mm), every hold of the truth
/// gives exactly one observation inside it, and its averaged pose is within a fraction of the
/// tremor of the hold's pose.
#[test]
fn holds_are_found_under_a_few_mm_of_tremor() {
    for tremor_mm in [0.0, 1.0, 3.0, 5.0] {
        let tremor = [0.00035 * tremor_mm, 0.001 * tremor_mm];
        for seed in 60..64u64 {
            let stream = make_stream_with(seed, 4, [1.0, 3.0], tremor, Vector3::zeros());
            let (obs, tracker) = run_tracker(&stream, HoldConfig::default());
            let mut found = vec![0usize; stream.holds.len()];
            for o in &obs {
                let hold = stream
                    .holds
                    .iter()
                    .position(|h| o.host_time_ns >= h.start_ns && o.host_time_ns < h.end_ns);
                let Some(k) = hold else {
                    panic!("tremor {tremor_mm} mm, seed {seed}: an observation outside every hold");
                };
                found[k] += 1;
                let h = &stream.holds[k];
                let c = Point3::new(0.16, 0.10, 0.0);
                let off = (o.camera_from_board * c - h.from * c).norm();
                // The mean of ≥ 15 frames of a sinusoid keeps well under its amplitude.
                assert!(
                    off < 0.002 + 0.5e-3 * tremor_mm,
                    "tremor {tremor_mm} mm, seed {seed}: averaged pose {off} m off the hold's"
                );
            }
            assert!(
                found.iter().all(|&f| f == 1),
                "tremor {tremor_mm} mm, seed {seed}: observations per hold {found:?} ({:?})",
                tracker.stats()
            );
        }
    }
}

/// A board moved slowly, with 1 mm of tremor, is a slow move, not a hold: no observation comes
/// from it. Across the image at 2 cm/s (a smear of 3–6 cm over a hold); along its normal, the
/// depth a PnP measures worst (several mm per frame at 3 m), at 5 cm/s. (At 1 cm/s a far board's
/// 0.5 s stretch drifts by 5 mm, within the 30 fps PnP's noise: such a stretch can pass.)
#[test]
fn a_slow_move_is_not_a_hold() {
    for velocity in [
        Vector3::new(0.02, 0.0, 0.0),
        Vector3::new(0.0, 0.02, 0.0),
        Vector3::new(0.0, 0.0, 0.05),
    ] {
        for seed in 70..73u64 {
            let stream = make_stream_with(seed, 4, [1.5, 3.0], [0.00035, 0.001], velocity);
            let (obs, tracker) = run_tracker(&stream, HoldConfig::default());
            let stats = tracker.stats();
            assert!(
                obs.is_empty(),
                "{velocity:?} m/s, seed {seed}: {} observations from slow moves ({stats:?})",
                obs.len()
            );
            assert!(
                stats.drifting_runs > 0,
                "{velocity:?} m/s, seed {seed}: {stats:?}"
            );
        }
    }
}

/// The stop rule predicts what the solve reports: with 2 mm of tremor, the coverage's predicted
/// 1σ of the accepted set (with the hold disagreement and the measured tremor integrated out of
/// each hold, as the ML covariance has them) against the final ML solve's, per axis, within
/// ×/÷ 1.35 — where the information without them predicts up to several times smaller σ.
#[test]
fn predicted_sigma_matches_the_final_solve() {
    use crate::solve::coverage::{Coverage, CoverageConfig, observation_information};
    let camera = PinholeCamera::default_automotive();
    let board = a3_board();
    let mut worst_nominal = 1.0_f64;
    for seed in 80..83u64 {
        let stream = make_stream_with(seed, 7, [1.0, 2.0], [0.0007, 0.002], Vector3::zeros());
        let (obs, _) = run_tracker(&stream, HoldConfig::default());
        let mut coverage = Coverage::new(CoverageConfig::default(), None);
        for o in obs {
            coverage.consider(&camera, &board, o);
        }
        let kept: Vec<Observation> = coverage.accepted().into_iter().cloned().collect();
        assert!(kept.len() >= 5, "seed {seed}: {} accepted", kept.len());
        let start = crate::solve::closed_form::closed_form(&kept).unwrap();
        let ml = crate::solve::ml::solve_ml(
            &camera,
            &board,
            &kept,
            &start,
            &crate::solve::ml::MlConfig::default(),
        )
        .unwrap();
        let predicted = coverage.predicted_covariance().unwrap();
        let nominal: Matrix6<f64> = kept
            .iter()
            .map(|o| observation_information(&camera, &board, o, &ml.camera_from_lidar).unwrap())
            .sum::<Matrix6<f64>>()
            .try_inverse()
            .unwrap();
        for k in 0..6 {
            let ratio = (predicted[(k, k)] / ml.covariance[(k, k)]).sqrt();
            let nominal_ratio = (nominal[(k, k)] / ml.covariance[(k, k)]).sqrt();
            worst_nominal = worst_nominal.min(nominal_ratio);
            eprintln!(
                "seed {seed} axis {k}: predicted/final σ {ratio:.2} (without Q {nominal_ratio:.2})"
            );
            assert!(
                (1.0 / 1.35..1.35).contains(&ratio),
                "seed {seed} axis {k}: predicted σ {ratio} × the final solve's"
            );
        }
    }
    eprintln!(
        "without the disagreement the prediction is down to {worst_nominal:.2} × the solve's σ"
    );
}

/// The drift test's threshold is Hotelling's T²(3, m) at 95 %: the table's values where they
/// are known, decreasing to χ²₃'s 7.81 with many frames.
#[test]
fn flat_threshold_is_hotellings_t2() {
    // 3m/(m−2)·F(3, m−2): m = 8 → 4·4.76, m = 22 → 3.3·3.10.
    assert!((flat_threshold_3dof(8.0).unwrap() - 19.04).abs() < 0.01);
    assert!((flat_threshold_3dof(22.0).unwrap() - 10.23).abs() < 0.01);
    assert!(flat_threshold_3dof(2.5).is_none());
    let mut last = f64::INFINITY;
    for m in 3..2000 {
        let t = flat_threshold_3dof(f64::from(m)).unwrap();
        assert!(t < last && t > FLAT_CHI2_3DOF, "m {m}: {t}");
        last = t;
    }
    assert!(last - FLAT_CHI2_3DOF < 0.05, "{last}");
}

/// A truly still run (anisotropic, correlated noise about a fixed centre, as a far board's PnP
/// gives) is judged drifting about 5 % of the time whatever its length — with χ²₃'s threshold a
/// 10-frame run was judged drifting in about a third of the trials and its hold was lost.
#[test]
fn still_runs_are_judged_drifting_about_five_percent_of_the_time() {
    let mut rng = SynthRng::new(77);
    for frames in [8usize, 10, 15, 30] {
        let trials = 2000;
        let mut drifting = 0;
        for _ in 0..trials {
            let mut trend = Trend::default();
            for i in 0..frames {
                let (a, b, c) = (rng.normal(), rng.normal(), rng.normal());
                // 1 mm across the image, 6 mm in depth, correlated.
                let x = Vector3::new(0.001 * a, 0.001 * b, 0.006 * c + 0.002 * a);
                trend.push(i as f64 / 10.0, &x);
            }
            // An allowance of zero: only the significance decides.
            if trend.drifts((frames - 1) as f64 / 10.0, 0.0) {
                drifting += 1;
            }
        }
        let rate = f64::from(drifting) / f64::from(trials as u32);
        assert!((0.03..0.07).contains(&rate), "{frames} frames: {rate}");
    }
}

/// The lag-one statistic: the neighbouring products about the mean, in time order, with the
/// samples' spacing; left out for fewer than three samples or samples out of time order.
#[test]
fn scatter_carries_the_lag_one_sum_in_time_order() {
    let samples = [
        Vector3::new(1.0, 3.0, 0.5),
        Vector3::new(2.0, 1.0, -0.5),
        Vector3::new(4.0, 2.0, 1.5),
        Vector3::new(1.0, 2.0, 0.5),
    ];
    let times = [0u64, 100_000_000, 200_000_000, 300_000_000];
    let s = super::scatter_of(&samples, &times, &Vector3::zeros());
    let lag = s.lag_one.unwrap();
    let mean = samples.iter().sum::<Vector3<f64>>() / 4.0;
    let sum = |i: usize| -> f64 {
        samples
            .windows(2)
            .map(|w| (w[0][i] - mean[i]) * (w[1][i] - mean[i]))
            .sum()
    };
    assert!((lag.tilt_sum_rad2 - 0.5 * (sum(0) + sum(1))).abs() < 1e-12);
    assert!((lag.offset_sum_m2 - sum(2)).abs() < 1e-12);
    assert!((lag.sample_period_s - 0.1).abs() < 1e-12);
    let shuffled = [0u64, 200_000_000, 100_000_000, 300_000_000];
    assert_eq!(
        super::scatter_of(&samples, &shuffled, &Vector3::zeros()).lag_one,
        None
    );
    assert_eq!(
        super::scatter_of(&samples[..2], &times[..2], &Vector3::zeros()).lag_one,
        None
    );
    assert_eq!(s.samples, 4);
}

/// A scan inside a hold whose board is another plate (here the returns of a surface 20 % farther
/// along every beam: a wall behind the holder) is left out of the hold: the observation's plane
/// is the one the other scans give, not a blend of the two. Unmodified streams lose no scan.
#[test]
fn a_scan_of_another_plate_inside_a_hold_is_left_out() {
    for seed in 50..54u64 {
        let stream = make_stream(seed, 3, [1.5, 2.0]);
        let (clean, tracker) = run_tracker(&stream, HoldConfig::default());
        assert_eq!(tracker.stats().scans_off_the_hold, 0, "seed {seed}");
        let hold = stream.holds[1].clone();
        let mut spoiled = stream.clone();
        let inside: Vec<usize> = spoiled
            .scans
            .iter()
            .enumerate()
            .filter(|(_, (_, s, _))| {
                s.board.is_some()
                    && s.first_packet.host_ns > hold.start_ns + 300_000_000
                    && s.last_packet.host_ns + 300_000_000 < hold.end_ns
            })
            .map(|(k, _)| k)
            .collect();
        assert!(inside.len() >= 3, "seed {seed}: {} scans", inside.len());
        let k = inside[inside.len() / 2];
        let board = spoiled.scans[k].1.board.as_mut().unwrap();
        for p in &mut board.points {
            p.range_m *= 1.2;
            p.p_in_lidar = p.beam_origin_in_lidar + p.beam_direction_in_lidar * p.range_m;
        }
        board.plane = fit_lidar_plane(&board.points, SIGMA_RANGE_M).unwrap();
        let (obs, tracker) = run_tracker(&spoiled, HoldConfig::default());
        assert_eq!(tracker.stats().scans_off_the_hold, 1, "seed {seed}");
        assert_eq!(obs.len(), clean.len(), "seed {seed}");
        let in_hold =
            |o: &&Observation| o.host_time_ns > hold.start_ns && o.host_time_ns < hold.end_ns;
        let (a, b) = (
            clean.iter().find(in_hold).unwrap(),
            obs.iter().find(in_hold).unwrap(),
        );
        // One scan fewer moves the plane by its noise (a fraction of a millimetre); the blend
        // moved it by centimetres.
        assert!(
            (a.lidar_plane.d_m - b.lidar_plane.d_m).abs() < 2e-3,
            "seed {seed}: d {} vs {}",
            a.lidar_plane.d_m,
            b.lidar_plane.d_m
        );
    }
}
