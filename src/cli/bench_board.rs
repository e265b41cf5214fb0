//! `planecal bench board`: checkerboard detection time per image and corner error, on the shared
//! real images and on renders with exact truth, against OpenCV (the reference times shipped with the
//! data and, with `--opencv-python`, OpenCV timed on this machine in the same run).

use crate::board::Board;
use crate::board::detect::{self, Detection, DetectorConfig, GreyImage, StageTimes};
use crate::camera::CameraModel;
use crate::sim::render::{self, Appearance, Scene};
use anyhow::Context;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `planecal bench board`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The shared checkerboard data folder (default: `../shared/data/checkerboards` beside the
    /// workspace, else `/work/shared/data/checkerboards`).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Timed runs per image (the median is reported).
    #[arg(long, default_value_t = 7)]
    pub repeats: usize,
    /// A Python interpreter with `opencv-python-headless` and numpy: OpenCV is then timed on the
    /// same images (and renders) in this run, on this machine.
    #[arg(long)]
    pub opencv_python: Option<PathBuf>,
    /// Only the images whose name contains this text.
    #[arg(long)]
    pub only: Option<String>,
    /// Instead: detect the board (`--board`, default the shipped A3) in every frame of this frame
    /// directory (a recording's `camera/`), in order, and print the thread CPU per frame split by
    /// outcome (found on the working level / found by the full-resolution retry / not found).
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// The board of `--frames` (a board.toml).
    #[arg(long)]
    pub board: Option<PathBuf>,
}

/// The checkerboard folder of the shared data.
pub fn shared_checkerboards() -> PathBuf {
    let beside = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/checkerboards");
    if beside.is_dir() {
        beside
    } else {
        PathBuf::from("/work/shared/data/checkerboards")
    }
}

/// The board of the OpenCV sample images: 9 × 6 inner corners, 25 mm.
pub fn opencv_sample_board() -> Board {
    Board {
        inner_corners: [9, 6],
        square_m: 0.025,
        outline_m: None,
    }
}

/// The ACFR board: 5 × 7 inner corners, 95 mm squares, 610 × 850 mm (squares centred).
pub fn acfr_board() -> Board {
    let s = 0.095;
    let (mx, my) = ((0.610 - 6.0 * s) / 2.0, (0.850 - 8.0 * s) / 2.0);
    Board {
        inner_corners: [5, 7],
        square_m: s,
        outline_m: Some([-s - mx, -s - my, 5.0 * s + mx, 7.0 * s + my]),
    }
}

/// The DESIGN.md A3 board.
pub fn a3_board() -> Board {
    Board {
        inner_corners: [8, 5],
        square_m: 0.040,
        outline_m: Some([-0.070, -0.0685, 0.350, 0.2285]),
    }
}

struct Case {
    name: String,
    image: GreyImage,
    board: Board,
    /// Reference corners (OpenCV classic + cornerSubPix from the JSON, or the render's truth).
    truth: Option<Vec<[f64; 2]>>,
    truth_is_exact: bool,
    reference_ms: Option<(f64, f64)>,
}

