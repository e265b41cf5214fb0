//! Across scans: the board as the thing that moves.
//!
//! A technician holds the board still for a moment, then moves it to the next pose; the scene
//! around it does not move. The tracker keeps a per-pixel background range — the farthest surface
//! seen lately, into which nearer surfaces creep only slowly — and ranks candidates that are in
//! front of it (they arrived recently) above those that are not.
//!
//! And it remembers the plates it has seen: a box face of the board's size is a rectangle too,
//! and one scan cannot tell it from the board, but a held board moves between holds (a hold
//! lasts seconds) while a box stays where it is. A candidate that has been the same plate (same
//! place, same facing, not displaced by more than segmentation and tremor do) for
//! [`STATIC_AFTER_S`] is not taken for the board — unless it *arrived*:
//! stillness alone does not tell a box from a board left on a stand or tripod between two moves,
//! but where it is does, since the board was brought there (most of its returns were nearer than
//! the background when the plate was first seen, or while it has stood there since), and a box
//! face has stood there since the first scan. With no history (the first scans) every candidate
//! is judged on its own, as the extractor does.
//!
//! Every scan is searched whole: the last board is no prior. Searching only around it (as this
//! tracker did first) locked on to a box face taken before the technician brought the board:
//! over the `sweep_sessions` sessions it found 182 of 450 held boards where the extractor alone
//! found 416.
//!
//! A prior (the board predicted from an earlier extrinsic and the camera's board pose,
//! [`Tracker::update_with_prior`]) does not narrow the search either: the scan is still searched
//! whole and the plate memory updated from every confident candidate exactly as without one, so
//! the memory (and a restarted detector's journal of it) does not depend on whether a prior was
//! given. Among the candidates, one inside the prior wins over the ranking and over the static
//! rule (the camera sees the board there: a board left still since before the first scan is the
//! board, a box face elsewhere is not). With none inside (a prior far off, or the board not
//! found in this scan):
//! - a plate that never arrived is not taken: it stood there before the camera saw the board
//!   elsewhere (the box face beside it, in the first seconds too);
//! - if a plate seen in the last [`CONFIRMED_WITHIN_S`] lies inside the prediction, the prior
//!   is confirmed where the camera sees the board and a plate farther than [`CONFIRMED_REACH`]
//!   radii from it is not taken either (a board moved faster than the prediction allows is);
//! - the rest is ranked as without a prior: a prior far off does not lose a board brought into
//!   view. (It does lose one that stood in view from the first scan, which without a prior is
//!   taken for [`STATIC_AFTER_S`], and one moved to a pose without coming in front of what was
//!   behind it: over the 64-beam `sweep_sessions_with_prior` sessions, 10 seeds, a prior 0.5 m /
//!   20° off found 717 of the 732 held boards found with none.)
//!
//! Confirmation and arrival come from the plate memory, so a restarted detector (its plates
//! journaled) decides as its predecessor did.
//!
//! Deterministic: the result of a scan depends only on the scans before it, in order (and on the
//! prior given with it).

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
/// A plate that has stayed where it is this long, and was there from the first time it was
/// seen (it never arrived), is part of the scene, not the board, seconds. A board brought to its
/// place arrived and is kept however long it stays; one that was there from the first scan is
/// kept for as long as the hold tracker uses of a hold (`HoldConfig::max_hold_ns`, 4 s).
pub const STATIC_AFTER_S: f64 = 4.0;
/// A candidate is the same plate as a remembered one when its centroid is within this distance
/// (segmentation moves a centroid by centimetres) and its normal within `SAME_PLATE_ANGLE_DEG`.
/// A board moved to its next pose goes farther.
const SAME_PLATE_RADIUS_M: f64 = 0.1;
const SAME_PLATE_ANGLE_DEG: f64 = 5.0;
/// The same plate was displaced (its stillness starts again) when its centroid is this far from
/// where it was first seen, metres, or its plane this far along the normal there, metres, or
/// turned by `DISPLACED_ANGLE_DEG`: beyond what segmentation and a hand's tremor change (a
/// centimetre or two of centroid, millimetres of plane), as a board nudged to its next pose.
const DISPLACED_CENTRE_M: f64 = 0.03;
const DISPLACED_OFFSET_M: f64 = 0.01;
const DISPLACED_ANGLE_DEG: f64 = 2.0;
/// A remembered plate not seen for this long is forgotten, seconds (someone walking in front of
/// a box for a while must not make it new again).
const FORGET_S: f64 = 30.0;
/// A plate arrived (was brought in front of the background) when at least this fraction of its
/// returns were nearer than the background by [`MOVED_IN_M`]: a board carried to its place
/// covers what was behind it with all of its returns, a box face seen from the first scan with
/// none.
const ARRIVED_FRACTION: f64 = 0.5;
/// A prior is confirmed by a remembered plate inside it that was seen at most this long before
/// the scan, seconds (the board's last scans).
pub const CONFIRMED_WITHIN_S: f64 = 1.0;
/// With a confirmed prior, candidates outside it are ranked only within this many radii of its
/// centre.
pub const CONFIRMED_REACH: f64 = 2.0;
/// Most plates remembered (the oldest seen goes first).
const MAX_PLATES: usize = 64;

