//! The solver process: observations in, `extrinsic.json` out.
//!
//! Every observation's decision is appended (fsynced) to the observation log before the next
//! message is taken, and a restarted solver replays the log through a fresh solver stage, which
//! gives the same decisions in the same order (the stage is deterministic), so a kill loses no
//! accepted observation. An observation already in the log (a restarted detector re-sends its
//! stream) is recognised and not offered twice. A `Status` is published after every decision and
//! on a timer (`[status] update_rate_hz`) for late joiners.

use super::recording::Recording;
use super::{DaemonError, DetectorMessage, DetectorSummary, EXIT_NOT_REACHED, EXIT_OK};
use crate::ipc::{Flow, Ipc, IpcConfig, MessagePublisher, Role, RunEnd, StatusHeader, Woken};
use crate::output::extrinsic::{Extrinsic, Residuals, WriteOutcome, WritePolicy, write_extrinsic};
use crate::output::obslog::{ObsLog, Record};
use crate::pipeline::solver::{SolveMode, SolverOutcome, SolverStage, describe};
use crate::solve::Observation;
use crate::solve::coverage::{CoverageConfig, Decision, StopStatus};
use crate::status::{AxisProgress, Phase, RejectCount, ResultSummary, Status};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

/// The observation log's name inside the output directory of a replay.
pub const OBSERVATION_LOG: &str = crate::config::OBSERVATION_LOG_FILE_NAME;

/// The solver's state without IPC: the stage, what it has seen, and its log.
pub struct SolverCore {
    stage: SolverStage,
    camera: Box<dyn crate::camera::Projection + Send + Sync>,
    log: ObsLog,
    known: HashMap<u64, Vec<Observation>>,
    seen: u32,
    restored: usize,
    duplicates: u64,
    min_separated_normals: usize,
}

impl std::fmt::Debug for SolverCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SolverCore")
            .field("stage", &self.stage)
            .field("log", &self.log)
            .field("seen", &self.seen)
            .field("restored", &self.restored)
            .finish()
    }
}

impl SolverCore {
    /// Opens (or creates) the log at `log_path` and replays its records into a fresh stage.
    pub fn open(rec: &Recording, mode: SolveMode, log_path: &Path) -> Result<Self, DaemonError> {
        Self::open_with(rec, mode, log_path, CoverageConfig::default())
    }

    /// [`SolverCore::open`] with the coverage thresholds and σ targets `config` (the live
    /// processes take them from `[solver]`).
    pub fn open_with(
        rec: &Recording,
        mode: SolveMode,
        log_path: &Path,
        config: CoverageConfig,
    ) -> Result<Self, DaemonError> {
        let mut stage = SolverStage::new(
            Box::new(rec.intrinsics.model.clone()),
            rec.board.clone(),
            mode,
            config,
        );
        let (log, records) = ObsLog::open(log_path)?;
        let mut known: HashMap<u64, Vec<Observation>> = HashMap::new();
        let restored = records.len();
        let mut seen = 0u32;
        for r in records {
            let (o, was_accepted) = match r {
                Record::Accepted(o) => (o, true),
                Record::Quarantined { observation, .. } => (observation, false),
            };
            let d = stage.push(o.clone());
            if matches!(d, Decision::Accepted { .. }) != was_accepted {
                // Only a different build of the stage can decide differently; the log's
                // decision is what the technician saw, the stage's is what the result uses.
                tracing::warn!(
                    host_time_ns = o.host_time_ns,
                    logged_accepted = was_accepted,
                    decision = ?d,
                    "restored observation decided differently than logged"
                );
            }
            seen = seen.saturating_add(1);
            known.entry(o.host_time_ns).or_default().push(o);
        }
        if restored > 0 {
            tracing::info!(
                restored,
                accepted = stage.accepted(),
                "observation log restored"
            );
        }
        Ok(Self {
            stage,
            camera: Box::new(rec.intrinsics.model.clone()),
            log,
            known,
            seen,
            restored,
            duplicates: 0,
            min_separated_normals: config.min_separated_normals,
        })
    }

    /// Records restored from the log at open.
    pub fn restored(&self) -> usize {
        self.restored
    }

    /// Observations recognised as already logged and not offered again.
    pub fn duplicates(&self) -> u64 {
        self.duplicates
    }

    /// Offers one observation: decides, logs (fsynced) and returns the decision; `None` when it
    /// is already in the log.
    pub fn offer(&mut self, o: Observation) -> Result<Option<Decision>, DaemonError> {
        if self
            .known
            .get(&o.host_time_ns)
            .is_some_and(|v| v.contains(&o))
        {
            self.duplicates += 1;
            return Ok(None);
        }
        let d = self.stage.push(o.clone());
        let record = match &d {
            Decision::Accepted { .. } => Record::Accepted(o.clone()),
            Decision::Quarantined(q) => Record::Quarantined {
                observation: o.clone(),
                reason: q.to_string(),
            },
        };
        self.log.append(&record)?;
        tracing::info!(host_time_ns = o.host_time_ns, decision = ?d, "observation");
        self.seen = self.seen.saturating_add(1);
        self.known.entry(o.host_time_ns).or_default().push(o);
        Ok(Some(d))
    }

