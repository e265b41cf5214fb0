//! `planecal simulate --out <dir> --truth <file>`: a synthetic recording (DESIGN.md layout) with its
//! truth written outside it. The work is `planecal::sim::recording::simulate`.

use crate::board::Board;
use crate::sim::recording::{LensKind, Profile, Settings, simulate};
use anyhow::{Context, bail};
use std::path::PathBuf;

/// Real metadata files shipped under `config/ouster/` (small; see its README).
const META_32: &str = include_str!("../../config/ouster/os1-32_v2.1.1_1024x10.json");
const META_64: &str = include_str!("../../config/ouster/os1-64_v2.1.2_1024x10.json");
const META_128: &str = include_str!("../../config/ouster/os1-128_v2.4.0_1024x10.json");

/// Arguments of `planecal simulate`. Every default is [`Settings::default`]'s.
///
/// Size: a 128-beam 1024-column RNG19 scan is ~1.6 MB of pcap over the whole rotation (~0.4 MB
/// in the default column window, ±41° of azimuth on every beam) and a noisy 1280x800 PNG
/// ~0.5 MB, so by default only the scans in the central 0.5 s of each hold and the one in the
/// middle of each move are written (`--every-scan` writes all 10 Hz scans), camera frames at
/// 5 fps in the central 1 s of each hold and 1 fps elsewhere: ~61 MB at 128 beams (25 MB of it
/// LiDAR), ~48 MB at 64, ~42 MB at 32. The truth file records the choice.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The recording directory to write (created; must not exist or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Where to write the truth JSON (must be outside the recording).
    #[arg(long)]
    pub truth: PathBuf,
    /// Seed of every random choice; the same seed gives byte-identical files.
    #[arg(long, default_value_t = Settings::default().seed)]
    pub seed: u64,
    /// Number of still board poses.
    #[arg(long, default_value_t = Settings::default().holds)]
    pub holds: usize,
    /// LiDAR beams: 32, 64 or 128 (the beam angles of a real sensor's metadata).
    #[arg(long, default_value_t = 64, value_parser = parse_beams)]
    pub beams: u32,
    /// Use this Ouster metadata JSON for the beam geometry instead of the shipped one.
    #[arg(long)]
    pub lidar_meta: Option<PathBuf>,
    /// The board to hold (a board.toml, DESIGN.md layout) instead of the shipped A3 board
    /// `config/boards/a3_9x6_40mm.toml`; it is copied into the recording as its board.toml.
    #[arg(long)]
    pub board: Option<PathBuf>,
    /// LiDAR UDP profile.
    #[arg(long, default_value = "rng19", value_parser = ["rng19", "legacy"])]
    pub profile: String,
    /// All boards nearly parallel (a degenerate pose set, for tests of the coverage rule).
    #[arg(long)]
    pub degenerate: bool,
    /// Camera lens model.
    #[arg(long, default_value = "pinhole", value_parser = ["pinhole", "fisheye"])]
    pub camera_model: String,
    /// Camera frame rate within each hold's camera window, Hz.
    #[arg(long, default_value_t = Settings::default().fps)]
    pub fps: f64,
    /// Camera frame rate outside the hold windows (moves), Hz; 0 writes none there.
    #[arg(long, default_value_t = Settings::default().move_fps)]
    pub move_fps: f64,
    /// Camera frames at `--fps` over every whole hold (not only its central window).
    #[arg(long)]
    pub every_hold_frame: bool,
    /// Image size, WxH.
    #[arg(long, default_value_t = default_size())]
    pub size: String,
    /// No person holding the board.
    #[arg(long)]
    pub no_person: bool,
    /// No walls, boxes or image background clutter (the ground stays).
    #[arg(long)]
    pub no_clutter: bool,
    /// A box whose face is the board's size stands in the LiDAR's view beside the board's poses
    /// (one scan cannot tell it from the board).
    #[arg(long)]
    pub decoy: bool,
    /// Write every 10 Hz LiDAR scan (large: ~8 MB/s at 64 beams over the whole rotation).
    #[arg(long)]
    pub every_scan: bool,
    /// Send the whole rotation (no column window).
    #[arg(long)]
    pub full_rotation: bool,
    /// Range noise, 1σ, metres.
    #[arg(long, default_value_t = Settings::default().range_sigma_m)]
    pub range_sigma_m: f64,
    /// Image noise, 1σ, grey levels.
    #[arg(long, default_value_t = Settings::default().image_noise)]
    pub image_noise: f64,
    /// Hand tremor during holds, mm (per LiDAR axis: a sinusoid's amplitude, a random walk's 1σ
    /// after one second); 0 holds the board perfectly still.
    #[arg(long, default_value_t = Settings::default().tremor_m * 1e3)]
    pub tremor_mm: f64,
    /// The tremor's frequencies, Hz, comma-separated: a sum of sinusoids of equal amplitude
    /// (the default is the one the LiDAR scene renders itself).
    #[arg(long, value_delimiter = ',', default_value = "9")]
    pub tremor_hz: Vec<f64>,
    /// A random-walk tremor (a drift) instead of sinusoids.
    #[arg(long, conflicts_with = "tremor_hz")]
    pub tremor_walk: bool,
}

