//! Capture reader: UDP datagrams out of pcap and pcapng files.
//!
//! The container (pcap with µs or ns timestamps in either byte order, the little-endian
//! "modified" pcap variant, pcapng with any number of sections and interfaces, each with its own
//! link type and `if_tsresol`/`if_tsoffset`) is parsed by `pcap-parser`. This module decodes
//! what is inside: the link layer (`link.rs`: Ethernet, Linux SLL/SLL2, raw IP, BSD loopback,
//! stacked VLAN tags), IPv4 (options allowed) and IPv6 (`ip.rs`, extension headers walked), and
//! UDP; IPv4 and IPv6 fragments are reassembled with bounded memory (`reassembly.rs`).
//!
//! [`CaptureReader::next`] is a lending iterator: the returned [`Datagram`] borrows the reader, so
//! an unfragmented datagram is handed out straight from the read buffer and a fragmented one from
//! a reused reassembly buffer, without a copy or an allocation per packet. Files are streamed
//! through a 1 MiB buffer (grown only for a larger record), so a recording of any length takes
//! bounded memory.
//!
//! What is not a UDP datagram — non-IP frames, other IP protocols, malformed headers, fragments
//! that never complete, traffic outside the [`Selection`] — is skipped and counted in
//! [`CaptureCounters`], never an error. Errors are kept for input that is not a capture at all or
//! whose container is corrupt mid-stream; a capture whose last record is cut short (a recording
//! interrupted by power loss) ends cleanly with [`CaptureCounters::truncated`] set.
//!
//! Time: a datagram's `host_time_ns` is the capture time of the record that completed it — for a
//! fragmented datagram, its last-arriving fragment, the time the receiving socket would have had it.

pub mod bench;
mod ip;
mod link;
mod reassembly;
pub mod writer;

use std::borrow::Cow;
use std::io::{self, Read};
use std::net::{IpAddr, SocketAddr};
use std::path::Path;

use pcap_parser::nom;
use pcap_parser::pcapng::Block;
use pcap_parser::{LegacyPcapBlock, PcapError};

use ip::Malformed;
use link::{LinkKind, Network};
use reassembly::{Added, FragmentKey, Reassembler};

pub use reassembly::{DEFAULT_MAX_AGE_NS, DEFAULT_MAX_IN_FLIGHT};

/// Bytes read from a file at a time: small enough that the buffer stays in L2 cache between the
/// read and the parse (measured: 1 MiB streams as fast as an in-memory capture, 4 MiB 30% slower).
const READ_CHUNK_BYTES: usize = 1 << 20;
/// The largest container record accepted (pcap-parser needs a record whole in memory).
/// Ethernet jumbo frames are 9 KiB and loopback 64 KiB; anything near this is corruption.
const MAX_RECORD_BYTES: usize = 16 << 20;
/// pcapng section header block type; the same in both byte orders.
const PCAPNG_SHB_MAGIC: u32 = 0x0a0d_0d0a;
/// Legacy pcap magic numbers as read little-endian: µs, ns and the "modified" (Kuznetsov) format.
const PCAP_MAGICS: [u32; 6] = [
    0xa1b2_c3d4,
    0xa1b2_3c4d,
    0xa1b2_cd34,
    0xd4c3_b2a1,
    0x4d3c_b2a1,
    0x34cd_b2a1,
];
const NS_PER_S: u64 = 1_000_000_000;

/// One UDP datagram from a capture or a socket.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Datagram<'a> {
    /// Host receive time, ns since the unix epoch: the capture record's time (for a fragmented
    /// datagram, the time of the fragment that completed it), or the socket's receive timestamp.
    pub host_time_ns: u64,
    /// Sender address.
    pub src: SocketAddr,
    /// Destination address.
    pub dst: SocketAddr,
    /// The UDP payload.
    pub payload: &'a [u8],
}

impl Datagram<'_> {
    /// Copies the datagram into an owned one.
    pub fn to_owned_datagram(&self) -> OwnedDatagram {
        OwnedDatagram {
            host_time_ns: self.host_time_ns,
            src: self.src,
            dst: self.dst,
            payload: self.payload.to_vec(),
        }
    }
}

/// A [`Datagram`] that owns its payload (for tests, the synthetic source and the writer's input).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OwnedDatagram {
    /// Host receive time, ns since the unix epoch.
    pub host_time_ns: u64,
    /// Sender address.
    pub src: SocketAddr,
    /// Destination address.
    pub dst: SocketAddr,
    /// The UDP payload.
    pub payload: Vec<u8>,
}

