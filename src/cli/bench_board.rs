//! `planecal bench board`.

/// Arguments of `planecal bench board`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: &Args) -> anyhow::Result<()> {
    anyhow::bail!("bench board is not built yet")
}
