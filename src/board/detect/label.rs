//! Validation and labelling of a refined grid: which board corner each grid corner is, or a refusal.

use super::refine::{FloatImage, RefinedCorner};
use super::{DetectedCorner, Detection, DetectorConfig};
use crate::board::Board;
use nalgebra::Vector2;
use std::collections::BTreeMap;

/// Largest second difference along a row or column, as a fraction of the step: distortion bends
/// rows smoothly (well under 0.1 even for fisheye lenses at the working scale); a misassigned
/// corner breaks this.
const MAX_SECOND_DIFFERENCE_FRAC: f64 = 0.2;
/// Largest fraction of refined corners that validation may drop before the grid is refused.
const MAX_DROPPED_FRAC: f64 = 0.15;
/// Two corners closer than this fraction of the step are the same feature twice.
const MIN_SEPARATION_FRAC: f64 = 0.4;
/// Fewest adjacent square pairs that must agree with the alternating colour pattern.
const MIN_COLOUR_AGREEMENT: f64 = 0.9;
/// Radius of the patch sampled at a square's centre, as a fraction of the step.
const PATCH_FRAC: f64 = 0.15;
/// Where the outer squares' edge is probed, inside and outside it, in steps from the last corner line.
const EDGE_PROBE_INSIDE: f64 = 0.8;
const EDGE_PROBE_OUTSIDE: f64 = 1.2;
/// Assumed white margin beyond the outer squares when the board has no `outline_m`, squares.
const DEFAULT_MARGIN_SQUARES: f64 = 0.5;
/// Least grey-level step between an outer square and the margin for the edge to count as seen.
const MIN_EDGE_CONTRAST: f64 = 10.0;

/// Largest difference between the margin and the light square beside it, as a fraction of the
/// square contrast, in [`end_evidence`].
const END_MARGIN_LEVEL_FRAC: f64 = 0.25;
/// Fewest row (or column) ends on one boundary line that [`end_evidence`] must see the edge beyond.
const END_MIN_AGREEING: usize = 2;
/// Least difference between the background past the board's edge and the margin, as a fraction
/// of the square contrast, in [`end_evidence`].
const END_BACKGROUND_MIN_FRAC: f64 = 0.25;
/// Where [`end_evidence`] reads the background, in squares past the board's physical edge.
const END_BACKGROUND_PROBE_SQUARES: f64 = 0.35;
/// How far inward along a row [`end_evidence`] looks for the perpendicular step, squares.
const END_PERP_SEARCH_SQUARES: i32 = 3;

type Cell = (i32, i32);

/// One of the four handedness-preserving placements of the grid on the board.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Placement {
    /// Quarter turns.
    k: u8,
    /// Offset added after turning and shifting the grid to start at (0, 0).
    oc: i32,
    or: i32,
}

/// Why a grid was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Refusal {
    /// The grid is a board, but more than one placement on the board fits what is visible: a
    /// grid with more corners (the small rings see corners closer to an occluder) may settle it.
    NotUnique { placements: usize },
    /// Anything else.
    Invalid(String),
}

impl From<String> for Refusal {
    fn from(reason: String) -> Self {
        Refusal::Invalid(reason)
    }
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::NotUnique { placements } => write!(
                f,
                "labelling not unique: {placements} placements on the board fit what is visible"
            ),
            Refusal::Invalid(reason) => f.write_str(reason),
        }
    }
}