/// A board found by the tracker.
#[derive(Debug, Clone)]
pub struct TrackedBoard {
    /// The detection (its confidence is the extractor's; motion only ranked it).
    pub detection: BoardDetection,
    /// Fraction of its inliers nearer than the background (moved into view recently).
    pub moved_fraction: f64,
    /// How long the plate has been where it is (as remembered across scans), seconds.
    pub still_s: f64,
    /// Whether the plate was brought where it is (seen in front of the background there), so
    /// that its stillness does not make it scene.
    pub arrived: bool,
    /// Whether it was taken for lying inside the prior given with the scan.
    pub in_prior: bool,
}

/// A plate seen in earlier scans: where it was first seen, when, and whether it arrived there.
/// The tracker's memory ([`Tracker::plates`]), which a restarted detector gets back from its
/// journal ([`Tracker::restore_plates`]) so that a box face it had found static stays so.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plate {
    /// Its plane when first seen, sensor frame.
    pub plane: Plane,
    /// Its centroid when first seen, sensor frame, metres.
    pub centre_m: Vector3<f64>,
    /// When it was first seen there (a candidate's mean column time), ns.
    pub since_ns: u64,
    /// When it was last seen there, ns.
    pub last_ns: u64,
    /// Whether it was brought there (seen in front of the background).
    pub arrived: bool,
}

impl Plate {
    /// Whether the numbers are a plate's (finite, unit normal, not last seen before first).
    pub fn is_plausible(&self) -> bool {
        self.plane.normal.iter().all(|v| v.is_finite())
            && (self.plane.normal.norm() - 1.0).abs() <= 1e-6
            && self.plane.d.is_finite()
            && self.centre_m.iter().all(|v| v.is_finite())
            && self.since_ns <= self.last_ns
    }
}

/// Board extraction over a sequence of scans of one sensor.
#[derive(Debug)]
pub struct Tracker {
    extractor: Extractor,
    background_m: Vec<f32>,
    plates: Vec<Plate>,
}

impl Tracker {
    /// A tracker around `extractor`.
    pub fn new(extractor: Extractor) -> Self {
        Tracker {
            extractor,
            background_m: Vec::new(),
            plates: Vec::new(),
        }
    }

    /// The extractor's configuration.
    pub fn config(&self) -> &super::ExtractConfig {
        self.extractor.config()
    }

    /// The plates remembered, in the order they were first seen.
    pub fn plates(&self) -> &[Plate] {
        &self.plates
    }

    /// Replaces the plate memory with `plates` (a restarted detector's, from its journal); the
    /// implausible ones and those beyond the most remembered are left out. The background is
    /// not restored: it starts again from the next scan.
    pub fn restore_plates(&mut self, plates: &[Plate]) {
        self.plates = plates
            .iter()
            .filter(|p| p.is_plausible())
            .take(MAX_PLATES)
            .copied()
            .collect();
    }

    /// Processes the next scan.
    pub fn update(&mut self, scan: &ScanView) -> Result<Option<TrackedBoard>, LidarError> {
        self.update_with_prior(scan, None)
    }

