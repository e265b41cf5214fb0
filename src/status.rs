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
