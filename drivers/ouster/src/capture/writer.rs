//! Capture writer: UDP datagrams to a pcap file, fragmented as a real network would.
//!
//! Each datagram becomes an IPv4/UDP packet in an Ethernet frame (optionally VLAN-tagged). A
//! datagram larger than the MTU is split into IPv4 fragments exactly as a sending host does it
//! (RFC 791): every fragment but the last carries a multiple of 8 payload bytes, as many as fit;
//! all share the identification, which increments per datagram. Header checksums are computed,
//! the UDP checksum too (over the RFC 768 pseudo-header), frames are padded to the 60-byte
//! Ethernet minimum. All fragments of a datagram carry the datagram's time, so the reader — which
//! dates a reassembled datagram by its completing fragment — returns the time written.
//!
//! Round trip: [`super::CaptureReader`] over the output returns the datagrams written, bit for bit
//! (with µs resolution the time is truncated to the µs).

use std::io::{self, Write};
use std::net::{IpAddr, Ipv4Addr, SocketAddr};

use super::Datagram;

/// The Ethernet MTU, the default fragment size limit.
pub const DEFAULT_MTU_BYTES: usize = 1500;
/// The smallest MTU IPv4 allows (RFC 791: every host must accept 68-byte packets).
pub const MIN_MTU_BYTES: usize = 68;
/// The largest UDP payload in one IPv4 datagram: 65535 − 20 (IP header) − 8 (UDP header).
pub const MAX_UDP_PAYLOAD_BYTES: usize = 65_507;

const IPV4_HEADER_BYTES: usize = 20;
const UDP_HEADER_BYTES: usize = 8;
const ETHERNET_MIN_FRAME_BYTES: usize = 60;
const SNAPLEN_BYTES: u32 = 262_144;
const IP_TTL: u8 = 64;

/// Timestamp resolution of the pcap file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TimestampResolution {
    /// Microseconds (magic a1b2c3d4), what most tools write.
    Microsecond,
    /// Nanoseconds (magic a1b23c4d).
    #[default]
    Nanosecond,
}

/// Writer settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriterOptions {
    /// Timestamp resolution.
    pub resolution: TimestampResolution,
    /// Largest IPv4 packet (header included) on the wire; larger datagrams are fragmented.
    pub mtu: usize,
    /// VLAN IDs to tag every frame with, outermost first (the outer ones as 802.1ad service
    /// tags, the innermost as an 802.1Q tag). Empty: untagged.
    pub vlan_ids: Vec<u16>,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            resolution: TimestampResolution::default(),
            mtu: DEFAULT_MTU_BYTES,
            vlan_ids: Vec::new(),
        }
    }
}

/// Errors of the writer.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The output failed.
    #[error("writing capture: {0}")]
    Io(#[from] io::Error),
    /// Only IPv4 datagrams are written.
    #[error("cannot write {src} -> {dst}: only IPv4 addresses are supported")]
    NotIpv4 {
        /// Sender.
        src: SocketAddr,
        /// Destination.
        dst: SocketAddr,
    },
    /// The payload does not fit one UDP/IPv4 datagram.
    #[error("UDP payload of {len} bytes exceeds the IPv4 maximum of {MAX_UDP_PAYLOAD_BYTES}")]
    PayloadTooLarge {
        /// Payload length.
        len: usize,
    },
    /// The MTU is below what IPv4 allows.
    #[error("MTU {mtu} is below the IPv4 minimum of {MIN_MTU_BYTES} bytes")]
    MtuTooSmall {
        /// The MTU asked for.
        mtu: usize,
    },
    /// The time does not fit a pcap record (seconds are 32-bit: after 2106-02-07).
    #[error("time {host_time_ns} ns does not fit a pcap timestamp (32-bit seconds)")]
    TimeOutOfRange {
        /// The time.
        host_time_ns: u64,
    },
    /// A VLAN ID above 4095.
    #[error("VLAN ID {0} is out of range 0..=4095")]
    VlanOutOfRange(u16),
}

/// Writes datagrams to a pcap stream. Give it a buffered writer.
#[derive(Debug)]
pub struct PcapWriter<W: Write> {
    out: W,
    options: WriterOptions,
    next_id: u16,
    /// Reused: UDP header + payload of the datagram being written.
    datagram: Vec<u8>,
    /// Reused: one Ethernet frame.
    frame: Vec<u8>,
}

