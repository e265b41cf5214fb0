//! `planecal inspect board`.

/// Arguments of `planecal inspect board`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: &Args) -> anyhow::Result<()> {
    anyhow::bail!("inspect board is not built yet")
}
