//! `planecal calibrate <recording> --out <dir> [--mode ml|plane] [--prior FILE]`: the whole
//! pipeline in one process (`--prior`: an earlier extrinsic.json predicts where the board is in
//! each scan, `crate::pipeline::prior`). Exit 0: a result was written to `<dir>/extrinsic.json`; 2: the recording was read but
//! coverage (or the solution's uncertainty) did not reach the targets, the weak directions are
//! named; 1: an input could not be read, the file is named. Nothing is written unless a result
//! passes.

use crate::output::extrinsic::{WriteOutcome, WritePolicy, write_extrinsic};
use crate::pipeline::{CalibrateOptions, CalibrationReport, SolveMode, SolverOutcome, calibrate};
use crate::solve::coverage::QuarantineReason;
use anyhow::Context;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

/// Exit code when the inputs were read but no result passed.
pub const EXIT_NOT_REACHED: u8 = 2;
/// Exit code for input errors.
pub const EXIT_INPUT_ERROR: u8 = 1;

/// Board-scale quarantines from which the summary names the print scale as the likely cause.
const SCALE_QUARANTINES_FOR_VERDICT: usize = 3;

/// Arguments of `planecal calibrate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The recording directory (lidar.pcap, lidar.json, camera.yaml, camera/, optional board.toml).
    pub recording: PathBuf,
    /// Directory to write extrinsic.json into (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Estimator: `ml` (joint maximum likelihood, default) or `plane` (the plane-to-plane baseline).
    #[arg(long, default_value = "ml", value_parser = ["ml", "plane"])]
    pub mode: String,
    /// Board definition when the recording has no board.toml (default: the A3 board of the config).
    #[arg(long)]
    pub board: Option<PathBuf>,
    /// Replace an existing result even if the new one has a larger uncertainty.
    #[arg(long)]
    pub force: bool,
    /// A known extrinsic (an earlier extrinsic.json): the LiDAR search prefers the board where it
    /// and the camera's pose put it, and searches each scan whole when nothing is there.
    #[arg(long)]
    pub prior: Option<PathBuf>,
    /// Also write every observation the hold tracker made (accepted or not), as a JSON array, to
    /// this file: to compare them with a simulator's truth or re-solve them another way.
    #[arg(long)]
    pub observations: Option<PathBuf>,
}

/// Runs the subcommand and maps the outcome to the exit code.
pub fn main(args: &Args) -> ExitCode {
    match run(args) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(EXIT_NOT_REACHED),
        Err(e) => {
            eprintln!("planecal: {e:#}");
            ExitCode::from(EXIT_INPUT_ERROR)
        }
    }
}

