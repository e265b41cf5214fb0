//! The one source of Ouster UDP datagrams, with live, replay and synthetic implementations.
//!
//! Everything downstream (scan batching, the lidar process) takes a [`PacketSource`] and cannot
//! tell a sensor from a recording from a simulation, which is what lets the replay and synthetic
//! tests stand for the live path. The conformance test (`tests/source_conformance.rs`) runs the
//! same checks over all three.
//!
//! | implementation | `next_datagram` blocks | ends with |
//! |---|---|---|
//! | [`UdpReceiver`] (live) | up to the timeout, in the kernel | never: [`Next::Timeout`] |
//! | [`CaptureReader`] (replay) | never (reads the file as fast as asked) | [`Next::End`] |
//! | [`SyntheticSource`] | never | [`Next::End`] |
//!
//! [`Paced`] wraps a replay or synthetic source to deliver datagrams at the pace their
//! timestamps say, for replays that must look live to the processes downstream.

use std::time::{Duration, Instant};

use crate::capture::{CaptureError, CaptureReader, Datagram, OwnedDatagram};
use crate::udp::{UdpError, UdpReceiver};

/// The result of asking a source for its next datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next<'a> {
    /// A datagram, borrowed from the source until the next call.
    Datagram(Datagram<'a>),
    /// Nothing arrived within the timeout (live sources only); ask again.
    Timeout,
    /// The source is exhausted (replay and synthetic sources); every later call says so too.
    End,
}

/// Counts every source keeps, so callers can report and check them the same way.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SourceCounters {
    /// Datagrams returned by `next_datagram`.
    pub datagrams: u64,
    /// Datagrams (or packets that would have been) not returned: deselected, foreign, malformed,
    /// incomplete after reassembly, oversize. The implementation's own counters say which.
    pub dropped: u64,
}

/// Errors of any source.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// From the capture reader.
    #[error(transparent)]
    Capture(#[from] CaptureError),
    /// From the UDP receiver.
    #[error(transparent)]
    Udp(#[from] UdpError),
}

/// A source of UDP datagrams from one sensor.
pub trait PacketSource {
    /// The next datagram. Live sources wait at most `timeout`; others ignore it.
    fn next_datagram(&mut self, timeout: Duration) -> Result<Next<'_>, SourceError>;

    /// What the source has delivered and dropped so far.
    fn counters(&self) -> SourceCounters;
}

impl PacketSource for CaptureReader<'_> {
    fn next_datagram(&mut self, _timeout: Duration) -> Result<Next<'_>, SourceError> {
        Ok(match self.next()? {
            Some(d) => Next::Datagram(d),
            None => Next::End,
        })
    }

    fn counters(&self) -> SourceCounters {
        let c = CaptureReader::counters(self);
        SourceCounters {
            datagrams: c.datagrams,
            dropped: c.filtered + c.malformed + c.reassembly_dropped + c.unsupported_link,
        }
    }
}

impl PacketSource for UdpReceiver {
    fn next_datagram(&mut self, timeout: Duration) -> Result<Next<'_>, SourceError> {
        Ok(match self.recv(timeout)? {
            Some(d) => Next::Datagram(d),
            None => Next::Timeout,
        })
    }

    fn counters(&self) -> SourceCounters {
        let c = UdpReceiver::counters(self);
        SourceCounters {
            datagrams: c.datagrams,
            dropped: c.foreign_dropped + c.oversize_dropped,
        }
    }
}

/// Datagrams held in memory, returned in order (the simulator's and tests' source).
#[derive(Debug, Clone, Default)]
pub struct SyntheticSource {
    datagrams: Vec<OwnedDatagram>,
    next: usize,
}

impl SyntheticSource {
    /// A source returning `datagrams` in order, then [`Next::End`].
    pub fn new(datagrams: Vec<OwnedDatagram>) -> Self {
        Self { datagrams, next: 0 }
    }
}

impl PacketSource for SyntheticSource {
    fn next_datagram(&mut self, _timeout: Duration) -> Result<Next<'_>, SourceError> {
        match self.datagrams.get(self.next) {
            Some(d) => {
                self.next += 1;
                Ok(Next::Datagram(d.as_datagram()))
            }
            None => Ok(Next::End),
        }
    }

    fn counters(&self) -> SourceCounters {
        SourceCounters {
            datagrams: self.next as u64,
            dropped: 0,
        }
    }
}

/// A gap in the recorded times longer than this is not waited out when pacing: the replay
/// carries on at once (a recording paused, or clocks that jumped).
pub const MAX_PACED_GAP: Duration = Duration::from_secs(2);

/// Delivers another source's datagrams at the pace of their `host_time_ns`, scaled by `speed`
/// (2.0 plays twice as fast). The wait happens before a datagram is returned and does not honour
/// the caller's timeout (a replay has nothing else to wait for); gaps over [`MAX_PACED_GAP`] and
/// times that go backwards are not waited for.
#[derive(Debug)]
pub struct Paced<S> {
    inner: S,
    speed: f64,
    /// Wall-clock instant and recorded time that correspond.
    origin: Option<(Instant, u64)>,
}

impl<S: PacketSource> Paced<S> {
    /// Paces `inner` at `speed` times its recorded rate (values that are not finite and
    /// positive mean 1).
    pub fn new(inner: S, speed: f64) -> Self {
        let speed = if speed.is_finite() && speed > 0.0 {
            speed
        } else {
            1.0
        };
        Self {
            inner,
            speed,
            origin: None,
        }
    }

    /// The wrapped source.
    pub fn into_inner(self) -> S {
        self.inner
    }
}

impl<S: PacketSource> PacketSource for Paced<S> {
    fn next_datagram(&mut self, timeout: Duration) -> Result<Next<'_>, SourceError> {
        let next = self.inner.next_datagram(timeout)?;
        if let Next::Datagram(d) = &next {
            let now = Instant::now();
            match self.origin {
                Some((wall, recorded)) if d.host_time_ns >= recorded => {
                    let offset = Duration::from_secs_f64(
                        (d.host_time_ns - recorded) as f64 / 1e9 / self.speed,
                    );
                    let due = wall + offset;
                    let wait = due.saturating_duration_since(now);
                    if wait > MAX_PACED_GAP {
                        self.origin = Some((now, d.host_time_ns));
                    } else if !wait.is_zero() {
                        std::thread::sleep(wait);
                    }
                }
                _ => self.origin = Some((now, d.host_time_ns)),
            }
        }
        Ok(next)
    }

    fn counters(&self) -> SourceCounters {
        self.inner.counters()
    }
}
