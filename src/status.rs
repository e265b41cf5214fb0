//! The solver's `Status`: what the technician sees (`planecal status`), published by the solver on
//! the status service after every decision and whenever its state changes (late joiners get the
//! latest one). One type for the wire, the JSON output and the human rendering, so the three never
//! disagree.
//!
//! Every field is plain data (no nalgebra types) so that the serialised shape is stable and
//! readable by other tools from `planecal status --json`.

use serde::{Deserialize, Serialize};

/// What the daemon is doing.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum Phase {
    /// Processes starting; no observation yet.
    Starting,
    /// Collecting board poses toward the targets.
    Collecting,
    /// The stop rule is met: solving and validating.
    Solving,
    /// A result was written (`Status::result`).
    Solved,
    /// The run ended without a result (`Status::message` says why; `weak` names the axes).
    Refused,
    /// Boot-time check: collecting observations to test the stored calibration.
    BootChecking,
    /// Boot-time check: the stored calibration agrees with the observations.
    Verified,
    /// Boot-time check: drift was significant and a new calibration was written.
    Recalibrated,
    /// Boot-time check: no board seen in the configured time; the stored calibration is untouched.
    GaveUp,
    /// A fatal error (`Status::message`).
    Failed,
}

/// Progress of one degree of freedom toward its 1σ target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AxisProgress {
    /// Human name, e.g. "rotation about camera x (right)" ([`crate::solve::Axis::name`]).
    pub axis: String,
    /// Predicted 1σ now, in display units (degrees for rotations, millimetres for translations);
    /// `None` before the set constrains the axis at all.
    pub sigma: Option<f64>,
    /// Target 1σ in the same unit.
    pub target: f64,
    /// "deg" or "mm".
    pub unit: String,
}

/// Count of observations quarantined for one reason.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RejectCount {
    /// Short reason class, e.g. "near duplicate", "adds too little information".
    pub reason: String,
    /// How many.
    pub count: u32,
}

/// Summary of a written result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResultSummary {
    /// The `extrinsic.json` written.
    pub path: String,
    /// 1σ per rotation axis, degrees.
    pub sigma_rotation_deg: [f64; 3],
    /// 1σ per translation axis, millimetres.
    pub sigma_translation_mm: [f64; 3],
    /// Observations solved from.
    pub observations: u32,
    /// Boot-check only: drift of the new result from the stored one (mm, degrees).
    pub drift_mm_deg: Option<[f64; 2]>,
}

/// The solver's status message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// The iceoryx2 instance prefix of the daemon that published this.
    pub instance: String,
    /// What the daemon is doing.
    pub phase: Phase,
    /// Host time of this status, ns since the unix epoch.
    pub time_ns: u64,
    /// Observations offered by the detector so far.
    pub observations_seen: u32,
    /// Observations accepted.
    pub accepted: u32,
    /// Quarantined observations by reason.
    pub rejected: Vec<RejectCount>,
    /// Progress per degree of freedom, in covariance order (rotation x y z, translation x y z).
    pub axes: Vec<AxisProgress>,
    /// Well-separated board normals so far, and how many the stop rule needs.
    pub separated_normals: [u32; 2],
    /// Axes above target, weakest first (names as in `axes`).
    pub weak: Vec<String>,
    /// The next pose to show, in one sentence a technician understands; empty when none is needed.
    pub next_pose: String,
    /// One line on the state (the refusal or failure reason, the boot-check verdict).
    pub message: String,
    /// The result, once written.
    pub result: Option<ResultSummary>,
}

impl crate::ipc::WireMessage for Status {
    const SCHEMA_VERSION: u32 = 1;
}

/// Width of a progress bar in characters (between the brackets).
pub const BAR_WIDTH_CHARS: usize = 24;

/// Seconds in a day, for the time of day in the human rendering.
const SECONDS_PER_DAY: u64 = 86_400;

impl Phase {
    /// What the phase means, in a few words for the technician.
    pub fn describe(&self) -> &'static str {
        match self {
            Phase::Starting => "starting (no observation yet)",
            Phase::Collecting => "collecting board poses",
            Phase::Solving => "coverage reached: solving and validating",
            Phase::Solved => "solved: result written",
            Phase::Refused => "stopped without a result",
            Phase::BootChecking => "boot check: collecting poses to test the stored calibration",
            Phase::Verified => "boot check: stored calibration verified",
            Phase::Recalibrated => "boot check: drift found, new calibration written",
            Phase::GaveUp => "boot check: no board seen in time, stored calibration untouched",
            Phase::Failed => "failed",
        }
    }

    /// Whether the daemon is done with this run (nothing more will change without a restart).
    pub fn is_final(&self) -> bool {
        matches!(
            self,
            Phase::Solved
                | Phase::Refused
                | Phase::Verified
                | Phase::Recalibrated
                | Phase::GaveUp
                | Phase::Failed
        )
    }
}