    /// The stage (accepted set, coverage).
    pub fn stage(&self) -> &SolverStage {
        &self.stage
    }

    /// The status as of now.
    pub fn status(&self, instance: &str, phase: Phase, message: String) -> Status {
        let cov = self.stage.coverage();
        let targets = self.stage.targets();
        let predicted = cov.predicted_covariance();
        let axes = crate::solve::Axis::ALL
            .iter()
            .map(|a| {
                let i = a.index();
                let rotation = i < 3;
                let (scale, target, unit) = if rotation {
                    (
                        1f64.to_degrees(),
                        targets.sigma_rotation_rad.to_degrees(),
                        "deg",
                    )
                } else {
                    (1e3, targets.sigma_translation_m * 1e3, "mm")
                };
                AxisProgress {
                    axis: a.name().to_owned(),
                    sigma: predicted
                        .as_ref()
                        .map(|c| c[(i, i)].max(0.0).sqrt() * scale)
                        .filter(|s| s.is_finite()),
                    target,
                    unit: unit.to_owned(),
                }
            })
            .collect();
        let mut reasons: BTreeMap<String, u32> = BTreeMap::new();
        for (_, q) in cov.quarantined() {
            let class = format!("{q:?}");
            let class = class
                .split(['(', ' ', '{'])
                .next()
                .unwrap_or_default()
                .to_owned();
            *reasons.entry(class).or_default() += 1;
        }
        let weak = match cov.stop() {
            StopStatus::NotYet { weak, .. } => {
                weak.iter().map(|w| w.axis.name().to_owned()).collect()
            }
            _ => Vec::new(),
        };
        let next_pose = if matches!(phase, Phase::Collecting | Phase::Starting | Phase::Refused) {
            cov.guidance(self.camera.as_ref())
        } else {
            String::new()
        };
        Status {
            instance: instance.to_owned(),
            phase,
            time_ns: super::now_ns(),
            observations_seen: self.seen,
            accepted: u32::try_from(self.stage.accepted()).unwrap_or(u32::MAX),
            rejected: reasons
                .into_iter()
                .map(|(reason, count)| RejectCount { reason, count })
                .collect(),
            axes,
            separated_normals: [
                u32::try_from(cov.separated_normals()).unwrap_or(u32::MAX),
                u32::try_from(self.min_separated_normals).unwrap_or(u32::MAX),
            ],
            weak,
            next_pose,
            message,
            result: None,
        }
    }
}

/// How a solver run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct SolverReport {
    /// The process exit status ([`EXIT_OK`] or [`EXIT_NOT_REACHED`]).
    pub exit: u8,
    /// One line: the verdict.
    pub message: String,
    /// The detector's counts.
    pub detector: DetectorSummary,
    /// The written file, if any.
    pub written: Option<PathBuf>,
}

/// Settings of the solver process in replay.
#[derive(Debug, Clone)]
pub struct SolverOptions {
    /// Estimator.
    pub mode: SolveMode,
    /// Output directory (`extrinsic.json`, `history/`, the observation log).
    pub out: PathBuf,
    /// Replace a result even if the new one has a larger uncertainty.
    pub force: bool,
    /// Status period.
    pub status_interval: Duration,
}