impl OwnedDatagram {
    /// Borrows it as a [`Datagram`].
    pub fn as_datagram(&self) -> Datagram<'_> {
        Datagram {
            host_time_ns: self.host_time_ns,
            src: self.src,
            dst: self.dst,
            payload: &self.payload,
        }
    }
}

/// Which UDP datagrams the reader returns. The default selects every datagram.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Selection {
    /// Destination ports to keep (e.g. 7502 for lidar data, 7503 for IMU); empty keeps all.
    pub dst_ports: Vec<u16>,
    /// Keep only datagrams from this sender address (two sensors sending to one port).
    pub src_ip: Option<IpAddr>,
    /// Keep only datagrams from this sender port.
    pub src_port: Option<u16>,
}

impl Selection {
    /// Everything sent to `port`.
    pub fn dst_port(port: u16) -> Self {
        Self {
            dst_ports: vec![port],
            ..Self::default()
        }
    }

    fn keeps(&self, src: SocketAddr, dst: SocketAddr) -> bool {
        (self.dst_ports.is_empty() || self.dst_ports.contains(&dst.port()))
            && self.src_ip.is_none_or(|ip| ip == src.ip())
            && self.src_port.is_none_or(|port| port == src.port())
    }
}

/// Reader settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReaderOptions {
    /// Which datagrams to return.
    pub selection: Selection,
    /// At most this many incomplete fragmented datagrams are held at once.
    pub max_in_flight: usize,
    /// An incomplete datagram is given up this long (capture time) after its first fragment.
    pub max_age_ns: u64,
}

impl Default for ReaderOptions {
    fn default() -> Self {
        Self {
            selection: Selection::default(),
            max_in_flight: DEFAULT_MAX_IN_FLIGHT,
            max_age_ns: DEFAULT_MAX_AGE_NS,
        }
    }
}

/// What the reader saw, for the caller to report or check.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CaptureCounters {
    /// Packet records read (pcap records, pcapng enhanced and simple packet blocks).
    pub records: u64,
    /// UDP datagrams returned.
    pub datagrams: u64,
    /// IPv4 and IPv6 fragments of UDP datagrams seen (records that were one piece of a larger
    /// datagram).
    pub fragments: u64,
    /// Datagrams completed from fragments (included in `datagrams` unless deselected).
    pub reassembled: u64,
    /// Incomplete datagrams given up: too old, no room, contradicting fragments, or still
    /// incomplete at the end of the capture.
    pub reassembly_dropped: u64,
    /// Fragments that carried nothing new (already received).
    pub duplicate_fragments: u64,
    /// Records that are not UDP: other link protocols (ARP, LLDP, ...) and other IP protocols.
    pub non_udp_skipped: u64,
    /// Records whose link, IP or UDP header failed a sanity check (bad lengths, bad IHL, UDP
    /// length beyond the payload, packets cut by the capture's snap length).
    pub malformed: u64,
    /// UDP datagrams outside the [`Selection`].
    pub filtered: u64,
    /// Records on a pcapng interface whose link type is not decoded.
    pub unsupported_link: u64,
    /// The capture ended inside a record (e.g. the recorder was killed): the partial record was
    /// ignored and the stream ended there.
    pub truncated: bool,
}

/// The container format of a capture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureFormat {
    /// Legacy pcap.
    Pcap {
        /// Byte order of the file.
        big_endian: bool,
        /// Timestamps in ns rather than µs.
        nanosecond: bool,
    },
    /// pcapng.
    PcapNg,
}

/// Errors of the capture reader. Every variant names the input (a path, or the name given to
/// an in-memory capture).
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// The file could not be opened or read.
    #[error("reading capture {name}: {source}")]
    Io {
        /// The input.
        name: String,
        /// The cause.
        #[source]
        source: io::Error,
    },
    /// The input does not start like a capture.
    #[error(
        "{name} is not a packet capture: expected a pcap header (magic a1b2c3d4 or a1b23c4d, \
         either byte order) or a pcapng section header block (0a0d0d0a), found {found}"
    )]
    NotACapture {
        /// The input.
        name: String,
        /// Hex of the first bytes, or "an empty file".
        found: String,
    },
    /// The input ends inside the file header.
    #[error("{name}: capture file header is truncated ({len} bytes, expected {expected})")]
    HeaderTruncated {
        /// The input.
        name: String,
        /// Bytes present.
        len: usize,
        /// Bytes needed.
        expected: usize,
    },
    /// A legacy pcap whose link type is not one the reader decodes.
    #[error(
        "{name}: unsupported link type {linktype}; expected Ethernet (1), Linux SLL (113), \
         Linux SLL2 (276), raw IP (101, 12, 14, 228, 229) or loopback (0, 108)"
    )]
    UnsupportedLinkType {
        /// The input.
        name: String,
        /// The link type in the file header.
        linktype: i32,
    },
    /// The container is corrupt past the header.
    #[error("{name}: corrupt capture at byte {offset}: {reason}")]
    Corrupt {
        /// The input.
        name: String,
        /// Byte offset of the record that failed.
        offset: u64,
        /// What was wrong.
        reason: String,
    },
}

