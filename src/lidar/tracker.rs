//! Across scans: the board as the thing that moves.
//!
//! A technician holds the board still for a moment, then moves it to the next pose; the scene
//! around it does not move. The tracker keeps a per-pixel background range — the farthest surface
//! seen lately, into which nearer surfaces creep only slowly — and rewards candidates that are in
//! front of it (they arrived recently). It also uses the last board as a prior so a held board is
//! searched for where it was.
//!
//! And it remembers the plates it has seen: a box face of the board's size is a rectangle too,
//! and one scan cannot tell it from the board, but a held board moves between holds (a hold
//! lasts seconds) while a box stays where it is. A candidate whose plane has not moved by more
//! than the fit's noise for [`STATIC_AFTER_S`] is not taken for the board. With no history (the
//! first scans) every candidate is judged on its own, as the extractor does.

use super::LidarError;
use super::extract::{BoardDetection, BoardPrior, Extractor};
use super::plane::Plane;
use super::scan::ScanView;
use nalgebra::Vector3;

/// How much nearer than the background a pixel must be to count as having moved in, metres.
const MOVED_IN_M: f64 = 0.1;
/// Fraction of the gap by which the background approaches a nearer surface per scan (≈ 5 s at
/// 10 Hz before a parked object becomes background).
const BACKGROUND_ADAPT: f32 = 0.02;
/// Most a candidate's rank among confident candidates is raised for having moved in (factor
/// `1 + MOVE_BONUS·moved`); its confidence is the extractor's.
const MOVE_BONUS: f64 = 0.3;
/// Search radius around the last board, metres.
const PRIOR_RADIUS_M: f64 = 1.0;
/// The last board is used as a prior for this many scans.
const PRIOR_SCANS: usize = 5;
/// A plate that has stayed still this long is part of the scene, not a held board, seconds
/// (a technician holds each pose for one to a few seconds, then moves to the next).
pub const STATIC_AFTER_S: f64 = 8.0;
/// A candidate is the same plate as a remembered one when its centroid is within this distance
/// (segmentation moves a centroid by centimetres) and its normal within `SAME_PLATE_ANGLE_DEG`.
const SAME_PLATE_RADIUS_M: f64 = 0.1;
const SAME_PLATE_ANGLE_DEG: f64 = 5.0;
/// A plate has moved when its plane, at the remembered centroid, is farther than this from the
/// remembered plane, metres (hand tremor ~1 mm; the plane's own noise is added, 4σ), or turned by
/// more than `MOVED_ANGLE_DEG` (plus 4σ).
const MOVED_OFFSET_M: f64 = 0.003;
const MOVED_ANGLE_DEG: f64 = 0.3;
/// A remembered plate not seen for this long is forgotten, seconds.
const FORGET_S: f64 = 2.0;

/// A board found by the tracker.
#[derive(Debug, Clone)]
pub struct TrackedBoard {
    /// The detection (its confidence is the extractor's; motion only ranked it).
    pub detection: BoardDetection,
    /// Fraction of its inliers nearer than the background (moved into view recently).
    pub moved_fraction: f64,
    /// Whether the last board's region was used as a prior.
    pub from_prior: bool,
    /// How long the plate has been where it is (as remembered across scans), seconds.
    pub still_s: f64,
}

/// A plate seen in earlier scans: where it was first seen still, and when.
#[derive(Debug, Clone, Copy)]
struct Plate {
    plane: Plane,
    centre_m: Vector3<f64>,
    since_ns: u64,
    last_ns: u64,
}

/// Board extraction over a sequence of scans of one sensor.
#[derive(Debug)]
pub struct Tracker {
    extractor: Extractor,
    background_m: Vec<f32>,
    last: Option<(BoardDetection, usize)>,
    plates: Vec<Plate>,
}

impl Tracker {
    /// A tracker around `extractor`.
    pub fn new(extractor: Extractor) -> Self {
        Tracker {
            extractor,
            background_m: Vec::new(),
            last: None,
            plates: Vec::new(),
        }
    }

