//! `planecal demo`: simulates a recording with a known extrinsic, replays it through the four
//! processes and prints the error of the result against the truth. No hardware, no arguments;
//! works as a normal user (everything goes into a fresh temporary directory, kept with `--keep`).

use crate::board::Board;
use crate::daemon::supervisor::{ReplayOptions, replay};
use crate::geometry::left_delta;
use crate::output::extrinsic::read_extrinsic;
use crate::pipeline::SolveMode;
use crate::sim::recording::{Settings, simulate};
use anyhow::{Context, bail};
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// The shipped 32-beam metadata the demo's LiDAR uses.
const META_32: &str = include_str!("../../config/ouster/os1-32_v2.1.1_1024x10.json");

/// Arguments of `planecal demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Seed of the simulated scene.
    #[arg(long, default_value_t = 11)]
    pub seed: u64,
    /// Board holds to simulate.
    #[arg(long, default_value_t = 13)]
    pub holds: usize,
    /// Keep the work directory (recording, truth, result) and print its path.
    #[arg(long)]
    pub keep: bool,
}

/// The demo's scene: explicit so that changes of the simulator's defaults do not change it. Small
/// (640×400 frames, a 32-beam LiDAR, no person or clutter) so that simulating and replaying take
/// about a minute; the same scene as the replay tests' solving case.
pub fn demo_settings(seed: u64, holds: usize) -> Settings {
    Settings {
        seed,
        holds,
        fps: 10.0,
        size: [640, 400],
        person: false,
        clutter: false,
        lidar_window_s: Some(0.3),
        range_sigma_m: 0.01,
        image_noise: 2.0,
        ..Settings::default()
    }
}

/// Runs the demo.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let work = WorkDir::create()?;
    let rec = work.path().join("recording");
    let out = work.path().join("out");
    let mut stdout = std::io::stdout().lock();
    let board = Board::from_toml_str(
        include_str!("../../config/boards/a3_9x6_40mm.toml"),
        "config/boards/a3_9x6_40mm.toml",
    )
    .context("reading the default board")?;
    let t0 = Instant::now();
    let sim = simulate(
        &demo_settings(args.seed, args.holds),
        META_32,
        "config/ouster/os1-32_v2.1.1_1024x10.json",
        &board,
        &rec,
    )
    .with_context(|| format!("simulating into {}", rec.display()))?;
    std::fs::write(
        work.path().join("truth.json"),
        serde_json::to_string_pretty(&sim.truth).context("serialising the truth")?,
    )
    .context("writing the truth")?;
    writeln!(
        stdout,
        "simulated {} holds, {} frames in {:.1} s: {}",
        args.holds,
        sim.frames,
        t0.elapsed().as_secs_f64(),
        rec.display()
    )?;
    let t1 = Instant::now();
    let outcome = replay(&ReplayOptions {
        recording: rec.clone(),
        out: out.clone(),
        mode: SolveMode::Ml,
        board: None,
        realtime: false,
        force: false,
        prior: None,
        instance: None,
        ipc_root: Some(work.path().join("ipc")),
        exe: None,
    })
    .context("replaying the simulated recording")?;
    writeln!(
        stdout,
        "replayed through camera, lidar, detector and solver processes in {:.1} s",
        t1.elapsed().as_secs_f64()
    )?;
    if outcome.exit != 0 {
        writeln!(stdout, "work directory kept: {}", work.keep().display())?;
        bail!("{}", outcome.message);
    }
    let path = out.join(crate::output::extrinsic::FILE_NAME);
    let ex = read_extrinsic(&path).with_context(|| format!("reading {}", path.display()))?;
    let est = ex
        .camera_from_lidar()
        .context("the written extrinsic has no valid transform")?;
    let e = left_delta(&sim.camera_from_lidar, &est);
    let rot_deg = e.fixed_rows::<3>(0).norm().to_degrees();
    let trans_mm = e.fixed_rows::<3>(3).norm() * 1e3;
    writeln!(
        stdout,
        "error against truth: rotation {rot_deg:.3}°, translation {trans_mm:.2} mm (reported 1σ: rotation {:.3}/{:.3}/{:.3}°, translation {:.2}/{:.2}/{:.2} mm; {} observations)",
        ex.sigma_rotation_deg[0],
        ex.sigma_rotation_deg[1],
        ex.sigma_rotation_deg[2],
        ex.sigma_translation_mm[0],
        ex.sigma_translation_mm[1],
        ex.sigma_translation_mm[2],
        ex.observations
    )?;
    write_axes(&mut stdout, &e, &ex.covariance)?;
    if args.keep {
        let kept: PathBuf = work.keep();
        writeln!(stdout, "work directory kept: {}", kept.display())?;
    } else {
        writeln!(
            stdout,
            "(the recording, truth, result and overlay are removed; --keep keeps them)"
        )?;
    }
    Ok(())
}

/// The error per axis beside the reported σ (the left perturbation in the camera frame, as the
/// covariance is given), and the normalised estimation error squared over all six axes: what
/// "the covariance is honest" means for this one run (6 expected on average; above 22.5 is
/// beyond the χ²₆ 99.9 % point).
fn write_axes(
    out: &mut impl Write,
    error: &nalgebra::Vector6<f64>,
    covariance: &[[f64; 6]; 6],
) -> anyhow::Result<()> {
    let cov = nalgebra::Matrix6::from_row_iterator(covariance.iter().flatten().copied());
    writeln!(out, "  axis (camera frame)     error       1σ   error/σ")?;
    let names = [
        "rotation x",
        "rotation y",
        "rotation z",
        "translation x",
        "translation y",
        "translation z",
    ];
    for (k, ((name, e), var)) in names
        .iter()
        .zip(error.iter())
        .zip(cov.diagonal().iter())
        .enumerate()
    {
        let sigma = var.sqrt();
        if k < 3 {
            writeln!(
                out,
                "  {name:<18} {:>8.3}° {:>7.3}° {:>8.2}",
                e.to_degrees(),
                sigma.to_degrees(),
                e / sigma
            )?;
        } else {
            writeln!(
                out,
                "  {name:<18} {:>7.2} mm {:>5.2} mm {:>8.2}",
                e * 1e3,
                sigma * 1e3,
                e / sigma
            )?;
        }
    }
    match cov.cholesky() {
        Some(ch) => writeln!(
            out,
            "  NEES eᵀΣ⁻¹e = {:.1} (6 expected on average for an honest covariance)",
            error.dot(&ch.solve(error))
        )?,
        None => writeln!(
            out,
            "  NEES: the reported covariance is not positive definite"
        )?,
    }
    Ok(())
}

/// A fresh private directory in the temp dir, removed on drop unless kept.
struct WorkDir {
    path: PathBuf,
    keep: bool,
}

impl WorkDir {
    fn create() -> anyhow::Result<Self> {
        let path = std::env::temp_dir().join(format!(
            "planecal-demo-{}-{}",
            std::process::id(),
            crate::daemon::now_ns()
        ));
        std::fs::create_dir(&path)
            .with_context(|| format!("creating the work directory {}", path.display()))?;
        Ok(Self { path, keep: false })
    }

    fn path(&self) -> &std::path::Path {
        &self.path
    }

    fn keep(mut self) -> PathBuf {
        self.keep = true;
        self.path.clone()
    }
}

impl Drop for WorkDir {
    fn drop(&mut self) {
        if !self.keep
            && let Err(e) = std::fs::remove_dir_all(&self.path)
        {
            tracing::warn!(path = %self.path.display(), error = %e, "could not remove the work directory");
        }
    }
}