/// Runs the solver until the detector's end of stream (replay) or a stop.
pub fn run(
    config: &IpcConfig,
    rec: &Recording,
    options: &SolverOptions,
) -> Result<SolverReport, DaemonError> {
    let ipc = Ipc::open(config, Role::Solver)?;
    std::fs::create_dir_all(&options.out).map_err(|error| DaemonError::Io {
        path: options.out.clone(),
        op: "creating the output directory",
        error,
    })?;
    let mut core = SolverCore::open(rec, options.mode, &options.out.join(OBSERVATION_LOG))?;
    let subscriber = ipc.observation_subscriber::<DetectorMessage>()?;
    let mut status_pub = ipc.status_publisher::<Status>()?;
    let instance = config.instance.clone();
    status_pub.publish(&core.status(
        &instance,
        if core.restored() > 0 {
            Phase::Collecting
        } else {
            Phase::Starting
        },
        format!("restored {} observations from the log", core.restored()),
    ))?;
    let waiter = ipc.waiter()?;
    let mut failure: Option<DaemonError> = None;
    let mut end_of_stream: Option<DetectorSummary> = None;
    let mut step = |woken: Woken,
                    core: &mut SolverCore,
                    status_pub: &mut MessagePublisher<Status, StatusHeader>|
     -> Result<Flow, DaemonError> {
        if woken == Woken::Tick {
            status_pub.serve_late_joiners()?;
            return Ok(Flow::Continue);
        }
        while let Some(m) = subscriber.receive()? {
            match m.value {
                DetectorMessage::Observation(o) => {
                    if let Some(d) = core.offer(*o)? {
                        let msg = match d {
                            Decision::Accepted { .. } => "observation accepted".to_owned(),
                            Decision::Quarantined(q) => format!("observation quarantined: {q}"),
                        };
                        status_pub.publish(&core.status(&instance, Phase::Collecting, msg))?;
                    }
                }
                DetectorMessage::EndOfStream(s) => {
                    end_of_stream = Some(s);
                    return Ok(Flow::Stop);
                }
            }
        }
        Ok(Flow::Continue)
    };
    let end = waiter.run(
        &[&subscriber],
        Some(options.status_interval),
        |w| match step(w, &mut core, &mut status_pub) {
            Ok(f) => f,
            Err(e) => {
                failure = Some(e);
                Flow::Stop
            }
        },
    )?;
    if let Some(e) = failure {
        return Err(e);
    }
    let Some(detector) = end_of_stream else {
        let _ = end == RunEnd::StopRequested;
        return Err(DaemonError::Stopped);
    };
    status_pub.publish(&core.status(&instance, Phase::Solving, "solving".to_owned()))?;
    let outcome = core.stage().finish();
    let (exit, message, written, status) = match &outcome {
        SolverOutcome::Solved(s) => {
            let ex = Extrinsic::new(
                &s.camera_from_lidar,
                &s.covariance,
                u32::try_from(s.observations).unwrap_or(u32::MAX),
                Residuals {
                    camera_rms_px: s.camera_rms_px,
                    lidar_rms_m: s.lidar_rms_m,
                },
                SystemTime::now(),
                rec.provenance()?,
            );
            let path = options.out.join(crate::output::extrinsic::FILE_NAME);
            match write_extrinsic(
                &path,
                &ex,
                WritePolicy {
                    force: options.force,
                },
            )? {
                WriteOutcome::Written { .. } => {
                    write_overlay(rec, &core, &path, &options.out);
                    let mut st = core.status(
                        &instance,
                        Phase::Solved,
                        format!("wrote {}", path.display()),
                    );
                    st.result = Some(ResultSummary {
                        path: path.display().to_string(),
                        sigma_rotation_deg: ex.sigma_rotation_deg,
                        sigma_translation_mm: ex.sigma_translation_mm,
                        observations: ex.observations,
                        drift_mm_deg: None,
                    });
                    (EXIT_OK, format!("wrote {}", path.display()), Some(path), st)
                }
                WriteOutcome::KeptExisting { reason } => {
                    let m = format!(
                        "kept the existing {}: {reason} (use --force to replace it)",
                        path.display()
                    );
                    (
                        EXIT_NOT_REACHED,
                        m.clone(),
                        None,
                        core.status(&instance, Phase::Refused, m),
                    )
                }
            }
        }
        SolverOutcome::Refused(r) => {
            let mut m = format!("no result: {}", r.reason);
            if !r.weak.is_empty() && !m.contains("weak") {
                m.push_str(&format!("; weak: {}", describe(&r.weak)));
            }
            let mut st = core.status(&instance, Phase::Refused, m.clone());
            st.next_pose = r.guidance.clone();
            (EXIT_NOT_REACHED, m, None, st)
        }
    };
    status_pub.publish(&status)?;
    tracing::info!(exit, %message, duplicates = core.duplicates(), "solver done");
    Ok(SolverReport {
        exit,
        message,
        detector,
        written,
    })
}

/// File name of the overlay written beside `extrinsic.json`.
pub const OVERLAY_FILE: &str = "overlay.png";

/// Draws the recording's LiDAR points through the new result on the frame of an accepted
/// observation (the middle one), beside a coverage panel, as `<out>/overlay.png` — for checking
/// the result by eye. Best effort: a failure is logged and never costs the result.
fn write_overlay(rec: &Recording, core: &SolverCore, extrinsic: &Path, out: &Path) {
    let accepted = core.stage().coverage().accepted();
    let frame = accepted
        .get(accepted.len() / 2)
        .map(|o| o.host_time_ns)
        // A hold's time is one of its frames' in practice; else the overlay takes the middle frame.
        .filter(|t| {
            ["png", "jpg", "pgm"]
                .iter()
                .any(|ext| rec.frames_dir.join(format!("{t}.{ext}")).exists())
        });
    let args = crate::cli::overlay::Args {
        recording: rec.dir.clone(),
        extrinsic: extrinsic.to_path_buf(),
        frame,
        index: None,
        out: out.join(OVERLAY_FILE),
    };
    match crate::cli::overlay::run(&args) {
        Ok(()) => tracing::info!(path = %args.out.display(), "overlay written"),
        Err(e) => tracing::warn!(error = %format!("{e:#}"), "no overlay written"),
    }
}