/// The bytes of the capture: an in-memory slice, or a file streamed through an owned buffer.
struct Input<'a> {
    buf: Cow<'a, [u8]>,
    pos: usize,
    /// File offset of `buf[0]`.
    base: u64,
    reader: Option<Box<dyn Read + Send + 'a>>,
}

impl Input<'_> {
    fn avail(&self) -> &[u8] {
        self.buf.get(self.pos..).unwrap_or(&[])
    }

    fn offset(&self) -> u64 {
        self.base + self.pos as u64
    }

    fn consume(&mut self, n: usize) {
        self.pos = (self.pos + n).min(self.buf.len());
    }

    /// Reads more bytes. `Ok(false)` at the end of the input.
    fn refill(&mut self) -> io::Result<bool> {
        let Some(reader) = self.reader.as_mut() else {
            return Ok(false);
        };
        let buf = self.buf.to_mut();
        if self.pos > 0 {
            // Only the unparsed tail (less than one record) moves.
            buf.drain(..self.pos);
            self.base += self.pos as u64;
            self.pos = 0;
        }
        // Doubling lets one record larger than a chunk be read whole.
        let want = READ_CHUNK_BYTES.max(buf.len()) as u64;
        let n = reader.take(want).read_to_end(buf)?;
        if n == 0 {
            self.reader = None;
            return Ok(false);
        }
        Ok(true)
    }
}

#[derive(Debug, Clone, Copy)]
enum TsUnit {
    /// 10^-k s.
    Decimal(u32),
    /// 2^-k s.
    Binary(u32),
}

impl TsUnit {
    /// From a pcapng `if_tsresol` byte.
    fn from_tsresol(r: u8) -> Option<Self> {
        if r & 0x80 == 0 {
            (r <= 19).then_some(Self::Decimal(u32::from(r)))
        } else {
            let k = u32::from(r & 0x7f);
            (k <= 63).then_some(Self::Binary(k))
        }
    }

    fn to_ns(self, ticks: u64) -> u64 {
        match self {
            Self::Decimal(k) if k <= 9 => ticks.saturating_mul(10u64.pow(9 - k)),
            Self::Decimal(k) => ticks / 10u64.pow(k - 9),
            Self::Binary(k) => {
                u64::try_from((u128::from(ticks) * u128::from(NS_PER_S)) >> k).unwrap_or(u64::MAX)
            }
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Interface {
    link: Option<LinkKind>,
    unit: TsUnit,
    offset_s: i64,
}

enum Container {
    Pcap {
        big_endian: bool,
        nanosecond: bool,
        modified: bool,
        link: LinkKind,
    },
    PcapNg {
        big_endian: bool,
        interfaces: Vec<Interface>,
    },
}

/// Where a found datagram's payload lives.
enum At<'f> {
    /// Inside the record just parsed.
    Record(&'f [u8]),
    /// In a reassembly buffer.
    Reassembled {
        slot: usize,
        start: usize,
        len: usize,
    },
}

struct Found<'f> {
    src: SocketAddr,
    dst: SocketAddr,
    at: At<'f>,
}

/// `Found` with its record payload turned into an offset in the input buffer, so no borrow of
/// the buffer outlives one step (the next step may refill it).
enum Payload {
    Input {
        start: usize,
        len: usize,
    },
    Reassembled {
        slot: usize,
        start: usize,
        len: usize,
    },
}

struct Hit {
    time_ns: u64,
    src: SocketAddr,
    dst: SocketAddr,
    payload: Payload,
}

enum Step {
    Hit(Hit),
    Skipped,
    End,
}

/// Everything below the container: link, IP, UDP, reassembly, selection, counters.
struct Decoder {
    selection: Selection,
    reassembler: Reassembler,
    counters: CaptureCounters,
}

impl Decoder {
    fn frame<'f>(&mut self, link: LinkKind, time_ns: u64, frame: &'f [u8]) -> Option<Found<'f>> {
        self.counters.records += 1;
        let found = match link::network(link, frame) {
            Network::Ipv4(packet) => self.ipv4(time_ns, packet),
            Network::Ipv6(packet) => self.ipv6(time_ns, packet),
            Network::Other => {
                self.counters.non_udp_skipped += 1;
                None
            }
            Network::Malformed => {
                self.malformed(Malformed::Short);
                None
            }
        };
        self.counters.reassembly_dropped = self.reassembler.dropped;
        if found.is_some() {
            self.counters.datagrams += 1;
        }
        found
    }