impl<W: Write> PcapWriter<W> {
    /// Writes the pcap file header (Ethernet link type) and returns the writer.
    pub fn new(mut out: W, options: WriterOptions) -> Result<Self, WriteError> {
        if options.mtu < MIN_MTU_BYTES {
            return Err(WriteError::MtuTooSmall { mtu: options.mtu });
        }
        if let Some(&id) = options.vlan_ids.iter().find(|&&id| id > 0x0fff) {
            return Err(WriteError::VlanOutOfRange(id));
        }
        let magic: u32 = match options.resolution {
            TimestampResolution::Microsecond => 0xa1b2_c3d4,
            TimestampResolution::Nanosecond => 0xa1b2_3c4d,
        };
        let mut header = Vec::with_capacity(24);
        header.extend_from_slice(&magic.to_le_bytes());
        header.extend_from_slice(&2u16.to_le_bytes());
        header.extend_from_slice(&4u16.to_le_bytes());
        header.extend_from_slice(&0i32.to_le_bytes()); // thiszone
        header.extend_from_slice(&0u32.to_le_bytes()); // sigfigs
        header.extend_from_slice(&SNAPLEN_BYTES.to_le_bytes());
        header.extend_from_slice(&1u32.to_le_bytes()); // LINKTYPE_ETHERNET
        out.write_all(&header)?;
        Ok(Self {
            out,
            options,
            next_id: 0,
            datagram: Vec::new(),
            frame: Vec::new(),
        })
    }

    /// Writes one datagram, fragmenting it at the MTU.
    pub fn write(&mut self, d: &Datagram<'_>) -> Result<(), WriteError> {
        let (IpAddr::V4(src_ip), IpAddr::V4(dst_ip)) = (d.src.ip(), d.dst.ip()) else {
            return Err(WriteError::NotIpv4 {
                src: d.src,
                dst: d.dst,
            });
        };
        if d.payload.len() > MAX_UDP_PAYLOAD_BYTES {
            return Err(WriteError::PayloadTooLarge {
                len: d.payload.len(),
            });
        }
        let secs = d.host_time_ns / 1_000_000_000;
        let ts_sec = u32::try_from(secs).map_err(|_| WriteError::TimeOutOfRange {
            host_time_ns: d.host_time_ns,
        })?;
        let sub_ns = (d.host_time_ns % 1_000_000_000) as u32;
        let ts_frac = match self.options.resolution {
            TimestampResolution::Microsecond => sub_ns / 1_000,
            TimestampResolution::Nanosecond => sub_ns,
        };

        // UDP header and payload: the IP payload to be cut into fragments.
        let udp_len = UDP_HEADER_BYTES + d.payload.len();
        self.datagram.clear();
        self.datagram.extend_from_slice(&d.src.port().to_be_bytes());
        self.datagram.extend_from_slice(&d.dst.port().to_be_bytes());
        self.datagram
            .extend_from_slice(&(udp_len as u16).to_be_bytes());
        self.datagram.extend_from_slice(&[0, 0]);
        self.datagram.extend_from_slice(d.payload);
        let checksum = udp_checksum(src_ip, dst_ip, &self.datagram);
        if let Some(c) = self.datagram.get_mut(6..8) {
            c.copy_from_slice(&checksum.to_be_bytes());
        }

        let id = self.next_id;
        self.next_id = self.next_id.wrapping_add(1);
        // Every fragment but the last carries a multiple of 8 bytes (the offset unit).
        let per_fragment = (self.options.mtu - IPV4_HEADER_BYTES) / 8 * 8;
        let mut offset = 0;
        loop {
            let end = (offset + per_fragment).min(udp_len);
            let more = end < udp_len;
            let piece = self.datagram.get(offset..end).unwrap_or(&[]);
            build_frame(
                &mut self.frame,
                &self.options.vlan_ids,
                src_ip,
                dst_ip,
                id,
                offset,
                more,
                piece,
            );
            let len = self.frame.len() as u32;
            let mut record = [0u8; 16];
            record[..4].copy_from_slice(&ts_sec.to_le_bytes());
            record[4..8].copy_from_slice(&ts_frac.to_le_bytes());
            record[8..12].copy_from_slice(&len.to_le_bytes());
            record[12..].copy_from_slice(&len.to_le_bytes());
            self.out.write_all(&record)?;
            self.out.write_all(&self.frame)?;
            if !more {
                return Ok(());
            }
            offset = end;
        }
    }

