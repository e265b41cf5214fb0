//! The extractor's border returns (`BoardDetection::edge_pixels`) against the simulator's truth:
//! each must be the board's last return before a grid neighbour that misses the sheet, so that
//! the true border crosses within one grid step outwards of it, as the ML adjustment's edge model
//! ([`planecal::solve::model`]) takes it.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use nalgebra::{Isometry3, Point3, Vector3};
use planecal::lidar::plane::SplitMix64;
use planecal::lidar::sim::{self, BeamModel, BoardMotion, Scene, SceneSpec, SensorSpec};
use planecal::lidar::{ExtractConfig, Extractor};

const META_128: &str = include_str!("../config/ouster/os1-128_v2.4.0_1024x10.json");

/// Where the beam `o + t u` meets the plane of `board_in_sensor`, board frame.
fn hit(
    board_in_sensor: &Isometry3<f64>,
    o: &Vector3<f64>,
    u: &Vector3<f64>,
) -> Option<Point3<f64>> {
    let inv = board_in_sensor.inverse();
    let (ol, ul) = (inv * Point3::from(*o), inv * u);
    (ul.z.abs() > 1e-9).then(|| ol + ul * (-ol.z / ul.z))
}

/// The inside distance of the true border from each border return, over the largest outward
/// shift to one of its four grid neighbours, for held boards without a person (nothing at the
/// rim but the board): (returns checked, returns farther inside than that step).
fn border_returns_beyond_one_step(dropout: f64, seeds: std::ops::Range<u64>) -> (usize, usize) {
    let beams = BeamModel::from_metadata_json(META_128, "os1-128").unwrap();
    let board = sim::a3_board();
    let [x0, y0, x1, y1] = board.outline_m.unwrap();
    let sides = [
        (Vector3::x(), x1),
        (-Vector3::x(), -x0),
        (Vector3::y(), y1),
        (-Vector3::y(), -y0),
    ];
    let spec = SceneSpec {
        person: false,
        board_range_m: (1.0, 3.0),
        motion: BoardMotion::Hold { tremor_m: 0.0 },
        ..SceneSpec::default()
    };
    let w = beams.width;
    let sensor = SensorSpec {
        dropout,
        columns: Some((w / 2 - w / 8, w / 2 + w / 8)),
        ..SensorSpec::default()
    };
    let mut ex = Extractor::new(&board, ExtractConfig::default());
    let (mut checked, mut beyond) = (0, 0);
    for seed in seeds {
        let mut rng = SplitMix64(seed.wrapping_mul(7919) ^ 0xed9e);
        let scene = Scene::random(&spec, &board, &mut rng);
        let s = sim::render(&scene, &board, &beams, &sensor, &mut rng);
        let Some(pose) = s.board_in_sensor else {
            continue;
        };
        let Some(d) = ex.extract(&s.scan.view(), None).unwrap() else {
            continue;
        };
        let scan = &s.scan;
        let (w, h) = (scan.width as isize, scan.height as isize);
        let beam = |i: usize| {
            let (o, u) = (scan.beam_origin_m[i], scan.beam_dir[i]);
            (
                Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64),
                Vector3::new(u[0] as f64, u[1] as f64, u[2] as f64),
            )
        };
        for &p in &d.edge_pixels {
            let p = p as usize;
            let (o, u) = beam(p);
            let Some(hp) = hit(&pose, &o, &u) else {
                continue;
            };
            let (row, col) = ((p / scan.width) as isize, (p % scan.width) as isize);
            let neighbours: Vec<Point3<f64>> = [(0, 1), (0, -1), (1, 0), (-1, 0)]
                .iter()
                .filter(|(dr, _)| (0..h).contains(&(row + dr)))
                .filter_map(|(dr, dc)| {
                    let q = ((row + dr) * w + (col + dc).rem_euclid(w)) as usize;
                    let (o, u) = beam(q);
                    hit(&pose, &o, &u)
                })
                .collect();
            // Its side: the one it is nearest outwards; returns within a step of another side
            // (a corner) are left out, as the model leaves them out.
            let dist: Vec<f64> = sides.iter().map(|(m, x)| m.dot(&hp.coords) - x).collect();
            let step = |m: &Vector3<f64>| {
                neighbours
                    .iter()
                    .map(|hq| m.dot(&(hq - hp)))
                    .fold(0.0f64, f64::max)
            };
            let k = (0..4).max_by(|&a, &b| dist[a].total_cmp(&dist[b])).unwrap();
            let corner = (0..4).any(|j| j != k && dist[j] > -step(&sides[j].0));
            if corner {
                continue;
            }
            checked += 1;
            if -dist[k] > step(&sides[k].0) + 1e-6 {
                beyond += 1;
            }
        }
    }
    (checked, beyond)
}

/// With many dropouts (5 % of the returns lost) no border return lies more than a grid step
/// inside the true border: a missing neighbour with a return beyond it is no evidence that the
/// board ends there (it may be a dropout on the board, and with the return beyond it lost too,
/// the return may lie anywhere inside). Before, when the return beyond the gap stood in for the
/// neighbour's, 417 of 2826 border returns did (these seeds); now 0 of 2312.
#[test]
fn border_returns_lie_within_a_step_of_the_true_border() {
    let (checked, beyond) = border_returns_beyond_one_step(0.05, 0..30);
    eprintln!("{beyond} of {checked} border returns beyond a step");
    assert!(checked > 2000, "{checked} border returns checked");
    assert_eq!(
        beyond, 0,
        "{beyond} of {checked} border returns beyond a step"
    );
}