impl AxisProgress {
    /// The σ if it is usable: present, finite and positive. The message comes from another
    /// process, so a NaN or a negative value is treated as "not constrained" rather than trusted.
    pub fn usable_sigma(&self) -> Option<f64> {
        self.sigma.filter(|s| s.is_finite() && *s > 0.0)
    }

    /// Progress toward the target in [0, 1]: the fraction of the information the target needs,
    /// `(target / σ)²`. Information grows about linearly with the number of comparable poses
    /// (σ ∝ 1/√n), so the bar fills at an even pace as the technician works; a ratio of σs would
    /// crawl near the end. 0 while the axis is not constrained, 1 once σ ≤ target.
    pub fn fraction(&self) -> f64 {
        match self.usable_sigma() {
            Some(sigma) if self.target.is_finite() && self.target > 0.0 => {
                ((self.target / sigma).powi(2)).min(1.0)
            }
            _ => 0.0,
        }
    }

    /// Whether σ is at or below its target.
    pub fn reached(&self) -> bool {
        self.usable_sigma().is_some_and(|s| s <= self.target)
    }
}

/// A progress bar of [`BAR_WIDTH_CHARS`] cells: `[#########---------------]`. Plain ASCII so it
/// reads the same over ssh, in a log file and on any terminal font.
pub fn progress_bar(fraction: f64) -> String {
    let f = if fraction.is_finite() {
        fraction.clamp(0.0, 1.0)
    } else {
        0.0
    };
    // Rounded down, so a bar is full only when the target is actually met.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // in [0, BAR_WIDTH]
    let filled = ((f * BAR_WIDTH_CHARS as f64).floor() as usize).min(BAR_WIDTH_CHARS);
    format!(
        "[{}{}]",
        "#".repeat(filled),
        "-".repeat(BAR_WIDTH_CHARS - filled)
    )
}

/// `HH:MM:SS UTC` of a unix time in ns (the daemon's clock), for "when was this".
fn time_of_day_utc(time_ns: u64) -> String {
    let s = (time_ns / 1_000_000_000) % SECONDS_PER_DAY;
    format!("{:02}:{:02}:{:02} UTC", s / 3600, (s / 60) % 60, s % 60)
}

/// A σ with its unit, or why there is none.
fn sigma_text(a: &AxisProgress) -> String {
    match a.usable_sigma() {
        Some(s) => format!("{} {}", number(s), a.unit),
        None => "not constrained yet".to_owned(),
    }
}

/// A display number: three significant figures without an exponent for everyday sizes.
fn number(v: f64) -> String {
    let a = v.abs();
    if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 0.1 {
        format!("{v:.2}")
    } else if a >= 0.001 {
        format!("{v:.3}")
    } else {
        format!("{v:.1e}")
    }
}

