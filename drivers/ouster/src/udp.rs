//! Live UDP receiver for Ouster lidar/IMU packets (Linux).
//!
//! One socket (socket2) bound to the configured address and port, `SO_REUSEADDR`, a large receive
//! buffer (an Ouster OS-1-128 at 2048×10 sends ~30 MB/s; a buffer of tens of MB rides out a
//! scheduling hiccup of a few hundred ms), kernel receive timestamps (`SO_TIMESTAMPNS`, host
//! realtime clock, falling back to a clock read when a datagram carries none) and the kernel's
//! count of datagrams dropped for a full buffer (`SO_RXQ_OVFL`).
//!
//! Datagrams are fetched in batches with `recvmmsg(2)`: one system call per batch of up to
//! [`UdpConfig::batch`] datagrams rather than one per datagram. A receive blocks in the kernel
//! (`MSG_WAITFORONE` with `SO_RCVTIMEO`) for at most the timeout given: no busy polling.
//!
//! Datagrams from addresses other than the configured sensor are dropped and counted. Loss inside
//! the sensor's stream is detected from frame and measurement ids by the scan batcher, which
//! gets every datagram with its receive time; [`UdpCounters::kernel_dropped`] adds what the
//! kernel discarded before the socket saw it.
//!
//! The `recvmmsg` call and the control-message walk are the crate's only `unsafe` code; both are
//! in `Batch::fill` with the invariants they rely on written beside them.

use std::io;
use std::net::{IpAddr, SocketAddr};
use std::os::fd::AsRawFd;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use socket2::{Domain, Protocol, SockAddr, SockAddrStorage, Socket, Type};

use crate::capture::Datagram;

/// The receive buffer asked for by default (the kernel may grant less: see
/// [`UdpReceiver::recv_buffer_bytes`]; raise `net.core.rmem_max` to allow it).
pub const DEFAULT_RECV_BUFFER_BYTES: usize = 32 << 20;
/// Datagrams fetched per `recvmmsg` call by default.
pub const DEFAULT_BATCH: usize = 32;
/// The most datagrams per `recvmmsg` call.
pub const MAX_BATCH: usize = 64;
/// Room per datagram: the largest UDP payload over IPv4 fits.
pub const MAX_DATAGRAM_BYTES: usize = 65_536;
/// Control-message room per datagram: a timespec and a u32 drop counter with their headers.
const CONTROL_WORDS: usize = 16;

/// Receiver settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UdpConfig {
    /// Local address and port to bind (e.g. `0.0.0.0:7502`); port 0 picks a free one.
    pub bind: SocketAddr,
    /// Accept only datagrams from this sender address (the sensor); `None` accepts any.
    pub sensor_ip: Option<IpAddr>,
    /// Accept only datagrams from this sender port; `None` accepts any.
    pub sensor_port: Option<u16>,
    /// Receive buffer to ask the kernel for.
    pub recv_buffer_bytes: usize,
    /// Datagrams per `recvmmsg` call, 1..=[`MAX_BATCH`].
    pub batch: usize,
}

impl UdpConfig {
    /// Binds `bind`, accepting datagrams from anyone, with the default buffer and batch.
    pub fn new(bind: SocketAddr) -> Self {
        Self {
            bind,
            sensor_ip: None,
            sensor_port: None,
            recv_buffer_bytes: DEFAULT_RECV_BUFFER_BYTES,
            batch: DEFAULT_BATCH,
        }
    }
}

/// What the receiver saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct UdpCounters {
    /// Datagrams taken from the socket.
    pub received: u64,
    /// Datagrams returned to the caller.
    pub datagrams: u64,
    /// Datagrams from an address other than the configured sensor, dropped.
    pub foreign_dropped: u64,
    /// Datagrams larger than [`MAX_DATAGRAM_BYTES`] (cut by the kernel), dropped.
    pub oversize_dropped: u64,
    /// Datagrams that carried no kernel timestamp and were dated by a clock read instead.
    pub clock_fallback: u64,
    /// Datagrams the kernel dropped because the receive buffer was full (`SO_RXQ_OVFL`,
    /// cumulative since the socket opened, as of the last batch).
    pub kernel_dropped: u64,
    /// `recvmmsg` calls that returned datagrams.
    pub batches: u64,
}