const OPENCV_SCRIPT: &str = r#"
import sys, json, time, cv2, numpy as np
cv2.setNumThreads(2)
out = {}
for line in sys.stdin:
    path, cols, rows = line.split()
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    ps = (int(cols), int(rows))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    def classic():
        ok, c = cv2.findChessboardCorners(img, ps, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if ok:
            c = cv2.cornerSubPix(img, c, (11, 11), (-1, -1), crit)
        return ok, c
    def sb():
        return cv2.findChessboardCornersSB(img, ps)
    res = {}
    for name, f in (("classic", classic), ("sb", sb)):
        ts = []
        for _ in range(3):
            t = time.perf_counter(); ok, c = f(); ts.append((time.perf_counter() - t) * 1e3)
        ts.sort()
        res[name] = {"found": bool(ok), "ms": ts[1], "corners": c.reshape(-1, 2).tolist() if ok else []}
    out[path] = res
json.dump(out, sys.stdout)
"#;

/// Runs the benchmark.
pub fn run(args: &Args) -> anyhow::Result<()> {
    if let Some(dir) = &args.frames {
        return run_frames(dir, args.board.as_deref());
    }
    let data = args.data.clone().unwrap_or_else(shared_checkerboards);
    let mut cases = shared_cases(&data)?;
    cases.extend(render_cases()?);
    if let Some(only) = &args.only {
        cases.retain(|c| c.name.contains(only.as_str()));
    }
    let cfg = DetectorConfig::default();
    // The detector as it was before the full-resolution retry, timed in the same run.
    let cfg_before = DetectorConfig {
        full_resolution_retry: false,
        ..DetectorConfig::default()
    };
    let repeats = args.repeats.max(1);
    let tmp = tempfile_dir()?;
    let opencv = match &args.opencv_python {
        Some(py) => Some(run_opencv(py, &cases, &tmp)?),
        None => None,
    };
    let mut stdout = std::io::stdout().lock();
    writeln!(
        stdout,
        "{:<28} {:>5} {:>5} {:>8} {:>6} {:>8} {:>6} {:>9} {:>9} {:>7} {:>7} {:>9} {:>9} {:>8} {:>8}",
        "image",
        "found",
        "n",
        "ms",
        "found0",
        "ms0",
        "ms/ms0",
        "ref_cls",
        "ref_SB",
        "vsCls",
        "vsSB",
        "rms_px",
        "ocv_rms",
        "ocv_ms",
        "ocvSB_ms"
    )?;
    let (mut sum_ours, mut sum_cls, mut sum_sb) = (0.0, 0.0, 0.0);
    let (mut sum_now, mut sum_before) = (0.0, 0.0);
    let mut stages: Vec<(String, StageTimes)> = Vec::with_capacity(cases.len());
    for case in &cases {
        let view = case.image.view()?;
        let mut times = Vec::with_capacity(repeats);
        let mut last: Option<Detection> = None;
        let mut runs: Vec<StageTimes> = Vec::with_capacity(repeats);
        for _ in 0..repeats {
            let t0 = Instant::now();
            let (d, st) = detect::detect_timed(&view, &case.board, &cfg)?;
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            last = d;
            runs.push(st);
        }
        stages.push((case.name.clone(), median_stages(&runs)));
        times.sort_by(f64::total_cmp);
        let ms = times.get(times.len() / 2).copied().unwrap_or(0.0);
        let mut times0 = Vec::with_capacity(repeats);
        let mut found0 = false;
        for _ in 0..repeats {
            let t0 = Instant::now();
            let d = detect::detect(&view, &case.board, &cfg_before)?;
            times0.push(t0.elapsed().as_secs_f64() * 1e3);
            found0 = d.is_some();
        }
        times0.sort_by(f64::total_cmp);
        let ms0 = times0.get(times0.len() / 2).copied().unwrap_or(0.0);
        sum_now += ms;
        sum_before += ms0;
        let n = last.as_ref().map_or(0, |d| d.corners.len());
        let rms = match (&last, &case.truth) {
            (Some(d), Some(t)) => corner_rms(d, t, &case.board),
            _ => None,
        };
        let ocv = opencv.as_ref().and_then(|o| o.get(&case.name));
        let (ocv_ms, ocv_sb_ms, ocv_rms) = match ocv {
            Some(r) => (
                Some(r.classic_ms),
                Some(r.sb_ms),
                match (&r.classic_corners, &case.truth) {
                    (Some(c), Some(t)) if case.truth_is_exact => nearest_rms(c, t),
                    _ => None,
                },
            ),
            None => (None, None, None),
        };
        // Ratios against the same-machine OpenCV run when there is one, else the shipped times.
        let (cls, sb) = match (ocv_ms, ocv_sb_ms, case.reference_ms) {
            (Some(a), Some(b), _) => (Some(a), Some(b)),
            (_, _, Some((a, b))) => (Some(a), Some(b)),
            _ => (None, None),
        };
        if let (Some(a), Some(b)) = (cls, sb) {
            sum_ours += ms;
            sum_cls += a;
            sum_sb += b;
        }
        let f = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |x| format!("{x:.p$}"));
        writeln!(
            stdout,
            "{:<28} {:>5} {:>5} {:>8.2} {:>6} {:>8.2} {:>6.2} {:>9} {:>9} {:>7} {:>7} {:>9} {:>9} {:>8} {:>8}",
            case.name,
            last.is_some(),
            n,
            ms,
            found0,
            ms0,
            ms / ms0.max(1e-9),
            f(case.reference_ms.map(|r| r.0), 2),
            f(case.reference_ms.map(|r| r.1), 2),
            f(cls.map(|c| c / ms), 2),
            f(sb.map(|s| s / ms), 2),
            f(rms, 3),
            f(ocv_rms, 3),
            f(ocv_ms, 2),
            f(ocv_sb_ms, 2),
        )?;
    }
    writeln!(
        stdout,
        "\ntotal: ours {sum_ours:.1} ms, OpenCV classic+cornerSubPix {sum_cls:.1} ms ({:.2}x ours), \
         findChessboardCornersSB {sum_sb:.1} ms ({:.2}x ours); reference = {}",
        sum_cls / sum_ours.max(1e-9),
        sum_sb / sum_ours.max(1e-9),
        if opencv.is_some() {
            "OpenCV timed in this run"
        } else {
            "times shipped in opencv_reference_corners.json (2-core machine)"
        }
    )?;
    writeln!(
        stdout,
        "all images: ours {sum_now:.1} ms, without the full-resolution retry {sum_before:.1} ms \
         ({:.2}x)",
        sum_now / sum_before.max(1e-9)
    )?;
    writeln!(
        stdout,
        "columns: ms = our median; found0/ms0 = without the full-resolution retry (the detector \
         before it), same run; ms/ms0 = their ratio; ref_* = shipped OpenCV times; vsCls/vsSB = OpenCV time / ours; \
         rms_px = our corners against the OpenCV classic+cornerSubPix corners (real images) or the \
         exact truth (renders); ocv_rms = OpenCV classic+cornerSubPix against the exact truth"
    )?;
    writeln!(
        stdout,
        "\nper stage (median over the runs, ms): level = float copy, downsampling, smoothing; \
         resp = ChESS response; cand = NMS and edge directions; grid = grid growing; refine = \
         subpixel refinement; label = validation and labelling; grids = grids refined"
    )?;
    writeln!(
        stdout,
        "{:<28} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6}",
        "image", "level", "resp", "cand", "grid", "refine", "label", "ncand", "grids"
    )?;
    for (name, st) in &stages {
        writeln!(
            stdout,
            "{:<28} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>6} {:>6}",
            name,
            st.level_s * 1e3,
            st.response_s * 1e3,
            st.candidates_s * 1e3,
            st.grid_s * 1e3,
            st.refine_s * 1e3,
            st.label_s * 1e3,
            st.candidates,
            st.grids_tried
        )?;
    }
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}