impl Status {
    /// Total quarantined observations.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.iter().map(|r| u64::from(r.count)).sum()
    }

    /// The full human rendering for `planecal status`: one block of lines, ending in a newline.
    ///
    /// ```text
    /// planecal main — collecting board poses (at 10:00:31 UTC)
    ///   observations: 14 seen, 9 accepted, 5 rejected (near duplicate 3, adds too little information 2)
    ///   board orientations well separated: 2 of 3 needed
    ///   rotation about camera x (right)        [########################]  0.061 deg  target 0.10 deg
    ///   translation along camera z (forward)   [#######-----------------]  5.6 mm  target 3.00 mm  WEAK
    ///   weak: translation along camera z (forward)
    ///   next pose: tilt the board top towards the camera, about 30°
    ///   result: /var/lib/planecal/extrinsic.json …
    /// ```
    pub fn render_human(&self) -> String {
        let mut out = String::new();
        let mut line = |s: String| {
            out.push_str(&s);
            out.push('\n');
        };
        line(format!(
            "planecal {} — {} (at {})",
            self.instance,
            self.phase.describe(),
            time_of_day_utc(self.time_ns)
        ));
        if !self.message.is_empty() {
            line(format!("  {}", self.message));
        }
        let mut obs = format!(
            "  observations: {} seen, {} accepted, {} rejected",
            self.observations_seen,
            self.accepted,
            self.rejected_total()
        );
        let reasons: Vec<String> = self
            .rejected
            .iter()
            .filter(|r| r.count > 0)
            .map(|r| format!("{} {}", r.reason, r.count))
            .collect();
        if !reasons.is_empty() {
            obs.push_str(&format!(" ({})", reasons.join(", ")));
        }
        line(obs);
        let [have, need] = self.separated_normals;
        line(format!(
            "  board orientations well separated: {have} of {need} needed"
        ));
        let name_width = self.axes.iter().map(|a| a.axis.chars().count()).max();
        for a in &self.axes {
            let pad = name_width
                .unwrap_or(0)
                .saturating_sub(a.axis.chars().count());
            let weak = if self.weak.iter().any(|w| w == &a.axis) {
                "  WEAK"
            } else if a.reached() {
                "  ok"
            } else {
                ""
            };
            line(format!(
                "  {}{}  {}  {}  target {} {}{weak}",
                a.axis,
                " ".repeat(pad),
                progress_bar(a.fraction()),
                sigma_text(a),
                number(a.target),
                a.unit
            ));
        }
        if !self.weak.is_empty() {
            line(format!("  weak: {}", self.weak.join(", ")));
        }
        if !self.next_pose.is_empty() {
            line(format!("  next pose: {}", self.next_pose));
        }
        if let Some(r) = &self.result {
            line(format!("  result: {}", result_text(r)));
        }
        out
    }

    /// One line for logs and pipes (`planecal status --follow` when stdout is not a terminal):
    /// time, phase, counts, each axis as σ/target, the next pose.
    pub fn render_line(&self) -> String {
        let axes: Vec<String> = self
            .axes
            .iter()
            .map(|a| {
                let sigma = a.usable_sigma().map_or_else(|| "-".to_owned(), number);
                format!("{}/{}{}", sigma, number(a.target), a.unit)
            })
            .collect();
        let mut s = format!(
            "{} {} {:?}: seen {} accepted {} rejected {}; normals {}/{}; sigma {}",
            time_of_day_utc(self.time_ns),
            self.instance,
            self.phase,
            self.observations_seen,
            self.accepted,
            self.rejected_total(),
            self.separated_normals[0],
            self.separated_normals[1],
            axes.join(" ")
        );
        if !self.weak.is_empty() {
            s.push_str(&format!("; weak: {}", self.weak.join(", ")));
        }
        if !self.next_pose.is_empty() {
            s.push_str(&format!("; next: {}", self.next_pose));
        }
        if !self.message.is_empty() {
            s.push_str(&format!("; {}", self.message));
        }
        if let Some(r) = &self.result {
            s.push_str(&format!("; result: {}", result_text(r)));
        }
        s
    }

    /// The status as one line of JSON (`planecal status --json`), the same shape as the wire
    /// message (field names as in this struct).
    pub fn to_json(&self) -> Result<String, serde_json::Error> {
        serde_json::to_string(self)
    }
}