/// Validates `corners` and labels them on `board`; `Err` says why the grid was refused.
pub(crate) fn validate_and_label(
    img: &FloatImage<'_>,
    corners: &[RefinedCorner],
    board: &Board,
    config: &DetectorConfig,
) -> Result<Detection, Refusal> {
    let total = corners.len();
    let mut at: BTreeMap<Cell, RefinedCorner> = corners.iter().map(|c| ((c.i, c.j), *c)).collect();
    drop_outliers(&mut at);
    if (at.len() as f64) < (1.0 - MAX_DROPPED_FRAC) * total as f64 || at.len() < config.min_corners
    {
        return Err(format!(
            "{} of {total} corners left after the smoothness check",
            at.len()
        )
        .into());
    }
    check_separation(&at)?;
    // Make the grid's (i, j) as right-handed in the image as the board's (c, r): the camera sees
    // the printed face, so the board's x × y points away from the camera.
    let (mut ax, mut bx) = (Vector2::zeros(), Vector2::zeros());
    for (&(i, j), c) in &at {
        if let Some(n) = at.get(&(i + 1, j)) {
            ax += n.pixel - c.pixel;
        }
        if let Some(n) = at.get(&(i, j + 1)) {
            bx += n.pixel - c.pixel;
        }
    }
    if ax.x * bx.y - ax.y * bx.x < 0.0 {
        at = at
            .into_values()
            .map(|c| {
                let t = RefinedCorner {
                    i: c.j,
                    j: c.i,
                    ..c
                };
                ((t.i, t.j), t)
            })
            .collect();
    }
    // Shift to start at (0, 0).
    let imin = at.keys().map(|k| k.0).min().unwrap_or(0);
    let jmin = at.keys().map(|k| k.1).min().unwrap_or(0);
    at = at
        .into_values()
        .map(|c| {
            let t = RefinedCorner {
                i: c.i - imin,
                j: c.j - jmin,
                ..c
            };
            ((t.i, t.j), t)
        })
        .collect();
    let w = at.keys().map(|k| k.0).max().unwrap_or(0) + 1;
    let h = at.keys().map(|k| k.1).max().unwrap_or(0) + 1;

    let colours = square_colours(img, &at);
    let (dark_even, contrast) = colour_parity(&colours, config.min_contrast)?;
    let evidence = edge_evidence(img, &at, &colours, dark_even, board, w, h);

    let [nc, nr] = [board.inner_corners[0] as i32, board.inner_corners[1] as i32];
    let placements = |dark_even: bool| -> Vec<Placement> {
        let mut consistent = Vec::new();
        for k in 0..4u8 {
            let (wr, hr) = if k % 2 == 0 { (w, h) } else { (h, w) };
            if wr > nc || hr > nr {
                continue;
            }
            for oc in 0..=(nc - wr) {
                for or in 0..=(nr - hr) {
                    let p = Placement { k, oc, or };
                    if placement_consistent(p, w, h, dark_even, &evidence, nc, nr) {
                        consistent.push(p);
                    }
                }
            }
        }
        consistent
    };
    let mut consistent = placements(dark_even);
    // A print with the opposite colour convention (white square at the origin) is still labelled
    // when the whole board is visible: the offsets are then forced and only the turn depends on
    // the colours. A partial board must match DESIGN.md's convention.
    let mut opposite_colours = false;
    if consistent.is_empty() && at.len() == board.corner_count() {
        consistent = placements(!dark_even);
        opposite_colours = !consistent.is_empty();
    }
    let symmetric = (nc + nr) % 2 == 0;
    let chosen = choose(&consistent, &at, w, h, nc, nr, symmetric)?;
    let mut out: Vec<DetectedCorner> = at
        .values()
        .map(|c| {
            let (bc, br) = place(chosen, c.i, c.j, w, h);
            DetectedCorner {
                index: [bc as usize, br as usize],
                pixel: c.pixel,
                response: f64::from(c.response),
                sigma_px: c.sigma_px,
            }
        })
        .collect();
    out.sort_by_key(|c| (c.index[1], c.index[0]));
    Ok(Detection {
        complete: out.len() == board.corner_count(),
        corners: out,
        ambiguous_180: symmetric,
        opposite_colours,
        contrast,
    })
}