/// The tremor model of the `--tremor-*` options.
pub fn tremor_model(hz: &[f64], walk: bool) -> anyhow::Result<crate::sim::recording::TremorModel> {
    use crate::sim::recording::TremorModel;
    if walk {
        return Ok(TremorModel::RandomWalk);
    }
    if hz.is_empty()
        || hz
            .iter()
            .any(|f| !(f.is_finite() && *f > 0.0 && *f <= 1000.0))
    {
        bail!("--tremor-hz {hz:?}: expected one or more frequencies in (0, 1000] Hz");
    }
    Ok(TremorModel::Sines(hz.to_vec()))
}

fn default_size() -> String {
    let [w, h] = Settings::default().size;
    format!("{w}x{h}")
}

fn parse_beams(s: &str) -> Result<u32, String> {
    match s {
        "32" => Ok(32),
        "64" => Ok(64),
        "128" => Ok(128),
        _ => Err(format!("{s:?}: expected 32, 64 or 128")),
    }
}

fn parse_size(s: &str) -> anyhow::Result<[u32; 2]> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--size {s:?}: expected WxH, e.g. 1280x800"))?;
    let w: u32 = w.parse().with_context(|| format!("--size {s:?}: width"))?;
    let h: u32 = h.parse().with_context(|| format!("--size {s:?}: height"))?;
    if !(16..=8192).contains(&w) || !(16..=8192).contains(&h) {
        bail!("--size {s:?}: each side must be 16..=8192 pixels");
    }
    Ok([w, h])
}

/// Runs the subcommand.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let out_abs = std::path::absolute(&args.out).context("resolving --out")?;
    let truth_abs = std::path::absolute(&args.truth).context("resolving --truth")?;
    if truth_abs.starts_with(&out_abs) {
        bail!(
            "--truth {} is inside the recording {}: the truth must stay outside it",
            args.truth.display(),
            args.out.display()
        );
    }
    if args.out.exists()
        && std::fs::read_dir(&args.out)
            .with_context(|| format!("reading {}", args.out.display()))?
            .next()
            .is_some()
    {
        bail!("--out {} exists and is not empty", args.out.display());
    }
    let (meta, origin) = match &args.lidar_meta {
        Some(p) => (
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            p.display().to_string(),
        ),
        None => {
            let (text, name) = match args.beams {
                32 => (META_32, "config/ouster/os1-32_v2.1.1_1024x10.json"),
                128 => (META_128, "config/ouster/os1-128_v2.4.0_1024x10.json"),
                _ => (META_64, "config/ouster/os1-64_v2.1.2_1024x10.json"),
            };
            (text.to_string(), name.to_string())
        }
    };
    let settings = settings(args)?;
    let board = board(args)?;
    let sim = simulate(&settings, &meta, &origin, &board, &args.out)
        .with_context(|| format!("simulating into {}", args.out.display()))?;
    let text = serde_json::to_string_pretty(&sim.truth).context("serialising the truth")?;
    std::fs::write(&args.truth, text)
        .with_context(|| format!("writing the truth {}", args.truth.display()))?;
    tracing::info!(
        out = %args.out.display(),
        frames = sim.frames,
        holds = settings.holds,
        "recording written"
    );
    Ok(())
}

