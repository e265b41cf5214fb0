//! The systemd notification protocol (`sd_notify(3)`), implemented directly: one datagram per
//! message to the Unix socket named by `$NOTIFY_SOCKET` (a path, or an abstract name written with
//! a leading `@`). The units are `Type=notify`, `NotifyAccess=main`, `WatchdogSec=15s`: the main
//! process sends `READY=1` once it serves, `WATCHDOG=1` at half `$WATCHDOG_USEC`, `STATUS=…` lines
//! for `systemctl status`, and `STOPPING=1` when it shuts down.

use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

/// Errors of the notification socket.
#[derive(Debug, thiserror::Error)]
pub enum NotifyError {
    /// `$NOTIFY_SOCKET` is not a usable address.
    #[error("NOTIFY_SOCKET={value:?}: {detail}")]
    BadAddress {
        /// The variable's value.
        value: String,
        /// Why it cannot be used.
        detail: String,
    },
    /// Sending failed.
    #[error("sending {message:?} to the systemd notification socket: {error}")]
    Send {
        /// The message.
        message: String,
        /// The OS error.
        error: std::io::Error,
    },
}

/// A connection to the service manager's notification socket.
#[derive(Debug)]
pub struct Notifier {
    socket: UnixDatagram,
    addr: SocketAddr,
    watchdog: Option<Duration>,
}

impl Notifier {
    /// From the environment: `None` when not started by systemd with notification (no
    /// `$NOTIFY_SOCKET`). The watchdog period is `$WATCHDOG_USEC`, when set for this process
    /// (`$WATCHDOG_PID` absent or equal to our pid).
    pub fn from_env() -> Result<Option<Self>, NotifyError> {
        let Some(value) = std::env::var_os("NOTIFY_SOCKET") else {
            return Ok(None);
        };
        let value = value.to_string_lossy().into_owned();
        let watchdog = watchdog_from(
            std::env::var("WATCHDOG_USEC").ok().as_deref(),
            std::env::var("WATCHDOG_PID").ok().as_deref(),
            std::process::id(),
        );
        Self::connect(&value, watchdog).map(Some)
    }

    /// To the socket `address` (a path, or `@name` for an abstract socket).
    pub fn connect(address: &str, watchdog: Option<Duration>) -> Result<Self, NotifyError> {
        let bad = |detail: String| NotifyError::BadAddress {
            value: address.to_owned(),
            detail,
        };
        let addr = if let Some(name) = address.strip_prefix('@') {
            SocketAddr::from_abstract_name(name.as_bytes()).map_err(|e| bad(e.to_string()))?
        } else if address.starts_with('/') {
            SocketAddr::from_pathname(address).map_err(|e| bad(e.to_string()))?
        } else {
            return Err(bad("expected an absolute path or @abstract-name".into()));
        };
        let socket = UnixDatagram::unbound().map_err(|e| bad(e.to_string()))?;
        Ok(Self {
            socket,
            addr,
            watchdog,
        })
    }

    /// Sends one message (e.g. `"READY=1"`; several assignments may be joined by newlines).
    pub fn send(&self, message: &str) -> Result<(), NotifyError> {
        self.socket
            .send_to_addr(message.as_bytes(), &self.addr)
            .map(|_| ())
            .map_err(|error| NotifyError::Send {
                message: message.to_owned(),
                error,
            })
    }

    /// `READY=1` with a status line.
    pub fn ready(&self, status: &str) -> Result<(), NotifyError> {
        self.send(&format!("READY=1\nSTATUS={}", one_line(status)))
    }

    /// `STATUS=…`.
    pub fn status(&self, status: &str) -> Result<(), NotifyError> {
        self.send(&format!("STATUS={}", one_line(status)))
    }

    /// `WATCHDOG=1`.
    pub fn watchdog(&self) -> Result<(), NotifyError> {
        self.send("WATCHDOG=1")
    }

    /// `STOPPING=1`.
    pub fn stopping(&self) -> Result<(), NotifyError> {
        self.send("STOPPING=1")
    }

    /// How often to send `WATCHDOG=1`: half the manager's timeout, or `None` without a watchdog.
    pub fn watchdog_interval(&self) -> Option<Duration> {
        self.watchdog.map(|w| w / 2)
    }
}

/// The watchdog timeout from `$WATCHDOG_USEC` and `$WATCHDOG_PID` for process `pid`.
pub fn watchdog_from(usec: Option<&str>, wpid: Option<&str>, pid: u32) -> Option<Duration> {
    let usec: u64 = usec?.trim().parse().ok().filter(|&u| u > 0)?;
    match wpid {
        Some(p) if p.trim().parse::<u32>().ok() != Some(pid) => None,
        _ => Some(Duration::from_micros(usec)),
    }
}

/// A status must be one line: the protocol separates assignments by newlines.
fn one_line(s: &str) -> String {
    s.replace(['\n', '\r'], " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recv(sock: &UnixDatagram) -> String {
        let mut buf = [0u8; 512];
        let n = sock.recv(&mut buf).unwrap();
        String::from_utf8(buf[..n].to_vec()).unwrap()
    }

    #[test]
    fn messages_arrive_on_a_path_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify.sock");
        let server = UnixDatagram::bind(&path).unwrap();
        let n = Notifier::connect(path.to_str().unwrap(), Some(Duration::from_secs(15))).unwrap();
        n.ready("collecting\nboard poses").unwrap();
        assert_eq!(recv(&server), "READY=1\nSTATUS=collecting board poses");
        n.watchdog().unwrap();
        assert_eq!(recv(&server), "WATCHDOG=1");
        n.stopping().unwrap();
        assert_eq!(recv(&server), "STOPPING=1");
        assert_eq!(n.watchdog_interval(), Some(Duration::from_millis(7500)));
    }

    #[test]
    fn messages_arrive_on_an_abstract_socket() {
        let name = format!("planecal-test-notify-{}", std::process::id());
        let addr = SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let server = UnixDatagram::bind_addr(&addr).unwrap();
        let n = Notifier::connect(&format!("@{name}"), None).unwrap();
        n.status("3 of 5 poses").unwrap();
        assert_eq!(recv(&server), "STATUS=3 of 5 poses");
        assert_eq!(n.watchdog_interval(), None);
    }

    #[test]
    fn relative_addresses_are_refused() {
        assert!(matches!(
            Notifier::connect("notify.sock", None),
            Err(NotifyError::BadAddress { .. })
        ));
    }

    #[test]
    fn watchdog_applies_to_the_named_pid_only() {
        assert_eq!(
            watchdog_from(Some("15000000"), None, 7),
            Some(Duration::from_secs(15))
        );
        assert_eq!(
            watchdog_from(Some("15000000"), Some("7"), 7),
            Some(Duration::from_secs(15))
        );
        assert_eq!(watchdog_from(Some("15000000"), Some("8"), 7), None);
        assert_eq!(watchdog_from(Some("0"), None, 7), None);
        assert_eq!(watchdog_from(Some("x"), None, 7), None);
        assert_eq!(watchdog_from(None, None, 7), None);
    }
}