/// Board index of grid cell (i, j) under a placement.
fn place(p: Placement, i: i32, j: i32, w: i32, h: i32) -> (i32, i32) {
    let (c, r) = match p.k {
        0 => (i, j),
        1 => (j, w - 1 - i),
        2 => (w - 1 - i, h - 1 - j),
        _ => (h - 1 - j, i),
    };
    (c + p.oc, r + p.or)
}

/// Removes, one at a time, the corner with the worst second difference along its row or column
/// until every one is within `MAX_SECOND_DIFFERENCE_FRAC`.
fn drop_outliers(at: &mut BTreeMap<Cell, RefinedCorner>) {
    loop {
        let mut worst: Option<(Cell, f64)> = None;
        for (&(i, j), c) in at.iter() {
            for (di, dj) in [(1, 0), (0, 1)] {
                let (Some(a), Some(b)) = (at.get(&(i - di, j - dj)), at.get(&(i + di, j + dj)))
                else {
                    continue;
                };
                let second = (a.pixel + b.pixel - 2.0 * c.pixel).norm();
                let step = 0.5 * (b.pixel - a.pixel).norm();
                let frac = second / step.max(1e-9);
                if frac > MAX_SECOND_DIFFERENCE_FRAC && worst.is_none_or(|(_, f)| frac > f) {
                    worst = Some(((i, j), frac));
                }
            }
        }
        match worst {
            Some((cell, _)) => {
                at.remove(&cell);
            }
            None => return,
        }
    }
}

fn check_separation(at: &BTreeMap<Cell, RefinedCorner>) -> Result<(), String> {
    let v: Vec<&RefinedCorner> = at.values().collect();
    for (k, a) in v.iter().enumerate() {
        for b in v.iter().skip(k + 1) {
            let d = (a.pixel - b.pixel).norm();
            if d < MIN_SEPARATION_FRAC * a.step_px.min(b.step_px) {
                return Err(format!(
                    "corners ({}, {}) and ({}, {}) coincide",
                    a.i, a.j, b.i, b.j
                ));
            }
        }
    }
    Ok(())
}

/// Mean intensity at the centre of every square whose four corners were found, keyed by its
/// minimum corner.
fn square_colours(img: &FloatImage<'_>, at: &BTreeMap<Cell, RefinedCorner>) -> BTreeMap<Cell, f64> {
    let mut out = BTreeMap::new();
    for (&(i, j), c) in at {
        let (Some(a), Some(b), Some(d)) = (
            at.get(&(i + 1, j)),
            at.get(&(i, j + 1)),
            at.get(&(i + 1, j + 1)),
        ) else {
            continue;
        };
        let centre = 0.25 * (c.pixel + a.pixel + b.pixel + d.pixel);
        let r = PATCH_FRAC * c.step_px;
        out.insert((i, j), img.patch_mean(centre.x, centre.y, r));
    }
    out
}

/// Whether the squares with i + j even are the dark ones, and the median contrast; refuses when
/// adjacent squares do not alternate clearly.
fn colour_parity(colours: &BTreeMap<Cell, f64>, min_contrast: f64) -> Result<(bool, f64), String> {
    let mut even_darker = 0usize;
    let mut diffs = Vec::new();
    for (&(i, j), &v) in colours {
        for n in [(i + 1, j), (i, j + 1)] {
            let Some(&u) = colours.get(&n) else { continue };
            // (i, j) and n have opposite parity.
            let (even, odd) = if (i + j) % 2 == 0 { (v, u) } else { (u, v) };
            if even < odd {
                even_darker += 1;
            }
            diffs.push((even - odd).abs());
        }
    }
    if diffs.is_empty() {
        return Err("no two adjacent squares with all corners found".into());
    }
    let n = diffs.len();
    let agree = even_darker.max(n - even_darker) as f64 / n as f64;
    diffs.sort_by(f64::total_cmp);
    let contrast = diffs.get(n / 2).copied().unwrap_or(0.0);
    if agree < MIN_COLOUR_AGREEMENT {
        return Err(format!(
            "square colours alternate in only {:.0} % of adjacent pairs",
            100.0 * agree
        ));
    }
    if contrast < min_contrast {
        return Err(format!(
            "square contrast {contrast:.1} below {min_contrast}"
        ));
    }
    Ok((2 * even_darker > n, contrast))
}

