//! `planecal status [--follow] [--json] [--config FILE]`: what the daemon is doing, for the
//! technician — progress toward the σ targets per axis, accepted and rejected poses, the weak
//! degrees of freedom, the next pose to show, the result once written.
//!
//! It subscribes to the solver's status service of the configured instance (history 1: the latest
//! status arrives on joining) and never publishes anything, so it can run from any terminal or ssh
//! session beside the daemon. The rendering is [`Status::render_human`], [`Status::render_line`]
//! and [`Status::to_json`]; this file only waits and prints.
//!
//! Exit codes: 0 after printing (or, with `--follow`, on Ctrl-C / SIGTERM);
//! [`EXIT_NO_DAEMON`] when no status arrives within [`NO_DAEMON_WAIT`]; 1 for other errors.

use crate::config::{Config, DEFAULT_CONFIG_PATH};
use crate::ipc::{Delivery, Flow, Ipc, IpcConfig, Role, RunEnd, Woken};
use crate::status::Status;
use anyhow::Context;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// How long to wait for the first status before concluding that no daemon runs. The solver
/// serves a late subscriber the latest status on its housekeeping tick (a fraction of a second at
/// the default 2 Hz update rate); three seconds leave room for a loaded vehicle computer.
pub const NO_DAEMON_WAIT: Duration = Duration::from_secs(3);

/// Exit code when no daemon answered (distinct from 1, an error, so scripts can tell them apart).
pub const EXIT_NO_DAEMON: u8 = 3;

/// ANSI: cursor home, clear the screen — a redraw in place on a terminal.
const CLEAR_SCREEN: &str = "\x1b[H\x1b[2J";

/// Arguments of `planecal status`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Keep running and redraw on every new status, until Ctrl-C.
    #[arg(long)]
    pub follow: bool,
    /// One JSON object per status (one per line), the shape of `planecal::status::Status`.
    #[arg(long)]
    pub json: bool,
    /// The daemon's configuration (its `[ipc]` section names the instance to watch). Default:
    /// /etc/planecal/planecal.toml if it exists, else the built-in defaults (instance "main").
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Why `planecal status` ended without a status to show.
#[derive(Debug, thiserror::Error)]
#[error(
    "no planecal daemon (instance {instance}) is running: no status within {waited:?} on {root}"
)]
pub struct NoDaemon {
    /// The instance looked for.
    pub instance: String,
    /// Its iceoryx2 root directory.
    pub root: String,
    /// How long it waited.
    pub waited: Duration,
}

/// Runs the subcommand and maps the outcome to the exit code.
pub fn main(args: &Args) -> ExitCode {
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("planecal: {e:#}");
            if e.downcast_ref::<NoDaemon>().is_some() {
                ExitCode::from(EXIT_NO_DAEMON)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

fn load_config(args: &Args) -> anyhow::Result<Config> {
    match &args.config {
        Some(path) => Config::from_file(path).context("reading the configuration"),
        None => {
            let default = std::path::Path::new(DEFAULT_CONFIG_PATH);
            if default.is_file() {
                Config::from_file(default).context("reading the configuration")
            } else {
                tracing::debug!("no {DEFAULT_CONFIG_PATH}; using the built-in defaults");
                Ok(Config::default())
            }
        }
    }
}

/// Waits for statuses and prints them.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let config = load_config(args)?;
    let section = &config.ipc;
    let no_daemon = || NoDaemon {
        instance: section.instance.clone(),
        root: section.root_dir.display().to_string(),
        waited: NO_DAEMON_WAIT,
    };
    // A running daemon has created its root; without one there is nothing to subscribe to, and
    // creating /run/planecal as a technician would fail with a confusing permission error.
    if !section.root_dir.is_dir() {
        return Err(no_daemon().into());
    }
    // The status service has the same capacity in both delivery modes; the tool's own delivery
    // setting matters for nothing it opens.
    let ipc_config = IpcConfig::new(&section.instance)
        .with_root(&section.root_dir)
        .with_delivery(Delivery::Live);
    let ipc = Ipc::open(&ipc_config, Role::Tool).with_context(|| {
        format!(
            "connecting to the daemon's IPC in {} (its shared memory is owner-only: run as the \
             daemon's user, e.g. `sudo -u planecal planecal status`)",
            section.root_dir.display()
        )
    })?;
    let subscriber = ipc
        .status_subscriber::<Status>()
        .context("subscribing to the daemon's status")?;
    let waiter = ipc.waiter().context("creating the event loop")?;

    let terminal = std::io::stdout().is_terminal();
    let mut out = std::io::stdout().lock();
    let mut shown = 0u64;
    let mut failure: Option<anyhow::Error> = None;
    let mut timed_out = false;
    // The tick is only the no-daemon deadline: before the first status the first tick ends the
    // wait; afterwards ticks are ignored (a daemon may legitimately go quiet while nothing changes).
    let end = waiter
        .run(&[&subscriber], Some(NO_DAEMON_WAIT), |woken| match woken {
            Woken::Tick => {
                if shown == 0 {
                    timed_out = true;
                    Flow::Stop
                } else {
                    Flow::Continue
                }
            }
            Woken::Ready(_) => {
                // Only the newest matters: a redraw of an older one would be stale at once.
                let mut latest = None;
                loop {
                    match subscriber.receive() {
                        Ok(Some(m)) => latest = Some(m.value),
                        Ok(None) => break,
                        Err(e) => {
                            failure =
                                Some(anyhow::Error::new(e).context("reading the daemon's status"));
                            return Flow::Stop;
                        }
                    }
                }
                let Some(status) = latest else {
                    return Flow::Continue;
                };
                match print(&mut out, &status, args, terminal) {
                    Ok(true) => {}
                    // The reader went away (`| head`): done, not an error.
                    Ok(false) => return Flow::Stop,
                    Err(e) => {
                        failure = Some(e);
                        return Flow::Stop;
                    }
                }
                shown += 1;
                if args.follow {
                    Flow::Continue
                } else {
                    Flow::Stop
                }
            }
        })
        .context("waiting for the daemon's status")?;
    if let Some(e) = failure {
        return Err(e);
    }
    if timed_out {
        return Err(no_daemon().into());
    }
    if end == RunEnd::StopRequested {
        tracing::debug!(shown, "stopped by a signal");
        if shown == 0 {
            anyhow::bail!("interrupted before any status arrived");
        }
    }
    Ok(())
}

/// Prints one status; `Ok(false)` when stdout is closed.
fn print(
    out: &mut impl Write,
    status: &Status,
    args: &Args,
    terminal: bool,
) -> anyhow::Result<bool> {
    let text = if args.json {
        let mut j = status.to_json().context("encoding the status as JSON")?;
        j.push('\n');
        j
    } else if args.follow && terminal {
        format!("{CLEAR_SCREEN}{}", status.render_human())
    } else if args.follow {
        // Piped or logged: one line per status, greppable, no escape codes.
        format!("{}\n", status.render_line())
    } else {
        status.render_human()
    };
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(false),
        Err(e) => Err(anyhow::Error::new(e).context("writing to standard output")),
    }
}