/// Errors of the receiver.
#[derive(Debug, thiserror::Error)]
pub enum UdpError {
    /// The socket could not be created or configured.
    #[error("setting up the UDP socket for {addr}: {source}")]
    Setup {
        /// The address to bind.
        addr: SocketAddr,
        /// The cause.
        #[source]
        source: io::Error,
    },
    /// The address could not be bound (in use, not local, no permission).
    #[error("binding UDP {addr}: {source}")]
    Bind {
        /// The address to bind.
        addr: SocketAddr,
        /// The cause.
        #[source]
        source: io::Error,
    },
    /// Receiving failed.
    #[error("receiving on UDP {addr}: {source}")]
    Receive {
        /// The bound address.
        addr: SocketAddr,
        /// The cause.
        #[source]
        source: io::Error,
    },
}

/// Per-datagram results of one batch.
#[derive(Debug, Clone, Copy)]
struct Slot {
    len: usize,
    src: Option<SocketAddr>,
    time_ns: Option<u64>,
    truncated: bool,
}

const EMPTY_SLOT: Slot = Slot {
    len: 0,
    src: None,
    time_ns: None,
    truncated: false,
};

/// Buffers for one `recvmmsg` batch, reused for every call.
struct Batch {
    /// `batch` slots of [`MAX_DATAGRAM_BYTES`].
    data: Vec<u8>,
    /// Sender addresses as the kernel writes them.
    names: Vec<SockAddrStorage>,
    /// Control messages; u64 words keep `cmsghdr` alignment.
    control: Vec<[u64; CONTROL_WORDS]>,
    slots: Vec<Slot>,
    /// Kernel drop counter from the last control message that carried it.
    kernel_dropped: Option<u32>,
}

impl Batch {
    fn new(batch: usize) -> Self {
        Self {
            data: vec![0; batch * MAX_DATAGRAM_BYTES],
            names: (0..batch).map(|_| SockAddrStorage::zeroed()).collect(),
            control: vec![[0; CONTROL_WORDS]; batch],
            slots: vec![EMPTY_SLOT; batch],
            kernel_dropped: None,
        }
    }

    /// One `recvmmsg` call. Returns how many slots were filled.
    fn fill(&mut self, fd: libc::c_int, flags: libc::c_int) -> io::Result<usize> {
        let n = self.slots.len().min(MAX_BATCH);
        let mut iovs = [libc::iovec {
            iov_base: std::ptr::null_mut(),
            iov_len: 0,
        }; MAX_BATCH];
        // SAFETY: `mmsghdr` is a plain C struct of integers and raw pointers, for which all-zero
        // bytes are a valid value (null pointers, zero lengths).
        let mut headers: [libc::mmsghdr; MAX_BATCH] = unsafe { std::mem::zeroed() };
        for ((((header, iov), data), name), control) in headers
            .iter_mut()
            .zip(iovs.iter_mut())
            .zip(self.data.chunks_exact_mut(MAX_DATAGRAM_BYTES))
            .zip(self.names.iter_mut())
            .zip(self.control.iter_mut())
            .take(n)
        {
            iov.iov_base = data.as_mut_ptr().cast();
            iov.iov_len = data.len();
            header.msg_hdr.msg_iov = iov;
            header.msg_hdr.msg_iovlen = 1;
            header.msg_hdr.msg_namelen = name.size_of();
            // `SockAddrStorage` is repr(transparent) over `sockaddr_storage`.
            header.msg_hdr.msg_name = (name as *mut SockAddrStorage).cast();
            header.msg_hdr.msg_control = control.as_mut_ptr().cast();
            header.msg_hdr.msg_controllen = std::mem::size_of_val(control) as _;
        }
        // SAFETY: `headers[..n]` point at `n` distinct, live, writable buffers (data slots,
        // address storage, control words) of the lengths given, owned by `self` and `iovs`,
        // which outlive the call; the kernel writes at most those lengths. `n <= MAX_BATCH` is
        // the length of `headers`. A null timeout is allowed (blocking is bounded by SO_RCVTIMEO).
        let got = unsafe {
            libc::recvmmsg(
                fd,
                headers.as_mut_ptr(),
                n as libc::c_uint,
                flags,
                std::ptr::null_mut(),
            )
        };
        if got < 0 {
            return Err(io::Error::last_os_error());
        }
        let got = (got as usize).min(n);
        for ((header, name), slot) in headers
            .iter()
            .zip(self.names.iter_mut())
            .zip(self.slots.iter_mut())
            .take(got)
        {
            let mut time_ns = None;
            // SAFETY: the kernel set `msg_controllen` to the bytes of control messages it wrote
            // into our control buffer; CMSG_FIRSTHDR/CMSG_NXTHDR stay within it and return null
            // at its end; each message's data is read unaligned with the size its type defines.
            unsafe {
                let msg: *const libc::msghdr = &header.msg_hdr;
                let mut cmsg = libc::CMSG_FIRSTHDR(msg);
                while !cmsg.is_null() {
                    let (level, kind) = ((*cmsg).cmsg_level, (*cmsg).cmsg_type);
                    if level == libc::SOL_SOCKET && kind == libc::SCM_TIMESTAMPNS {
                        let ts: libc::timespec =
                            std::ptr::read_unaligned(libc::CMSG_DATA(cmsg).cast());
                        time_ns = u64::try_from(ts.tv_sec).ok().and_then(|s| {
                            s.checked_mul(1_000_000_000)?
                                .checked_add(u64::try_from(ts.tv_nsec).ok()?)
                        });
                    } else if level == libc::SOL_SOCKET && kind == libc::SO_RXQ_OVFL {
                        let dropped: u32 = std::ptr::read_unaligned(libc::CMSG_DATA(cmsg).cast());
                        self.kernel_dropped = Some(dropped);
                    }
                    cmsg = libc::CMSG_NXTHDR(msg, cmsg);
                }
            }
            let name_len = header.msg_hdr.msg_namelen;
            let storage = std::mem::replace(name, SockAddrStorage::zeroed());
            // SAFETY: the kernel wrote the sender's address, of the family it names and
            // `msg_namelen` bytes long, into the (zero-initialised) storage.
            let src = (name_len > 0)
                .then(|| unsafe { SockAddr::new(storage, name_len) })
                .and_then(|a| a.as_socket())
                // A dual-stack IPv6 socket reports IPv4 senders as ::ffff:a.b.c.d.
                .map(|a| SocketAddr::new(a.ip().to_canonical(), a.port()));
            *slot = Slot {
                len: (header.msg_len as usize).min(MAX_DATAGRAM_BYTES),
                src,
                time_ns,
                truncated: header.msg_hdr.msg_flags & libc::MSG_TRUNC != 0,
            };
        }
        Ok(got)
    }
}