/// Per side of the grid (i = 0, i = w − 1, j = 0, j = h − 1): whether the board's outer edge was seen
/// there — beyond the last corner line, one more square (alternating in colour), whose outer edge
/// lies one step out, then the light margin.
///
/// And per corner that ends its row or column in the grid (the grid has no corner beyond it):
/// whether the outer edge was seen beyond it ([`end_evidence`]), where at least two such ends lie
/// on one boundary line. A hand over the board, or hands gripping its edges, take corners out of
/// the middle of the grid's sides, so that no side is a straight line of corners and the sides
/// carry no evidence; the rows that reach past the hand still end at the board's edge.
#[derive(Debug, Clone, Default)]
struct Evidence {
    /// [i = 0, i = w − 1, j = 0, j = h − 1]
    margin_seen: [bool; 4],
    /// (cell, outward grid step) of each corner beyond which the outer edge was seen.
    ends_seen: Vec<(Cell, Cell)>,
}

fn edge_evidence(
    img: &FloatImage<'_>,
    at: &BTreeMap<Cell, RefinedCorner>,
    colours: &BTreeMap<Cell, f64>,
    dark_even: bool,
    board: &Board,
    w: i32,
    h: i32,
) -> Evidence {
    let s = board.square_m;
    let margin_squares = match board.outline_m {
        Some([x0, y0, x1, y1]) => {
            let [nc, nr] = board.inner_corners;
            let m = [-x0 - s, -y0 - s, x1 - nc as f64 * s, y1 - nr as f64 * s];
            m.iter().fold(f64::INFINITY, |a, &b| a.min(b)) / s
        }
        None => DEFAULT_MARGIN_SQUARES,
    };
    // Probe the margin halfway across it (at most one square out).
    let margin_probe = 1.0 + 0.5 * margin_squares.clamp(0.1, 1.0);
    let mut ev = Evidence {
        ends_seen: end_evidence(
            img,
            at,
            colours,
            dark_even,
            margin_probe,
            1.0 + margin_squares.max(0.0) + END_BACKGROUND_PROBE_SQUARES,
        ),
        ..Evidence::default()
    };
    // Sides: (fixed coordinate is i?, value on the side, inward direction).
    let sides = [
        (true, 0, 1),
        (true, w - 1, -1),
        (false, 0, 1),
        (false, h - 1, -1),
    ];
    for (side, &(along_j, fixed, inward)) in sides.iter().enumerate() {
        let len = if along_j { h } else { w };
        let cell_at = |t: i32| -> Cell { if along_j { (fixed, t) } else { (t, fixed) } };
        let step_in = |c: Cell| -> Cell {
            if along_j {
                (c.0 + inward, c.1)
            } else {
                (c.0, c.1 + inward)
            }
        };
        let mut dark_votes = 0;
        let mut refuted = false;
        for t in 0..len - 1 {
            let (c0, c1) = (cell_at(t), cell_at(t + 1));
            let (Some(p0), Some(p1), Some(q0), Some(q1)) = (
                at.get(&c0),
                at.get(&c1),
                at.get(&step_in(c0)),
                at.get(&step_in(c1)),
            ) else {
                continue;
            };
            // The inner square beside this stretch of the side, keyed by its minimum corner.
            let key = (
                c0.0.min(c1.0).min(step_in(c0).0),
                c0.1.min(c1.1).min(step_in(c0).1),
            );
            let Some(&inner) = colours.get(&key) else {
                continue;
            };
            let inner_dark = ((key.0 + key.1) % 2 == 0) == dark_even;
            if inner_dark {
                // The outer square beside a dark square is light: it merges with the margin, so
                // it carries no evidence of where the board ends.
                continue;
            }
            // Outward steps at both corners.
            let (d0, d1) = (p0.pixel - q0.pixel, p1.pixel - q1.pixel);
            let probe = |f: f64| 0.5 * ((p0.pixel + f * d0) + (p1.pixel + f * d1));
            let r = PATCH_FRAC * p0.step_px.min(p1.step_px);
            let outer = probe(0.5);
            let inside = probe(EDGE_PROBE_INSIDE);
            let outside = probe(EDGE_PROBE_OUTSIDE);
            let margin = probe(margin_probe);
            let margin_r = r.min(0.5 * (margin_probe - 1.0) * d0.norm().min(d1.norm()));
            if ![outer, inside, outside, margin]
                .iter()
                .all(|p| img.contains(p.x, p.y, r + 1.0))
            {
                refuted = true;
                break;
            }
            let light = inner;
            let v_outer = img.patch_mean(outer.x, outer.y, r);
            let v_in = img.patch_mean(inside.x, inside.y, r * 0.5);
            let v_out = img.patch_mean(outside.x, outside.y, r * 0.5);
            let v_margin = img.patch_mean(margin.x, margin.y, margin_r.max(0.5));
            // The outer square must be dark, ending one step out in a light margin.
            let mid = 0.5 * (light + v_outer);
            let ok =
                light - v_outer > MIN_EDGE_CONTRAST && v_in < mid && v_out > mid && v_margin > mid;
            if ok {
                dark_votes += 1;
            } else {
                refuted = true;
                break;
            }
        }
        let needed = if len >= 5 { 2 } else { 1 };
        if let Some(m) = ev.margin_seen.get_mut(side) {
            *m = !refuted && dark_votes >= needed;
        }
    }
    ev
}