    /// Processes the next scan.
    pub fn update(&mut self, scan: &ScanView) -> Result<Option<TrackedBoard>, LidarError> {
        scan.validate()?;
        let n = scan.range_m.len();
        if self.background_m.len() != n {
            self.background_m = scan.range_m.to_vec();
        }
        let prior = self.last.as_ref().and_then(|(d, age)| {
            (*age < PRIOR_SCANS).then_some(BoardPrior {
                plane: d.fit.plane,
                centre_m: d.centroid_m,
                radius_m: PRIOR_RADIUS_M,
                max_angle_rad: 0.6,
            })
        });
        let min_conf = self.extractor.config().min_confidence;
        let mut best: Option<(f64, TrackedBoard)> = None;
        let mut seen = Vec::new();
        for (p, from_prior) in [(prior, true), (None, false)] {
            if from_prior && p.is_none() {
                continue;
            }
            for d in self.extractor.candidates(scan, p.as_ref())? {
                // Motion ranks boards, it does not make one: a candidate is taken on the
                // extractor's own confidence, and among those the one that moved in wins.
                if d.quality.confidence < min_conf {
                    continue;
                }
                // What has stayed put for longer than any hold is scene, not the board.
                let still_s = self.still_for(&d);
                seen.push(d.clone());
                if still_s >= STATIC_AFTER_S {
                    continue;
                }
                let moved = moved_fraction(&d, scan.range_m, &self.background_m);
                let rank = d.quality.confidence * (1.0 + MOVE_BONUS * moved);
                if best.as_ref().is_none_or(|(r, _)| rank > *r) {
                    best = Some((
                        rank,
                        TrackedBoard {
                            detection: d,
                            moved_fraction: moved,
                            from_prior,
                            still_s,
                        },
                    ));
                }
            }
            if best.is_some() {
                break;
            }
        }
        for d in &seen {
            self.remember(d);
        }
        if let Some(now) = seen.iter().map(|d| d.time_ns).max() {
            let forget = (FORGET_S * 1e9) as u64;
            self.plates
                .retain(|p| now.saturating_sub(p.last_ns) <= forget);
        }
        for (bg, &r) in self.background_m.iter_mut().zip(scan.range_m) {
            if r > *bg || *bg <= 0.0 {
                *bg = r;
            } else if r > 0.0 {
                *bg += (r - *bg) * BACKGROUND_ADAPT;
            }
        }
        let best = best.map(|(_, b)| b);
        self.last = match (&best, self.last.take()) {
            (Some(b), _) => Some((b.detection.clone(), 0)),
            (None, Some((d, age))) => Some((d, age + 1)),
            (None, None) => None,
        };
        Ok(best)
    }
}

impl Tracker {
    /// The remembered plate `d` is, if any.
    fn plate_of(&self, d: &BoardDetection) -> Option<usize> {
        let cos_same = SAME_PLATE_ANGLE_DEG.to_radians().cos();
        self.plates.iter().position(|p| {
            (p.centre_m - d.centroid_m).norm() <= SAME_PLATE_RADIUS_M
                && p.plane.normal.dot(&d.fit.plane.normal).abs() >= cos_same
        })
    }

    /// Whether `d`'s plane is where the remembered `plate` was (within tremor and its noise).
    fn unmoved(plate: &Plate, d: &BoardDetection) -> bool {
        let n = d.fit.plane.normal;
        let c = &d.fit.tangent_covariance;
        let offset = (n.dot(&plate.centre_m) - d.fit.plane.d).abs();
        let angle = n.dot(&plate.plane.normal).abs().min(1.0).acos();
        let sd_offset = c[(2, 2)].max(0.0).sqrt();
        let sd_angle = (c[(0, 0)] + c[(1, 1)]).max(0.0).sqrt();
        offset <= MOVED_OFFSET_M + 4.0 * sd_offset
            && angle <= MOVED_ANGLE_DEG.to_radians() + 4.0 * sd_angle
    }

    /// How long `d` has been still, seconds (0 for a plate not seen before or just moved).
    fn still_for(&self, d: &BoardDetection) -> f64 {
        match self.plate_of(d).and_then(|i| self.plates.get(i)) {
            Some(p) if Self::unmoved(p, d) => d.time_ns.saturating_sub(p.since_ns) as f64 * 1e-9,
            _ => 0.0,
        }
    }

    /// Updates the plate memory with a confident candidate.
    fn remember(&mut self, d: &BoardDetection) {
        let fresh = Plate {
            plane: d.fit.plane,
            centre_m: d.centroid_m,
            since_ns: d.time_ns,
            last_ns: d.time_ns,
        };
        match self.plate_of(d) {
            Some(i) => {
                let Some(p) = self.plates.get(i).copied() else {
                    return;
                };
                let next = if Self::unmoved(&p, d) {
                    Plate {
                        last_ns: d.time_ns.max(p.last_ns),
                        ..p
                    }
                } else {
                    fresh
                };
                if let Some(slot) = self.plates.get_mut(i) {
                    *slot = next;
                }
            }
            None => self.plates.push(fresh),
        }
    }
}

fn moved_fraction(d: &BoardDetection, range_m: &[f32], background_m: &[f32]) -> f64 {
    let moved = d
        .inliers
        .iter()
        .filter(|&&p| {
            let (Some(&r), Some(&bg)) = (range_m.get(p as usize), background_m.get(p as usize))
            else {
                return false;
            };
            (bg as f64) - (r as f64) > MOVED_IN_M
        })
        .count();
    moved as f64 / d.inliers.len().max(1) as f64
}