    fn malformed(&mut self, why: Malformed) {
        self.counters.malformed += 1;
        tracing::trace!(?why, "skipping malformed packet");
    }

    fn select(&mut self, src: SocketAddr, dst: SocketAddr) -> bool {
        let keep = self.selection.keeps(src, dst);
        if !keep {
            self.counters.filtered += 1;
        }
        keep
    }

    fn ipv4<'f>(&mut self, time_ns: u64, packet: &'f [u8]) -> Option<Found<'f>> {
        let ip = match ip::parse_ipv4(packet) {
            Ok(ip) => ip,
            Err(why) => {
                self.malformed(why);
                return None;
            }
        };
        if ip.protocol != ip::PROTO_UDP {
            self.counters.non_udp_skipped += 1;
            return None;
        }
        // The source address is in every fragment: deselect before paying for reassembly.
        if self
            .selection
            .src_ip
            .is_some_and(|want| want != IpAddr::V4(ip.src))
        {
            self.counters.filtered += 1;
            return None;
        }
        if !ip.is_fragment() {
            let udp = match ip::parse_udp(ip.payload) {
                Ok(udp) => udp,
                Err(why) => {
                    self.malformed(why);
                    return None;
                }
            };
            let src = SocketAddr::new(IpAddr::V4(ip.src), udp.src_port);
            let dst = SocketAddr::new(IpAddr::V4(ip.dst), udp.dst_port);
            return self.select(src, dst).then_some(Found {
                src,
                dst,
                at: At::Record(udp.payload),
            });
        }
        let key = FragmentKey {
            src: IpAddr::V4(ip.src),
            dst: IpAddr::V4(ip.dst),
            protocol: ip.protocol,
            id: u32::from(ip.id),
        };
        self.fragment(
            key,
            time_ns,
            ip.fragment_offset,
            ip.more_fragments,
            ip.payload,
        )
    }

    /// Adds an IPv4 or IPv6 fragment; the datagram when it completes.
    fn fragment<'f>(
        &mut self,
        key: FragmentKey,
        time_ns: u64,
        offset: usize,
        more: bool,
        data: &[u8],
    ) -> Option<Found<'f>> {
        self.counters.fragments += 1;
        match self.reassembler.add(key, time_ns, offset, more, data) {
            Added::Complete { slot, len } => {
                self.counters.reassembled += 1;
                let whole = self.reassembler.payload(slot, len);
                let (src_port, dst_port, payload_len) = match ip::parse_udp(whole) {
                    Ok(udp) => (udp.src_port, udp.dst_port, udp.payload.len()),
                    Err(why) => {
                        self.malformed(why);
                        return None;
                    }
                };
                let src = SocketAddr::new(key.src, src_port);
                let dst = SocketAddr::new(key.dst, dst_port);
                self.select(src, dst).then_some(Found {
                    src,
                    dst,
                    at: At::Reassembled {
                        slot,
                        start: 8,
                        len: payload_len,
                    },
                })
            }
            Added::Pending | Added::Conflict => None,
            Added::Duplicate => {
                self.counters.duplicate_fragments += 1;
                None
            }
            Added::Invalid => {
                self.malformed(Malformed::Fragment);
                None
            }
        }
    }

    fn ipv6<'f>(&mut self, time_ns: u64, packet: &'f [u8]) -> Option<Found<'f>> {
        let ip = match ip::parse_ipv6(packet) {
            Ok(ip) => ip,
            Err(why) => {
                self.malformed(why);
                return None;
            }
        };
        if ip.protocol != ip::PROTO_UDP {
            self.counters.non_udp_skipped += 1;
            return None;
        }
        if self
            .selection
            .src_ip
            .is_some_and(|want| want != IpAddr::V6(ip.src))
        {
            self.counters.filtered += 1;
            return None;
        }
        if let Some(fragment) = ip.fragment {
            let key = FragmentKey {
                src: IpAddr::V6(ip.src),
                dst: IpAddr::V6(ip.dst),
                protocol: ip.protocol,
                id: fragment.id,
            };
            return self.fragment(key, time_ns, fragment.offset, fragment.more, ip.payload);
        }
        let udp = match ip::parse_udp(ip.payload) {
            Ok(udp) => udp,
            Err(why) => {
                self.malformed(why);
                return None;
            }
        };
        let src = SocketAddr::new(IpAddr::V6(ip.src), udp.src_port);
        let dst = SocketAddr::new(IpAddr::V6(ip.dst), udp.dst_port);
        self.select(src, dst).then_some(Found {
            src,
            dst,
            at: At::Record(udp.payload),
        })
    }
}