/// Median grey level of the dark and of the light squares.
fn square_levels(colours: &BTreeMap<Cell, f64>, dark_even: bool) -> Option<(f64, f64)> {
    let (mut dark, mut light): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    for (&(i, j), &v) in colours {
        if ((i + j).rem_euclid(2) == 0) == dark_even {
            dark.push(v);
        } else {
            light.push(v);
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied()
    };
    Some((median(dark)?, median(light)?))
}

/// The corners that end their row or column in the grid beyond which the board's outer edge is
/// seen, each with its outward grid step.
///
/// Beyond a corner p that has an inward neighbour (outward step d) the test looks at both bands of
/// squares that meet at p (either side of the row, perpendicular steps ±e): in each, the inner
/// square (p − d/2 + e/2) and the outer one (p + d/2 + e/2) must alternate in colour, and past the
/// outer square, halfway across the margin (p + `margin_probe`·d + e/2), the light margin must lie.
/// Where the board goes on instead, the square past the outer one has the inner one's colour: in the
/// band whose inner square is dark it is dark, and the test fails. A finger or the image border
/// there also fails it (no evidence, never false evidence).
fn end_evidence(
    img: &FloatImage<'_>,
    at: &BTreeMap<Cell, RefinedCorner>,
    colours: &BTreeMap<Cell, f64>,
    dark_even: bool,
    margin_probe: f64,
    background_probe: f64,
) -> Vec<(Cell, Cell)> {
    let Some((dark, light)) = square_levels(colours, dark_even) else {
        return Vec::new();
    };
    if light - dark < 2.0 * MIN_EDGE_CONTRAST {
        return Vec::new();
    }
    let mid = 0.5 * (dark + light);
    let add = |a: Cell, b: Cell| (a.0 + b.0, a.1 + b.1);
    let sub = |a: Cell, b: Cell| (a.0 - b.0, a.1 - b.1);
    let mut out = Vec::new();
    for (&cell, c) in at {
        for dir in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
            if at.contains_key(&add(cell, dir)) {
                continue;
            }
            let Some(inward) = at.get(&sub(cell, dir)) else {
                continue;
            };
            let d = c.pixel - inward.pixel;
            let q = (dir.1.abs(), dir.0.abs());
            // The perpendicular step on side s: from the corner's own neighbour, else from the
            // nearest corner inward along the row that has one (the squares change little over a
            // few of them; fingers often take the neighbours of the row's end corner).
            let perp = |s: i32| -> Option<Vector2<f64>> {
                let qs = (s * q.0, s * q.1);
                (0..=END_PERP_SEARCH_SQUARES).find_map(|k| {
                    let from = (cell.0 - k * dir.0, cell.1 - k * dir.1);
                    let a = at.get(&from)?;
                    at.get(&add(from, qs)).map(|n| n.pixel - a.pixel)
                })
            };
            let (ep, em) = match (perp(1), perp(-1)) {
                (Some(a), Some(b)) => (a, b),
                (Some(a), None) => (a, -a),
                (None, Some(b)) => (-b, b),
                (None, None) => continue,
            };
            let r = PATCH_FRAC * d.norm().min(ep.norm()).min(em.norm());
            let seen = [(1, ep), (-1, em)].iter().all(|&(s, e)| {
                let qs = (s * q.0, s * q.1);
                let cells = [cell, sub(cell, dir), add(cell, qs), add(sub(cell, dir), qs)];
                let ki = cells.iter().map(|k| k.0).min().unwrap_or(0);
                let kj = cells.iter().map(|k| k.1).min().unwrap_or(0);
                let inner_dark = ((ki + kj).rem_euclid(2) == 0) == dark_even;
                let inner = c.pixel - 0.5 * d + 0.5 * e;
                let outer = c.pixel + 0.5 * d + 0.5 * e;
                let margin = c.pixel + margin_probe * d + 0.5 * e;
                if ![inner, outer, margin]
                    .iter()
                    .all(|p| img.contains(p.x, p.y, r + 1.0))
                {
                    return false;
                }
                let vi = img.patch_mean(inner.x, inner.y, r);
                let vo = img.patch_mean(outer.x, outer.y, r);
                let vm = img.patch_mean(margin.x, margin.y, r);
                let alternate = if inner_dark {
                    vi < mid && vo > mid
                } else {
                    vi > mid && vo < mid
                };
                if !(alternate && (vo - vi).abs() > MIN_EDGE_CONTRAST && vm > mid) {
                    return false;
                }
                // The margin is the light squares' paper: as bright as the light square of this band.
                let v_light = vi.max(vo);
                if (vm - v_light).abs() > END_MARGIN_LEVEL_FRAC * (v_light - vi.min(vo)) {
                    return false;
                }
                // Past the margin the board ends: the background must differ from the paper there
                // (else no evidence). A light occluder that mimics the margin beyond the outer
                // square is wider or narrower than the margin: a palm covers the background probe
                // too, a finger does not reach from the outer edge to the margin probe.
                let background = c.pixel + background_probe * d + 0.5 * e;
                if !img.contains(background.x, background.y, r + 1.0) {
                    return false;
                }
                let vb = img.patch_mean(background.x, background.y, r);
                (vb - vm).abs() > END_BACKGROUND_MIN_FRAC * (v_light - vi.min(vo))
            });
            if seen {
                out.push((cell, dir));
            }
        }
    }
    // One row end can still be mimicked (2 of 1705 single ends on the hands-over-the-board
    // renders); two ends on the same boundary line (the same grid column for ends along i, the
    // same row for ends along j) are taken as evidence.
    let line = |&(cell, dir): &(Cell, Cell)| {
        if dir.0 != 0 {
            (dir, cell.0)
        } else {
            (dir, cell.1)
        }
    };
    let agreed: Vec<(Cell, Cell)> = out
        .iter()
        .filter(|a| out.iter().filter(|b| line(b) == line(a)).count() >= END_MIN_AGREEING)
        .copied()
        .collect();
    agreed
}

