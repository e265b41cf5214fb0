//! Grid growing: from a seed quad of X-corner candidates, corner by corner, each new corner predicted
//! from its assigned neighbours.

use super::response::{Candidate, angle_diff_mod_pi};
use std::collections::{BTreeMap, VecDeque};

/// Longest distance between neighbouring corners, working-level pixels (the shortest depends on
/// the rings the candidates were found with: `Rings::min_step_px`).
const MAX_STEP_PX: f32 = 400.0;
/// Largest angle between the direction to a neighbour and an edge line of the corner, radians.
const MAX_NEIGHBOUR_ANGLE_RAD: f32 = 0.4;
/// Largest ratio of the two step lengths of a seed quad (perspective foreshortening).
const MAX_SEED_STEP_RATIO: f32 = 3.0;
/// Search radius around a predicted corner, as a fraction of the local step.
const PREDICTION_TOLERANCE_FRAC: f32 = 0.3;
/// Bucket size of the spatial index, working-level pixels.
const BUCKET_PX: f32 = 8.0;

/// A predicted position, the local step length, and the neighbour it was predicted from.
type Prediction = ((f32, f32), f32, (f32, f32));

/// One corner of a grown grid.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GridCorner {
    /// Grid index, not yet a board index.
    pub i: i32,
    pub j: i32,
    /// Position, pixels (working level until [`Grid::scaled`]).
    pub x: f64,
    pub y: f64,
    pub response: f32,
}

/// A grid of corners connected through their neighbours.
#[derive(Debug, Clone)]
pub(crate) struct Grid {
    pub corners: Vec<GridCorner>,
}

impl Grid {
    /// Positions in full-resolution pixels: working pixel x covers full pixels x·s .. x·s + s − 1,
    /// whose centre is (x + ½)·s − ½.
    pub fn scaled(&self, scale: usize) -> Grid {
        let s = scale as f64;
        Grid {
            corners: self
                .corners
                .iter()
                .map(|c| GridCorner {
                    x: (c.x + 0.5) * s - 0.5,
                    y: (c.y + 0.5) * s - 0.5,
                    ..*c
                })
                .collect(),
        }
    }
}

struct Index {
    buckets: BTreeMap<(i32, i32), Vec<usize>>,
}

impl Index {
    fn new(c: &[Candidate]) -> Self {
        let mut buckets: BTreeMap<(i32, i32), Vec<usize>> = BTreeMap::new();
        for (k, p) in c.iter().enumerate() {
            buckets.entry(bucket(p.x, p.y)).or_default().push(k);
        }
        Index { buckets }
    }

    /// Nearest candidate to (x, y) within `radius` that `ok` accepts.
    fn nearest(
        &self,
        c: &[Candidate],
        x: f32,
        y: f32,
        radius: f32,
        ok: impl Fn(usize) -> bool,
    ) -> Option<usize> {
        let (b0, b1) = (
            bucket(x - radius, y - radius),
            bucket(x + radius, y + radius),
        );
        let mut best: Option<(usize, f32)> = None;
        for bx in b0.0..=b1.0 {
            for by in b0.1..=b1.1 {
                let Some(list) = self.buckets.get(&(bx, by)) else {
                    continue;
                };
                for &k in list {
                    let Some(p) = c.get(k) else { continue };
                    let d2 = (p.x - x).powi(2) + (p.y - y).powi(2);
                    if d2 <= radius * radius && best.is_none_or(|(_, b)| d2 < b) && ok(k) {
                        best = Some((k, d2));
                    }
                }
            }
        }
        best.map(|(k, _)| k)
    }
}

fn bucket(x: f32, y: f32) -> (i32, i32) {
    (
        (x / BUCKET_PX).floor() as i32,
        (y / BUCKET_PX).floor() as i32,
    )
}

/// Whether the direction (dx, dy) runs along one of the candidate's edge lines.
fn along_axis(c: &Candidate, dx: f32, dy: f32) -> bool {
    let a = dy.atan2(dx);
    c.axes
        .iter()
        .any(|&ax| angle_diff_mod_pi(a, ax) < MAX_NEIGHBOUR_ANGLE_RAD)
}

/// Grows grids from up to `max_seeds` seeds (strongest candidates first); returns those with at least
/// `min_corners`, largest first, with neighbours at least `min_step_px` apart. Stops early once a
/// grid of `stop_at` corners is found.
pub(crate) fn grow_grids(
    cands: &[Candidate],
    min_step_px: f32,
    max_seeds: usize,
    min_corners: usize,
    stop_at: usize,
) -> Vec<Grid> {
    let index = Index::new(cands);
    let mut consumed = vec![false; cands.len()];
    let mut grids = Vec::new();
    let mut tried = 0;
    for seed in 0..cands.len() {
        if tried >= max_seeds {
            break;
        }
        if consumed.get(seed).copied().unwrap_or(true) {
            continue;
        }
        tried += 1;
        let Some(quad) = seed_quad(cands, &index, seed, min_step_px) else {
            continue;
        };
        let grid = grow(cands, &index, quad, min_step_px);
        if grid.len() >= min_corners {
            for &(_, k) in &grid {
                if let Some(c) = consumed.get_mut(k) {
                    *c = true;
                }
            }
            let full = grid.len() >= stop_at;
            grids.push(Grid {
                corners: grid
                    .iter()
                    .filter_map(|&((i, j), k)| {
                        cands.get(k).map(|c| GridCorner {
                            i,
                            j,
                            x: f64::from(c.x),
                            y: f64::from(c.y),
                            response: c.response,
                        })
                    })
                    .collect(),
            });
            if full {
                break;
            }
        }
    }
    grids.sort_by_key(|g| std::cmp::Reverse(g.corners.len()));
    grids
}