fn result_text(r: &ResultSummary) -> String {
    let rot: Vec<String> = r.sigma_rotation_deg.iter().map(|v| number(*v)).collect();
    let tra: Vec<String> = r.sigma_translation_mm.iter().map(|v| number(*v)).collect();
    let mut s = format!(
        "{} from {} observations, 1σ rotation [{}] deg, translation [{}] mm",
        r.path,
        r.observations,
        rot.join(", "),
        tra.join(", ")
    );
    if let Some([mm, deg]) = r.drift_mm_deg {
        s.push_str(&format!(
            "; drift from the stored result {} mm, {} deg",
            number(mm),
            number(deg)
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::Axis;

    const ALL_PHASES: [Phase; 10] = [
        Phase::Starting,
        Phase::Collecting,
        Phase::Solving,
        Phase::Solved,
        Phase::Refused,
        Phase::BootChecking,
        Phase::Verified,
        Phase::Recalibrated,
        Phase::GaveUp,
        Phase::Failed,
    ];

    /// A collecting status: rotations reached, translation x/y on the way, z unconstrained.
    fn sample() -> Status {
        let sigmas = [
            Some(0.05),
            Some(0.1),
            Some(0.08),
            Some(6.0),
            Some(4.0),
            None,
        ];
        let axes = Axis::ALL
            .iter()
            .zip(sigmas)
            .map(|(a, sigma)| {
                let rot = a.index() < 3;
                AxisProgress {
                    axis: a.name().to_owned(),
                    sigma,
                    target: if rot { 0.1 } else { 3.0 },
                    unit: if rot { "deg" } else { "mm" }.to_owned(),
                }
            })
            .collect();
        Status {
            instance: "veh-7".into(),
            phase: Phase::Collecting,
            // 2026-03-02T10:00:31Z
            time_ns: 1_772_445_631_000_000_000,
            observations_seen: 14,
            accepted: 9,
            rejected: vec![
                RejectCount {
                    reason: "near duplicate".into(),
                    count: 3,
                },
                RejectCount {
                    reason: "adds too little information".into(),
                    count: 2,
                },
            ],
            axes,
            separated_normals: [2, 3],
            weak: vec![
                Axis::TranslationZ.name().to_owned(),
                Axis::TranslationX.name().to_owned(),
            ],
            next_pose: "tilt the board top towards the camera, about 30°".into(),
            message: String::new(),
            result: None,
        }
    }

    fn line_of(text: &str, axis: Axis) -> &str {
        text.lines().find(|l| l.contains(axis.name())).unwrap()
    }

    #[test]
    fn bar_fills_with_the_fraction_and_is_full_only_at_one() {
        assert_eq!(
            progress_bar(0.0),
            format!("[{}]", "-".repeat(BAR_WIDTH_CHARS))
        );
        assert_eq!(
            progress_bar(1.0),
            format!("[{}]", "#".repeat(BAR_WIDTH_CHARS))
        );
        assert_eq!(progress_bar(7.0), progress_bar(1.0));
        assert_eq!(progress_bar(-1.0), progress_bar(0.0));
        assert_eq!(progress_bar(f64::NAN), progress_bar(0.0));
        assert_eq!(progress_bar(0.5).matches('#').count(), BAR_WIDTH_CHARS / 2);
        assert!(!progress_bar(0.9999).contains(&"#".repeat(BAR_WIDTH_CHARS)));
        let mut last = 0;
        for k in 0..=1000 {
            let b = progress_bar(f64::from(k) / 1000.0);
            assert_eq!(b.chars().count(), BAR_WIDTH_CHARS + 2);
            let n = b.matches('#').count();
            assert!(n >= last, "bar shrank at {k}");
            last = n;
        }
    }

    #[test]
    fn fraction_is_information_share_and_untrusted_sigmas_count_as_unconstrained() {
        let mut a = AxisProgress {
            axis: "x".into(),
            sigma: Some(6.0),
            target: 3.0,
            unit: "mm".into(),
        };
        assert!((a.fraction() - 0.25).abs() < 1e-12);
        assert!(!a.reached());
        a.sigma = Some(3.0);
        assert_eq!(a.fraction(), 1.0);
        assert!(a.reached());
        a.sigma = Some(1.0);
        assert_eq!(a.fraction(), 1.0);
        for bad in [
            None,
            Some(f64::NAN),
            Some(f64::INFINITY),
            Some(-1.0),
            Some(0.0),
        ] {
            a.sigma = bad;
            assert_eq!(a.fraction(), 0.0, "{bad:?}");
            assert!(!a.reached(), "{bad:?}");
        }
        // Monotone: a smaller σ never shows less progress.
        let mut last = 0.0;
        for k in (1..=400).rev() {
            a.sigma = Some(f64::from(k) * 0.05);
            let f = a.fraction();
            assert!(f >= last && (0.0..=1.0).contains(&f));
            last = f;
        }
    }

    #[test]
    fn human_rendering_shows_bars_units_weak_axes_and_the_next_pose() {
        let s = sample();
        let text = s.render_human();
        assert!(text.starts_with("planecal veh-7 — collecting board poses (at 10:00:31 UTC)\n"));
        assert!(text.contains(
            "14 seen, 9 accepted, 5 rejected (near duplicate 3, adds too little information 2)"
        ));
        assert!(text.contains("well separated: 2 of 3 needed"));
        // Reached axes: full bar, "ok", in degrees.
        let rx = line_of(&text, Axis::RotationX);
        assert!(rx.contains(&progress_bar(1.0)), "{rx}");
        assert!(rx.contains("0.050 deg") && rx.contains("target 0.10 deg") && rx.ends_with("ok"));
        // σ exactly at target counts as reached.
        assert!(line_of(&text, Axis::RotationY).ends_with("ok"));
        // 6 mm against 3 mm: a quarter of the information, weak.
        let tx = line_of(&text, Axis::TranslationX);
        assert!(
            tx.contains(&progress_bar(0.25)) && tx.contains("6.00 mm"),
            "{tx}"
        );
        assert!(tx.ends_with("WEAK"), "{tx}");
        // Above target but not named weak by the solver: no marker either way.
        let ty = line_of(&text, Axis::TranslationY);
        assert!(!ty.ends_with("WEAK") && !ty.ends_with("ok"), "{ty}");
        let tz = line_of(&text, Axis::TranslationZ);
        assert!(tz.contains("not constrained yet") && tz.contains(&progress_bar(0.0)));
        assert!(tz.ends_with("WEAK"));
        // Bars line up: every axis line has its bar at the same column.
        let cols: Vec<usize> = Axis::ALL
            .iter()
            .map(|a| line_of(&text, *a).find('[').unwrap())
            .collect();
        assert!(cols.windows(2).all(|w| w[0] == w[1]), "{text}");
        assert!(text.contains(
            "weak: translation along camera z (forward), translation along camera x (right)\n"
        ));
        assert!(text.contains("next pose: tilt the board top towards the camera, about 30°\n"));
        assert!(!text.contains("result:"));
    }

    #[test]
    fn every_phase_renders_its_own_description_and_the_message() {
        let mut seen = std::collections::HashSet::new();
        for phase in ALL_PHASES {
            let mut s = sample();
            s.phase = phase.clone();
            s.message = format!("message of {phase:?}");
            let text = s.render_human();
            let first = text.lines().next().unwrap();
            assert!(first.contains(phase.describe()), "{first}");
            assert!(text.contains(&format!("  message of {phase:?}\n")));
            assert!(seen.insert(phase.describe()), "{phase:?} shares its text");
            let line = s.render_line();
            assert!(!line.contains('\n'));
            assert!(line.contains(&format!("{phase:?}")) && line.contains(&s.message));
        }
        assert!(!Phase::Collecting.is_final() && !Phase::BootChecking.is_final());
        assert!(Phase::Solved.is_final() && Phase::GaveUp.is_final() && Phase::Failed.is_final());
    }

    #[test]
    fn result_and_drift_are_shown_once_written() {
        let mut s = sample();
        s.phase = Phase::Recalibrated;
        s.weak.clear();
        s.next_pose.clear();
        s.result = Some(ResultSummary {
            path: "/var/lib/planecal/extrinsic.json".into(),
            sigma_rotation_deg: [0.05, 0.06, 0.04],
            sigma_translation_mm: [1.5, 2.0, 2.9],
            observations: 12,
            drift_mm_deg: Some([7.25, 0.31]),
        });
        let text = s.render_human();
        assert!(
            text.contains(
                "result: /var/lib/planecal/extrinsic.json from 12 observations, 1σ rotation \
             [0.050, 0.060, 0.040] deg, translation [1.50, 2.00, 2.90] mm; drift from the \
             stored result 7.25 mm, 0.31 deg\n"
            ),
            "{text}"
        );
        assert!(!text.contains("weak:") && !text.contains("next pose:"));
        assert!(
            s.render_line()
                .contains("result: /var/lib/planecal/extrinsic.json")
        );
    }

    #[test]
    fn json_is_one_line_and_reads_back_to_the_same_status() {
        for phase in ALL_PHASES {
            let mut s = sample();
            s.phase = phase;
            let j = s.to_json().unwrap();
            assert!(!j.contains('\n'));
            let back: Status = serde_json::from_str(&j).unwrap();
            assert_eq!(back, s);
        }
        let v: serde_json::Value = serde_json::from_str(&sample().to_json().unwrap()).unwrap();
        assert_eq!(v["axes"][5]["sigma"], serde_json::Value::Null);
        assert_eq!(v["phase"], "Collecting");
    }

    #[test]
    fn numbers_keep_three_significant_figures() {
        assert_eq!(number(123.4), "123");
        assert_eq!(number(12.34), "12.3");
        assert_eq!(number(1.234), "1.23");
        assert_eq!(number(0.01234), "0.012");
        assert_eq!(number(0.0001234), "1.2e-4");
        assert_eq!(time_of_day_utc(1_772_445_631_999_999_999), "10:00:31 UTC");
    }
}
