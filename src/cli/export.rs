//! `planecal export`: `extrinsic.json` in another tool's format (see `planecal::output::export`
//! for each format's conventions).

use crate::output::{ExportFormat, export, read_extrinsic};
use anyhow::Context;
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `planecal export`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The result to export.
    pub extrinsic: PathBuf,
    /// Target format.
    #[arg(long, value_parser = ["ros", "autoware", "opencv", "kalibr"])]
    pub format: String,
    /// Write here (atomically) instead of standard output.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs the subcommand.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let format = ExportFormat::from_name(&args.format)
        .with_context(|| format!("unknown export format {:?}", args.format))?;
    let ex = read_extrinsic(&args.extrinsic).context("reading the result to export")?;
    let text = export(&ex, format);
    match &args.out {
        Some(out) => {
            let dir = out
                .parent()
                .filter(|d| !d.as_os_str().is_empty())
                .map_or_else(|| PathBuf::from("."), PathBuf::from);
            let name = out
                .file_name()
                .map_or_else(|| "export".into(), |n| n.to_string_lossy().into_owned());
            let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
            let write = || -> std::io::Result<()> {
                let mut f = std::fs::File::create(&tmp)?;
                f.write_all(text.as_bytes())?;
                f.sync_all()?;
                std::fs::rename(&tmp, out)?;
                std::fs::File::open(&dir)?.sync_all()
            };
            write().with_context(|| format!("writing {}", out.display()))?;
        }
        None => {
            let mut stdout = std::io::stdout().lock();
            stdout
                .write_all(text.as_bytes())
                .context("writing to standard output")?;
        }
    }
    Ok(())
}