/// Reads UDP datagrams from a pcap or pcapng capture. See the [module docs](self).
pub struct CaptureReader<'a> {
    name: String,
    input: Input<'a>,
    container: Container,
    decoder: Decoder,
    /// Time of the last packet record, for pcapng simple packet blocks (which carry none).
    last_time_ns: u64,
    done: bool,
    warned_unsupported_link: bool,
}

impl std::fmt::Debug for CaptureReader<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CaptureReader")
            .field("name", &self.name)
            .field("format", &self.format())
            .field("offset", &self.input.offset())
            .field("counters", &self.decoder.counters)
            .finish_non_exhaustive()
    }
}

impl CaptureReader<'static> {
    /// Opens a capture file, streaming it.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, CaptureError> {
        Self::open_with(path, ReaderOptions::default())
    }

    /// Opens a capture file with options.
    pub fn open_with(path: impl AsRef<Path>, options: ReaderOptions) -> Result<Self, CaptureError> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let file = std::fs::File::open(path).map_err(|source| CaptureError::Io {
            name: name.clone(),
            source,
        })?;
        Self::from_reader(name, file, options)
    }

    /// A capture held in an owned buffer.
    pub fn from_vec(
        name: impl Into<String>,
        bytes: Vec<u8>,
        options: ReaderOptions,
    ) -> Result<Self, CaptureError> {
        Self::new(name.into(), Cow::Owned(bytes), None, options)
    }
}

impl<'a> CaptureReader<'a> {
    /// A capture in memory, with default options (the fuzz target's entry point).
    pub fn from_bytes(bytes: &'a [u8]) -> Result<Self, CaptureError> {
        Self::from_bytes_with("<memory>", bytes, ReaderOptions::default())
    }

    /// A capture in memory, named `name` in errors.
    pub fn from_bytes_with(
        name: impl Into<String>,
        bytes: &'a [u8],
        options: ReaderOptions,
    ) -> Result<Self, CaptureError> {
        Self::new(name.into(), Cow::Borrowed(bytes), None, options)
    }

    /// A capture streamed from any reader, named `name` in errors.
    pub fn from_reader(
        name: impl Into<String>,
        reader: impl Read + Send + 'a,
        options: ReaderOptions,
    ) -> Result<Self, CaptureError> {
        Self::new(
            name.into(),
            Cow::Owned(Vec::new()),
            Some(Box::new(reader)),
            options,
        )
    }