/// Stage by stage median of several runs (the counts are the same in every run).
fn median_stages(runs: &[StageTimes]) -> StageTimes {
    let med = |f: fn(&StageTimes) -> f64| {
        let mut v: Vec<f64> = runs.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    StageTimes {
        level_s: med(|s| s.level_s),
        response_s: med(|s| s.response_s),
        candidates_s: med(|s| s.candidates_s),
        grid_s: med(|s| s.grid_s),
        refine_s: med(|s| s.refine_s),
        label_s: med(|s| s.label_s),
        candidates: runs.first().map_or(0, |s| s.candidates),
        grids_tried: runs.first().map_or(0, |s| s.grids_tried),
        levels: runs.first().map_or(0, |s| s.levels),
    }
}

fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("planecal-bench-board-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

fn shared_cases(data: &Path) -> anyhow::Result<Vec<Case>> {
    let ref_path = data.join("opencv_reference_corners.json");
    let text = std::fs::read_to_string(&ref_path)
        .with_context(|| format!("reading {}", ref_path.display()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", ref_path.display()))?;
    let images = json
        .get("images")
        .and_then(|v| v.as_object())
        .with_context(|| format!("{}: no `images` object", ref_path.display()))?;
    let mut out = Vec::new();
    for (name, entry) in images {
        let det = entry.get("detectors");
        let get = |d: &str| det.and_then(|x| x.get(d));
        let ms = |d: &str| {
            get(d)
                .and_then(|x| x.get("time_ms"))
                .and_then(|v| v.as_f64())
        };
        let corners = get("findChessboardCorners+cornerSubPix")
            .and_then(|x| x.get("corners"))
            .and_then(|c| c.as_array())
            .map(|a| {
                a.iter()
                    .filter_map(|p| Some([p.get(0)?.as_f64()?, p.get(1)?.as_f64()?]))
                    .collect::<Vec<_>>()
            })
            .filter(|v| !v.is_empty());
        let board = if name.starts_with("acfr") {
            acfr_board()
        } else {
            opencv_sample_board()
        };
        let image = crate::cli::inspect_board::load_grey(&data.join(name))?;
        out.push(Case {
            name: name.clone(),
            image,
            board,
            truth: corners,
            truth_is_exact: false,
            reference_ms: ms("findChessboardCorners+cornerSubPix")
                .zip(ms("findChessboardCornersSB")),
        });
    }
    Ok(out)
}

fn render_cases() -> anyhow::Result<Vec<Case>> {
    let board = a3_board();
    let mut out = Vec::new();
    for (w, h, f) in [(1280u32, 800u32, 1000.0), (1920, 1200, 1500.0)] {
        let lens = CameraModel::plumb_bob(
            w,
            h,
            f,
            f,
            f64::from(w) / 2.0 - 0.3,
            f64::from(h) / 2.0 + 0.2,
            [-0.25, 0.08, 0.0005, -0.0003, -0.01],
        )?;
        for with_board in [true, false] {
            let pose = Isometry3::from_parts(
                Translation3::new(-0.12, -0.08, if with_board { 1.0 } else { -1.0 }),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -0.25, 0.1)),
            );
            let look = Appearance {
                noise_sigma: 2.0,
                defocus_sigma_px: 0.8,
                light_gradient: [0.4, -0.2],
                vignetting: 0.2,
                supersampling: 8,
                seed: 7,
                ..Appearance::default()
            }
            .with_random_clutter([w, h], 40, 25.0, 11);
            let t0 = Instant::now();
            let r = render::render(
                &Scene {
                    board: &board,
                    camera_from_board: pose,
                    lens: &lens,
                },
                &look,
            )?;
            tracing::info!(
                width = w,
                height = h,
                with_board,
                ms = t0.elapsed().as_secs_f64() * 1e3,
                "rendered"
            );
            let truth: Vec<[f64; 2]> = r
                .corners
                .iter()
                .filter(|c| c.visible)
                .filter_map(|c| c.pixel.map(|p| [p.x, p.y]))
                .collect();
            out.push(Case {
                name: format!(
                    "render {w}x{h} {}",
                    if with_board { "board" } else { "empty" }
                ),
                image: r.image,
                board: board.clone(),
                truth: with_board.then_some(truth),
                truth_is_exact: true,
                reference_ms: None,
            });
        }
    }
    out.extend(far_held_cases()?);
    Ok(out)
}

/// Boards held by both hands (the simulator's hand model) 3.2 m away at 1280×800, f = 960 px: the
/// squares are 10–12 px, too small for the ChESS ring at the 2× working level.
fn far_held_cases() -> anyhow::Result<Vec<Case>> {
    let lens = CameraModel::plumb_bob(
        1280,
        800,
        960.0,
        960.0,
        642.5,
        397.5,
        [-0.12, 0.05, 0.0005, -0.0003, 0.0],
    )?;
    let a4 = Board {
        inner_corners: [8, 5],
        square_m: 0.028,
        outline_m: Some([-0.0505, -0.049, 0.2465, 0.161]),
    };
    let mut out = Vec::new();
    for (name, board, z) in [("A3", a3_board(), 3.2), ("A4", a4, 2.6)] {
        let o = board.outline();
        let centre = Vector3::new(0.5 * (o[0] + o[2]), 0.5 * (o[1] + o[3]), 0.0);
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(0.2, -0.3, 0.25));
        let target = Vector3::new(0.3, -0.1, z);
        let pose = Isometry3::from_parts(Translation3::from(target - rot * centre), rot);
        let mut look = Appearance {
            noise_sigma: 2.0,
            defocus_sigma_px: 0.6,
            light_gradient: [0.1, -0.05],
            vignetting: 0.15,
            supersampling: 8,
            seed: 5,
            ..Appearance::default()
        }
        .with_random_clutter([1280, 800], 12, 10.0, 13);
        // The simulator's grip: a hand at the middle of the outline's left and right edges.
        let ymid = 0.5 * (o[1] + o[3]);
        for (x, inward_m) in [(o[0], 0.05), (o[2], -0.05)] {
            use crate::camera::Projection;
            let g = lens.project(&(pose * nalgebra::Point3::new(x, ymid, 0.0)).coords);
            let i = lens.project(&(pose * nalgebra::Point3::new(x + inward_m, ymid, 0.0)).coords);
            if let (Some(g), Some(i)) = (g, i) {
                let size = ((i - g).norm() * 1.6).max(4.0);
                let ang = (i.y - g.y).atan2(i.x - g.x);
                look.occluders
                    .extend(render::hand([g.x, g.y], size, ang, 75.0));
            }
        }
        let r = render::render(
            &Scene {
                board: &board,
                camera_from_board: pose,
                lens: &lens,
            },
            &look,
        )?;
        let truth: Vec<[f64; 2]> = r
            .corners
            .iter()
            .filter(|c| c.visible)
            .filter_map(|c| c.pixel.map(|p| [p.x, p.y]))
            .collect();
        out.push(Case {
            name: format!("render held {name} {z} m"),
            image: r.image,
            board,
            truth: Some(truth),
            truth_is_exact: true,
            reference_ms: None,
        });
    }
    Ok(out)
}

/// RMS distance from our corners to the reference corners, matched by nearest neighbour (the
/// OpenCV ordering is one of two 180° turns of ours; nearest neighbour needs neither).
fn corner_rms(d: &Detection, truth: &[[f64; 2]], _board: &Board) -> Option<f64> {
    let ours: Vec<[f64; 2]> = d.corners.iter().map(|c| [c.pixel.x, c.pixel.y]).collect();
    nearest_rms(&ours, truth)
}

fn nearest_rms(ours: &[[f64; 2]], truth: &[[f64; 2]]) -> Option<f64> {
    if ours.is_empty() {
        return None;
    }
    let mut acc = 0.0;
    for p in ours {
        let d2 = truth
            .iter()
            .map(|t| (t[0] - p[0]).powi(2) + (t[1] - p[1]).powi(2))
            .fold(f64::INFINITY, f64::min);
        acc += d2;
    }
    Some((acc / ours.len() as f64).sqrt())
}

struct OpenCvResult {
    classic_ms: f64,
    sb_ms: f64,
    classic_corners: Option<Vec<[f64; 2]>>,
}

fn run_opencv(
    python: &Path,
    cases: &[Case],
    tmp: &Path,
) -> anyhow::Result<std::collections::HashMap<String, OpenCvResult>> {
    let mut list = String::new();
    let mut names = std::collections::HashMap::new();
    for (k, case) in cases.iter().enumerate() {
        let path = tmp.join(format!("case{k}.pgm"));
        let (w, h) = (
            u32::try_from(case.image.width).context("image width")?,
            u32::try_from(case.image.height).context("image height")?,
        );
        std::fs::write(&path, camera::pgm::write_pgm(w, h, &case.image.data))
            .with_context(|| format!("writing {}", path.display()))?;
        list.push_str(&format!(
            "{} {} {}\n",
            path.display(),
            case.board.inner_corners[0],
            case.board.inner_corners[1]
        ));
        names.insert(path.display().to_string(), case.name.clone());
    }
    let mut child = std::process::Command::new(python)
        .arg("-c")
        .arg(OPENCV_SCRIPT)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", python.display()))?;
    child
        .stdin
        .take()
        .context("python stdin")?
        .write_all(list.as_bytes())?;
    let output = child.wait_with_output()?;
    anyhow::ensure!(
        output.status.success(),
        "{} failed (is opencv-python-headless installed?)",
        python.display()
    );
    let json: serde_json::Value =
        serde_json::from_slice(&output.stdout).context("parsing the OpenCV timings")?;
    let mut out = std::collections::HashMap::new();
    if let Some(obj) = json.as_object() {
        for (path, v) in obj {
            let Some(name) = names.get(path) else {
                continue;
            };
            let ms = |k: &str| v.get(k).and_then(|x| x.get("ms")).and_then(|x| x.as_f64());
            let corners = v
                .get("classic")
                .filter(|c| c.get("found").and_then(|f| f.as_bool()) == Some(true))
                .and_then(|c| c.get("corners"))
                .and_then(|c| c.as_array())
                .map(|a| {
                    a.iter()
                        .filter_map(|p| Some([p.get(0)?.as_f64()?, p.get(1)?.as_f64()?]))
                        .collect()
                });
            if let (Some(c), Some(s)) = (ms("classic"), ms("sb")) {
                out.insert(
                    name.clone(),
                    OpenCvResult {
                        classic_ms: c,
                        sb_ms: s,
                        classic_corners: corners,
                    },
                );
            }
        }
    }
    Ok(out)
}

/// `--frames`: the detector over a frame directory, thread CPU per frame by outcome.
fn run_frames(dir: &Path, board: Option<&Path>) -> anyhow::Result<()> {
    let board = match board {
        Some(p) => Board::from_toml_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            &p.display().to_string(),
        )
        .with_context(|| format!("reading {}", p.display()))?,
        None => Board::from_toml_str(
            include_str!("../../config/boards/a3_9x6_40mm.toml"),
            "config/boards/a3_9x6_40mm.toml",
        )
        .context("reading the default board")?,
    };
    let mut source = ::camera::replay::ReplaySource::open(dir, Default::default())
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("opening {}", dir.display()))?;
    let cfg = DetectorConfig::default();
    // Outcome → (frames, CPU s, stage times summed).
    let mut rows: std::collections::BTreeMap<&'static str, (usize, f64, StageTimes)> =
        std::collections::BTreeMap::new();
    let mut frames = 0usize;
    while let Some(f) = source
        .next_frame_ref()
        .map_err(|e| anyhow::anyhow!("{e}"))?
    {
        let view = detect::GreyView::new(
            f.width as usize,
            f.height as usize,
            f.width as usize,
            f.grey,
        )?;
        let cpu0 = crate::cpu_time::thread_cpu_ns();
        let (d, st) = detect::detect_timed(&view, &board, &cfg)?;
        let cpu = match (cpu0, crate::cpu_time::thread_cpu_ns()) {
            (Some(a), Some(b)) => b.saturating_sub(a) as f64 * 1e-9,
            _ => {
                st.level_s + st.response_s + st.candidates_s + st.grid_s + st.refine_s + st.label_s
            }
        };
        let outcome = match (d.is_some(), st.levels) {
            (true, 1) => "found on the working level",
            (true, _) => "found by the full-resolution retry",
            (false, 1) => "not found, no retry",
            (false, _) => "not found after the retry",
        };
        let e = rows.entry(outcome).or_default();
        e.0 += 1;
        e.1 += cpu;
        let s = &mut e.2;
        s.level_s += st.level_s;
        s.response_s += st.response_s;
        s.candidates_s += st.candidates_s;
        s.grid_s += st.grid_s;
        s.refine_s += st.refine_s;
        s.label_s += st.label_s;
        frames += 1;
    }
    let total: f64 = rows.values().map(|r| r.1).sum();
    let mut stdout = std::io::stdout().lock();
    writeln!(
        stdout,
        "{} frames of {}: detector thread CPU {:.3} s, {:.2} ms a frame",
        frames,
        dir.display(),
        total,
        total * 1e3 / frames.max(1) as f64
    )?;
    writeln!(
        stdout,
        "{:<36} {:>6} {:>8} {:>7} | wall ms a frame: {:>6} {:>6} {:>6} {:>6} {:>6} {:>6}",
        "outcome", "frames", "cpu ms", "share", "level", "resp", "cand", "grid", "refine", "label"
    )?;
    for (name, (n, cpu, s)) in &rows {
        let per = |v: f64| v * 1e3 / (*n).max(1) as f64;
        writeln!(
            stdout,
            "{:<36} {:>6} {:>8.2} {:>6.1}% | {:>21.2} {:>6.2} {:>6.2} {:>6.2} {:>6.2} {:>6.2}",
            name,
            n,
            per(*cpu),
            100.0 * cpu / total.max(1e-12),
            per(s.level_s),
            per(s.response_s),
            per(s.candidates_s),
            per(s.grid_s),
            per(s.refine_s),
            per(s.label_s)
        )?;
    }
    Ok(())
}
