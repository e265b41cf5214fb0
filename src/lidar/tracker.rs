//! Across scans: the board as the thing that moves.
//!
//! A technician holds the board still for a moment, then moves it to the next pose; the scene
//! around it does not move. The tracker keeps a per-pixel background range — the farthest surface
//! seen lately, into which nearer surfaces creep only slowly — and rewards candidates that are in
//! front of it (they arrived recently). It also uses the last board as a prior so a held board is
//! searched for where it was.

use super::LidarError;
use super::extract::{BoardDetection, BoardPrior, Extractor};
use super::scan::ScanView;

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

/// A board found by the tracker.
#[derive(Debug, Clone)]
pub struct TrackedBoard {
    /// The detection (its confidence is the extractor's; motion only ranked it).
    pub detection: BoardDetection,
    /// Fraction of its inliers nearer than the background (moved into view recently).
    pub moved_fraction: f64,
    /// Whether the last board's region was used as a prior.
    pub from_prior: bool,
}

/// Board extraction over a sequence of scans of one sensor.
#[derive(Debug)]
pub struct Tracker {
    extractor: Extractor,
    background_m: Vec<f32>,
    last: Option<(BoardDetection, usize)>,
}

impl Tracker {
    /// A tracker around `extractor`.
    pub fn new(extractor: Extractor) -> Self {
        Tracker {
            extractor,
            background_m: Vec::new(),
            last: None,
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
                let moved = moved_fraction(&d, scan.range_m, &self.background_m);
                let rank = d.quality.confidence * (1.0 + MOVE_BONUS * moved);
                if best.as_ref().is_none_or(|(r, _)| rank > *r) {
                    best = Some((
                        rank,
                        TrackedBoard {
                            detection: d,
                            moved_fraction: moved,
                            from_prior,
                        },
                    ));
                }
            }
            if best.is_some() {
                break;
            }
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