    fn new(
        name: String,
        buf: Cow<'a, [u8]>,
        reader: Option<Box<dyn Read + Send + 'a>>,
        options: ReaderOptions,
    ) -> Result<Self, CaptureError> {
        let mut input = Input {
            buf,
            pos: 0,
            base: 0,
            reader,
        };
        let io_err = |source| CaptureError::Io {
            name: name.clone(),
            source,
        };
        const PCAP_HEADER_BYTES: usize = 24;
        while input.avail().len() < PCAP_HEADER_BYTES && input.refill().map_err(io_err)? {}
        let head = input.avail();
        let magic = u32_at(head, 0, false);
        let container = match magic {
            Some(m) if PCAP_MAGICS.contains(&m) => {
                let header = match pcap_parser::parse_pcap_header(head) {
                    Ok((_, header)) => header,
                    Err(nom::Err::Incomplete(_)) => {
                        return Err(CaptureError::HeaderTruncated {
                            name,
                            len: head.len(),
                            expected: PCAP_HEADER_BYTES,
                        });
                    }
                    Err(_) => {
                        return Err(CaptureError::NotACapture {
                            name,
                            found: hex_prefix(head),
                        });
                    }
                };
                // The upper bits carry FCS information (pcap spec, LinkType and additional
                // information); the link type is the low 16.
                let linktype = header.network.0 & 0xffff;
                let link = LinkKind::from_linktype(linktype).ok_or_else(|| {
                    CaptureError::UnsupportedLinkType {
                        name: name.clone(),
                        linktype,
                    }
                })?;
                input.consume(PCAP_HEADER_BYTES);
                Container::Pcap {
                    big_endian: header.is_bigendian(),
                    nanosecond: header.is_nanosecond_precision(),
                    modified: header.is_modified_format(),
                    link,
                }
            }
            Some(PCAPNG_SHB_MAGIC) => {
                // Validate the section header now, so a file that merely starts with the magic
                // is rejected at open. The block itself is handled again by `next`.
                loop {
                    let parsed = match pcap_parser::parse_sectionheaderblock(input.avail()) {
                        Ok(_) => Ok(()),
                        Err(nom::Err::Incomplete(_)) => Err(true),
                        Err(_) => Err(false),
                    };
                    match parsed {
                        Ok(()) => break,
                        Err(true) if input.refill().map_err(io_err)? => {}
                        Err(true) => {
                            return Err(CaptureError::HeaderTruncated {
                                name,
                                len: input.avail().len(),
                                expected: 28,
                            });
                        }
                        Err(false) => {
                            return Err(CaptureError::NotACapture {
                                name,
                                found: hex_prefix(input.avail()),
                            });
                        }
                    }
                }
                Container::PcapNg {
                    big_endian: false,
                    interfaces: Vec::new(),
                }
            }
            _ => {
                return Err(CaptureError::NotACapture {
                    name,
                    found: hex_prefix(head),
                });
            }
        };
        Ok(Self {
            name,
            input,
            container,
            decoder: Decoder {
                selection: options.selection,
                reassembler: Reassembler::new(options.max_in_flight, options.max_age_ns),
                counters: CaptureCounters::default(),
            },
            last_time_ns: 0,
            done: false,
            warned_unsupported_link: false,
        })
    }

    /// The input's name (its path, or the name given).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The container format.
    pub fn format(&self) -> CaptureFormat {
        match self.container {
            Container::Pcap {
                big_endian,
                nanosecond,
                ..
            } => CaptureFormat::Pcap {
                big_endian,
                nanosecond,
            },
            Container::PcapNg { .. } => CaptureFormat::PcapNg,
        }
    }

    /// What has been read so far.
    pub fn counters(&self) -> &CaptureCounters {
        &self.decoder.counters
    }