    /// Processes the next scan with a predicted board region: the confident candidate inside
    /// `prior` that lies nearest the prediction is the board; with none inside, the ranking
    /// decides as [`Tracker::update`] does. The plate memory is updated the same either way.
    pub fn update_with_prior(
        &mut self,
        scan: &ScanView,
        prior: Option<&BoardPrior>,
    ) -> Result<Option<TrackedBoard>, LidarError> {
        scan.validate()?;
        if self.background_m.len() != scan.range_m.len() {
            self.background_m = scan.range_m.to_vec();
        }
        let min_conf = self.extractor.config().min_confidence;
        let mut best: Option<(f64, TrackedBoard)> = None;
        // Inside the prior, by how far from the prediction (smallest first).
        let mut best_in_prior: Option<(f64, TrackedBoard)> = None;
        let mut seen = Vec::new();
        // A plate in memory inside the prior, seen lately: where the board was found last.
        let confirmed = prior.is_some_and(|p| {
            let now = scan.column_time_ns.iter().copied().max().unwrap_or(0);
            let within = (CONFIRMED_WITHIN_S * 1e9) as u64;
            self.plates.iter().any(|pl| {
                pl.last_ns <= now
                    && now - pl.last_ns <= within
                    && inside_prior(p, &pl.centre_m, &pl.plane.normal).is_some()
            })
        });
        for d in self.extractor.candidates(scan, None)? {
            // Motion ranks boards, it does not make one: a candidate is taken on the extractor's
            // own confidence, and among those the one that moved in wins.
            if d.quality.confidence < min_conf {
                continue;
            }
            let moved = moved_fraction(&d, scan.range_m, &self.background_m);
            let (still_s, arrived) = self.still_for(&d, moved);
            seen.push((d.centroid_m, d.fit.plane, d.time_ns, moved));
            if let Some(miss) = prior.and_then(|p| prior_miss(p, &d)) {
                if best_in_prior.as_ref().is_none_or(|(m, _)| miss < *m) {
                    best_in_prior = Some((
                        miss,
                        TrackedBoard {
                            detection: d,
                            moved_fraction: moved,
                            still_s,
                            arrived,
                            in_prior: true,
                        },
                    ));
                }
                continue;
            }
            // Outside the prior, a plate that never arrived is what stood there before the
            // camera saw the board elsewhere: scene, whether or not it has stood for long.
            if prior.is_some() && !arrived {
                continue;
            }
            if confirmed
                && prior.is_some_and(|p| {
                    (d.centroid_m - p.centre_m).norm() > CONFIRMED_REACH * p.radius_m
                })
            {
                continue;
            }
            // What has stood where it is for longer than any hold, since it was first seen, is
            // scene; what was brought there is the board on a stand.
            if still_s >= STATIC_AFTER_S && !arrived {
                continue;
            }
            let rank = d.quality.confidence * (1.0 + MOVE_BONUS * moved);
            if best.as_ref().is_none_or(|(r, _)| rank > *r) {
                best = Some((
                    rank,
                    TrackedBoard {
                        detection: d,
                        moved_fraction: moved,
                        still_s,
                        arrived,
                        in_prior: false,
                    },
                ));
            }
        }
        for (centre_m, plane, time_ns, moved) in &seen {
            self.remember(centre_m, plane, *time_ns, *moved);
        }
        if let Some(now) = seen.iter().map(|s| s.2).max() {
            let forget = (FORGET_S * 1e9) as u64;
            // A plate "seen" later than now is from before the sensor's clock went back (a
            // reboot): forgotten too.
            self.plates
                .retain(|p| p.last_ns <= now && now - p.last_ns <= forget);
        }
        for (bg, &r) in self.background_m.iter_mut().zip(scan.range_m) {
            if r > *bg || *bg <= 0.0 {
                *bg = r;
            } else if r > 0.0 {
                *bg += (r - *bg) * BACKGROUND_ADAPT;
            }
        }
        Ok(best_in_prior.or(best).map(|(_, b)| b))
    }
}

/// How far `d` is from the prediction `p`, as the sum of its centroid's distance over the
/// radius and its normal's angle over the largest angle (each at most 1 inside); `None` when
/// it is outside (the extractor's test of a region against a prior, on the fitted plane).
fn prior_miss(p: &BoardPrior, d: &BoardDetection) -> Option<f64> {
    inside_prior(p, &d.centroid_m, &d.fit.plane.normal)
}