    /// Flushes and returns the underlying writer.
    pub fn into_inner(mut self) -> Result<W, WriteError> {
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Writes `datagrams` to a new pcap file at `path`.
pub fn write_pcap_file<'d>(
    path: impl AsRef<std::path::Path>,
    datagrams: impl IntoIterator<Item = Datagram<'d>>,
    options: WriterOptions,
) -> Result<(), WriteError> {
    let file = std::fs::File::create(path)?;
    let mut writer = PcapWriter::new(io::BufWriter::with_capacity(1 << 20, file), options)?;
    for d in datagrams {
        writer.write(&d)?;
    }
    writer
        .into_inner()?
        .into_inner()
        .map_err(|e| e.into_error())?;
    Ok(())
}

/// One Ethernet frame carrying one IPv4 packet (a whole datagram or one fragment of it).
#[allow(clippy::too_many_arguments)]
fn build_frame(
    frame: &mut Vec<u8>,
    vlan_ids: &[u16],
    src: Ipv4Addr,
    dst: Ipv4Addr,
    id: u16,
    offset: usize,
    more: bool,
    piece: &[u8],
) {
    frame.clear();
    // Locally administered MACs derived from the addresses: readable in Wireshark, never real.
    let dst_oct = dst.octets();
    let src_oct = src.octets();
    frame.extend_from_slice(&[0x02, 0x00]);
    frame.extend_from_slice(&dst_oct);
    frame.extend_from_slice(&[0x02, 0x00]);
    frame.extend_from_slice(&src_oct);
    for (i, &vid) in vlan_ids.iter().enumerate() {
        let tpid: u16 = if i + 1 == vlan_ids.len() {
            0x8100
        } else {
            0x88a8
        };
        frame.extend_from_slice(&tpid.to_be_bytes());
        frame.extend_from_slice(&vid.to_be_bytes());
    }
    frame.extend_from_slice(&0x0800u16.to_be_bytes());
    let ip_start = frame.len();
    let total = (IPV4_HEADER_BYTES + piece.len()) as u16;
    let flags_offset = (offset / 8) as u16 | if more { 0x2000 } else { 0 };
    frame.extend_from_slice(&[0x45, 0]);
    frame.extend_from_slice(&total.to_be_bytes());
    frame.extend_from_slice(&id.to_be_bytes());
    frame.extend_from_slice(&flags_offset.to_be_bytes());
    frame.extend_from_slice(&[IP_TTL, 17, 0, 0]);
    frame.extend_from_slice(&src_oct);
    frame.extend_from_slice(&dst_oct);
    let checksum = frame
        .get(ip_start..)
        .map_or(0, |header| !fold(sum16(header, 0)));
    if let Some(c) = frame.get_mut(ip_start + 10..ip_start + 12) {
        c.copy_from_slice(&checksum.to_be_bytes());
    }
    frame.extend_from_slice(piece);
    if frame.len() < ETHERNET_MIN_FRAME_BYTES {
        frame.resize(ETHERNET_MIN_FRAME_BYTES, 0);
    }
}

/// The ones'-complement sum of 16-bit big-endian words (RFC 1071), unfolded.
fn sum16(bytes: &[u8], mut acc: u64) -> u64 {
    let mut words = bytes.chunks_exact(2);
    for w in &mut words {
        if let &[hi, lo] = w {
            acc += u64::from(u16::from_be_bytes([hi, lo]));
        }
    }
    if let &[last] = words.remainder() {
        acc += u64::from(last) << 8;
    }
    acc
}

fn fold(mut acc: u64) -> u16 {
    while acc > 0xffff {
        acc = (acc & 0xffff) + (acc >> 16);
    }
    acc as u16
}

/// The UDP checksum over the IPv4 pseudo-header and `udp` (header with a zero checksum field).
pub(crate) fn udp_checksum(src: Ipv4Addr, dst: Ipv4Addr, udp: &[u8]) -> u16 {
    let mut acc = sum16(&src.octets(), 0);
    acc = sum16(&dst.octets(), acc);
    acc += 17 + udp.len() as u64;
    let c = !fold(sum16(udp, acc));
    // Zero means "no checksum" in IPv4 UDP; a computed zero is sent as all ones (RFC 768).
    if c == 0 { 0xffff } else { c }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ip_header_checksum_verifies() {
        let mut frame = Vec::new();
        build_frame(
            &mut frame,
            &[],
            Ipv4Addr::new(192, 168, 1, 10),
            Ipv4Addr::new(192, 168, 1, 1),
            0x1c46,
            0,
            false,
            &[0u8; 30],
        );
        // A header including its checksum sums to 0xffff.
        assert_eq!(fold(sum16(&frame[14..34], 0)), 0xffff);
    }

    #[test]
    fn udp_checksum_matches_a_known_packet() {
        // RFC 1071 style check: recomputing over the packet with its checksum in place gives 0.
        let src = Ipv4Addr::new(10, 0, 0, 1);
        let dst = Ipv4Addr::new(10, 0, 0, 2);
        let mut udp = vec![
            0x1d, 0x4e, 0x1d, 0x4e, 0, 13, 0, 0, b'h', b'e', b'l', b'l', b'o',
        ];
        let c = udp_checksum(src, dst, &udp);
        udp[6..8].copy_from_slice(&c.to_be_bytes());
        let mut acc = sum16(&src.octets(), 0);
        acc = sum16(&dst.octets(), acc);
        acc += 17 + udp.len() as u64;
        assert_eq!(fold(sum16(&udp, acc)), 0xffff);
    }
}