    /// The next selected UDP datagram, `Ok(None)` at the end of the capture.
    ///
    /// Not an `Iterator`: the datagram borrows the reader's buffers (no copy per packet).
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Result<Option<Datagram<'_>>, CaptureError> {
        let hit = loop {
            if self.done {
                return Ok(None);
            }
            let step = match self.container {
                Container::Pcap { .. } => self.step_pcap(),
                Container::PcapNg { .. } => self.step_pcapng(),
            };
            match step {
                Ok(Step::Hit(hit)) => break hit,
                Ok(Step::Skipped) => {}
                Ok(Step::End) => {
                    self.finish();
                    return Ok(None);
                }
                Err(e) => {
                    // A corrupt container cannot be resynchronised: the stream ends here.
                    self.done = true;
                    return Err(e);
                }
            }
        };
        let payload = match hit.payload {
            Payload::Input { start, len } => self.input.buf.get(start..start + len),
            Payload::Reassembled { slot, start, len } => self
                .decoder
                .reassembler
                .payload(slot, start + len)
                .get(start..),
        }
        .unwrap_or(&[]);
        Ok(Some(Datagram {
            host_time_ns: hit.time_ns,
            src: hit.src,
            dst: hit.dst,
            payload,
        }))
    }

    fn finish(&mut self) {
        self.done = true;
        let held = self.decoder.reassembler.in_flight();
        self.decoder.reassembler.flush();
        self.decoder.counters.reassembly_dropped = self.decoder.reassembler.dropped;
        if held > 0 {
            tracing::debug!(
                capture = %self.name,
                held,
                "capture ended with incomplete fragmented datagrams; dropped"
            );
        }
    }

    fn corrupt(&self, reason: String) -> CaptureError {
        CaptureError::Corrupt {
            name: self.name.clone(),
            offset: self.input.offset(),
            reason,
        }
    }

    /// The input ran out inside a record: read more, or end (truncated when bytes were left).
    fn incomplete(&mut self) -> Result<Step, CaptureError> {
        if self.input.avail().len() >= MAX_RECORD_BYTES {
            return Err(self.corrupt(format!("record larger than {MAX_RECORD_BYTES} bytes")));
        }
        if self.input.refill().map_err(|source| CaptureError::Io {
            name: self.name.clone(),
            source,
        })? {
            return Ok(Step::Skipped);
        }
        let left = self.input.avail().len();
        if left > 0 {
            self.decoder.counters.truncated = true;
            tracing::warn!(
                capture = %self.name,
                offset = self.input.offset(),
                bytes = left,
                "capture ends inside a record (truncated); stopping there"
            );
        }
        Ok(Step::End)
    }

    /// Converts a found datagram's record slice to an offset in the input buffer.
    fn hit(buf_start: usize, time_ns: u64, found: Found<'_>) -> Hit {
        let payload = match found.at {
            At::Record(bytes) => Payload::Input {
                start: bytes.as_ptr().addr().saturating_sub(buf_start),
                len: bytes.len(),
            },
            At::Reassembled { slot, start, len } => Payload::Reassembled { slot, start, len },
        };
        Hit {
            time_ns,
            src: found.src,
            dst: found.dst,
            payload,
        }
    }

    fn step_pcap(&mut self) -> Result<Step, CaptureError> {
        let Container::Pcap {
            big_endian,
            nanosecond,
            modified,
            link,
        } = self.container
        else {
            return Ok(Step::End);
        };
        let avail = self.input.avail();
        if avail.is_empty() && self.input.reader.is_none() {
            return Ok(Step::End);
        }
        let parsed: Result<(usize, LegacyPcapBlock<'_>), Option<String>> = {
            let r = if modified {
                pcap_parser::parse_pcap_frame_modified(avail)
            } else if big_endian {
                pcap_parser::parse_pcap_frame_be(avail)
            } else {
                pcap_parser::parse_pcap_frame(avail)
            };
            match r {
                Ok((rest, frame)) => Ok((avail.len() - rest.len(), frame)),
                Err(nom::Err::Incomplete(_)) => Err(None),
                Err(nom::Err::Error(e) | nom::Err::Failure(e)) => Err(Some(describe(&e))),
            }
        };
        match parsed {
            Ok((consumed, frame)) => {
                let frac_ns = if nanosecond { 1 } else { 1_000 };
                let time_ns = u64::from(frame.ts_sec) * NS_PER_S
                    + u64::from(frame.ts_usec).saturating_mul(frac_ns);
                self.last_time_ns = time_ns;
                let buf_start = self.input.buf.as_ptr().addr();
                let found = self.decoder.frame(link, time_ns, frame.data);
                let step = match found {
                    Some(found) => Step::Hit(Self::hit(buf_start, time_ns, found)),
                    None => Step::Skipped,
                };
                self.input.consume(consumed);
                Ok(step)
            }
            Err(None) => self.incomplete(),
            Err(Some(reason)) => Err(self.corrupt(reason)),
        }
    }

    fn step_pcapng(&mut self) -> Result<Step, CaptureError> {
        let Self {
            name,
            input,
            container,
            decoder,
            last_time_ns,
            warned_unsupported_link,
            ..
        } = self;
        let Container::PcapNg {
            big_endian,
            interfaces,
        } = container
        else {
            return Ok(Step::End);
        };
        let avail = input.avail();
        if avail.is_empty() && input.reader.is_none() {
            return Ok(Step::End);
        }
        let corrupt = |reason: String| CaptureError::Corrupt {
            name: name.clone(),
            offset: input.offset(),
            reason,
        };
        let r = if *big_endian {
            pcap_parser::parse_block_be(avail)
        } else {
            pcap_parser::parse_block_le(avail)
        };
        let (consumed, block) = match r {
            Ok((rest, block)) => (avail.len() - rest.len(), block),
            Err(nom::Err::Incomplete(_)) => {
                // A block whose declared length is present in full but whose content runs past
                // it is corrupt, not truncated.
                let declared = u32_at(avail, 4, *big_endian);
                if let Some(len) = declared
                    && len >= 12
                    && (len as usize) <= avail.len()
                {
                    return Err(corrupt(format!(
                        "pcapng block content overruns its length {len}"
                    )));
                }
                return self.incomplete();
            }
            Err(nom::Err::Error(e) | nom::Err::Failure(e)) => {
                return Err(corrupt(describe(&e)));
            }
        };
        let buf_start = input.buf.as_ptr().addr();
        let previous_time_ns = *last_time_ns;
        let mut step = Step::Skipped;
        let mut packet = |interface: Option<Interface>, time_ns: u64, data: &[u8]| -> Step {
            let Some(interface) = interface else {
                decoder.counters.records += 1;
                decoder.malformed(Malformed::Short);
                return Step::Skipped;
            };
            let Some(link) = interface.link else {
                decoder.counters.records += 1;
                decoder.counters.unsupported_link += 1;
                return Step::Skipped;
            };
            *last_time_ns = time_ns;
            match decoder.frame(link, time_ns, data) {
                Some(found) => Step::Hit(Self::hit(buf_start, time_ns, found)),
                None => Step::Skipped,
            }
        };
        match block {
            Block::SectionHeader(shb) => {
                // A new section starts afresh: its own byte order and interface list.
                *big_endian = shb.big_endian();
                interfaces.clear();
            }
            Block::InterfaceDescription(idb) => {
                let Some(unit) = TsUnit::from_tsresol(idb.if_tsresol) else {
                    return Err(corrupt(format!(
                        "interface {} has if_tsresol {:#04x}, expected 10^-k with k <= 19 or \
                         2^-k with k <= 63",
                        interfaces.len(),
                        idb.if_tsresol
                    )));
                };
                let link = LinkKind::from_linktype(idb.linktype.0 & 0xffff);
                if link.is_none() && !*warned_unsupported_link {
                    *warned_unsupported_link = true;
                    tracing::warn!(
                        capture = %name,
                        interface = interfaces.len(),
                        linktype = idb.linktype.0,
                        "capture interface has a link type that is not decoded; its packets are skipped"
                    );
                }
                // pcap-parser decodes if_tsoffset little-endian whatever the section's order;
                // decode it in the section's byte order here.
                let offset_s = idb
                    .options
                    .iter()
                    .find(|o| o.code == pcap_parser::OptionCode::IfTsoffset)
                    .and_then(|o| o.value().get(..8))
                    .and_then(|v| <[u8; 8]>::try_from(v).ok())
                    .map_or(0, |v| {
                        if *big_endian {
                            i64::from_be_bytes(v)
                        } else {
                            i64::from_le_bytes(v)
                        }
                    });
                interfaces.push(Interface {
                    link,
                    unit,
                    offset_s,
                });
            }
            Block::EnhancedPacket(epb) => {
                let interface = usize::try_from(epb.if_id)
                    .ok()
                    .and_then(|i| interfaces.get(i))
                    .copied();
                let ticks = (u64::from(epb.ts_high) << 32) | u64::from(epb.ts_low);
                let time_ns = interface.map_or(0, |i| {
                    i.unit
                        .to_ns(ticks)
                        .saturating_add_signed(i.offset_s.saturating_mul(NS_PER_S as i64))
                });
                let data = pcap_parser::traits::PcapNGPacketBlock::packet_data(&epb);
                step = packet(interface, time_ns, data);
            }
            Block::SimplePacket(spb) => {
                // A simple packet block has no timestamp: it inherits the previous record's.
                let interface = interfaces.first().copied();
                let data = pcap_parser::traits::PcapNGPacketBlock::packet_data(&spb);
                step = packet(interface, previous_time_ns, data);
            }
            _ => {}
        }
        input.consume(consumed);
        Ok(step)
    }
}

/// A short description of a container parse error (never the whole remaining input).
fn describe(e: &PcapError<&[u8]>) -> String {
    match e {
        PcapError::NomError(_, kind) | PcapError::OwnedNomError(_, kind) => {
            format!("invalid record ({kind:?})")
        }
        other => other.to_string(),
    }
}

fn u32_at(bytes: &[u8], at: usize, big_endian: bool) -> Option<u32> {
    let word: [u8; 4] = bytes.get(at..at.checked_add(4)?)?.try_into().ok()?;
    Some(if big_endian {
        u32::from_be_bytes(word)
    } else {
        u32::from_le_bytes(word)
    })
}

fn hex_prefix(bytes: &[u8]) -> String {
    if bytes.is_empty() {
        return "an empty file".to_owned();
    }
    let shown: String = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
    format!("bytes {shown}")
}