/// Runs the pipeline; `Ok(true)` when a result was written.
pub fn run(args: &Args) -> anyhow::Result<bool> {
    let options = CalibrateOptions {
        mode: if args.mode == "plane" {
            SolveMode::Plane
        } else {
            SolveMode::Ml
        },
        board: args.board.clone(),
        prior: match &args.prior {
            Some(p) => Some(
                crate::pipeline::prior::ExtrinsicPrior::read(p)
                    .with_context(|| format!("reading the prior {}", p.display()))?,
            ),
            None => None,
        },
        ..CalibrateOptions::default()
    };
    let report = calibrate(&args.recording, &options)
        .with_context(|| format!("calibrating from {}", args.recording.display()))?;
    if let Some(path) = &args.observations {
        let json = serde_json::to_vec(&report.observations).context("serialising observations")?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    let mut out = std::io::stdout().lock();
    write!(out, "{}", summary(&report)).context("writing to stdout")?;
    let Some(ex) = &report.extrinsic else {
        return Ok(false);
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating output directory {}", args.out.display()))?;
    let path = args.out.join("extrinsic.json");
    match write_extrinsic(&path, ex, WritePolicy { force: args.force })
        .with_context(|| format!("writing {}", path.display()))?
    {
        WriteOutcome::Written {
            previous_in_history,
        } => {
            writeln!(out, "wrote {}", path.display())?;
            if let Some(p) = previous_in_history {
                writeln!(out, "previous result moved to {}", p.display())?;
            }
            Ok(true)
        }
        WriteOutcome::KeptExisting { reason } => {
            writeln!(
                out,
                "kept the existing {}: {reason} (use --force to replace it)",
                path.display()
            )?;
            Ok(false)
        }
    }
}

/// The human summary: inputs, observations accepted and quarantined (with reasons), σ per axis
/// against the targets, the verdict and, when refused, the weak directions and the next pose.
pub fn summary(r: &CalibrationReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "recording {}: {} frames ({} with the board, {} skipped), {} lidar scans ({} with the board)",
        r.recording.display(),
        r.frames,
        r.frames_with_board,
        r.frames_undecodable,
        r.scans,
        r.scans_with_board
    );
    for w in &r.warnings {
        let _ = writeln!(s, "warning: {w}");
    }
    let h = &r.holds;
    let _ = writeln!(
        s,
        "holds: {} ({} without lidar, {} with too few returns, {} scans straddling motion, {} scans off their hold's plane, {} ambiguous frames)",
        h.holds,
        h.holds_without_lidar,
        h.holds_with_too_few_returns,
        h.scans_straddling_motion,
        h.scans_off_the_hold,
        h.ambiguous_frames
    );
    let _ = writeln!(
        s,
        "observations: {} accepted, {} quarantined",
        r.accepted,
        r.quarantined.len()
    );
    // Grouped by kind (the figures differ per observation): count, and the first as example.
    let mut reasons: BTreeMap<&'static str, (usize, String)> = BTreeMap::new();
    let mut scale_ratios: Vec<f64> = Vec::new();
    // The set's own list: it also holds an early board quarantined after it was accepted.
    for (_, q) in &r.quarantined {
        if let QuarantineReason::BoardScale { ratio } = q {
            scale_ratios.push(*ratio);
        }
        let e = reasons
            .entry(reason_kind(q))
            .or_insert_with(|| (0, q.to_string()));
        e.0 += 1;
    }
    for (kind, (n, example)) in &reasons {
        if *n == 1 {
            let _ = writeln!(s, "  quarantined 1 ({kind}): {example}");
        } else {
            let _ = writeln!(s, "  quarantined {n} ({kind}), e.g. {example}");
        }
    }
    // A wrong print scale shows as many scale quarantines before the set check can run: say so
    // first, since more poses will not help.
    if scale_ratios.len() >= SCALE_QUARANTINES_FOR_VERDICT {
        let lo = scale_ratios.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = scale_ratios
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        let _ = writeln!(
            s,
            "likely cause: {} observations put the board at another distance than the LiDAR (camera/LiDAR {lo:.3}–{hi:.3}): check that board.toml's square_m is the printed square size",
            scale_ratios.len()
        );
    }
    let t = &r.targets;
    match &r.outcome {
        SolverOutcome::Solved(sol) => {
            let tr = sol.camera_from_lidar.translation.vector;
            let (roll, pitch, yaw) = sol.camera_from_lidar.rotation.euler_angles();
            let _ = writeln!(
                s,
                "result: T_camera_lidar translation [{:.4}, {:.4}, {:.4}] m, rotation (roll, pitch, yaw) [{:.3}, {:.3}, {:.3}]°, {} observations",
                tr.x,
                tr.y,
                tr.z,
                roll.to_degrees(),
                pitch.to_degrees(),
                yaw.to_degrees(),
                sol.observations
            );
            sigma_lines(&mut s, &sol.covariance, t);
            let _ = writeln!(
                s,
                "residuals: camera {:.3} px RMS, lidar {:.2} mm RMS{}",
                sol.camera_rms_px,
                sol.lidar_rms_m * 1e3,
                if sol.noise_consistent {
                    ""
                } else {
                    " (the residuals disagree with the detectors' noise by more than 2×: check the inputs)"
                }
            );
            if let Some(d) = &sol.hold_disagreement {
                let _ = writeln!(
                    s,
                    "hold disagreement (camera vs LiDAR board pose, estimated, in the covariance): offset σ {:.2} mm, tilt σ {:.2} mrad",
                    d.offset_sigma_m * 1e3,
                    d.tilt_sigma_rad * 1e3
                );
            }
            let _ = writeln!(s, "verdict: coverage reached, every axis within target");
        }
        SolverOutcome::Refused(refusal) => {
            if let Some(sol) = &refusal.solution {
                let _ = writeln!(
                    s,
                    "solved from {} observations (not written):",
                    sol.observations
                );
                sigma_lines(&mut s, &sol.covariance, t);
            }
            let _ = writeln!(s, "verdict: no result: {}", refusal.reason);
            // Several weak directions can be dominated by the same axis: name each axis once,
            // with its weakest direction (the list is weakest first).
            let mut named = Vec::new();
            for w in &refusal.weak {
                if named.contains(&w.axis) {
                    continue;
                }
                named.push(w.axis);
                if w.sigma_over_target.is_finite() {
                    let _ = writeln!(
                        s,
                        "  weak: {} (predicted σ {:.1}× target)",
                        w.axis.name(),
                        w.sigma_over_target
                    );
                } else {
                    let _ = writeln!(s, "  weak: {} (not observed at all)", w.axis.name());
                }
            }
            let _ = writeln!(
                s,
                "  well-separated board orientations: {}",
                refusal.separated_normals
            );
            let _ = writeln!(s, "next pose: {}", refusal.guidance);
        }
    }
    s
}

/// The σ lines of a covariance against the targets, in degrees and millimetres.
fn sigma_lines(s: &mut String, c: &nalgebra::Matrix6<f64>, t: &crate::solve::Targets) {
    let sd = |i: usize| c[(i, i)].max(0.0).sqrt();
    let _ = writeln!(
        s,
        "σ rotation about camera x, y, z: {:.3}, {:.3}, {:.3}° (target {:.3}°)",
        sd(0).to_degrees(),
        sd(1).to_degrees(),
        sd(2).to_degrees(),
        t.sigma_rotation_rad.to_degrees()
    );
    let _ = writeln!(
        s,
        "σ translation along camera x, y, z: {:.2}, {:.2}, {:.2} mm (target {:.2} mm)",
        sd(3) * 1e3,
        sd(4) * 1e3,
        sd(5) * 1e3,
        t.sigma_translation_m * 1e3
    );
}

/// A short name for the kind of a quarantine reason.
fn reason_kind(q: &QuarantineReason) -> &'static str {
    match q {
        QuarantineReason::InvalidData(_) => "invalid data",
        QuarantineReason::TooFewPoints { .. } => "too few LiDAR points",
        QuarantineReason::NearDuplicate { .. } => "near duplicate",
        QuarantineReason::NoInformation { .. } => "adds too little",
        QuarantineReason::PixelsInconsistent { .. } => "corners inconsistent",
        QuarantineReason::RangesInconsistent { .. } => "LiDAR plane inconsistent",
        QuarantineReason::PlaneMismatch { .. } => "camera/LiDAR mismatch",
        QuarantineReason::NormalsInconsistent { .. } => "another plate in the LiDAR",
        QuarantineReason::BoardScale { .. } => "board scale",
    }
}