/// Whether placement `p` agrees with the square colours and with every side where the margin was
/// seen (such a side must be on the board's boundary).
fn placement_consistent(
    p: Placement,
    w: i32,
    h: i32,
    dark_even: bool,
    ev: &Evidence,
    nc: i32,
    nr: i32,
) -> bool {
    // Square with minimum grid corner (0, 0) → its board square's minimum corner (c0, r0); black
    // when c0 + r0 is even (DESIGN.md: square (i, j) from (−s + i·s, −s + j·s) black when i + j even).
    let corners = [(0, 0), (1, 0), (0, 1), (1, 1)].map(|(i, j)| place(p, i, j, w, h));
    let c0 = corners.iter().map(|c| c.0).min().unwrap_or(0);
    let r0 = corners.iter().map(|c| c.1).min().unwrap_or(0);
    let black = (c0 + r0).rem_euclid(2) == 0;
    if black != dark_even {
        return false;
    }
    // Sides with the margin seen must have no board corner beyond them.
    let beyond = [(-1, 0), (w, 0), (0, -1), (0, h)];
    for (side, &(i, j)) in beyond.iter().enumerate() {
        if !ev.margin_seen.get(side).copied().unwrap_or(false) {
            continue;
        }
        let (c, r) = place(p, i, j, w, h);
        if (0..nc).contains(&c) && (0..nr).contains(&r) {
            return false;
        }
    }
    // Likewise the cell beyond each row or column end where the edge was seen.
    ev.ends_seen.iter().all(|&((i, j), (di, dj))| {
        let (c, r) = place(p, i + di, j + dj, w, h);
        !((0..nc).contains(&c) && (0..nr).contains(&r))
    })
}