/// A seed: the candidate, its nearest neighbours along one direction of each edge line, and the
/// diagonal corner that closes the quad: indices for grid cells (0,0), (1,0), (0,1), (1,1).
fn seed_quad(c: &[Candidate], index: &Index, seed: usize, min_step_px: f32) -> Option<[usize; 4]> {
    let s = c.get(seed)?;
    let neighbour = |axis: f32, sign: f32| -> Option<usize> {
        let (ux, uy) = (sign * axis.cos(), sign * axis.sin());
        let mut best: Option<(usize, f32)> = None;
        for (k, q) in c.iter().enumerate() {
            if k == seed {
                continue;
            }
            let (dx, dy) = (q.x - s.x, q.y - s.y);
            let len = (dx * dx + dy * dy).sqrt();
            if !(min_step_px..=MAX_STEP_PX).contains(&len) {
                continue;
            }
            let cos = (dx * ux + dy * uy) / len;
            if cos < MAX_NEIGHBOUR_ANGLE_RAD.cos() || best.is_some_and(|(_, b)| len >= b) {
                continue;
            }
            if along_axis(q, dx, dy) {
                best = Some((k, len));
            }
        }
        best.map(|(k, _)| k)
    };
    let [a0, a1] = s.axes;
    for (sa, sb) in [(1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)] {
        let (Some(qa), Some(qb)) = (neighbour(a0, sa), neighbour(a1, sb)) else {
            continue;
        };
        let (pa, pb) = (c.get(qa)?, c.get(qb)?);
        let la = ((pa.x - s.x).powi(2) + (pa.y - s.y).powi(2)).sqrt();
        let lb = ((pb.x - s.x).powi(2) + (pb.y - s.y).powi(2)).sqrt();
        if la.max(lb) > MAX_SEED_STEP_RATIO * la.min(lb) {
            continue;
        }
        let (px, py) = (pa.x + pb.x - s.x, pa.y + pb.y - s.y);
        let tol = PREDICTION_TOLERANCE_FRAC * la.min(lb);
        let used = [seed, qa, qb];
        if let Some(qd) = index.nearest(c, px, py, tol, |k| !used.contains(&k)) {
            return Some([seed, qa, qb, qd]);
        }
    }
    None
}

/// Grows one grid from a seed quad; returns (cell, candidate) pairs.
fn grow(
    c: &[Candidate],
    index: &Index,
    quad: [usize; 4],
    min_step_px: f32,
) -> Vec<((i32, i32), usize)> {
    let mut cell_of: BTreeMap<(i32, i32), usize> = BTreeMap::new();
    let mut used: BTreeMap<usize, (i32, i32)> = BTreeMap::new();
    for (k, cell) in quad.iter().zip([(0, 0), (1, 0), (0, 1), (1, 1)]) {
        cell_of.insert(cell, *k);
        used.insert(*k, cell);
    }
    let pos = |cell_of: &BTreeMap<(i32, i32), usize>, i: i32, j: i32| -> Option<(f32, f32)> {
        cell_of
            .get(&(i, j))
            .and_then(|&k| c.get(k))
            .map(|p| (p.x, p.y))
    };
    let mut queue: VecDeque<(i32, i32)> = VecDeque::new();
    for &(i, j) in cell_of.keys() {
        for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
            queue.push_back((i + di, j + dj));
        }
    }
    while let Some((i, j)) = queue.pop_front() {
        if cell_of.contains_key(&(i, j)) {
            continue;
        }
        // Predictions: linear extrapolation along each of the four directions, and the
        // parallelogram rule in each of the four diagonal quadrants.
        let mut preds: Vec<Prediction> = Vec::new();
        for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
            if let (Some(p1), Some(p2)) = (
                pos(&cell_of, i - di, j - dj),
                pos(&cell_of, i - 2 * di, j - 2 * dj),
            ) {
                let step = (p1.0 - p2.0, p1.1 - p2.1);
                let len = (step.0 * step.0 + step.1 * step.1).sqrt();
                preds.push(((p1.0 + step.0, p1.1 + step.1), len, p1));
            }
        }
        for (di, dj) in [(1, 1), (1, -1), (-1, 1), (-1, -1)] {
            if let (Some(a), Some(b), Some(d)) = (
                pos(&cell_of, i - di, j),
                pos(&cell_of, i, j - dj),
                pos(&cell_of, i - di, j - dj),
            ) {
                let len = ((a.0 - d.0).powi(2) + (a.1 - d.1).powi(2))
                    .sqrt()
                    .min(((b.0 - d.0).powi(2) + (b.1 - d.1).powi(2)).sqrt());
                preds.push(((a.0 + b.0 - d.0, a.1 + b.1 - d.1), len, a));
            }
        }
        if preds.is_empty() {
            continue;
        }
        let n = preds.len() as f32;
        let px = preds.iter().map(|p| p.0.0).sum::<f32>() / n;
        let py = preds.iter().map(|p| p.0.1).sum::<f32>() / n;
        let step = preds.iter().map(|p| p.1).fold(f32::INFINITY, f32::min);
        let from = preds.first().map_or((px, py), |p| p.2);
        if step < min_step_px {
            continue;
        }
        let found = index.nearest(c, px, py, PREDICTION_TOLERANCE_FRAC * step, |k| {
            !used.contains_key(&k)
                && c.get(k)
                    .is_some_and(|q| along_axis(q, q.x - from.0, q.y - from.1))
        });
        if let Some(k) = found {
            cell_of.insert((i, j), k);
            used.insert(k, (i, j));
            for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                if !cell_of.contains_key(&(i + di, j + dj)) {
                    queue.push_back((i + di, j + dj));
                }
            }
        }
    }
    let mut out: Vec<((i32, i32), usize)> = cell_of.into_iter().collect();
    out.sort();
    out
}