/// [`prior_miss`] of a plate at `centre_m` facing along `normal`.
fn inside_prior(p: &BoardPrior, centre_m: &Vector3<f64>, normal: &Vector3<f64>) -> Option<f64> {
    let dist = (centre_m - p.centre_m).norm();
    let angle = normal.dot(&p.plane.normal).abs().min(1.0).acos();
    let inside = dist <= p.radius_m && angle <= p.max_angle_rad;
    inside.then(|| dist / p.radius_m.max(f64::MIN_POSITIVE) + angle / p.max_angle_rad.max(1e-9))
}

impl Tracker {
    /// The remembered plate at `centre_m` facing along `plane`, if any.
    fn plate_of(&self, centre_m: &Vector3<f64>, plane: &Plane) -> Option<usize> {
        let cos_same = SAME_PLATE_ANGLE_DEG.to_radians().cos();
        self.plates.iter().position(|p| {
            (p.centre_m - centre_m).norm() <= SAME_PLATE_RADIUS_M
                && p.plane.normal.dot(&plane.normal).abs() >= cos_same
        })
    }

    /// Whether the plate at `centre_m` on `plane` is `p` displaced (see [`DISPLACED_CENTRE_M`]).
    fn displaced(p: &Plate, centre_m: &Vector3<f64>, plane: &Plane) -> bool {
        let offset = (plane.normal.dot(&p.centre_m) - plane.d).abs();
        let angle = plane.normal.dot(&p.plane.normal).abs().min(1.0).acos();
        (p.centre_m - centre_m).norm() > DISPLACED_CENTRE_M
            || offset > DISPLACED_OFFSET_M
            || angle > DISPLACED_ANGLE_DEG.to_radians()
    }

    /// How long `d` has been where it is, seconds (0 for a plate not seen before or just
    /// displaced), and whether it arrived there (`moved`: the fraction of its returns in front
    /// of the background now).
    fn still_for(&self, d: &BoardDetection, moved: f64) -> (f64, bool) {
        let arrived_now = moved >= ARRIVED_FRACTION;
        match self
            .plate_of(&d.centroid_m, &d.fit.plane)
            .and_then(|i| self.plates.get(i))
        {
            Some(p) if Self::displaced(p, &d.centroid_m, &d.fit.plane) => {
                (0.0, p.arrived || arrived_now)
            }
            Some(p) if d.time_ns < p.since_ns => (0.0, arrived_now),
            Some(p) => (
                d.time_ns.saturating_sub(p.since_ns) as f64 * 1e-9,
                p.arrived || arrived_now,
            ),
            None => (0.0, arrived_now),
        }
    }

    /// Updates the plate memory with a confident candidate (`moved` as in [`Self::still_for`]).
    fn remember(&mut self, centre_m: &Vector3<f64>, plane: &Plane, time_ns: u64, moved: f64) {
        let arrived = moved >= ARRIVED_FRACTION;
        match self
            .plate_of(centre_m, plane)
            .and_then(|i| self.plates.get_mut(i))
        {
            Some(p) => {
                if time_ns < p.since_ns {
                    // The clock went back: a plate seen anew.
                    *p = Plate {
                        plane: *plane,
                        centre_m: *centre_m,
                        since_ns: time_ns,
                        last_ns: time_ns,
                        arrived,
                    };
                    return;
                }
                if Self::displaced(p, centre_m, plane) {
                    p.plane = *plane;
                    p.centre_m = *centre_m;
                    p.since_ns = time_ns;
                }
                p.last_ns = p.last_ns.max(time_ns);
                p.arrived |= arrived;
            }
            None => {
                if self.plates.len() >= MAX_PLATES
                    && let Some(oldest) = self
                        .plates
                        .iter()
                        .enumerate()
                        .min_by_key(|(_, p)| p.last_ns)
                        .map(|(i, _)| i)
                {
                    self.plates.remove(oldest);
                }
                self.plates.push(Plate {
                    plane: *plane,
                    centre_m: *centre_m,
                    since_ns: time_ns,
                    last_ns: time_ns,
                    arrived,
                });
            }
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