/// The one labelling among the consistent placements, or why there is none. Placements related by
/// the board's 180° symmetry count as one; the convention of the module docs picks between them.
fn choose(
    consistent: &[Placement],
    at: &BTreeMap<Cell, RefinedCorner>,
    w: i32,
    h: i32,
    nc: i32,
    nr: i32,
    symmetric: bool,
) -> Result<Placement, Refusal> {
    let mut classes: Vec<Vec<Placement>> = Vec::new();
    for &p in consistent {
        let turned = |q: Placement| -> bool {
            // q = p turned by 180° on the board: every corner maps to (nc−1−c, nr−1−r).
            [(0, 0), (1, 0), (0, 1)].iter().all(|&(i, j)| {
                let (c, r) = place(p, i, j, w, h);
                place(q, i, j, w, h) == (nc - 1 - c, nr - 1 - r)
            })
        };
        match classes
            .iter_mut()
            .find(|cl| symmetric && cl.iter().any(|&q| turned(q)))
        {
            Some(cl) => cl.push(p),
            None => classes.push(vec![p]),
        }
    }
    match classes.as_slice() {
        [] => Err(Refusal::Invalid(
            "no placement on the board agrees with the square colours and edges".into(),
        )),
        [one] => {
            // Convention for symmetric boards: the +r direction points down the image (v grows).
            let down = |p: Placement| -> f64 {
                let mut v = 0.0;
                for (&(i, j), c) in at {
                    let (bc, br) = place(p, i, j, w, h);
                    for (&(i2, j2), c2) in [(i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)]
                        .iter()
                        .filter_map(|k| at.get(k).map(|c2| (k, c2)))
                    {
                        let (bc2, br2) = place(p, i2, j2, w, h);
                        if bc2 == bc && br2 == br + 1 {
                            v += c2.pixel.y - c.pixel.y;
                        }
                    }
                }
                v
            };
            one.iter()
                .copied()
                .max_by(|a, b| down(*a).total_cmp(&down(*b)))
                .ok_or_else(|| Refusal::Invalid("empty placement class".into()))
        }
        many => Err(Refusal::NotUnique {
            placements: many.len(),
        }),
    }
}