/// The board of `--board`, or the shipped A3 board.
fn board(args: &Args) -> anyhow::Result<Board> {
    match &args.board {
        Some(p) => Board::from_file(p).with_context(|| format!("reading --board {}", p.display())),
        None => Board::from_toml_str(
            include_str!("../../config/boards/a3_9x6_40mm.toml"),
            "config/boards/a3_9x6_40mm.toml",
        )
        .context("reading the default board"),
    }
}

/// The simulation settings of `args` (the defaults are [`Settings::default`]).
fn settings(args: &Args) -> anyhow::Result<Settings> {
    let settings = Settings {
        seed: args.seed,
        holds: args.holds,
        profile: if args.profile == "legacy" {
            Profile::Legacy
        } else {
            Profile::Rng19
        },
        degenerate: args.degenerate,
        lens: if args.camera_model == "fisheye" {
            LensKind::Fisheye
        } else {
            LensKind::Pinhole
        },
        fps: args.fps,
        move_fps: args.move_fps,
        size: parse_size(&args.size)?,
        person: !args.no_person,
        clutter: !args.no_clutter,
        decoy: args.decoy,
        range_sigma_m: args.range_sigma_m,
        image_noise: args.image_noise,
        tremor_m: {
            if !(args.tremor_mm.is_finite() && (0.0..=100.0).contains(&args.tremor_mm)) {
                bail!(
                    "--tremor-mm {}: expected a tremor in [0, 100] mm",
                    args.tremor_mm
                );
            }
            args.tremor_mm * 1e-3
        },
        tremor_model: tremor_model(&args.tremor_hz, args.tremor_walk)?,
        ..Settings::default()
    };
    let settings = Settings {
        lidar_window_s: settings.lidar_window_s.filter(|_| !args.every_scan),
        camera_window_s: settings.camera_window_s.filter(|_| !args.every_hold_frame),
        lidar_half_window_deg: settings
            .lidar_half_window_deg
            .filter(|_| !args.full_rotation),
        ..settings
    };
    Ok(settings)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    /// One source of truth: the command line without options is `Settings::default()`.
    #[test]
    fn cli_defaults_are_the_settings_defaults() {
        let cli = Cli::try_parse_from(["simulate", "--out", "o", "--truth", "t"]).unwrap();
        assert_eq!(
            format!("{:?}", settings(&cli.args).unwrap()),
            format!("{:?}", Settings::default())
        );
        let cli = Cli::try_parse_from([
            "simulate",
            "--out",
            "o",
            "--truth",
            "t",
            "--every-scan",
            "--full-rotation",
            "--every-hold-frame",
        ])
        .unwrap();
        let s = settings(&cli.args).unwrap();
        assert!(
            s.lidar_window_s.is_none()
                && s.lidar_half_window_deg.is_none()
                && s.camera_window_s.is_none()
        );
    }

    /// `--board` replaces the A3 board; a missing file is an error naming it.
    #[test]
    fn board_option_reads_the_file_and_names_it_when_missing() {
        let a4 = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/boards/a4_9x6_28mm.toml"
        );
        let cli =
            Cli::try_parse_from(["simulate", "--out", "o", "--truth", "t", "--board", a4]).unwrap();
        assert_eq!(board(&cli.args).unwrap().square_m, 0.028);
        let cli = Cli::try_parse_from(["simulate", "--out", "o", "--truth", "t"]).unwrap();
        assert_eq!(board(&cli.args).unwrap().square_m, 0.040);
        let cli = Cli::try_parse_from([
            "simulate",
            "--out",
            "o",
            "--truth",
            "t",
            "--board",
            "/nonexistent/b.toml",
        ])
        .unwrap();
        let err = format!("{:#}", board(&cli.args).unwrap_err());
        assert!(err.contains("/nonexistent/b.toml"), "{err}");
    }
}