/// A bound UDP socket receiving datagrams in batches.
pub struct UdpReceiver {
    socket: Socket,
    local: SocketAddr,
    config: UdpConfig,
    recv_buffer_bytes: usize,
    timestamps: bool,
    batch: Batch,
    filled: usize,
    next: usize,
    /// The SO_RCVTIMEO currently set (`Some(None)`: no limit; `None`: not set yet), to skip
    /// the system call when it has not changed.
    read_timeout: Option<Option<Duration>>,
    counters: UdpCounters,
}

impl std::fmt::Debug for UdpReceiver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UdpReceiver")
            .field("local", &self.local)
            .field("config", &self.config)
            .field("recv_buffer_bytes", &self.recv_buffer_bytes)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

fn set_int_option(socket: &Socket, name: libc::c_int, value: libc::c_int) -> io::Result<()> {
    // SAFETY: a valid fd, and a pointer to an int with its size, as SOL_SOCKET int options take.
    let r = unsafe {
        libc::setsockopt(
            socket.as_raw_fd(),
            libc::SOL_SOCKET,
            name,
            (&raw const value).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

impl UdpReceiver {
    /// Creates, configures and binds the socket.
    pub fn bind(config: UdpConfig) -> Result<Self, UdpError> {
        let addr = config.bind;
        let setup = |source| UdpError::Setup { addr, source };
        let socket = Socket::new(Domain::for_address(addr), Type::DGRAM, Some(Protocol::UDP))
            .map_err(setup)?;
        // Lets a restarted driver rebind at once, and a recorder share the port.
        socket.set_reuse_address(true).map_err(setup)?;
        if let Err(e) = socket.set_recv_buffer_size(config.recv_buffer_bytes) {
            tracing::warn!(error = %e, "could not set the UDP receive buffer size");
        }
        let recv_buffer_bytes = socket.recv_buffer_size().map_err(setup)?;
        // Linux reports twice the usable size (it counts bookkeeping); compare like with like.
        if recv_buffer_bytes < config.recv_buffer_bytes {
            tracing::warn!(
                requested = config.recv_buffer_bytes,
                granted = recv_buffer_bytes,
                "UDP receive buffer smaller than requested; raise net.core.rmem_max"
            );
        } else {
            tracing::info!(granted = recv_buffer_bytes, "UDP receive buffer");
        }
        let timestamps = match set_int_option(&socket, libc::SO_TIMESTAMPNS, 1) {
            Ok(()) => true,
            Err(e) => {
                tracing::warn!(error = %e, "no kernel receive timestamps; using clock reads");
                false
            }
        };
        if let Err(e) = set_int_option(&socket, libc::SO_RXQ_OVFL, 1) {
            tracing::debug!(error = %e, "no kernel drop counter (SO_RXQ_OVFL)");
        }
        socket
            .bind(&SockAddr::from(addr))
            .map_err(|source| UdpError::Bind { addr, source })?;
        let local = socket
            .local_addr()
            .map_err(setup)?
            .as_socket()
            .unwrap_or(addr);
        let batch = config.batch.clamp(1, MAX_BATCH);
        Ok(Self {
            socket,
            local,
            recv_buffer_bytes,
            timestamps,
            batch: Batch::new(batch),
            filled: 0,
            next: 0,
            read_timeout: None,
            config,
            counters: UdpCounters::default(),
        })
    }

    /// The bound address (with the port the kernel chose when 0 was asked).
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// The receive buffer the kernel granted, as it reports it (Linux reports double the
    /// payload capacity).
    pub fn recv_buffer_bytes(&self) -> usize {
        self.recv_buffer_bytes
    }

    /// True when datagrams are dated by the kernel (`SO_TIMESTAMPNS`).
    pub fn kernel_timestamps(&self) -> bool {
        self.timestamps
    }

    /// What has been received so far.
    pub fn counters(&self) -> &UdpCounters {
        &self.counters
    }

    fn accepts(&self, src: SocketAddr) -> bool {
        self.config.sensor_ip.is_none_or(|ip| ip == src.ip())
            && self.config.sensor_port.is_none_or(|p| p == src.port())
    }

    /// The next datagram from the sensor, waiting at most `timeout`; `Ok(None)` when none came.
    ///
    /// `host_time_ns` is the kernel's receive time; `dst` is the bound address.
    pub fn recv(&mut self, timeout: Duration) -> Result<Option<Datagram<'_>>, UdpError> {
        // A timeout too large to add to now (Duration::MAX) means: wait as long as it takes.
        let deadline = Instant::now().checked_add(timeout);
        let index = loop {
            if let Some(index) = self.take_buffered() {
                break index;
            }
            let remaining = deadline.map(|d| d.saturating_duration_since(Instant::now()));
            let flags = if remaining.is_some_and(|r| r.is_zero()) {
                libc::MSG_DONTWAIT
            } else {
                // SO_RCVTIMEO has µs resolution and zero means "forever": never set a zero.
                let wait = remaining.map(|r| r.max(Duration::from_micros(1)));
                if self.read_timeout != Some(wait) {
                    self.socket
                        .set_read_timeout(wait)
                        .map_err(|source| self.receive_error(source))?;
                    self.read_timeout = Some(wait);
                }
                libc::MSG_WAITFORONE
            };
            match self.batch.fill(self.socket.as_raw_fd(), flags) {
                Ok(n) => {
                    self.filled = n;
                    self.next = 0;
                    if n > 0 {
                        self.counters.batches += 1;
                    }
                    if let Some(d) = self.batch.kernel_dropped {
                        self.counters.kernel_dropped = u64::from(d);
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.receive_error(e)),
            }
            if self.filled == 0 && deadline.is_some_and(|d| Instant::now() >= d) {
                return Ok(None);
            }
        };
        let slot = self.batch.slots.get(index).copied().unwrap_or(EMPTY_SLOT);
        let start = index * MAX_DATAGRAM_BYTES;
        let payload = self.batch.data.get(start..start + slot.len).unwrap_or(&[]);
        let host_time_ns = slot.time_ns.unwrap_or_else(|| {
            self.counters.clock_fallback += 1;
            now_ns()
        });
        Ok(Some(Datagram {
            host_time_ns,
            src: slot.src.unwrap_or(self.local),
            dst: self.local,
            payload,
        }))
    }

    /// The next accepted datagram of the current batch, counting the ones skipped.
    fn take_buffered(&mut self) -> Option<usize> {
        while self.next < self.filled {
            let index = self.next;
            self.next += 1;
            let slot = self.batch.slots.get(index).copied().unwrap_or(EMPTY_SLOT);
            self.counters.received += 1;
            if slot.truncated {
                self.counters.oversize_dropped += 1;
                continue;
            }
            match slot.src {
                Some(src) if self.accepts(src) => {}
                _ => {
                    self.counters.foreign_dropped += 1;
                    continue;
                }
            }
            self.counters.datagrams += 1;
            return Some(index);
        }
        None
    }

    fn receive_error(&self, source: io::Error) -> UdpError {
        UdpError::Receive {
            addr: self.local,
            source,
        }
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}
